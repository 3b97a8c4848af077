"""zenoh session configuration: a typed options model and the builder of ``zenoh.Config``.

The embedded default is a peer listening on an explicit loopback endpoint with
multicast scouting off, so that nothing is discovered or exposed by accident. Client
mode connects to a router. An optional zenoh JSON5 config file is loaded first and the
explicit options are applied on top of it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Literal

import zenoh
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

ZenohMode = Literal["peer", "client", "router"]


def zenoh_reason(exc: Exception) -> str:
    """zenoh's own message of an error, without its Rust source locations."""
    text = str(exc)
    m = re.search(r'msg: "(.*?)"', text)
    return (m.group(1) if m else text).split(" at /")[0]


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` when zenoh reads it as one (``<protocol>/<address>``, e.g.
    ``tcp/127.0.0.1:7447``); else ValueError with zenoh's reason. Only the form is checked:
    whether the address resolves or listens shows when the session opens."""
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
    except zenoh.ZError as exc:
        raise ValueError(f"{endpoint!r} is not a zenoh endpoint ({zenoh_reason(exc)})") from None
    return endpoint


Endpoints = Annotated[
    tuple[str, ...], AfterValidator(lambda v: tuple(check_endpoint(e) for e in v))
]
"""zenoh endpoints, each checked by :func:`check_endpoint`."""


class ZenohOptions(BaseModel):
    """How a process joins zenoh. ``None`` leaves zenoh's (or the config file's) value."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: ZenohMode = Field("peer", description="peer (embedded), client (via a router), router")
    listen: Endpoints = Field((), description="endpoints to listen on, tcp/127.0.0.1:7447")
    connect: Endpoints = Field((), description="endpoints to connect to, e.g. tcp/zenoh:7447")
    multicast_scouting: bool = Field(False, description="discover peers/routers by multicast")
    config_file: Path | None = Field(None, description="zenoh JSON5 config applied first")
    shared_memory: bool | None = Field(
        None, description="same-host shared-memory transport (zenoh 1.10 default: on)"
    )
    connect_timeout_ms: int | None = Field(
        None, ge=-1, description="-1: keep retrying until the router is up (client mode)"
    )
    drop_wait_us: int | None = Field(
        None, ge=0, le=1_000_000, description="DROP wait for an ordinary message, µs"
    )
    fragment_drop_wait_us: int | None = Field(
        None, ge=0, le=10_000_000, description="DROP wait for a fragmented message, µs"
    )
    tx_queue_size: int | None = Field(
        None, ge=1, le=16, description="tx batches queued per priority (zenoh default 2)"
    )
    user: str | None = Field(None, description="zenoh user/password authentication: user")
    password: str | None = Field(None, repr=False, description="its password (never logged)")
    password_file: Path | None = Field(
        None, description="file holding the password (first line), e.g. a docker secret"
    )
    auth_dictionary_file: Path | None = Field(
        None, description="router side: the user:password file that sessions must match"
    )
    tls_root_ca: Path | None = Field(
        None, description="mutual TLS on tls/ endpoints: the CA both sides' certificates chain to"
    )
    tls_certificate: Path | None = Field(
        None, description="this process's certificate (PEM), presented listening and connecting"
    )
    tls_private_key: Path | None = Field(None, description="its private key (PEM)")

    @property
    def where(self) -> str:
        """Where this process joins zenoh, for messages: its connect (else listen)
        endpoints."""
        return ", ".join(self.connect or self.listen) or "the endpoints of its zenoh config"

    def resolved_password(self) -> str | None:
        """The password, read from ``password_file`` when given. Raises TransportError-free
        OSError / ValueError for an unreadable or empty file (the caller reports it)."""
        if self.password_file is not None:
            text = self.password_file.read_text(encoding="utf-8").splitlines()
            if not text or not text[0].strip():
                raise ValueError(f"zenoh password file {self.password_file} is empty")
            return text[0].strip()
        return self.password


def build_config(options: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` for ``options`` (file first, then explicit keys)."""
    config = (
        zenoh.Config.from_file(str(options.config_file))
        if options.config_file is not None
        else zenoh.Config()
    )

    def put(key: str, value: object) -> None:
        config.insert_json5(key, json.dumps(value))

    put("mode", options.mode)
    tls = (options.tls_root_ca, options.tls_certificate, options.tls_private_key)
    if any(p is not None for p in tls):
        if any(p is None for p in tls):
            raise ValueError("mutual TLS needs a root CA, a certificate and its private key")
        # mutual TLS: both ends present a certificate of the CA, and access control can name
        # the other end by its certificate's common name (the mesh of the cluster routers)
        ca, cert, key = (str(p) for p in tls)
        put(
            "transport/link/tls",
            {
                "root_ca_certificate": ca,
                "listen_certificate": cert,
                "listen_private_key": key,
                "connect_certificate": cert,
                "connect_private_key": key,
                "enable_mtls": True,
                "verify_name_on_connect": True,
            },
        )
    if options.user is not None:
        password = options.resolved_password()
        if not password:
            raise ValueError("zenoh user set without a password (or password file)")
        put("transport/auth/usrpwd/user", options.user)
        put("transport/auth/usrpwd/password", password)
    if options.auth_dictionary_file is not None:
        put("transport/auth/usrpwd/dictionary_file", str(options.auth_dictionary_file))
    if options.listen or options.config_file is None:
        # Without a file, an empty list means "listen nowhere" (a pure client or a
        # connecting peer), not zenoh's default of every interface.
        put("listen/endpoints", list(options.listen))
    if options.connect or options.config_file is None:
        put("connect/endpoints", list(options.connect))
    put("scouting/multicast/enabled", options.multicast_scouting)
    if options.shared_memory is not None:
        put("transport/shared_memory/enabled", options.shared_memory)
    if options.connect_timeout_ms is not None:
        put("connect/timeout_ms", options.connect_timeout_ms)
        if options.connect_timeout_ms < 0:
            put("connect/exit_on_failure", False)
    drop = "transport/link/tx/queue/congestion_control/drop"
    if options.drop_wait_us is not None:
        put(f"{drop}/wait_before_drop", options.drop_wait_us)
    if options.fragment_drop_wait_us is not None:
        put(f"{drop}/max_wait_before_drop_fragments", options.fragment_drop_wait_us)
    if options.tx_queue_size is not None:
        size = options.tx_queue_size
        put(
            "transport/link/tx/queue/size",
            {
                "control": 2,
                "real_time": size,
                "interactive_high": size,
                "interactive_low": size,
                "data_high": size,
                "data": size,
                "data_low": size,
                "background": size,
            },
        )
    return config


def loopback_options(port: int, *, listen: bool) -> ZenohOptions:
    """Peer options on ``tcp/127.0.0.1:<port>``: the listening side or the connecting side."""
    endpoint = f"tcp/127.0.0.1:{port}"
    if listen:
        return ZenohOptions(mode="peer", listen=(endpoint,))
    return ZenohOptions(mode="peer", connect=(endpoint,))
