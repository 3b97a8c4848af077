"""The narrow transport interface: the only module that talks to zenoh sessions.

``Transport`` owns one zenoh session and hands out publishers and subscriptions that
speak plain Python types (:class:`Message`, bytes), so nothing else imports zenoh.

Quality of service (docs/WIRE.md, "QoS"): frames go out with ``CongestionControl.DROP``
at ``Priority.DATA_LOW``; meta at ``Priority.DATA``, IMU batches at ``Priority.DATA_HIGH``
(DROP) and control at ``Priority.INTERACTIVE_HIGH``. zenoh runs one tx pipeline per
priority, so a frame backlog never delays meta or control messages.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Self, TypeVar

import zenoh

from service.transport.config import ZenohOptions, build_config, zenoh_reason
from service.transport.mailbox import LatestMailbox

log = logging.getLogger(__name__)


class Channel(StrEnum):
    """What a publisher carries; decides its priority and congestion control."""

    FRAMES = "frames"
    META = "meta"
    CONTROL = "control"
    IMU = "imu"


_QOS: dict[Channel, tuple[zenoh.Priority, zenoh.CongestionControl]] = {
    Channel.FRAMES: (zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP),
    Channel.META: (zenoh.Priority.DATA, zenoh.CongestionControl.DROP),
    Channel.CONTROL: (zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.BLOCK),
    # small batches ahead of the frames they cover: above frames and meta, never blocking
    Channel.IMU: (zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.DROP),
}


class TransportError(RuntimeError):
    """The zenoh session could not be opened or an entity could not be declared."""


class TransportCancelled(TransportError):
    """The session was still waiting for zenoh (a router not up yet, connect timeout -1)
    when the transport's ``cancel`` asked to stop."""


@dataclass(frozen=True, slots=True)
class Message:
    """One received sample, copied out of zenoh.

    payload: the bytes; encoding: zenoh encoding string; attachment: bytes or None.
    received: wall clock at reception, seconds since the Unix epoch.
    received_mono: ``time.perf_counter()`` at reception, for in-process latencies.
    """

    key: str
    payload: bytes
    encoding: str
    attachment: bytes | None
    received: float
    received_mono: float


def _to_message(
    sample: zenoh.Sample, received: float | None = None, received_mono: float | None = None
) -> Message:
    attachment = sample.attachment
    return Message(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        encoding=str(sample.encoding),
        attachment=None if attachment is None else attachment.to_bytes(),
        received=time.time() if received is None else received,
        received_mono=time.perf_counter() if received_mono is None else received_mono,
    )


# A sample as it waits in a latest-wins mailbox: not copied out of zenoh until taken,
# so a frame that a newer one replaces costs no copy.
_Pending = tuple[zenoh.Sample, float, float]


class Publisher:
    """Puts messages on one key. Thread-safe (zenoh publishers are)."""

    def __init__(self, publisher: zenoh.Publisher, channel: Channel) -> None:
        self._pub = publisher
        self.channel = channel
        self.key = str(publisher.key_expr)
        self.sent = 0
        self._closed = False

    def put(self, payload: bytes, *, encoding: str, attachment: bytes | None = None) -> None:
        """Publish ``payload``. A DROP channel may drop it under congestion (never blocks)."""
        if self._closed:
            return
        self._pub.put(payload, encoding=encoding, attachment=attachment)
        self.sent += 1

    @property
    def has_subscribers(self) -> bool:
        """Whether any subscriber matching this key is currently known (zenoh matching).

        zenoh returns a ``MatchingStatus`` (its stubs say bool), which is always truthy: its
        ``matching`` field is the answer."""
        if self._closed:
            return False
        status = self._pub.matching_status
        return bool(getattr(status, "matching", status))

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Poll :attr:`has_subscribers` for up to ``timeout`` s; returns the final status."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.has_subscribers

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._pub.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError:  # the session closed first: nothing left to undeclare
                log.debug("undeclaring publisher %s failed", self.key, exc_info=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Subscription:
    """A callback subscription; the callback runs on a zenoh thread and must be quick."""

    def __init__(self, key: str) -> None:
        self.key = key
        self._sub: zenoh.Subscriber[Any] | None = None
        self.errors = 0

    def _attach(self, subscriber: zenoh.Subscriber[Any]) -> None:
        self._sub = subscriber

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()  # type: ignore[no-untyped-call]
            except zenoh.ZError:  # the session closed first: nothing left to undeclare
                log.debug("undeclaring subscriber %s failed", self.key, exc_info=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class LatestSubscription(Subscription):
    """Latest-frame-wins input: a 1-slot mailbox fed by the zenoh callback.

    ``received`` counts samples, ``dropped`` the ones replaced before ``take`` got them.
    """

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.mailbox: LatestMailbox[_Pending] = LatestMailbox()

    @property
    def received(self) -> int:
        return self.mailbox.received

    @property
    def dropped(self) -> int:
        return self.mailbox.dropped

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a sample waits (not taking it), ``timeout`` s or close."""
        return self.mailbox.wait(timeout)

    @property
    def last_received(self) -> float | None:
        """``time.monotonic()`` of the newest sample, None before any."""
        return self.mailbox.last_put

    def take(self, timeout: float | None = None) -> Message | None:
        """The newest sample as a :class:`Message`, or None after ``timeout`` s / close."""
        pending = self.mailbox.take(timeout)
        return None if pending is None else _to_message(*pending)

    def close(self) -> None:
        super().close()
        self.mailbox.close()


_E = TypeVar("_E", Publisher, Subscription, LatestSubscription)


class Transport:
    """One zenoh session and the entities declared on it. A context manager.

    Example::

        with Transport(ZenohOptions(listen=("tcp/127.0.0.1:7447",))) as t:
            pub = t.publisher("stillpoint/cam1/stabilized", Channel.FRAMES)
            sub = t.subscribe_latest("stillpoint/cam1/raw")
            msg = sub.take(timeout=1.0)
    """

    OPEN_POLL_S = 0.05
    """How soon a waiting :meth:`open` notices ``cancel`` or a signal."""
    OPEN_NOTICE_S = 2.0
    """After this long, a waiting :meth:`open` logs what it waits for (once)."""

    def __init__(
        self,
        options: ZenohOptions,
        *,
        express_frames: bool = False,
        cancel: Callable[[], bool] | None = None,
    ) -> None:
        """``cancel``: polled while :meth:`open` waits for zenoh; true ends the wait
        (``StopSignal.is_set``: a stop signal must end a process still waiting for its
        router)."""
        self.options = options
        self.express_frames = express_frames
        self._cancel = cancel
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._entities: list[Publisher | Subscription] = []

    def open(self) -> Self:
        """Open the session (idempotent). Raises TransportError, TransportCancelled."""
        with self._lock:
            if self._session is None:
                try:
                    config = build_config(self.options)
                except (OSError, ValueError) as exc:  # e.g. an unreadable password file
                    raise TransportError(f"invalid zenoh options: {exc}") from exc
                except zenoh.ZError as exc:  # e.g. a config file's value zenoh refuses
                    raise TransportError(f"invalid zenoh options: {zenoh_reason(exc)}") from exc
                try:
                    self._session = self._open_waiting(config)
                except zenoh.ZError as exc:
                    detail = zenoh_reason(exc)
                    hint = (
                        " (wrong zenoh user/password, or the router is down)"
                        if self.options.user is not None
                        else ""
                    )
                    raise TransportError(f"cannot open zenoh session: {detail}{hint}") from exc
        return self

    def _open_waiting(self, config: zenoh.Config) -> zenoh.Session:
        """``zenoh.open(config)`` on a helper thread, waited for in short slices.

        ``zenoh.open`` blocks in native code for as long as it waits for a router (connect
        timeout -1, docs/DEPLOY.md), and Python runs signal handlers only between
        bytecodes: called directly, a process waiting for its router ignored Ctrl-C, and
        ``stillpoint serve`` (whose stop handlers only record the signal) SIGTERM too.
        Here the caller's thread stays in Python: its signal handlers run (Ctrl-C raises
        KeyboardInterrupt out of this wait) and ``cancel`` is polled. An abandoned open
        goes on in its daemon thread and closes the session should it ever get one.
        """
        done = threading.Event()
        lock = threading.Lock()
        result: list[zenoh.Session] = []
        error: list[BaseException] = []
        abandoned = False

        def run() -> None:
            try:
                session = zenoh.open(config)
            except BaseException as exc:  # handed to the waiting thread
                error.append(exc)
            else:
                with lock:
                    late = abandoned
                    if not late:
                        result.append(session)
                if late:
                    session.close()  # type: ignore[no-untyped-call]
            finally:
                done.set()

        threading.Thread(target=run, name="stillpoint-zenoh-open", daemon=True).start()
        try:
            # returns as soon as the session is open; signal handlers run between the
            # slices (none of ours touches ``done``: see StopSignal on setting an event
            # from a handler)
            started, told = time.monotonic(), False
            while not done.wait(self.OPEN_POLL_S):
                if self._cancel is not None and self._cancel():
                    raise TransportCancelled("stopped while waiting for zenoh to open")
                if not told and time.monotonic() - started >= self.OPEN_NOTICE_S:
                    told = True
                    log.warning(
                        "zenoh session not open after %.0f s: waiting for connect=%s",
                        self.OPEN_NOTICE_S,
                        list(self.options.connect),
                    )
        except BaseException:
            with lock:
                abandoned = True
                late_result = list(result)
            for session in late_result:  # opened just as the wait was given up
                session.close()  # type: ignore[no-untyped-call]
            raise
        if error:
            raise error[0]
        return result[0]

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise TransportError("transport is not open")
        return self._session

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def publisher(self, key: str, channel: Channel) -> Publisher:
        """Declare a publisher on ``key`` with the QoS of ``channel``."""
        priority, congestion = _QOS[channel]
        express = self.express_frames if channel is Channel.FRAMES else True
        try:
            pub = self.session.declare_publisher(
                key, congestion_control=congestion, priority=priority, express=express
            )
        except zenoh.ZError as exc:
            raise TransportError(
                f"cannot declare publisher on {key!r}: {zenoh_reason(exc)}"
            ) from exc
        return self._track(Publisher(pub, channel))

    def subscribe_latest(self, key: str) -> LatestSubscription:
        """Subscribe to ``key`` with latest-wins delivery (see :class:`LatestSubscription`)."""
        sub = LatestSubscription(key)
        mailbox = sub.mailbox

        def on_sample(sample: zenoh.Sample) -> None:
            mailbox.put((sample, time.time(), time.perf_counter()))

        sub._attach(self._declare(key, on_sample))
        return self._track(sub)

    def subscribe(self, key: str, callback: Callable[[Message], None]) -> Subscription:
        """Call ``callback(message)`` for every sample on ``key`` (on a zenoh thread).

        Exceptions from the callback are logged and counted in ``errors``, never raised
        into zenoh.
        """
        sub = Subscription(key)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(_to_message(sample))
            except Exception:
                sub.errors += 1
                if sub.errors <= 3:
                    log.exception("subscriber callback on %s failed", key)

        sub._attach(self._declare(key, on_sample))
        return self._track(sub)

    def _declare(
        self, key: str, on_sample: Callable[[zenoh.Sample], None]
    ) -> zenoh.Subscriber[Any]:
        try:
            return self.session.declare_subscriber(key, zenoh.handlers.Callback(on_sample))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to {key!r}: {zenoh_reason(exc)}") from exc

    def _track(self, entity: _E) -> _E:
        with self._lock:
            self._entities = [e for e in self._entities if not _is_closed(e)]
            self._entities.append(entity)
        return entity

    def close(self) -> None:
        """Undeclare everything declared here, then close the session (idempotent)."""
        with self._lock:
            entities, self._entities = self._entities, []
            session, self._session = self._session, None
        for entity in entities:
            try:
                entity.close()
            except zenoh.ZError:
                log.debug("closing %s failed", entity, exc_info=True)
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _is_closed(entity: Publisher | Subscription) -> bool:
    if isinstance(entity, Publisher):
        return entity._closed
    return entity._sub is None
