"""``stillpoint worker``: a process that runs the feeds it owns.

Membership: the worker declares the liveliness token ``stillpoint/@workers/<id>`` and
watches the others' (zenoh tells every process when a worker's session ends, also by
kill -9: the router drops the transport). Ownership: a feed is run by
``ownership.owner(feed, live workers)``; every worker computes the same answer, so no
coordinator decides. The feeds themselves run in a :class:`FeedManager` (the same
per-feed stages as in one process), with this worker named in meta and stats.

Failover: the owner puts each feed's registration state (``Stabilizer.export_state``) on
``stillpoint/@state/<feed>`` at most every ``state_period_s`` and when the reference
changes, its images apart and each once (``statestore``, "Blobs"); every worker caches
the newest (:class:`StateCache`). A worker that becomes the
owner restores the newest state it or any cache holds, so it continues registering to
the same reference. On a planned move (a worker joined), the old owner stops the feed
and puts a final ``handover`` state; the new owner waits for it while the old owner
lives (at most ``handover_wait_s``), so the two never run the feed together.

Control: the owner declares ``stillpoint/@ctl/<feed>/*`` (``stats``, ``reset``,
``snapshot-raw``, ``snapshot-stabilized``, ``alive``, ``version``, ``history``), which
the control planes query; zenoh routes the query to whoever declared it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from service.cluster import keys
from service.cluster.ownership import owner
from service.cluster.registry import read_registry
from service.cluster.statestore import (
    BLOB_REFRESH_S,
    FeedState,
    StateCache,
    publish_blob,
    publish_state,
    split_blobs,
)
from service.feeds.manager import FeedManager
from service.feeds.models import FeedSpec
from service.transport import DEFAULT_ENDPOINT, Transport, TransportError
from service.transport.cluster import (
    Queryable,
    QueryFailed,
    Request,
    Token,
    Watcher,
    declare_token,
    live_tokens,
    served,
    watch_liveliness,
)

if TYPE_CHECKING:
    from service.settings import Settings

log = logging.getLogger(__name__)

STATE_PERIOD_S = 1.0
REGISTRY_PERIOD_S = 1.0
HANDOVER_WAIT_S = 15.0
"""How long a new owner waits for the live old owner's hand-over state (it then starts
from the newest state there is, logged as a warning: the two may overlap briefly). An old
owner releases a feed on its next reconcile step, one feed at a time; on a saturated
machine that took longer than 5 s in a test run, so the wait is generous: a planned move
must not run a feed twice."""
RELEASE_GRACE_S = 1.0
"""How long a new owner waits for the hand-over state of an old owner that runs the feed
no longer (or never did: workers that started before any control plane): it may be in
the middle of its release, which closes the feed's queryable before the final state."""
TICK_S = 0.05
NO_CONTROL_PLANE_S = 10.0
"""How long a worker reads no registry (no control plane answers) before it says so: it
runs nothing meanwhile, which a wrong endpoint or a control plane that is down looks
like from outside."""
PUBLISH_CHECK_S = 0.2
"""How often the owner checks its feeds for a state to publish (reference changes)."""


def new_worker_id() -> str:
    host = socket.gethostname().split(".")[0] or "host"
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in host)
    return f"{safe}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


@dataclass(slots=True)
class _Owned:
    spec: FeedSpec
    ctl: Queryable
    seq: int = 0
    last_state: float = 0.0
    reference: int | None = None
    t: float = 0.0  # of the last state put
    blobs: frozenset[str] = frozenset()  # put by this owner, named by its last state
    blobs_put: float = 0.0  # monotonic time all of them were last put


class ClusterWorker:
    """Runs the feeds this worker owns (see the module docstring). A context manager."""

    def __init__(
        self,
        transport: Transport,
        worker_id: str | None = None,
        *,
        state_period_s: float = STATE_PERIOD_S,
        registry_period_s: float = REGISTRY_PERIOD_S,
        handover_wait_s: float = HANDOVER_WAIT_S,
        max_feeds: int = 64,
        feed_nice: int = 10,
        no_control_plane_s: float = NO_CONTROL_PLANE_S,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.id = worker_id or new_worker_id()
        self._transport = transport
        self._state_period = state_period_s
        self._registry_period = registry_period_s
        self._handover_wait = handover_wait_s
        self._manager = FeedManager(
            transport, owner=self.id, max_feeds=max_feeds, feed_nice=feed_nice
        )
        self._live: set[str] = set()
        self._live_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._specs: dict[str, FeedSpec] = {}
        self._registry_read = 0.0
        self._registry_dirty = True
        self._owned: dict[str, _Owned] = {}
        self._token: Token | None = None
        self._watcher: Watcher | None = None
        self._cache: StateCache | None = None
        self._thread: threading.Thread | None = None
        self._changed_sub: Any = None
        self._states_checked = 0.0
        self._prev_live: set[str] = set()  # the live set of the previous reconcile step
        self._known: set[str] | None = None  # the feeds of the registry read before
        self._registry_ok = False  # a registry was read at least once
        self._no_control_plane_s = no_control_plane_s
        self._answered = time.monotonic()  # when a control plane last answered (or start)
        self._unanswered_said = False
        self._clock = clock  # the wall clock of the states' times (a test skews it)

    # ---- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        self._manager.start()  # opens the transport
        self._cache = StateCache(self._transport)
        self._changed_sub = self._transport.subscribe(keys.REGISTRY_CHANGED, self._on_changed)
        self._watcher = watch_liveliness(self._transport, f"{keys.WORKERS}/*", self._on_live)
        # the watcher's history arrives asynchronously: ask once, synchronously, so that
        # the first reconcile never sees a live set of this worker alone
        existing = {keys.worker_of(k) for k in live_tokens(self._transport, f"{keys.WORKERS}/*")}
        self._token = declare_token(self._transport, keys.worker_token(self.id))
        with self._live_lock:
            self._live |= existing | {self.id}
        self._prev_live = existing  # the cluster as it was before this worker joined
        self._thread = threading.Thread(target=self._run, name="cluster-worker", daemon=True)
        self._thread.start()
        log.info("worker %s started", self.id)

    def close(self) -> None:
        """Hand every feed over (final states), leave the cluster, stop."""
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(10.0)
        # final states first, then the token: whoever takes a feed over finds its state
        for feed_id in list(self._owned):
            self._release(feed_id, reason="handover")
        if self._token is not None:
            self._token.close()
        for entity in (self._watcher, self._changed_sub, self._cache):
            if entity is not None:
                entity.close()
        self._manager.close()

    def __enter__(self) -> ClusterWorker:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---- zenoh callbacks (quick, no zenoh calls) -------------------------------------
    def _on_live(self, key: str, alive: bool) -> None:
        worker = keys.worker_of(key)
        with self._live_lock:
            if alive:
                self._live.add(worker)
            elif worker != self.id:
                self._live.discard(worker)
        self._wake.set()

    def _on_changed(self, _msg: object) -> None:
        self._registry_dirty = True
        self._wake.set()

    # ---- the loop --------------------------------------------------------------------
    def live(self) -> set[str]:
        with self._live_lock:
            return set(self._live)

    def owned(self) -> list[str]:
        return sorted(self._owned)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(TICK_S)
            self._wake.clear()
            try:
                self._step()
            except Exception:  # the loop must survive anything (e.g. zenoh hiccups)
                log.exception("worker %s: reconcile step failed", self.id)
                self._stop.wait(0.5)

    def _say_control_plane(self, answered: bool, now: float) -> None:
        """Log once when no control plane has answered for ``no_control_plane_s``, and
        once when one answers again."""
        if answered:
            self._answered = now
            if self._unanswered_said:
                self._unanswered_said = False
                log.info("worker %s: a control plane answers again", self.id)
        elif not self._unanswered_said and now - self._answered >= self._no_control_plane_s:
            self._unanswered_said = True
            doing = (
                f"it keeps running the {len(self._owned)} feed(s) it owns"
                if self._registry_ok
                else "so it runs no feed"
            )
            log.warning(
                "worker %s: no control plane has answered for %.0f s, %s (is one running, "
                "and zenoh reachable at %s?)",
                self.id,
                now - self._answered,
                doing,
                self._transport.options.where,
            )

    def _step(self) -> None:
        now = time.monotonic()
        if self._registry_dirty or now - self._registry_read >= self._registry_period:
            self._registry_dirty = False
            self._registry_read = now
            try:
                specs = read_registry(self._transport)
            except (TransportError, QueryFailed, ValueError) as exc:
                log.warning("worker %s: registry unreadable: %s", self.id, exc)
                specs = None
            self._say_control_plane(specs is not None, now)
            if specs is not None:  # no control plane answered: keep what we know
                self._specs = specs
                self._registry_ok = True
                assert self._cache is not None
                for gone in self._cache.feeds() - set(specs):  # a feed made again starts afresh
                    self._cache.forget(gone)
        live = self.live()
        prev_live, self._prev_live = self._prev_live, live
        # a feed the registry did not have at the previous step is new: nobody ran it
        known = set(self._specs) if self._known is None else self._known
        if self._registry_ok:
            self._known = set(self._specs)
        mine = {f for f in self._specs if owner(f, live) == self.id}
        for feed_id in sorted(set(self._owned) - mine):
            if self._stop.is_set():
                return
            self._release(feed_id, reason="handover")
        for feed_id in sorted(mine - set(self._owned)):
            if self._stop.is_set():
                return
            self._take(self._specs[feed_id], live, prev_live if feed_id in known else set())
        for feed_id in sorted(mine & set(self._owned)):
            owned = self._owned[feed_id]
            spec = self._specs[feed_id]
            if spec != owned.spec:
                try:
                    self._manager.replace(spec)
                    owned.spec = spec
                except Exception as exc:
                    log.error("worker %s: feed %s not updated: %s", self.id, feed_id, exc)
        if now - self._states_checked >= PUBLISH_CHECK_S:
            self._states_checked = now
            self._publish_states()

    def _take(self, spec: FeedSpec, live: set[str], prev_live: set[str]) -> None:
        """Start ``spec`` here, from the newest registration state there is. ``prev_live``:
        the live set when somebody may have run the feed (empty for a new feed)."""
        assert self._cache is not None
        previous = owner(spec.id, prev_live - {self.id})  # not this worker: it does not run it
        latest = self._cache.fetch(spec.id)
        if (
            (previous is None or previous not in live)
            and latest is not None
            and latest.reason != "handover"
            and latest.worker != self.id
            and latest.worker in live
        ):
            # the live set seen at start may be incomplete (liveliness replies still on
            # their way): whoever published the feed's newest state runs it
            previous = latest.worker
        state: FeedState | None
        if previous is not None and previous != self.id and previous in live:
            # a planned move: the old owner is alive and stops the feed; wait for its
            # final (handover) state rather than run the feed twice
            state = self._wait_handover(spec.id, previous)
        else:
            state = latest
        if state is not None and state.blobs:
            joined = self._cache.resolve(state)
            if joined is None:  # logged; a fresh start beats none
                log.warning(
                    "worker %s: feed %s starts afresh: its state's images are nowhere",
                    self.id,
                    spec.id,
                )
            state = joined
        engine = None if state is None else state.engine
        try:
            self._manager.create(spec, engine_state=engine)
        except Exception as exc:
            log.error("worker %s: feed %s not started: %s", self.id, spec.id, exc)
            return
        feed_id = spec.id
        ctl = Queryable(
            self._transport,
            keys.ctl_key(feed_id, "*"),
            lambda request: self._control(feed_id, request),
        )
        self._owned[spec.id] = _Owned(spec, ctl)
        log.info(
            "worker %s took feed %s (%s)",
            self.id,
            spec.id,
            "fresh" if state is None else f"state of {state.worker}, seq {state.seq}",
        )

    def _wait_handover(self, feed_id: str, previous: str) -> FeedState | None:
        """The old owner's hand-over state, waited for while it is alive (at most
        ``handover_wait_s``, or :data:`RELEASE_GRACE_S` when no worker serves the feed's
        control key); then the newest state there is."""
        assert self._cache is not None
        try:  # the feed's owner serves its control key: nobody runs it when none does
            idle = not served(self._transport, keys.ctl_key(feed_id, "alive"))
        except TransportError:
            idle = False
        wait = min(self._handover_wait, RELEASE_GRACE_S) if idle else self._handover_wait
        deadline = time.monotonic() + wait
        while True:
            left = deadline - time.monotonic()
            state = self._cache.wait_handover(feed_id, previous, min(0.1, left))
            done = state is not None and state.reason == "handover" and state.worker == previous
            if done or left <= 0 or self._stop.is_set():
                if not done and left <= 0 and idle:
                    log.info(
                        "worker %s: feed %s runs nowhere (the live %s does not run it); "
                        "starting from the newest state",
                        self.id, feed_id, previous,
                    )  # fmt: skip
                elif not done and left <= 0:
                    log.warning(
                        "worker %s: no hand-over of feed %s from the live %s within %.0f s; "
                        "starting from the newest state",
                        self.id, feed_id, previous, wait,
                    )  # fmt: skip
                return state
            if previous not in self.live():  # it died meanwhile: take what there is
                return self._cache.fetch(feed_id)

    def _release(self, feed_id: str, reason: str) -> None:
        owned = self._owned.pop(feed_id, None)
        if owned is None:
            return
        owned.ctl.close()
        engine = None
        try:
            engine = self._manager.engine_state(feed_id)
        except Exception:
            log.debug("feed %s: no final state", feed_id, exc_info=True)
        try:
            self._manager.delete(feed_id)
        except Exception:
            log.debug("feed %s: stop failed", feed_id, exc_info=True)
        if engine is not None and feed_id in self._specs:  # a deleted feed leaves no state
            self._put_state(feed_id, owned, engine, reason)
        log.info("worker %s released feed %s", self.id, feed_id)

    def _publish_states(self) -> None:
        now = time.monotonic()
        for feed_id, owned in list(self._owned.items()):
            try:
                stats = self._manager.stats(feed_id)
            except Exception:
                continue
            reference = stats.reference_index
            changed = reference is not None and reference != owned.reference
            if not changed and now - owned.last_state < self._state_period:
                continue
            if stats.frames_processed == 0:
                continue
            engine = self._manager.engine_state(feed_id)
            if engine is None:
                continue
            owned.last_state = now
            owned.reference = reference
            self._put_state(feed_id, owned, engine, "reference" if changed else "periodic")

    def _put_state(self, feed_id: str, owned: _Owned, engine: dict[str, Any], why: str) -> None:
        owned.seq += 1
        assert self._cache is not None
        # ordered after every state of the feed this worker has seen, whatever the clocks
        # of the machines say (as the registry's versions are): a new owner whose clock is
        # behind the old one's had its states refused by every cache until its clock caught
        # up, and a failover meanwhile restored the old owner's
        newest = max(self._cache.newest_t(feed_id) or 0.0, owned.t)
        t = owned.t = max(self._clock(), newest + 1e-3)
        doc, blobs = split_blobs(engine)
        now = time.monotonic()
        refresh = now - owned.blobs_put >= BLOB_REFRESH_S
        state = FeedState(feed_id, self.id, t, owned.seq, doc, why, tuple(sorted(blobs)))
        try:
            for digest, raw in blobs.items():  # before the state that names them
                if refresh or digest not in owned.blobs:
                    publish_blob(self._transport, feed_id, digest, raw)
            publish_state(self._transport, state)
        except TransportError as exc:
            log.warning("feed %s: state not published: %s", feed_id, exc)
            owned.blobs = frozenset()  # all again next time
            return
        owned.blobs = frozenset(blobs)
        if refresh:
            owned.blobs_put = now

    # ---- control queryable -----------------------------------------------------------
    def _control(self, feed_id: str, request: Request) -> list[tuple[str, bytes]]:
        """The answer of one control operation on the feed (``request.key`` ends with the
        operation; a wildcard query over all feeds, such as ``stillpoint/@ctl/*/alive``,
        reaches every owned feed's queryable) under the feed's own key."""
        op = request.key.split("/")[-1]
        return [(keys.ctl_key(feed_id, op), self._operation(feed_id, op, request))]

    def _operation(self, feed_id: str, op: str, request: Request) -> bytes:
        if op == "stats":
            return self._manager.stats(feed_id).model_dump_json().encode()
        if op == "alive":
            return json.dumps(self._manager.workers_alive().get(feed_id, False)).encode()
        if op == "version":
            return json.dumps(self._manager.frame_version(feed_id)).encode()
        if op == "history":
            since = request.json()
            return json.dumps(
                self._manager.history(feed_id, None if since is None else float(since))
            ).encode()
        if op == "reset":
            self._manager.reset_reference(feed_id)
            return b"{}"
        if op.startswith("snapshot-"):
            which = op.removeprefix("snapshot-")
            if which not in ("raw", "stabilized"):
                raise ValueError(f"no snapshot {which!r}")
            jpeg = self._manager.snapshot_jpeg(feed_id, which)  # type: ignore[arg-type]
            return b"" if jpeg is None else jpeg
        raise ValueError(f"unknown control operation {op!r}")


# ---- the command ---------------------------------------------------------------------
def client_defaults(settings: Settings) -> dict[str, Any]:
    """The zenoh mode and endpoints a worker takes when it is told none.

    Ownership needs every worker to see every other's liveliness token. A client of the
    routers does (a router forwards between its clients); a peer sees only the sessions it
    is connected to, since a router does not forward between its peers, and a peer that
    listens nowhere cannot be reached by the others. Two peer workers of one router each
    saw itself alone and ran every feed. So a worker is a client unless a flag or
    ``STILLPOINT_ZENOH_MODE`` says otherwise (the mode always overrides a zenoh config
    file's), and a client of the local router (``stillpoint serve``'s, on
    :data:`DEFAULT_ENDPOINT`) unless told where, by a flag, the environment or the
    endpoints of a zenoh config file.
    """
    told = settings.model_fields_set
    update: dict[str, Any] = {}
    if "zenoh_mode" not in told:
        update["zenoh_mode"] = "client"
        if "zenoh_connect" not in told and settings.zenoh_config_file is None:
            update["zenoh_connect"] = (DEFAULT_ENDPOINT,)
    return update


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", help="worker id (default: host-pid-random)")
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh connect (a client with none: {DEFAULT_ENDPOINT}, the local router)",
    )
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help="zenoh listen")
    parser.add_argument(
        "--zenoh-mode",
        choices=["peer", "client", "router"],
        help="zenoh mode (default client: a peer does not see the workers of other peers)",
    )
    parser.add_argument("--zenoh-config", help="zenoh JSON5 config file")
    parser.add_argument("--log-level", help="DEBUG, INFO, WARNING, ...")
    parser.add_argument(
        "--state-period", type=float, default=STATE_PERIOD_S, help="s between state snapshots"
    )
    parser.add_argument(
        "--parent-pid", type=int, help="stop when this process (the control plane) is gone"
    )


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.runtime.serve import configure_logging, settings_error, settings_from
    from service.runtime.signals import StopSignal, open_or_exit_code
    from service.runtime.threads import limit_threads

    try:
        # a worker serves no REST API: the API key rules do not apply to it
        settings = settings_from(args, api_host="127.0.0.1", dev_mode=True)
        client = client_defaults(settings)
        if client:
            settings = settings_from(args, api_host="127.0.0.1", dev_mode=True, **client)
    except ValidationError as exc:
        print(settings_error(exc), file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    if settings.zenoh_mode == "peer":
        log.warning(
            "worker in zenoh peer mode: it sees only the workers it is connected to directly "
            "(a router does not forward between its peers), and a worker it does not see "
            "runs the same feeds; run workers as clients of the routers (the default)"
        )
    limit_threads(settings.blas_threads, settings.opencv_threads)
    with StopSignal() as stop:

        def orphaned() -> bool:
            return args.parent_pid is not None and os.getppid() != args.parent_pid

        # a stop signal, or the control plane gone, while the session still waits for its
        # router (a local worker starts before its control plane listens) ends the wait
        transport = Transport(settings.zenoh_options(), cancel=lambda: stop.is_set() or orphaned())
        code = open_or_exit_code(transport, "stillpoint worker")
        if code is not None:
            return code
        worker = ClusterWorker(
            transport,
            args.id,
            state_period_s=args.state_period,
            max_feeds=settings.max_feeds,
            feed_nice=settings.feed_nice,
        )
        try:
            worker.start()
        except TransportError as exc:
            print(f"stillpoint worker: {exc}", file=sys.stderr)
            transport.close()
            return 1
        print(f"stillpoint worker {worker.id} running", flush=True)
        try:
            while not stop.wait(0.5):
                if orphaned():
                    log.warning("worker %s: the control plane is gone, stopping", worker.id)
                    break
        finally:
            worker.close()
            transport.close()
    print(f"stillpoint worker {worker.id} stopped", flush=True)
    return 0
