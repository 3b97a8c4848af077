"""Run uvicorn in a background thread and stop on SIGINT/SIGTERM from the main thread.

uvicorn's own signal capture re-raises the signal after shutdown, which would kill the
process before the feed manager and zenoh session are closed. Here the main thread owns
the signals (:class:`StopSignal`), the server runs in a thread without signal handlers,
and the caller closes everything in order once the server has stopped.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from types import FrameType

import uvicorn
from fastapi import FastAPI

log = logging.getLogger(__name__)


class ServerStartError(RuntimeError):
    """uvicorn did not start (port taken, bad host, ...)."""


class StopSignal:
    """A context manager that turns SIGINT/SIGTERM into a stop request (main thread only).

    A second SIGINT while stopping restores the default handler, so a third one kills.

    The handler takes no lock. Python runs it on the main thread between two bytecodes,
    possibly while that thread is inside ``threading.Event.wait`` holding the event's
    lock: setting the event there deadlocks the process (seen: a demo that ignored SIGTERM
    and its own ``--duration`` for 40 minutes). The handler only records the signal;
    :meth:`wait` polls for it in short slices.
    """

    POLL_S = 0.05
    """How soon :meth:`wait` notices a signal."""

    def __init__(self) -> None:
        self.event = threading.Event()  # set() from other threads
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is not None and signum == signal.SIGINT:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
        self.received = signum  # a plain assignment: no lock (see the class docstring)

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc_info: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()

    def is_set(self) -> bool:
        return self.received is not None or self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """True once a stop was requested (a signal, or ``set()``), False after
        ``timeout`` s without one (None: wait for ever)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = self.POLL_S
            if deadline is not None:
                left = min(left, deadline - time.monotonic())
            if left <= 0:
                return False
            self.event.wait(left)
        return True

    def set(self) -> None:
        self.event.set()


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
