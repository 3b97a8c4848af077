"""``stillpoint keygen``: strong random API keys and zenoh credentials.

``stillpoint keygen`` prints one API key (``secrets.token_urlsafe(32)``: 256 bits).
``stillpoint keygen --out DIR`` writes the secrets of the compose deployment
(docs/DEPLOY.md, "Secrets"), each file mode 0600 in a directory of mode 0700, and refuses
to overwrite existing ones unless ``--force``:

    keys.env                    STILLPOINT_API_KEY=... and STILLPOINT_VIEWER_KEY=...
    zenoh_users                 the router's user:password dictionary
    zenoh_<user>_password       each client's password (camera, stillpoint, viewer) and
                                the routers' own (router: the mesh of the cluster compose)
    mesh_ca.pem                 the CA of the cluster's router mesh (its key is not kept)
    <router>.pem, <router>.key  each mesh router's certificate and key (zenoh1, zenoh2):
                                mutual TLS between the routers, which name each other by
                                the certificate's common name (deploy/zenoh-router-cluster.json5)

The CA signs the routers' certificates and is then forgotten: nobody can issue another
router identity from these files. Adding a router means ``--force`` (new secrets for all).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import secrets
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from service.settings import key_weakness

ZENOH_USERS = ("camera", "stillpoint", "viewer", "router")
"""zenoh users of the compose deployments: cameras, the service, viewers (see the ACL of
deploy/zenoh-router.json5), and the routers of the cluster's mesh, which authenticate to
each other (deploy/zenoh-router-cluster.json5)."""


MESH_ROUTERS = ("zenoh1", "zenoh2")
"""The routers of the cluster compose's mesh: each gets a certificate whose common name
(and DNS name) is its compose service name."""

CERT_DAYS = 3650


def new_key() -> str:
    """A fresh API key: 32 random bytes, URL-safe base64 (43 characters)."""
    key = secrets.token_urlsafe(32)
    assert key_weakness(key) is None
    return key


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _pem_key(key: ec.EllipticCurvePrivateKey) -> str:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    ).decode()


def mesh_certificates(routers: tuple[str, ...] = MESH_ROUTERS) -> dict[str, str]:
    """File name -> PEM of a fresh mesh CA (``mesh_ca.pem``) and, per router, a certificate
    (``<router>.pem``: common name and DNS name the router's, also ``localhost`` and
    127.0.0.1 for a mesh on one host; server and client use) and its key
    (``<router>.key``), all ECDSA P-256. The CA's key is dropped."""
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=CERT_DAYS)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("stillpoint mesh CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    files = {"mesh_ca.pem": ca.public_bytes(serialization.Encoding.PEM).decode()}
    for router in routers:
        key = ec.generate_private_key(ec.SECP256R1())
        names: list[x509.GeneralName] = [
            x509.DNSName(router),
            x509.DNSName("localhost"),
            x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
        ]
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(router))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        files[f"{router}.pem"] = cert.public_bytes(serialization.Encoding.PEM).decode()
        files[f"{router}.key"] = _pem_key(key)
    return files


def secret_files() -> dict[str, str]:
    """File name -> content of every secret of the compose deployment (fresh values)."""
    passwords = {user: secrets.token_urlsafe(24) for user in ZENOH_USERS}
    files = {
        "keys.env": f"STILLPOINT_API_KEY={new_key()}\nSTILLPOINT_VIEWER_KEY={new_key()}\n",
        "zenoh_users": "".join(f"{user}:{pw}\n" for user, pw in passwords.items()),
    }
    files.update({f"zenoh_{user}_password": f"{pw}\n" for user, pw in passwords.items()})
    files.update(mesh_certificates())
    return files


def write_secrets(out: Path, *, force: bool = False) -> list[Path]:
    """Write :func:`secret_files` into ``out``; FileExistsError unless ``force``."""
    files = secret_files()
    out.mkdir(parents=True, exist_ok=True, mode=0o700)
    out.chmod(0o700)
    existing = [out / name for name in files if (out / name).exists()]
    if existing and not force:
        raise FileExistsError(
            f"{existing[0]} exists: keep it, or pass --force to replace every secret"
        )
    written = []
    for name, content in files.items():
        path = out / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(content)
        path.chmod(0o600)
        written.append(path)
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="write the compose deployment's secrets here")
    parser.add_argument("--force", action="store_true", help="replace existing secret files")


def run(args: argparse.Namespace) -> int:
    if args.out is None:
        print(new_key())
        return 0
    try:
        written = write_secrets(args.out, force=args.force)
    except (FileExistsError, OSError) as exc:
        print(f"stillpoint keygen: {exc}", file=sys.stderr)
        return 1
    for path in written:
        print(f"wrote {path}")
    return 0
