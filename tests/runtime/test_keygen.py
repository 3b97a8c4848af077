"""``stillpoint keygen``: the deployment's secrets, and the mesh routers' certificates."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from service.runtime.keygen import MESH_ROUTERS, mesh_certificates, write_secrets
from service.transport import ZenohOptions
from service.transport.config import build_config


def _cn(name: x509.Name) -> str:
    return str(name.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_mesh_certificates_chain_to_a_fresh_ca_per_call() -> None:
    files = mesh_certificates()
    assert set(files) == {"mesh_ca.pem"} | {
        f"{r}.{x}" for r in MESH_ROUTERS for x in ("pem", "key")
    }
    ca = x509.load_pem_x509_certificate(files["mesh_ca.pem"].encode())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for router in MESH_ROUTERS:
        cert = x509.load_pem_x509_certificate(files[f"{router}.pem"].encode())
        assert _cn(cert.subject) == router
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert router in sans.get_values_for_type(x509.DNSName)
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(usage)
        private = load_pem_private_key(files[f"{router}.key"].encode(), password=None)
        assert isinstance(private, ec.EllipticCurvePrivateKey)
        public = cert.public_key()
        assert isinstance(public, ec.EllipticCurvePublicKey)
        assert private.public_key().public_numbers() == public.public_numbers()
    # another call: another CA, so its certificates do not chain to the first one's
    other = x509.load_pem_x509_certificate(mesh_certificates()["zenoh1.pem"].encode())
    with pytest.raises(InvalidSignature):
        other.verify_directly_issued_by(ca)
    assert "BEGIN PRIVATE KEY" not in files["mesh_ca.pem"], "the CA's key is not kept"


def test_write_secrets_keeps_every_file_private(tmp_path: Path) -> None:
    written = write_secrets(tmp_path / "s")
    names = {p.name for p in written}
    assert {"mesh_ca.pem", "zenoh1.key", "zenoh2.pem", "zenoh_users"} <= names
    for path in written:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    with pytest.raises(FileExistsError):
        write_secrets(tmp_path / "s")


def test_mutual_tls_needs_all_three_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mutual TLS needs"):
        build_config(ZenohOptions(mode="router", tls_root_ca=tmp_path / "ca.pem"))
    config = build_config(
        ZenohOptions(
            mode="router",
            tls_root_ca=tmp_path / "ca.pem",
            tls_certificate=tmp_path / "r.pem",
            tls_private_key=tmp_path / "r.key",
        )
    )
    assert config.get_json("transport/link/tls/enable_mtls") == "true"
    assert config.get_json("transport/link/tls/connect_certificate") == f'"{tmp_path / "r.pem"}"'
