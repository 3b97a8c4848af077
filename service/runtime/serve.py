"""``stillpoint serve``: the streaming service alone (zenoh + feeds + REST API).

Settings come from the environment (``STILLPOINT_*``, see docs/DEPLOY.md); the flags
below override single values. Runs until SIGINT/SIGTERM, then closes the API server,
the feed workers and the zenoh session in that order.

Light to import (the settings helpers serve ``stillpoint worker`` too): the API and
engine stack is imported in :func:`run`, after the local workers have been started.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from service.runtime.signals import StopSignal
from service.runtime.threads import limit_threads
from service.settings import Settings
from service.transport import TransportCancelled, TransportError

log = logging.getLogger(__name__)

# flag dest -> Settings field
_OVERRIDES = {
    "host": "api_host",
    "port": "api_port",
    "state_file": "state_file",
    "feeds_file": "feeds_file",
    "log_level": "log_level",
    "zenoh_mode": "zenoh_mode",
    "listen": "zenoh_listen",
    "connect": "zenoh_connect",
    "zenoh_config": "zenoh_config_file",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="REST bind address (STILLPOINT_API_HOST)")
    parser.add_argument("--port", type=int, help="REST port (STILLPOINT_API_PORT)")
    parser.add_argument("--state-file", type=Path, help="feed state file (STILLPOINT_STATE_FILE)")
    parser.add_argument("--feeds-file", type=Path, help="declarative feeds YAML/JSON")
    parser.add_argument("--log-level", help="DEBUG, INFO, WARNING, ...")
    parser.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help="zenoh listen")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh connect")
    parser.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config file")


def settings_from(args: argparse.Namespace, **extra: Any) -> Settings:
    """Settings from the environment, overridden by the flags given and by ``extra``."""
    overrides: dict[str, Any] = {}
    for dest, field in _OVERRIDES.items():
        value = getattr(args, dest, None)
        if value is not None:
            overrides[field] = tuple(value) if isinstance(value, list) else value
    overrides.update(extra)
    return Settings(**overrides)


def settings_error(exc: ValidationError) -> str:
    """One readable line per invalid setting."""
    lines = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        lines.append(f"  {('STILLPOINT_' + loc.upper()) if loc else 'settings'}: {msg}")
    return "invalid settings:\n" + "\n".join(lines)


def configure_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from(args)
    except ValidationError as exc:
        print(settings_error(exc), file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    from service.cluster.local import start_local_workers

    with StopSignal() as stop:
        # the local workers first: their imports overlap the API stack's, just below
        workers = start_local_workers(settings)
        try:
            # this process runs feeds too when workers=0
            limit_threads(settings.blas_threads, settings.opencv_threads, settings.workers == 0)
            from service.feeds import FeedStoreError
            from service.runtime.server import ServerStartError
            from service.runtime.service import running_service
        except BaseException:
            if workers is not None:
                workers.close()
            raise
        try:
            with running_service(settings, workers=workers, cancel=stop.is_set) as svc:
                opts = settings.zenoh_options()
                print(
                    f"stillpoint serving: API {svc.api_url} (docs {svc.api_url}/docs), "
                    f"zenoh {opts.mode} listen={list(opts.listen)} connect={list(opts.connect)}, "
                    f"{len(svc.manager.list())} feed(s)",
                    flush=True,
                )
                while not stop.wait(0.5):
                    if not svc.server.running:
                        log.error("the API server stopped unexpectedly")
                        return 1
                log.info("stopping (signal %s)", stop.received)
        except TransportCancelled:
            log.info("stopping (signal %s) while waiting for zenoh", stop.received)
        except (TransportError, FeedStoreError, ServerStartError) as exc:
            print(f"stillpoint serve: {exc}", file=sys.stderr)
            return 1
        finally:
            if workers is not None:  # closed with the service, unless it never started
                workers.close()
    print("stillpoint stopped", flush=True)
    return 0
