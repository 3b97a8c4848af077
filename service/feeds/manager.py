"""FeedManager: many feeds in one process, created, changed and deleted at run time.

Every change is persisted through the :class:`~service.feeds.store.FeedStore` before
the call returns. Feeds pre-defined by a declarative file are passed as ``predefined``;
at :meth:`FeedManager.start` they override a persisted definition of the same id (the
file is the deployment's source of truth; a warning is logged when they differ). A
PATCH of a pre-defined feed lasts until the next restart; deleting one lasts until the
next restart too, when the file brings it back.
"""

from __future__ import annotations

import builtins
import logging
import threading
from collections.abc import Sequence
from typing import Any, Self

from service.feeds.governor import Capacity, FrameGovernor
from service.feeds.models import (
    FeedExistsError,
    FeedNotFoundError,
    FeedPatch,
    FeedSpec,
    FeedStats,
    Which,
    apply_patch,
)
from service.feeds.stats import HISTORY_S, STATS_WINDOW_S, StatsCollector
from service.feeds.store import FeedStore, MemoryStore
from service.feeds.worker import FEED_NICE, EngineFactory, FeedWorker, default_engine_factory
from service.transport.keys import intersects
from service.transport.session import Transport

log = logging.getLogger(__name__)


def check_conflicts(spec: FeedSpec, others: Sequence[FeedSpec]) -> None:
    """FeedExistsError (409) when ``spec`` would share an output prefix with another
    feed, when any feed's input or IMU key (its own included) overlaps any feed's output
    keys (a feed must never consume stabilized frames or meta; its own: a loop), or when
    its IMU key overlaps its own input key (frames on the IMU decoder and vice versa).
    ``others``: the other feeds (not ``spec`` itself)."""
    for other in others:
        if other.resolved_output_prefix == spec.resolved_output_prefix:
            raise FeedExistsError(
                f"output prefix {spec.resolved_output_prefix!r} is used by feed {other.id!r}"
            )
    for reader in [spec, *others]:
        for writer in [spec, *others]:
            if reader is not spec and writer is not spec:
                continue  # pairs of existing feeds were checked when they came
            for out in (writer.stabilized_key, writer.meta_key):
                for what, key in (
                    ("input key", reader.resolved_input_key),
                    ("IMU key", reader.resolved_imu_key),
                ):
                    if intersects(key, out):
                        who = "its own" if reader is writer else f"feed {writer.id!r}'s"
                        raise FeedExistsError(
                            f"feed {reader.id!r}: {what} {key!r} overlaps {who} output {out!r}"
                        )
    if intersects(spec.resolved_imu_key, spec.resolved_input_key):
        raise FeedExistsError(
            f"feed {spec.id!r}: IMU key {spec.resolved_imu_key!r} overlaps its input key "
            f"{spec.resolved_input_key!r}"
        )


class FeedManager:
    """Owns one :class:`FeedWorker` per feed. Thread-safe. A context manager.

    transport: an open (or openable) :class:`Transport`; the manager does not close it.
    store: where definitions persist (default: memory only).
    predefined: feeds from the declarative feeds file (see module docstring).
    engine_factory: builds a feed's engine from its EngineConfig (default: Stabilizer).
    owner: the cluster worker this manager runs in (named in every feed's meta and stats).
    """

    def __init__(
        self,
        transport: Transport,
        store: FeedStore | None = None,
        *,
        predefined: Sequence[FeedSpec] = (),
        engine_factory: EngineFactory = default_engine_factory,
        history_s: float = HISTORY_S,
        stats_window_s: float = STATS_WINDOW_S,
        governor: FrameGovernor | None = None,
        max_feeds: int = 64,
        feed_nice: int = FEED_NICE,
        watchdog_s: float = 1.0,
        owner: str | None = None,
    ) -> None:
        self._transport = transport
        self._owner = owner
        self._store: FeedStore = store if store is not None else MemoryStore()
        self._predefined = list(predefined)
        self._engine_factory = engine_factory
        self._history_s = history_s
        self._stats_window_s = stats_window_s
        self._governor = governor if governor is not None else FrameGovernor()
        self._max_feeds = max_feeds
        self._feed_nice = feed_nice
        self._watchdog_s = watchdog_s
        self._watchdog: threading.Thread | None = None
        self._watchdog_stop = threading.Event()
        self._lock = threading.RLock()
        self._workers: dict[str, FeedWorker] = {}
        self._invalid: builtins.list[str] = []
        self._started = False

    # ---- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Open the transport, restore persisted feeds, apply the pre-defined ones."""
        with self._lock:
            if self._started:
                return
            self._transport.open()
            specs: dict[str, FeedSpec] = {s.id: s for s in self._store.load()}
            self._invalid = list(getattr(self._store, "invalid", []))
            overridden = False
            for spec in self._predefined:
                old = specs.get(spec.id)
                if old is not None and old != spec:
                    log.warning(
                        "feed %s: the feeds file replaces its persisted definition", spec.id
                    )
                overridden = overridden or old != spec
                specs[spec.id] = spec
            try:
                for spec in specs.values():
                    try:
                        self._check_conflicts(spec)
                    except FeedExistsError as exc:  # one bad feed never keeps the others down
                        self._invalid.append(f"feed {spec.id!r} not started: {exc}")
                        log.error("feed %s not started: %s", spec.id, exc)
                        continue
                    self._workers[spec.id] = self._start_worker(spec)
            except BaseException:
                self._stop_all()
                raise
            self._started = True
            if overridden:
                self._persist()
            self._watchdog_stop.clear()
            self._watchdog = threading.Thread(target=self._watch, name="feed-watchdog", daemon=True)
            self._watchdog.start()
            log.info("feed manager started with %d feed(s)", len(self._workers))

    def _watch(self) -> None:
        """The supervisor: restarts dead stage threads, fails stuck feeds."""
        while not self._watchdog_stop.wait(self._watchdog_s):
            with self._lock:
                workers = list(self._workers.values())
            for worker in workers:
                try:
                    worker.supervise()
                except Exception:  # the watchdog itself must survive anything
                    log.exception("watchdog: supervising feed %s failed", worker.spec.id)

    def close(self) -> None:
        """Stop every feed (definitions stay persisted). Idempotent."""
        self._watchdog_stop.set()
        watchdog, self._watchdog = self._watchdog, None
        if watchdog is not None and watchdog is not threading.current_thread():
            watchdog.join(5.0)
        with self._lock:
            self._stop_all()
            self._started = False

    def _stop_all(self) -> None:
        workers, self._workers = list(self._workers.values()), {}
        for worker in workers:
            worker.stop()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _start_worker(
        self, spec: FeedSpec, engine_state: dict[str, Any] | None = None
    ) -> FeedWorker:
        worker = FeedWorker(
            spec,
            self._transport,
            self._engine_factory,
            stats=StatsCollector(window_s=self._stats_window_s, history_s=self._history_s),
            governor=self._governor,
            nice=self._feed_nice,
            owner=self._owner,
        )
        if engine_state is not None:
            worker.restore_engine_state(engine_state)
        worker.start()
        return worker

    def _persist(self) -> None:
        self._store.save([w.spec for w in self._workers.values()])

    def _worker(self, feed_id: str) -> FeedWorker:
        with self._lock:
            worker = self._workers.get(feed_id)
        if worker is None:
            raise FeedNotFoundError(f"no feed {feed_id!r}")
        return worker

    def _check_conflicts(self, spec: FeedSpec, *, ignore: str | None = None) -> None:
        """FeedExistsError (409): see :func:`check_conflicts`."""
        others = [w.spec for w in self._workers.values() if w.spec.id not in (spec.id, ignore)]
        check_conflicts(spec, others)

    # ---- CRUD ------------------------------------------------------------------------
    def list(self) -> builtins.list[FeedSpec]:
        with self._lock:
            return [w.spec for w in self._workers.values()]

    def get(self, feed_id: str) -> FeedSpec:
        return self._worker(feed_id).spec

    def create(self, spec: FeedSpec, engine_state: dict[str, Any] | None = None) -> FeedSpec:
        """Start a new feed; raises FeedExistsError (id or output prefix taken).
        ``engine_state``: continue from another worker's registration state
        (:meth:`engine_state`; the cluster's failover)."""
        with self._lock:
            if spec.id in self._workers:
                raise FeedExistsError(f"feed {spec.id!r} exists already")
            if len(self._workers) >= self._max_feeds:
                raise FeedExistsError(
                    f"this service runs at most {self._max_feeds} feeds (STILLPOINT_MAX_FEEDS)"
                )
            self._check_conflicts(spec)
            worker = self._start_worker(spec, engine_state)
            self._workers[spec.id] = worker
            try:
                self._persist()
            except BaseException:
                del self._workers[spec.id]
                worker.stop()
                raise
            log.info("feed %s created (input %s)", spec.id, spec.resolved_input_key)
            return spec

    def update(self, feed_id: str, patch: FeedPatch) -> FeedSpec:
        """Apply ``patch`` live; raises FeedNotFoundError, pydantic.ValidationError."""
        with self._lock:
            worker = self._worker(feed_id)
            old = worker.spec
            new = apply_patch(old, patch)
            self._check_conflicts(new, ignore=feed_id)
            worker.update(new)
            try:
                self._persist()
            except BaseException:
                worker.update(old)
                raise
            log.info("feed %s updated", feed_id)
            return new

    def replace(self, spec: FeedSpec) -> FeedSpec:
        """Apply a whole new definition of an existing feed live (as :meth:`update`)."""
        with self._lock:
            worker = self._worker(spec.id)
            old = worker.spec
            if spec == old:
                return spec
            self._check_conflicts(spec, ignore=spec.id)
            worker.update(spec)
            try:
                self._persist()
            except BaseException:
                worker.update(old)
                raise
            return spec

    def engine_state(self, feed_id: str) -> dict[str, Any] | None:
        """The feed's registration state now (see ``FeedWorker.export_engine_state``)."""
        return self._worker(feed_id).export_engine_state()

    def delete(self, feed_id: str) -> None:
        with self._lock:
            worker = self._worker(feed_id)
            del self._workers[feed_id]
            try:
                self._persist()
            finally:
                worker.stop()
            log.info("feed %s deleted", feed_id)

    # ---- per-feed operations ---------------------------------------------------------
    def reset_reference(self, feed_id: str) -> None:
        self._worker(feed_id).reset_reference()

    def stats(self, feed_id: str) -> FeedStats:
        return self._worker(feed_id).stats()

    def all_stats(self) -> builtins.list[FeedStats]:
        with self._lock:
            workers = list(self._workers.values())
        return [w.stats() for w in workers]

    def capacity(self) -> Capacity:
        """What the frame governor measured (slots, busy share, capacity fps)."""
        return self._governor.capacity()

    def problems(self) -> builtins.list[str]:
        """Feeds that could not be started at all (invalid definitions, conflicts)."""
        with self._lock:
            return list(self._invalid)

    def workers_alive(self) -> dict[str, bool]:
        """Per feed id: are its worker threads running (for /health)."""
        with self._lock:
            return {feed_id: w.alive for feed_id, w in self._workers.items()}

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None:
        return self._worker(feed_id).snapshot_jpeg(which)

    def frame_version(self, feed_id: str) -> int:
        return self._worker(feed_id).frame_version

    def wait_frame_version(self, feed_id: str, after: int, timeout: float = 1.0) -> int:
        """Block until the feed's frame_version exceeds ``after`` (or ``timeout`` s)."""
        return self._worker(feed_id).wait_frame_version(after, timeout)

    def history(self, feed_id: str, since: float | None = None) -> builtins.list[dict[str, Any]]:
        """Per-frame records of the last ~2 minutes, oldest first (see FrameRecord)."""
        return self._worker(feed_id).history(since)
