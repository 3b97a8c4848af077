"""Run uvicorn in a background thread and stop on SIGINT/SIGTERM from the main thread.

uvicorn's own signal capture re-raises the signal after shutdown, which would kill the
process before the feed manager and zenoh session are closed. Here the main thread owns
the signals (``service.runtime.signals.StopSignal``), the server runs in a thread without
signal handlers, and the caller closes everything in order once the server has stopped.
"""

from __future__ import annotations

import logging
import threading
import time

import uvicorn
from fastapi import FastAPI

log = logging.getLogger(__name__)


class ServerStartError(RuntimeError):
    """uvicorn did not start (port taken, bad host, ...)."""


class ApiServer:
    """uvicorn serving ``app`` on ``host:port`` in a daemon thread."""

    def __init__(self, app: FastAPI, host: str, port: int, log_level: str = "info") -> None:
        config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level=log_level.lower(),
            lifespan="auto",
            access_log=False,
            timeout_graceful_shutdown=3,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="uvicorn", daemon=True)
        self.host = host
        self.port = port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self, timeout_s: float = 15.0) -> None:
        """Start serving; raises ServerStartError when uvicorn does not come up."""
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive():
                raise ServerStartError(
                    f"the API server could not start on {self.host}:{self.port} "
                    "(is the port in use?)"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise ServerStartError(f"the API server did not start within {timeout_s:.0f} s")
            time.sleep(0.02)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def request_stop(self) -> None:
        """Stop accepting connections and finish the open ones (returns at once)."""
        self._server.should_exit = True

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask uvicorn to exit and wait for its thread (bounded)."""
        self.request_stop()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self._server.force_exit = True
                self._thread.join(2.0)
