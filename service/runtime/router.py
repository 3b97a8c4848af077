"""A zenoh router in a Python process: ``python -m service.runtime.router``.

The same role as the ``eclipse/zenoh`` container of ``deploy/docker-compose.yml`` (zenohd),
for machines without Docker and for the end-to-end topology test: clients and the
service connect to it on ``--listen`` (default ``tcp/127.0.0.1:7447``); ``--connect`` joins
it to other routers (the cluster's mesh: ``--tls-*`` for its mutual TLS). Multicast
scouting is off unless ``--multicast`` is given. Prints one ``router ready`` line with its
zenoh id, then runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from service.runtime.signals import StopSignal, open_or_exit_code
from service.transport import DEFAULT_ENDPOINT, Transport, ZenohOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to connect to (repeatable): a mesh, e.g. tls/zenoh1:7448",
    )
    parser.add_argument("--config", type=Path, help="zenoh JSON5 config applied first")
    parser.add_argument("--multicast", action="store_true", help="enable multicast scouting")
    parser.add_argument(
        "--shared-memory",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="same-host shared memory for large messages (default: zenoh's)",
    )
    parser.add_argument(
        "--auth-dictionary",
        type=Path,
        help="user:password file for user/password authentication (overrides the config's)",
    )
    parser.add_argument("--user", help="user/password authentication to the routers it connects to")
    parser.add_argument("--password-file", type=Path, help="that user's password (first line)")
    tls = parser.add_argument_group(
        "mutual TLS on tls/ endpoints (the cluster's router mesh; stillpoint keygen writes them)"
    )
    tls.add_argument("--tls-ca", type=Path, help="the mesh CA (mesh_ca.pem)")
    tls.add_argument("--tls-cert", type=Path, help="this router's certificate (zenoh1.pem)")
    tls.add_argument("--tls-key", type=Path, help="its private key (zenoh1.key)")


def run(args: argparse.Namespace) -> int:
    options = ZenohOptions(
        mode="router",
        listen=tuple(args.listen or (DEFAULT_ENDPOINT,)),
        connect=tuple(args.connect or ()),
        config_file=args.config,
        multicast_scouting=args.multicast,
        auth_dictionary_file=args.auth_dictionary,
        user=args.user,
        password_file=args.password_file,
        shared_memory=args.shared_memory,
        tls_root_ca=args.tls_ca,
        tls_certificate=args.tls_cert,
        tls_private_key=args.tls_key,
    )
    with StopSignal() as stop:
        transport = Transport(options, cancel=stop.is_set)
        code = open_or_exit_code(transport, "router")
        if code is not None:
            return code
        try:
            zid = transport.session.zid()
            print(f"router ready zid={zid} listen={','.join(options.listen)}", flush=True)
            stop.wait()
        finally:
            transport.close()
    print("router stopped", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.runtime.router", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
