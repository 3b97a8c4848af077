"""The feeds' registration states, kept where a new owner finds them.

The owner of a feed puts a :class:`FeedState` snapshot on ``stillpoint/@state/<feed>``
at a bounded rate (and when its reference changes, and when it hands the feed over).
Every :class:`StateCache` (in each worker and each control plane) subscribes to them,
keeps the newest per feed, and answers queries on the same keys: a replicated storage,
so the state of a feed survives its owner.

Payload: two JSON documents separated by one newline, the header (feed, worker, t, seq,
reason) and the engine state. Every cache reads only the header of every put; the engine
state (about 0.8 MB at 720p, mostly base64 reference images) is parsed only by the new
owner. Not compressed: zlib took 15 ms per snapshot to save a third of the bytes.
Payloads of earlier versions (one zlib-compressed JSON document) are still read.
"""

from __future__ import annotations

import json
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Any

from service.cluster import keys
from service.transport import Message, Transport
from service.transport.cluster import Queryable, Request, get, put


@dataclass(frozen=True, slots=True)
class FeedState:
    feed: str
    worker: str
    t: float  # wall clock of the snapshot, or just after the newest state its owner had seen
    seq: int  # per owner and feed, increasing
    engine: dict[str, Any]
    reason: str = "periodic"  # periodic, reference, handover

    def to_bytes(self) -> bytes:
        header = {
            "feed": self.feed,
            "worker": self.worker,
            "t": self.t,
            "seq": self.seq,
            "reason": self.reason,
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
        )


def _peek(data: bytes) -> tuple[str, float] | None:
    """(feed, t) of a state payload from its header only; None when malformed."""
    try:
        if data[:1] == b"{":
            head = json.loads(data.partition(b"\n")[0])
            return str(head["feed"]), float(head["t"])
        state = FeedState.from_bytes(data)
    except (ValueError, KeyError, TypeError, zlib.error):
        return None
    return state.feed, state.t


class StateCache:
    """Newest state payload per feed, from the puts on ``stillpoint/@state/*``; answers
    queries on those keys from the cache."""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport
        self._lock = threading.Condition()
        self._latest: dict[str, tuple[float, bytes]] = {}
        self._sub = transport.subscribe(f"{keys.STATE}/*", self._on_put)
        self._queryable = Queryable(transport, f"{keys.STATE}/*", self._answer)

    def _on_put(self, msg: Message) -> None:
        peek = _peek(msg.payload)
        if peek is None:
            return
        feed, t = peek
        with self._lock:
            old = self._latest.get(feed)
            if old is None or t >= old[0]:
                self._latest[feed] = (t, msg.payload)
                self._lock.notify_all()

    def _answer(self, request: Request) -> list[tuple[str, bytes]]:
        feed = keys.worker_of(request.key)  # the last chunk
        with self._lock:
            items = dict(self._latest) if feed == "*" else {feed: self._latest.get(feed)}
        return [(keys.state_key(f), v[1]) for f, v in items.items() if v is not None]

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

    def close(self) -> None:
        self._queryable.close()
        self._sub.close()


def publish_state(transport: Transport, state: FeedState) -> None:
    put(transport, keys.state_key(state.feed), state.to_bytes())
