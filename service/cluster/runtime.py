"""``stillpoint serve`` as a cluster control plane (``STILLPOINT_WORKERS`` > 0).

The control plane keeps the REST API, the dashboard and the feed registry; the feeds run
in ``stillpoint worker`` processes. ``STILLPOINT_WORKERS=N`` starts and supervises N
local workers; with ``STILLPOINT_LOCAL_WORKERS=false`` it starts
none and only serves workers that join over zenoh (other machines, compose ``worker``).

zenoh: on one machine the control plane's session becomes the router of its listen
endpoints (a peer does not forward between its peers), and the local workers are its
clients; a control plane that is itself a client of routers gives its workers the same
routers.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from contextlib import ExitStack

from service.cluster.control import ClusterFeedService
from service.cluster.local import LocalWorkers, control_plane_options, start_local_workers
from service.feeds.models import FeedSpec
from service.feeds.store import FeedStore
from service.settings import Settings
from service.transport import Transport

log = logging.getLogger(__name__)


def start_control_plane(
    settings: Settings,
    store: FeedStore,
    predefined: Sequence[FeedSpec],
    stack: ExitStack,
    workers: LocalWorkers | None = None,
    cancel: Callable[[], bool] | None = None,
) -> tuple[Transport, ClusterFeedService]:
    """Open the transport, start the registry and the local workers (``workers``: those
    already started, :func:`service.cluster.local.start_local_workers`); everything is
    stopped by ``stack`` (workers first, then the registry, then zenoh). ``cancel``: polled
    while the session waits for its router (``Transport``)."""
    options = control_plane_options(settings)
    transport = Transport(options, cancel=cancel)
    stack.callback(transport.close)
    service = ClusterFeedService(
        transport, store, predefined=predefined, max_feeds=settings.max_feeds
    )
    stack.callback(service.close)
    service.start()
    if workers is None:
        workers = start_local_workers(settings)
    if workers is not None:
        stack.callback(workers.close)
        service.expect_workers(workers.count)
    log.info(
        "control plane: zenoh %s listen=%s connect=%s, %d local worker(s), pid %d",
        options.mode,
        list(options.listen),
        list(options.connect),
        settings.workers if settings.local_workers else 0,
        os.getpid(),
    )
    return transport, service
