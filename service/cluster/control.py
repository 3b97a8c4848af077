"""The control plane of a cluster: the feed registry and the REST API's feed service.

:class:`ClusterFeedService` is what ``stillpoint serve`` runs instead of a
:class:`FeedManager` when ``STILLPOINT_WORKERS`` is set (> 0): it keeps the feed
definitions (persisted in the same state file, the feeds file overriding them as in one
process), serves them to the workers (:class:`RegistryServer`), keeps a copy of every
feed's registration state (:class:`StateCache`: the states survive any worker), and
answers the REST API's calls: definitions from the registry (same 404/409/422 errors as
in one process), run-time calls (stats, snapshot, reference reset) by a query to the
feed's owner over ``stillpoint/@ctl/<feed>/<op>``. With no live owner yet, stats say
``waiting`` and the other calls answer 503 (FeedUnavailableError).

Several control planes share one registry: every change is an *entry* (the definition,
or a deletion) with a version (wall clock of the change, then the control plane's id),
put on ``stillpoint/@registry/spec/<feed>``; every control plane applies entries newer
than its own (last writer wins) and persists them in its state file, and answers queries
on those keys, which a control plane that starts asks first. Definitions read from the
files (state and feeds file) have version 0: any entry made at run time wins over them;
between files, the definition's digest (:func:`file_version`).
"""

from __future__ import annotations

import builtins
import hashlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Self

from service.cluster import keys
from service.cluster.ownership import owner
from service.cluster.registry import RegistryServer
from service.cluster.statestore import StateCache
from service.feeds.manager import check_conflicts
from service.feeds.models import (
    FeedExistsError,
    FeedNotFoundError,
    FeedPatch,
    FeedSpec,
    FeedState,
    FeedStats,
    FeedUnavailableError,
    Which,
    apply_patch,
)
from service.feeds.store import FeedStore, MemoryStore
from service.files import write_atomic
from service.transport import Message, Transport, TransportError
from service.transport.cluster import (
    Queryable,
    QueryFailed,
    Request,
    Watcher,
    get,
    live_tokens,
    put,
    watch_liveliness,
)

log = logging.getLogger(__name__)

QUERY_TIMEOUT_S = 2.0
OWNER_WAIT_S = 3.0
"""How long a reset or snapshot waits for the owner to take a feed just created or moved
(typically 0.1-0.3 s on one machine) before it answers 503."""
SYNC_PERIOD_S = 10.0
"""How often a control plane asks the others for their registry entries (anti-entropy)."""
DOUBLED_S = 2.0
"""How long a feed must answer from more than one worker before ``/health`` says so: a
move never has two owners (the old one closes the feed's control key before it stops,
the new one declares it after the hand-over), but a start may overlap for a moment."""
FILE_ORIGIN = "file-"


def file_version(spec: FeedSpec) -> tuple[float, str]:
    """The version of a definition read from a file (the state or the feeds file): time 0,
    older than any change made at run time, and the definition's digest as its origin.
    Control planes whose files define a feed differently then all serve the same one (the
    greater digest); with one empty origin for all, each kept its own, and the workers
    read the two in turn (the feed changed its method every second or so)."""
    digest = hashlib.blake2b(spec.model_dump_json().encode(), digest_size=8).hexdigest()
    return (0.0, f"{FILE_ORIGIN}{digest}")


_ERRORS: dict[str, type[Exception]] = {
    "FeedNotFoundError": FeedNotFoundError,
    "FeedUnavailableError": FeedUnavailableError,
    "FeedExistsError": FeedExistsError,
}


class ClusterFeedService:
    """The REST API's feed service over a cluster of workers. Thread-safe; a context
    manager. The transport is opened by :meth:`start`, not closed."""

    def __init__(
        self,
        transport: Transport,
        store: FeedStore | None = None,
        *,
        predefined: Sequence[FeedSpec] = (),
        max_feeds: int = 64,
        query_timeout_s: float = QUERY_TIMEOUT_S,
        sync_period_s: float = SYNC_PERIOD_S,
    ) -> None:
        self._transport = transport
        self._store: FeedStore = store if store is not None else MemoryStore()
        self._predefined = list(predefined)
        self._max_feeds = max_feeds
        self._timeout = query_timeout_s
        self._lock = threading.RLock()
        self._closed = False  # run-time calls then answer 404, as a stopped manager's do
        self._expected = 0  # local workers started for this control plane
        self._specs: dict[str, FeedSpec] = {}
        self._invalid: builtins.list[str] = []
        self._live: set[str] = set()
        self._registry: RegistryServer | None = None
        self._cache: StateCache | None = None
        self._watcher: Watcher | None = None
        self.id = f"cp-{socket.gethostname().split('.')[0]}-{os.getpid()}-{id(self) % 10000}"
        self._versions: dict[str, tuple[float, str]] = {}  # feed -> version of its entry
        self._deleted: dict[str, tuple[float, str]] = {}  # tombstones: feed -> version
        self._entries_sub: Any = None
        self._entries_q: Queryable | None = None
        self._doubled: dict[str, tuple[float, int]] = {}  # feed -> (since, workers answering)
        self._doubled_said: set[str] = set()
        self._sync_period = sync_period_s
        self._files_said: set[tuple[str, ...]] = set()
        self._stop_sync = threading.Event()
        self._sync_thread: threading.Thread | None = None

    # ---- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        with self._lock:
            if self._registry is not None:
                return
            self._transport.open()
            specs = {s.id: s for s in self._store.load()}
            self._invalid = list(getattr(self._store, "invalid", []))
            overridden = False
            for spec in self._predefined:
                overridden = overridden or specs.get(spec.id) != spec
                specs[spec.id] = spec
            for spec in specs.values():
                try:
                    check_conflicts(spec, list(self._specs.values()))
                except FeedExistsError as exc:
                    self._invalid.append(f"feed {spec.id!r} not started: {exc}")
                    continue
                self._specs[spec.id] = spec
            if overridden:
                self._persist()
            self._versions = {f: file_version(s) for f, s in self._specs.items()}
            self._load_versions()
            self._entries_sub = self._transport.subscribe(
                f"{keys.REGISTRY_SPECS}/*", self._on_entry
            )
            self._entries_q = Queryable(
                self._transport, f"{keys.REGISTRY_SPECS}/*", self._answer_entries
            )
            # what the other control planes know (newer entries win); not our own
            # queryable: it waits for the lock this start holds (the query timed out)
            self._sync()
            for feed_id in set(self._specs) | set(self._deleted):  # ours, for those that lack them
                self._announce(feed_id)
            self._save_versions()
            self._cache = StateCache(self._transport)
            self._watcher = watch_liveliness(self._transport, f"{keys.WORKERS}/*", self._on_live)
            existing = live_tokens(self._transport, f"{keys.WORKERS}/*")
            self._live |= {keys.worker_of(k) for k in existing}
            self._registry = RegistryServer(self._transport, self.list)
            self._registry.changed()
            self._sync_thread = threading.Thread(
                target=self._sync_loop, name="registry-sync", daemon=True
            )
            self._sync_thread.start()
        log.info("control plane started with %d feed(s)", len(self._specs))

    def _sync(self) -> bool:
        """Ask the other control planes for their entries and apply the newer ones (the
        state file saved once if any changed); whether any changed."""
        try:
            replies = get(
                self._transport, f"{keys.REGISTRY_SPECS}/*", all_replies=True, remote_only=True
            )
        except (TransportError, QueryFailed) as exc:
            log.warning("registry: other control planes not asked: %s", exc)
            return False
        changed = [self._apply(r.payload, persist=False) for r in replies]
        if any(changed):
            with self._lock:
                self._persist()
                self._save_versions()
        return any(changed)

    def _sync_loop(self) -> None:
        """Anti-entropy: an entry put while this control plane was cut off (a router that
        died, a reconnect) is lost for it, and it served the older definition until the
        next change, with the workers reading both in turn. Every ``sync_period_s`` it asks
        the others again, so the registries meet within that period."""
        while not self._stop_sync.wait(self._sync_period):
            try:
                if self._sync():
                    self._changed()
            except Exception:  # the loop must survive anything (a closing session)
                log.exception("registry: sync with the other control planes failed")

    def close(self) -> None:
        self._stop_sync.set()
        thread, self._sync_thread = self._sync_thread, None
        if thread is not None:
            thread.join(5.0)
        with self._lock:
            self._closed = True  # ends the dashboard's open streams (uvicorn waits on them)
            entities = (
                self._registry,
                self._watcher,
                self._cache,
                self._entries_q,
                self._entries_sub,
            )
            self._registry = self._watcher = self._cache = None
            self._entries_q = self._entries_sub = None
        for entity in entities:
            if entity is not None:
                try:
                    entity.close()
                except Exception:
                    log.debug("closing %s failed", entity, exc_info=True)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _on_live(self, key: str, alive: bool) -> None:
        worker = keys.worker_of(key)
        with self._lock:
            if alive:
                self._live.add(worker)
            else:
                self._live.discard(worker)

    def revision(self, feed_id: str) -> object:
        """The version of the feed's registry entry (a definition or its deletion), from this
        control plane's own changes and the others' alike: the API's read cache keeps an
        answer only while it is unchanged, so a feed deleted or patched through another
        control plane is never served from before (lock-free: a dict read)."""
        return self._versions.get(feed_id) or self._deleted.get(feed_id)

    def live_workers(self) -> builtins.list[str]:
        with self._lock:
            return sorted(self._live)

    def owner_of(self, feed_id: str) -> str | None:
        """The worker that owns ``feed_id`` by the live set this control plane sees."""
        return owner(feed_id, self.live_workers())

    def _persist(self) -> None:
        self._store.save(list(self._specs.values()))

    def _versions_path(self) -> Path | None:
        """Where the registry's versions are kept: beside a state file (none in memory)."""
        path = getattr(self._store, "path", None)
        return None if path is None else Path(path).with_name(Path(path).name + ".versions")

    def _save_versions(self) -> None:
        """The version of every definition and deletion, beside the state file. Without
        them a restart made every definition of the state file version 0: a change made
        while another control plane was down, then a restart of the one that made it, left
        the two at version 0 with the older definition as likely to win as the newer, and a
        deletion was forgotten, so the returning control plane made the feed again.
        Best effort: the definitions themselves are saved first, and a failure here is
        logged."""
        path = self._versions_path()
        if path is None:
            return
        doc = {
            "version": 1,
            "feeds": {
                f: {"t": v[0], "origin": v[1], "digest": file_version(self._specs[f])[1]}
                for f, v in self._versions.items()
                if f in self._specs
            },
            "deleted": {f: {"t": v[0], "origin": v[1]} for f, v in self._deleted.items()},
        }
        try:
            write_atomic(path, json.dumps(doc, indent=1, sort_keys=True).encode())
        except OSError as exc:
            log.warning("registry: versions not saved to %s: %s", path, exc)

    def _load_versions(self) -> None:
        """The saved versions of the definitions this control plane starts with (those the
        files define as saved; an edited one is version 0 again) and its deletions."""
        path = self._versions_path()
        if path is None or not path.exists():
            return
        try:
            doc = json.loads(path.read_bytes())
            feeds = dict(doc["feeds"])
            deleted = dict(doc["deleted"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("registry: versions in %s unreadable, starting at 0: %s", path, exc)
            return
        for feed_id, rec in feeds.items():
            spec = self._specs.get(feed_id)
            try:
                if spec is not None and rec["digest"] == file_version(spec)[1]:
                    self._versions[feed_id] = (float(rec["t"]), str(rec["origin"]))
            except (KeyError, TypeError, ValueError):
                continue
        for feed_id, rec in deleted.items():
            try:
                if feed_id not in self._specs:
                    self._deleted[feed_id] = (float(rec["t"]), str(rec["origin"]))
            except (KeyError, TypeError, ValueError):
                continue

    # ---- the shared registry (entries, see the module docstring) ---------------------
    def _entry(self, feed_id: str) -> bytes:
        spec = self._specs.get(feed_id)
        t, origin = self._versions.get(feed_id) or self._deleted.get(feed_id) or (0.0, "")
        body = {
            "feed": feed_id,
            "t": t,
            "origin": origin,
            "spec": None if spec is None else spec.model_dump(mode="json"),
        }
        return json.dumps(body).encode()

    def _announce(self, feed_id: str) -> None:
        try:
            put(self._transport, f"{keys.REGISTRY_SPECS}/{feed_id}", self._entry(feed_id))
        except TransportError as exc:  # the others still find it by a query
            log.warning("registry entry of %s not announced: %s", feed_id, exc)

    def _bump(self, feed_id: str) -> tuple[float, str]:
        """A version newer than any this control plane saw for ``feed_id``."""
        old = self._versions.get(feed_id) or self._deleted.get(feed_id) or (0.0, "")
        return (max(time.time(), old[0] + 1e-6), self.id)

    def _apply(self, payload: bytes, *, persist: bool = True) -> bool:
        """Apply another control plane's entry when it is newer; whether it changed."""
        try:
            body = json.loads(payload)
            feed_id = str(body["feed"])
            version = (float(body["t"]), str(body["origin"]))
            spec = None if body["spec"] is None else FeedSpec.model_validate(body["spec"])
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("registry: malformed entry ignored: %s", exc)
            return False
        with self._lock:
            if version[1] == self.id:
                return False
            current = self._versions.get(feed_id) or self._deleted.get(feed_id)
            files_differ = (
                current is not None
                and version[0] == current[0] == 0.0
                and version[1] != current[1]
                and spec is not None
            )
            said = (feed_id, *sorted((version[1], current[1] if current else "")))
            if files_differ and said not in self._files_said:
                # two control planes' files disagree: say so on both sides, once
                self._files_said.add(said)
                log.warning(
                    "registry: feed %s is defined differently in another control plane's "
                    "files; every control plane serves the definition of digest %s",
                    feed_id,
                    max(version, current or version)[1].removeprefix(FILE_ORIGIN),
                )
            if current is not None and version <= current:
                return False
            if spec is None:
                self._specs.pop(feed_id, None)
                self._versions.pop(feed_id, None)
                self._deleted[feed_id] = version
                if self._cache is not None:
                    self._cache.forget(feed_id)
            else:
                self._specs[feed_id] = spec
                self._versions[feed_id] = version
                self._deleted.pop(feed_id, None)
            if persist:
                self._persist()
                self._save_versions()
        log.info(
            "registry: feed %s %s by %s", feed_id, "deleted" if spec is None else "set", version[1]
        )
        return True

    def _on_entry(self, msg: Message) -> None:
        self._apply(msg.payload)

    def _answer_entries(self, request: Request) -> builtins.list[tuple[str, bytes]]:
        with self._lock:
            feeds = set(self._specs) | set(self._deleted)
            return [(f"{keys.REGISTRY_SPECS}/{f}", self._entry(f)) for f in sorted(feeds)]

    def _changed(self) -> None:
        registry = self._registry
        if registry is not None:
            try:
                registry.changed()
            except TransportError as exc:  # the workers re-read the registry every second
                log.warning("registry change not announced: %s", exc)

    # ---- definitions (the registry) --------------------------------------------------
    def list(self) -> builtins.list[FeedSpec]:
        with self._lock:
            return list(self._specs.values())

    def get(self, feed_id: str) -> FeedSpec:
        with self._lock:
            spec = self._specs.get(feed_id)
        if spec is None:
            raise FeedNotFoundError(f"no feed {feed_id!r}")
        return spec

    def create(self, spec: FeedSpec) -> FeedSpec:
        with self._lock:
            if spec.id in self._specs:
                raise FeedExistsError(f"feed {spec.id!r} exists already")
            if len(self._specs) >= self._max_feeds:
                raise FeedExistsError(
                    f"this service runs at most {self._max_feeds} feeds (STILLPOINT_MAX_FEEDS)"
                )
            check_conflicts(spec, list(self._specs.values()))
            self._specs[spec.id] = spec
            try:
                self._persist()
            except BaseException:
                del self._specs[spec.id]
                raise
            self._versions[spec.id] = self._bump(spec.id)
            self._deleted.pop(spec.id, None)
            self._save_versions()
        self._announce(spec.id)
        self._changed()
        log.info("feed %s created (input %s)", spec.id, spec.resolved_input_key)
        return spec

    def update(self, feed_id: str, patch: FeedPatch) -> FeedSpec:
        with self._lock:
            old = self.get(feed_id)
            new = apply_patch(old, patch)
            check_conflicts(new, [s for s in self._specs.values() if s.id != feed_id])
            self._specs[feed_id] = new
            try:
                self._persist()
            except BaseException:
                self._specs[feed_id] = old
                raise
            self._versions[feed_id] = self._bump(feed_id)
            self._save_versions()
        self._announce(feed_id)
        self._changed()
        log.info("feed %s updated", feed_id)
        return new

    def delete(self, feed_id: str) -> None:
        with self._lock:
            old = self.get(feed_id)
            del self._specs[feed_id]
            try:
                self._persist()
            except BaseException:
                self._specs[feed_id] = old
                raise
            if self._cache is not None:
                self._cache.forget(feed_id)
            self._deleted[feed_id] = self._bump(feed_id)
            self._versions.pop(feed_id, None)
            self._save_versions()
        self._announce(feed_id)
        self._changed()
        log.info("feed %s deleted", feed_id)

    def expect_workers(self, count: int) -> None:
        """``count`` local workers are started for this control plane: until that many are
        live (at start, or while one restarts) ``/health`` is degraded, so a caller that
        waits for it sees the feeds on their final owners."""
        with self._lock:
            self._expected = count

    def problems(self) -> builtins.list[str]:
        with self._lock:
            out = list(self._invalid)
            live, expected = len(self._live), self._expected
            if self._specs and not live:
                out.append("no live worker: no feed is processed")
            elif live < expected:
                out.append(f"{live} of {expected} local workers are live (starting)")
            now = time.monotonic()
            doubled = {f: n for f, (since, n) in self._doubled.items() if now - since >= DOUBLED_S}
        for feed_id, n in sorted(doubled.items()):
            names = self._runners(feed_id)
            text = (
                f"feed {feed_id!r} runs on {n} workers at once"
                + (f" ({', '.join(names)})" if names else "")
                + ": they do not see each other's liveliness (run workers as zenoh clients "
                "of the routers; a router does not forward between its peers)"
            )
            out.append(text)
            if feed_id not in self._doubled_said:
                self._doubled_said.add(feed_id)
                log.error("%s", text)
        return out

    def _runners(self, feed_id: str) -> builtins.list[str]:
        """The workers whose stats answer for the feed (every one that runs it)."""
        try:
            replies = get(
                self._transport, keys.ctl_key(feed_id, "stats"), timeout=1.0, all_replies=True
            )
        except (TransportError, QueryFailed):
            return []
        names: set[str] = set()
        for reply in replies:
            try:
                worker = FeedStats.model_validate_json(reply.payload).worker
            except ValueError:
                continue
            if worker:
                names.add(worker)
        return sorted(names)

    # ---- run time (the owner) --------------------------------------------------------
    def _ctl(
        self, feed_id: str, op: str, payload: bytes | None = None, wait: bool = False
    ) -> bytes:
        """The owner's answer to ``op``. ``wait``: a feed just created (or moving) is taken
        by its owner a moment later; wait up to OWNER_WAIT_S for it instead of failing
        (the calls that have no answer without the owner: reset, snapshots)."""
        self.get(feed_id)  # 404 first, as in one process
        if self._closed:
            raise FeedNotFoundError(f"feed {feed_id!r}: the service is stopping")
        deadline = time.monotonic() + OWNER_WAIT_S
        while True:
            try:
                replies = get(
                    self._transport, keys.ctl_key(feed_id, op), payload, timeout=self._timeout
                )
            except QueryFailed as exc:
                name, _, text = str(exc).partition(": ")
                raise _ERRORS.get(name, FeedUnavailableError)(text or str(exc)) from None
            if (
                replies
                or not wait
                or self.owner_of(feed_id) is None
                or time.monotonic() >= deadline
            ):
                break
            time.sleep(0.05)
        if not replies:
            who = self.owner_of(feed_id)
            raise FeedUnavailableError(
                f"feed {feed_id!r}: no live worker runs it yet"
                + (f" (owner {who} did not answer)" if who else " (no live worker)")
            )
        return replies[0].payload

    def reset_reference(self, feed_id: str) -> None:
        self._ctl(feed_id, "reset", wait=True)

    def stats(self, feed_id: str) -> FeedStats:
        try:
            return FeedStats.model_validate_json(self._ctl(feed_id, "stats"))
        except FeedUnavailableError as exc:
            if "no live worker runs it" not in str(exc):
                raise
            return FeedStats(
                id=feed_id, state=FeedState.WAITING, failure=str(exc), worker=self.owner_of(feed_id)
            )

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None:
        return self._ctl(feed_id, f"snapshot-{which}", wait=True) or None

    def frame_version(self, feed_id: str) -> int:
        """The owner's frame version (the dashboard's streams); -1 with no owner yet (a
        value the owner's counter never has, so a stream refreshes when one takes over)."""
        try:
            return int(json.loads(self._ctl(feed_id, "version")))
        except FeedUnavailableError:
            return -1

    def history(self, feed_id: str, since: float | None = None) -> builtins.list[dict[str, Any]]:
        """The owner's per-frame records (the dashboard's plots); since a move, only the
        new owner's."""
        body = None if since is None else json.dumps(since).encode()
        try:
            records = json.loads(self._ctl(feed_id, "history", body))
        except FeedUnavailableError:
            return []
        return [dict(r) for r in records]

    def workers_alive(self) -> dict[str, bool]:
        """Per feed: its owner answers and its stage threads run (one query for all)."""
        alive = dict.fromkeys(s.id for s in self.list())
        try:
            replies = get(self._transport, f"{keys.CTL}/*/alive", timeout=1.0, all_replies=True)
        except (TransportError, QueryFailed):
            replies = []
        out = dict.fromkeys(alive, False)
        answers = dict.fromkeys(alive, 0)  # one per worker that runs the feed
        for reply in replies:
            feed_id = reply.key.split("/")[-2]
            if feed_id in out:
                out[feed_id] = out[feed_id] or bool(json.loads(reply.payload))
                answers[feed_id] += 1
        now = time.monotonic()
        with self._lock:
            for feed_id, n in answers.items():
                if n > 1:
                    since = self._doubled.get(feed_id, (now, n))[0]
                    self._doubled[feed_id] = (since, n)
                elif self._doubled.pop(feed_id, None) is not None:
                    self._doubled_said.discard(feed_id)
                    log.info("feed %s runs on one worker again", feed_id)
            for gone in set(self._doubled) - set(answers):
                del self._doubled[gone]
                self._doubled_said.discard(gone)
        return out
