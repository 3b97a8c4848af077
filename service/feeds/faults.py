"""What went wrong in a feed: counters by kind, the last error, rate-limited logging.

One :class:`FeedFaults` per feed. Bad payloads are *rejections* (counted by the wire
decoder's reason in :class:`~service.feeds.stats.StatsCollector`); everything else that
fails while a frame goes through the feed (engine, render, encode, publish) is an
*error* counted here by kind. Neither ever stops the feed.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import asdict, dataclass

from service.feeds.stats import RateLimitedLog

log = logging.getLogger("service.feeds.worker")


@dataclass
class ErrorCounters:
    """Errors of one feed by kind (names as in the stats' ``counters``)."""

    input_size_changes: int = 0  # not an error: frames of another size than the previous
    engine_errors: int = 0  # the engine (or its render) raised
    publish_errors: int = 0  # a zenoh put failed
    encode_errors: int = 0  # the output could not be encoded in the feed's format
    ingest_errors: int = 0  # the ingest stage raised on a frame (a bug: never expected)
    stage_crashes: int = 0  # an exception escaped a stage loop; the stage was restarted
    stage_restarts: int = 0  # a stage thread had died; the watchdog started a new one

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in asdict(self).items()}


class FeedFaults:
    """Counters, last error and rate-limited logs of one feed (thread-safe)."""

    def __init__(self, feed_id: str) -> None:
        self.feed_id = feed_id
        self.counters = ErrorCounters()
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._reject_log = RateLimitedLog()
        self._error_log = RateLimitedLog()

    def error(self, kind: str, message: str) -> None:
        """Count one error of ``kind`` (an :class:`ErrorCounters` field) and log it."""
        with self._lock:
            setattr(self.counters, kind, getattr(self.counters, kind) + 1)
            self.last_error = message
        ok, suppressed = self._error_log.allow()
        if ok:
            log.error("feed %s: %s%s", self.feed_id, message, _more(suppressed))

    def rejected(self, message: str) -> None:
        """A payload was refused (counted by the caller, by reason): remember and log it."""
        self.last_error = message
        ok, suppressed = self._reject_log.allow()
        if ok:
            log.warning("feed %s: rejected a frame: %s%s", self.feed_id, message, _more(suppressed))

    def stage_crashed(self, stage: str, exc: BaseException) -> None:
        """An exception escaped stage ``stage`` (it restarts): count and log, with trace."""
        with self._lock:
            self.counters.stage_crashes += 1
            self.last_error = f"{stage} stage crashed: {exc!r}"
        ok, suppressed = self._error_log.allow()
        if ok:
            log.error(
                "feed %s: %s stage crashed, restarting it%s",
                self.feed_id,
                stage,
                _more(suppressed),
                exc_info=exc,
            )

    def stage_restarted(self, stage: str) -> None:
        with self._lock:
            self.counters.stage_restarts += 1
            self.last_error = f"{stage} stage thread died; restarted"
        log.error("feed %s: the %s stage thread died; restarted it", self.feed_id, stage)

    def failed(self, reason: str) -> None:
        with self._lock:
            self.last_error = reason
        log.critical("feed %s has FAILED: %s", self.feed_id, reason)

    def size_changed(
        self, old: tuple[int, int] | None, new: tuple[int, int], kept: bool = False
    ) -> None:
        """The frames' size changed; ``kept``: the engine kept its reference through it."""
        with self._lock:
            self.counters.input_size_changes += 1
        reference = "reference kept" if kept else "new reference"
        log.info("feed %s: frame size %s -> %s (%s)", self.feed_id, old, new, reference)


def _more(suppressed: int) -> str:
    return f" ({suppressed} more since the last report)" if suppressed else ""
