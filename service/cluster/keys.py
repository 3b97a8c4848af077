"""The cluster's key expressions. All live under ``stillpoint/@...``: a verbatim chunk
(``@``) that no wildcard of a user's key expression matches (a feed subscribing to
``stillpoint/**`` never sees them), and that feed keys cannot contain (keys.py refuses
``@``)."""

from __future__ import annotations

ROOT = "stillpoint"
WORKERS = f"{ROOT}/@workers"
"""Liveliness tokens: ``stillpoint/@workers/<worker id>``, one per live worker."""
REGISTRY = f"{ROOT}/@registry/feeds"
"""Queryable of the control plane(s): the JSON list of every feed definition."""
REGISTRY_CHANGED = f"{ROOT}/@registry/changed"
"""Put by a control plane after any change of the registry (workers re-read it)."""
REGISTRY_SPECS = f"{ROOT}/@registry/spec"
"""``stillpoint/@registry/spec/<feed>``: one registry entry (a definition, or a deletion)
with its version, put by the control plane that made the change and kept by every
control plane (see ``service.cluster.control``); their queryables answer late joiners."""
STATE = f"{ROOT}/@state"
"""``stillpoint/@state/<feed>``: the owner's registration-state snapshots (put), and the
queryables of every process that caches them (a storage in the zenoh sense)."""
CTL = f"{ROOT}/@ctl"
"""``stillpoint/@ctl/<feed>/<op>``: the owner's control queryable of a feed."""


def worker_token(worker_id: str) -> str:
    return f"{WORKERS}/{worker_id}"


def worker_of(token_key: str) -> str:
    return token_key.rsplit("/", 1)[-1]


def state_key(feed_id: str) -> str:
    return f"{STATE}/{feed_id}"


def blob_key(feed_id: str, digest: str) -> str:
    """``stillpoint/@state/<feed>/blob/<digest>``: one large array of a feed's states (a
    reference image, the previous frame), put by the owner when it first appears in a
    state (and every ``BLOB_REFRESH_S``), kept and answered by every state cache."""
    return f"{STATE}/{feed_id}/blob/{digest}"


def ctl_key(feed_id: str, op: str) -> str:
    return f"{CTL}/{feed_id}/{op}"
