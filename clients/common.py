"""Connection flags shared by the zenoh clients (publisher, recorder).

By default a client is a peer that connects to the embedded service on
``tcp/127.0.0.1:7447`` with multicast scouting off; ``--mode client --connect
tcp/router:7447`` joins through a router instead.
"""

from __future__ import annotations

import argparse
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from service.argtypes import endpoint
from service.transport.config import DEFAULT_ENDPOINT, ZenohOptions


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--mode --connect --listen --multicast --zenoh-config --shm/--no-shm``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode", choices=("peer", "client"), default="peer", help="zenoh mode (default peer)"
    )
    group.add_argument(
        "--connect",
        action="append",
        type=endpoint,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT} unless --listen)",
    )
    group.add_argument(
        "--listen",
        action="append",
        type=endpoint,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable",
    )
    group.add_argument("--multicast", action="store_true", help="enable multicast scouting")
    group.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config applied first")
    group.add_argument("--zenoh-user", help="zenoh user/password authentication: the user")
    group.add_argument(
        "--zenoh-password-file", type=Path, help="file with the zenoh password (first line)"
    )
    group.add_argument(
        "--shm",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="same-host shared memory (default: zenoh's)",
    )


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The options the flags of :func:`add_zenoh_arguments` describe."""
    connect = tuple(args.connect or ())
    listen = tuple(args.listen or ())
    if not connect and not listen and args.zenoh_config is None:
        connect = (DEFAULT_ENDPOINT,)
    return ZenohOptions(
        mode=args.mode,
        connect=connect,
        listen=listen,
        multicast_scouting=args.multicast,
        config_file=args.zenoh_config,
        shared_memory=args.shm,
        connect_timeout_ms=-1 if args.mode == "client" else None,
        user=getattr(args, "zenoh_user", None),
        password_file=getattr(args, "zenoh_password_file", None),
    )


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT / SIGTERM while the block runs (main thread only)."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: object) -> None:
        stop.set()

    for sig in previous:
        signal.signal(sig, handler)
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
