"""Feed ownership by rendezvous (highest-random-weight) hashing over the live workers.

Every process that knows the same live set computes the same owner for a feed, with no
coordinator: the owner of feed ``f`` is the worker ``w`` with the highest
``hash(w, f)``. When a worker joins, only the feeds for which it scores highest move to
it; when one leaves, only its own feeds move, each to its second-highest worker.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def weight(worker: str, feed: str) -> int:
    """The rendezvous score of ``worker`` for ``feed`` (stable across processes and runs)."""
    digest = hashlib.blake2b(f"{worker}\x00{feed}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(feed: str, workers: Iterable[str]) -> str | None:
    """The live worker that owns ``feed``, None when no worker is live."""
    best: tuple[int, str] | None = None
    for w in workers:
        score = (weight(w, feed), w)
        if best is None or score > best:
            best = score
    return None if best is None else best[1]


def assignment(feeds: Iterable[str], workers: Iterable[str]) -> dict[str, str | None]:
    """Owner of every feed over the same live set."""
    live = sorted(set(workers))
    return {f: owner(f, live) for f in feeds}
