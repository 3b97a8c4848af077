"""StopSignal: a signal that arrives while the main thread is inside ``Event.wait`` (holding
the event's lock) must not deadlock the process, and every way to stop is seen by wait()."""

from __future__ import annotations

import signal
import threading

from service.runtime.signals import StopSignal


def test_a_signal_during_the_events_critical_section_does_not_deadlock() -> None:
    stop = StopSignal()
    # The handler runs on the thread that holds the event's lock (Python delivers signals
    # to the main thread between bytecodes, possibly inside Event.wait). Holding the lock
    # here and calling the handler from another thread shows whether the handler needs it.
    with stop.event._cond:  # type: ignore[attr-defined]
        handler = threading.Thread(target=stop._handle, args=(signal.SIGTERM, None))
        handler.start()
        handler.join(5.0)
        assert not handler.is_alive(), "the signal handler waits for the event's lock"
    assert stop.wait(0) and stop.received == signal.SIGTERM


def test_wait_times_out_then_sees_set_from_another_thread() -> None:
    stop = StopSignal()
    assert stop.wait(0.01) is False
    threading.Timer(0.05, stop.set).start()
    assert stop.wait(10.0) is True and stop.received is None


def test_a_real_signal_on_the_main_thread_stops_the_wait() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with StopSignal() as stop:
        signal.raise_signal(signal.SIGTERM)
        assert stop.wait(10.0) and stop.received == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) == before  # the previous handler is back
