"""The feeds' registration states, kept where a new owner finds them.

The owner of a feed puts a :class:`FeedState` snapshot on ``stillpoint/@state/<feed>``
at a bounded rate (and when its reference changes, and when it hands the feed over).
Every :class:`StateCache` (in each worker and each control plane) subscribes to them,
keeps the newest per feed, and answers queries on the same keys: a replicated storage,
so the state of a feed survives its owner.

Payload: two JSON documents separated by one newline, the header (feed, worker, t, seq,
reason, blobs) and the engine state. Every cache reads only the header of every put; the
engine state is parsed only by the new owner. Not compressed: zlib took 15 ms per
snapshot to save a third of the bytes. Payloads of earlier versions (one zlib-compressed
JSON document, or no blobs) are still read.

Blobs. A whole engine state is about 0.84 MB at 720p, 98 % of it three images: the
reference (twice: the registration's and the direct fallback's pyramid) and the previous
frame; put every second to every worker and control plane, that was more than the feed's
video. Each array of at least :data:`BLOB_MIN_BYTES` travels apart, as raw bytes on
``stillpoint/@state/<feed>/blob/<digest>`` (:func:`split_blobs`), put by the owner when it
first appears in one of its states and again every :data:`BLOB_REFRESH_S` (for caches
that joined since); the state names it by digest. Every cache keeps the blobs its newest
state of the feed names (and, for a while, those put ahead of their state or named by the
one before), answers queries on
them, and :meth:`StateCache.resolve` joins a state with its blobs (asking the other caches
for any it lacks) before the engine restores it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import threading
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from service.cluster import keys
from service.transport import Message, Transport, TransportError
from service.transport.cluster import Queryable, QueryFailed, Request, get, put

log = logging.getLogger(__name__)

BLOB_MIN_BYTES = 8192
"""Arrays of at least this many bytes travel as blobs; the rest of a state is 28 KB at 720p."""
BLOB_REFRESH_S = 30.0
"""How often the owner puts its states' blobs again, for the caches that joined since."""
# a held blob is named by no state yet, by the newest state, or by an older one
_AHEAD, _NAMED, _SUPERSEDED = 0, 1, 2
SUPERSEDED_S = 3.0
"""How long a cache keeps a blob once a newer state of the feed no longer names it."""
ASK_TIMEOUT_S = 5.0
"""The bound of a query for a blob: it ends as soon as every cache has answered, so only
an unresponsive one makes it wait (a restore is worth the wait: without its images the
feed starts afresh)."""
BLOB_GRACE_S = 30.0
"""How long a cache keeps a blob that its newest state of the feed does not name (one put
ahead of its state, or of the other owner during a move)."""


def _digest(raw: bytes) -> str:
    return hashlib.blake2b(raw, digest_size=16).hexdigest()


def split_blobs(engine: Any) -> tuple[Any, dict[str, bytes]]:
    """A copy of ``engine`` (an exported engine state) whose large arrays name their bytes
    by digest (``{"$blob": digest, "dtype": ..., "shape": ...}`` for ``{"$a": base64,
    ...}``), and those bytes by digest."""
    blobs: dict[str, bytes] = {}

    def walk(v: Any) -> Any:
        if isinstance(v, dict):
            text = v.get("$a")
            if isinstance(text, str) and len(text) * 3 // 4 >= BLOB_MIN_BYTES:
                raw = base64.b64decode(text)
                digest = _digest(raw)
                blobs[digest] = raw
                return {**{k: x for k, x in v.items() if k != "$a"}, "$blob": digest}
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    return walk(engine), blobs


def join_blobs(engine: Any, blobs: Mapping[str, bytes]) -> Any:
    """The inverse of :func:`split_blobs`; KeyError names a blob ``blobs`` lacks."""

    def walk(v: Any) -> Any:
        if isinstance(v, dict):
            digest = v.get("$blob")
            if isinstance(digest, str):
                text = base64.b64encode(blobs[digest]).decode("ascii")
                return {**{k: x for k, x in v.items() if k != "$blob"}, "$a": text}
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    return walk(engine)


@dataclass(frozen=True, slots=True)
class FeedState:
    feed: str
    worker: str
    t: float  # wall clock of the snapshot, or just after the newest state its owner had seen
    seq: int  # per owner and feed, increasing
    engine: dict[str, Any]
    reason: str = "periodic"  # periodic, reference, handover
    blobs: tuple[str, ...] = ()  # digests of the blobs the engine state names

    def to_bytes(self) -> bytes:
        header = {
            "feed": self.feed,
            "worker": self.worker,
            "t": self.t,
            "seq": self.seq,
            "reason": self.reason,
            "blobs": list(self.blobs),
        }
        compact = (",", ":")  # and no newline inside either document
        return b"\n".join(
            (
                json.dumps(header, separators=compact).encode(),
                json.dumps(self.engine, separators=compact).encode(),
            )
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> FeedState:
        if data[:1] == b"{":
            head, sep, engine = data.partition(b"\n")
            if not sep:
                raise ValueError("state payload without its engine state")
            body = dict(json.loads(head), engine=json.loads(engine))
        else:  # an earlier version's zlib-compressed document
            body = json.loads(zlib.decompress(data))
        return cls(
            feed=str(body["feed"]),
            worker=str(body["worker"]),
            t=float(body["t"]),
            seq=int(body["seq"]),
            engine=dict(body["engine"]),
            reason=str(body.get("reason", "periodic")),
            blobs=tuple(str(d) for d in body.get("blobs", ())),
        )


def _peek(data: bytes) -> tuple[str, float, frozenset[str]] | None:
    """(feed, t, blobs) of a state payload from its header only; None when malformed."""
    try:
        if data[:1] == b"{":
            head = json.loads(data.partition(b"\n")[0])
            blobs = frozenset(str(d) for d in head.get("blobs", ()))
            return str(head["feed"]), float(head["t"]), blobs
        state = FeedState.from_bytes(data)
    except (ValueError, KeyError, TypeError, AttributeError, zlib.error):
        return None
    return state.feed, state.t, frozenset(state.blobs)


class StateCache:
    """Newest state payload per feed, from the puts on ``stillpoint/@state/*``, and the
    blobs it names, from ``stillpoint/@state/*/blob/*``; answers queries on both."""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport
        self._lock = threading.Condition()
        self._latest: dict[str, tuple[float, bytes]] = {}
        self._named: dict[str, frozenset[str]] = {}  # feed -> blobs its newest state names
        # feed -> digest -> (since when, raw bytes, _AHEAD / _NAMED / _SUPERSEDED)
        self._blobs: dict[str, dict[str, tuple[float, bytes, int]]] = {}
        self._sub = transport.subscribe(f"{keys.STATE}/*", self._on_put)
        self._queryable = Queryable(transport, f"{keys.STATE}/*", self._answer)
        self._blob_sub = transport.subscribe(f"{keys.STATE}/*/blob/*", self._on_blob)
        self._blob_queryable = Queryable(transport, f"{keys.STATE}/*/blob/*", self._answer_blob)
        self._wanted: set[tuple[str, str]] = set()  # (feed, digest) named, not held
        self._closed = False
        self._filler = threading.Thread(target=self._fill, name="state-blobs", daemon=True)
        self._filler.start()

    def _on_put(self, msg: Message) -> None:
        peek = _peek(msg.payload)
        if peek is None:
            return
        feed, t, named = peek
        with self._lock:
            old = self._latest.get(feed)
            if old is None or t >= old[0]:
                self._latest[feed] = (t, msg.payload)
                self._named[feed] = named
                self._collect(feed)
                held = self._blobs.get(feed, {})
                self._wanted |= {(feed, d) for d in named if d not in held}
                self._lock.notify_all()

    def _on_blob(self, msg: Message) -> None:
        parts = msg.key.split("/")
        if len(parts) < 3 or parts[-2] != "blob" or parts[-1] != _digest(msg.payload):
            return  # garbage, or a payload that is not the blob its key names
        feed, digest = parts[-3], parts[-1]
        with self._lock:
            self._blobs.setdefault(feed, {})[digest] = (time.monotonic(), msg.payload, _AHEAD)
            self._collect(feed)

    def _fill(self) -> None:
        """Ask the other caches for the blobs a newest state names that this one lacks: a
        cache that joined after they were put (they are put once, when they first appear)
        gets them while their owner still lives, as it got whole states before."""
        while True:
            with self._lock:
                while not self._wanted and not self._closed:
                    self._lock.wait()
                if self._closed:
                    return
                feed, digest = self._wanted.pop()
                if digest not in self._named.get(feed, ()) or self.blob(feed, digest):
                    continue
            raw = self._ask(feed, digest)
            if raw is not None:
                with self._lock:
                    self._blobs.setdefault(feed, {})[digest] = (time.monotonic(), raw, _AHEAD)
                    self._collect(feed)

    def _ask(self, feed: str, digest: str, timeout: float = ASK_TIMEOUT_S) -> bytes | None:
        """The blob from any other cache that holds it; None when none answers (the query
        ends when every cache has answered, or after ``timeout``). The caches of this
        session are asked too (this one only when it lacks the blob, and then it answers
        nothing): a process that runs a worker beside another worker or a control plane
        holds every blob its owners put, delivered locally, where the puts to other
        processes can be dropped under load (the state's QoS is zenoh's DROP). A hand-over
        between two workers of one session found the reference image nowhere else."""
        try:
            replies = get(
                self._transport,
                keys.blob_key(feed, digest),
                timeout=timeout,
                all_replies=True,  # every cache: the nearest may lack it too
            )
        except (TransportError, QueryFailed):
            return None
        return next((r.payload for r in replies if _digest(r.payload) == digest), None)

    def _collect(self, feed: str) -> None:
        """Drop the feed's blobs that its newest state does not name: one an older state
        named :data:`SUPERSEDED_S` after it was superseded (a state being restored may
        still read it), one no state has named yet after :data:`BLOB_GRACE_S`. Not one
        grace for all: every periodic state names a new previous frame, and 30 s of those
        are 5.6 MB a feed."""
        held = self._blobs.get(feed)
        if not held:
            return
        named = self._named.get(feed, frozenset())
        now = time.monotonic()
        for digest, (when, raw, was) in list(held.items()):
            if digest in named:
                held[digest] = (when, raw, _NAMED)
                continue
            if was == _NAMED:  # superseded now: its grace starts
                when, was = now, _SUPERSEDED
                held[digest] = (when, raw, was)
            if now - when >= (SUPERSEDED_S if was == _SUPERSEDED else BLOB_GRACE_S):
                del held[digest]

    def _answer(self, request: Request) -> list[tuple[str, bytes]]:
        feed = keys.worker_of(request.key)  # the last chunk
        with self._lock:
            items = dict(self._latest) if feed == "*" else {feed: self._latest.get(feed)}
        return [(keys.state_key(f), v[1]) for f, v in items.items() if v is not None]

    def _answer_blob(self, request: Request) -> list[tuple[str, bytes]]:
        parts = request.key.split("/")
        feed, digest = parts[-3], parts[-1]
        with self._lock:
            entry = self._blobs.get(feed, {}).get(digest)
        return [] if entry is None else [(keys.blob_key(feed, digest), entry[1])]

    def blobs_held(self, feed: str) -> set[str]:
        with self._lock:
            return set(self._blobs.get(feed, {}))

    def blob(self, feed: str, digest: str) -> bytes | None:
        with self._lock:
            entry = self._blobs.get(feed, {}).get(digest)
        return None if entry is None else entry[1]

    def resolve(self, state: FeedState, timeout: float = ASK_TIMEOUT_S) -> FeedState | None:
        """``state`` with its blobs joined into the engine state (those this cache lacks
        asked of the others); None when one is found nowhere."""
        if not state.blobs:
            return state
        found: dict[str, bytes] = {}
        for digest in state.blobs:
            raw = self.blob(state.feed, digest) or self._ask(state.feed, digest, timeout)
            if raw is None:
                log.warning("state of %s: blob %s found nowhere", state.feed, digest)
                return None
            found[digest] = raw
        try:
            engine = join_blobs(state.engine, found)
        except KeyError as exc:  # the engine state names a blob its header does not
            log.warning("state of %s: blob %s not named in its header", state.feed, exc)
            return None
        return replace(state, engine=engine, blobs=())

    def latest(self, feed: str) -> FeedState | None:
        with self._lock:
            entry = self._latest.get(feed)
        return None if entry is None else FeedState.from_bytes(entry[1])

    def newest_t(self, feed: str) -> float | None:
        """The time of the newest state of ``feed`` this cache holds."""
        with self._lock:
            entry = self._latest.get(feed)
        return None if entry is None else entry[0]

    def wait_handover(self, feed: str, worker: str, timeout: float) -> FeedState | None:
        """Wait until the newest state of ``feed`` is ``worker``'s hand-over, at most
        ``timeout`` s; then the newest state there is (None: none). No clock is compared:
        a hand-over that no newer state follows is the feed's state since ``worker``
        stopped it, however long ago (and whatever the machines' clocks say)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                entry = self._latest.get(feed)
                state = None if entry is None else FeedState.from_bytes(entry[1])
                if state is not None and state.reason == "handover" and state.worker == worker:
                    return state
                left = deadline - time.monotonic()
                if left <= 0:
                    return state
                self._lock.wait(left)

    def fetch(self, feed: str, timeout: float = 1.0) -> FeedState | None:
        """The newest state any cache of the cluster holds for ``feed`` (local first)."""
        best = self.latest(feed)
        for reply in get(self._transport, keys.state_key(feed), timeout=timeout, all_replies=True):
            try:
                state = FeedState.from_bytes(reply.payload)
            except (ValueError, KeyError, TypeError, zlib.error):
                continue
            if best is None or state.t > best.t:
                best = state
        return best

    def feeds(self) -> set[str]:
        with self._lock:
            return set(self._latest)

    def forget(self, feed: str) -> None:
        with self._lock:
            self._latest.pop(feed, None)
            self._named.pop(feed, None)
            self._blobs.pop(feed, None)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        self._filler.join(5.0)
        self._blob_queryable.close()
        self._blob_sub.close()
        self._queryable.close()
        self._sub.close()


def publish_state(transport: Transport, state: FeedState) -> None:
    put(transport, keys.state_key(state.feed), state.to_bytes())


def publish_blob(transport: Transport, feed: str, digest: str, raw: bytes) -> None:
    put(transport, keys.blob_key(feed, digest), raw)
