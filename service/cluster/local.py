"""The local worker processes of a control plane (``STILLPOINT_WORKERS`` > 0 with
``STILLPOINT_LOCAL_WORKERS``): where they connect, and their supervisor.

Light on purpose (no engine, no API stack): ``stillpoint serve`` starts its workers
before it imports the API, so the three processes' imports overlap (about 3 s each on
2 cores). A worker started before the control plane's router listens waits for it
(:data:`CONNECT_TIMEOUT_MS`), then exits and is restarted.
"""

from __future__ import annotations

import builtins
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

from service.settings import Settings
from service.transport.config import ZenohOptions

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_MS = 30_000
"""How long a local worker waits for the control plane's router at start (ms), unless
``STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS`` says otherwise."""


def control_plane_options(settings: Settings) -> ZenohOptions:
    options = settings.zenoh_options()
    if options.mode == "peer" and options.listen:
        return options.model_copy(update={"mode": "router"})
    return options


def local_endpoints(options: ZenohOptions) -> tuple[str, ...]:
    """Where local workers connect: the routers the control plane connects to, else its
    own listen endpoints (a wildcard address on loopback)."""
    if options.mode == "client" or not options.listen:
        return options.connect
    return tuple(e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in options.listen)


def start_local_workers(settings: Settings) -> LocalWorkers | None:
    """The control plane's local workers, started (None when it has none): clients of
    its router (:func:`local_endpoints`), on its environment (zenoh user, password file,
    log level) but never its listen endpoints or its own worker count."""
    if settings.workers <= 0 or not settings.local_workers:
        return None
    options = control_plane_options(settings)
    connect = [a for e in local_endpoints(options) for a in ("--connect", e)]
    timeout = settings.zenoh_connect_timeout_ms
    workers = LocalWorkers(
        settings.workers,
        ["--zenoh-mode", "client", *connect],
        {
            "STILLPOINT_ZENOH_LISTEN": "",
            "STILLPOINT_WORKERS": "0",
            "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": str(
                CONNECT_TIMEOUT_MS if timeout is None else timeout
            ),
        },
    )
    workers.start()
    return workers


class LocalWorkers:
    """``count`` local ``stillpoint worker`` processes, restarted when one exits."""

    def __init__(self, count: int, argv: Sequence[str], env: dict[str, str] | None = None) -> None:
        self._count = count
        self._argv = list(argv)
        self._env = {**os.environ, **(env or {})}
        host = socket.gethostname().split(".")[0] or "host"
        self._ids = [
            "".join(c if c.isalnum() or c in "-_" else "-" for c in f"{host}-{os.getpid()}-{i}")
            for i in range(count)
        ]
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0

    @property
    def ids(self) -> builtins.list[str]:
        return list(self._ids)

    @property
    def count(self) -> int:
        return self._count

    def _spawn(self, wid: str) -> None:
        self._procs[wid] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.cli",
                "worker",
                "--id",
                wid,
                "--parent-pid",
                str(os.getpid()),
                *self._argv,
            ],
            env=self._env,
            stdin=subprocess.DEVNULL,
        )

    def start(self) -> None:
        for wid in self._ids:
            self._spawn(wid)
        self._thread = threading.Thread(target=self._supervise, name="local-workers", daemon=True)
        self._thread.start()
        log.info("started %d local worker(s): %s", self._count, ", ".join(self._ids))

    def _supervise(self) -> None:
        backoff: dict[str, float] = {}
        while not self._stop.wait(0.5):
            for wid, proc in list(self._procs.items()):
                if proc.poll() is None or self._stop.is_set():
                    continue
                now = time.monotonic()
                if now < backoff.get(wid, 0.0):
                    continue
                log.warning("local worker %s exited (%s): restarting", wid, proc.returncode)
                backoff[wid] = now + 2.0
                self.restarts += 1
                self._spawn(wid)

    def close(self) -> None:
        """Stop the supervisor, then every worker (SIGTERM, SIGKILL after 15 s); again:
        nothing more to do."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        for proc in self._procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self._procs.values():
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
