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
from collections.abc import Sequence
from contextlib import ExitStack

from service.cluster.control import ClusterFeedService, LocalWorkers
from service.feeds.models import FeedSpec
from service.feeds.store import FeedStore
from service.settings import Settings
from service.transport import Transport, ZenohOptions

log = logging.getLogger(__name__)


def control_plane_options(settings: Settings) -> ZenohOptions:
    options = settings.zenoh_options()
    if options.mode == "peer" and options.listen:
        return options.model_copy(update={"mode": "router"})
    return options


def local_endpoints(options: ZenohOptions) -> tuple[str, ...]:
    """Where local workers connect: the routers the control plane connects to, else its
    own listen endpoints (a wildcard address on loopback)."""
    if options.mode == "client" or not options.listen:
        return options.connect
    return tuple(e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in options.listen)


def start_control_plane(
    settings: Settings, store: FeedStore, predefined: Sequence[FeedSpec], stack: ExitStack
) -> tuple[Transport, ClusterFeedService]:
    """Open the transport, start the registry and the local workers; everything is
    stopped by ``stack`` (workers first, then the registry, then zenoh)."""
    options = control_plane_options(settings)
    transport = Transport(options)
    stack.callback(transport.close)
    service = ClusterFeedService(
        transport, store, predefined=predefined, max_feeds=settings.max_feeds
    )
    stack.callback(service.close)
    service.start()
    if settings.local_workers:
        connect = [a for e in local_endpoints(options) for a in ("--connect", e)]
        workers = LocalWorkers(
            settings.workers,
            ["--zenoh-mode", "client", *connect],
            # the workers share the control plane's environment (zenoh user, password
            # file, log level) but never its listen endpoints or its own worker count
            {"STILLPOINT_ZENOH_LISTEN": "", "STILLPOINT_WORKERS": "0"},
        )
        stack.callback(workers.close)
        service.expect_workers(settings.workers)
        workers.start()
    log.info(
        "control plane: zenoh %s listen=%s connect=%s, %d local worker(s), pid %d",
        options.mode,
        list(options.listen),
        list(options.connect),
        settings.workers if settings.local_workers else 0,
        os.getpid(),
    )
    return transport, service
