"""Feed definitions as the workers read them: the control plane serves its registry on
the queryable ``stillpoint/@registry/feeds`` and puts ``stillpoint/@registry/changed``
after each change; workers query it on that signal and once a second."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable

from pydantic import ValidationError

from service.cluster import keys
from service.feeds.models import FeedSpec
from service.transport import Transport
from service.transport.cluster import Queryable, Request, get, put

log = logging.getLogger(__name__)


def encode_specs(specs: list[FeedSpec]) -> bytes:
    return json.dumps([s.model_dump(mode="json") for s in specs]).encode()


def decode_specs(data: bytes) -> list[FeedSpec]:
    out: list[FeedSpec] = []
    for item in json.loads(data):
        try:
            out.append(FeedSpec.model_validate(item))
        except ValidationError as exc:  # one bad definition never hides the others
            log.error("registry: invalid feed definition skipped: %s", exc)
    return out


class RegistryServer:
    """The control plane's side: answers with ``specs()``; :meth:`changed` tells workers."""

    def __init__(self, transport: Transport, specs: Callable[[], list[FeedSpec]]) -> None:
        self._transport = transport
        self._specs = specs
        self._queryable = Queryable(transport, keys.REGISTRY, self._answer)

    def _answer(self, request: Request) -> bytes:
        return encode_specs(self._specs())

    def changed(self) -> None:
        put(self._transport, keys.REGISTRY_CHANGED, b"{}")

    def close(self) -> None:
        self._queryable.close()


def read_registry(transport: Transport, timeout: float = 1.0) -> dict[str, FeedSpec] | None:
    """Every feed definition of the cluster (union of the control planes' answers; None
    when no control plane answered)."""
    replies = get(transport, keys.REGISTRY, timeout=timeout, all_replies=True)
    if not replies:
        return None
    specs: dict[str, FeedSpec] = {}
    for reply in replies:
        for spec in decode_specs(reply.payload):
            specs.setdefault(spec.id, spec)
    return specs
