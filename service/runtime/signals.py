"""Turn SIGINT/SIGTERM into a stop request that the main thread polls (:class:`StopSignal`).

Its own module, without the API stack: the worker and the router use it too.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from types import FrameType

from service.transport import Transport, TransportCancelled, TransportError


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


def open_or_exit_code(transport: Transport, prog: str) -> int | None:
    """Open ``transport`` for a command line ``prog``: None once open, else its exit code
    with the reason printed: 0 when a stop ended the wait for zenoh (the transport's
    ``cancel``), 1 when the session cannot open."""
    try:
        transport.open()
    except TransportCancelled:
        print(f"{prog}: stopped while waiting for zenoh", flush=True)
        return 0
    except TransportError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    return None
