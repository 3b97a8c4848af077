"""Assemble the running service: zenoh transport, FeedManager with persistence, REST API.

Used by ``stillpoint serve`` and ``stillpoint demo``. On exit the API stops accepting
requests, the feed workers stop, the API server finishes, and the zenoh session closes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

from service.api import create_app
from service.cluster.control import ClusterFeedService
from service.cluster.local import LocalWorkers
from service.cluster.runtime import start_control_plane
from service.feeds import FeedManager, FeedStore, JsonFileStore, MemoryStore, load_feeds_file
from service.feeds.governor import FrameGovernor
from service.jobs import JobManager, JobsConfig, JsonJobStore
from service.runtime.server import ApiServer
from service.settings import Settings
from service.transport import Transport

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RunningService:
    """Handles on the parts of a running service (owned by :func:`running_service`)."""

    settings: Settings
    transport: Transport
    manager: FeedManager | ClusterFeedService
    server: ApiServer
    jobs: JobManager

    @property
    def api_url(self) -> str:
        return self.server.url


def _store(settings: Settings) -> FeedStore:
    return JsonFileStore(settings.state_file) if settings.state_file else MemoryStore()


def job_manager(settings: Settings) -> JobManager:
    """The batch-job manager the settings describe (not started)."""
    config = JobsConfig(
        results_dir=settings.results_dir,
        recordings_dir=settings.recordings_dir,
        workers=settings.jobs_workers,
        isolation=settings.jobs_isolation,
        max_attempts=settings.jobs_max_attempts,
        upload_max_bytes=settings.jobs_upload_max_bytes,
    )
    return JobManager(JsonJobStore(settings.results_dir / "jobs.json"), config)


@contextmanager
def running_service(
    settings: Settings,
    workers: LocalWorkers | None = None,
    cancel: Callable[[], bool] | None = None,
) -> Iterator[RunningService]:
    """Start transport, feeds and API; stop them in reverse order when the block exits.
    ``workers``: a control plane's local workers, already started (else it starts them);
    ``cancel``: polled while the zenoh session waits for its router (a stop signal).

    Raises TransportError (zenoh session cannot open, e.g. endpoint in use;
    TransportCancelled when ``cancel`` ended the wait),
    FeedStoreError (unreadable state or feeds file), ServerStartError (API port).
    """
    predefined = load_feeds_file(settings.feeds_file) if settings.feeds_file else []
    with ExitStack() as stack:
        manager: FeedManager | ClusterFeedService
        if settings.workers > 0:  # a cluster control plane (issue 13)
            transport, manager = start_control_plane(
                settings, _store(settings), predefined, stack, workers, cancel
            )
        else:
            transport = Transport(settings.zenoh_options(), cancel=cancel)
            stack.callback(transport.close)
            manager = FeedManager(
                transport,
                _store(settings),
                predefined=predefined,
                governor=FrameGovernor(settings.frames_in_flight or None),
                max_feeds=settings.max_feeds,
                feed_nice=settings.feed_nice,
            )
            stack.callback(manager.close)
            manager.start()  # opens the transport
        jobs = job_manager(settings)
        jobs.start()
        stack.callback(jobs.close)
        app = create_app(settings, manager, transport=transport, job_manager=jobs)
        server = ApiServer(app, settings.api_host, settings.api_port, settings.log_level)
        # On exit (callbacks run last-registered first): stop accepting requests, stop the
        # feeds (which also ends open MJPEG streams, so uvicorn's graceful shutdown does not
        # wait on them), join the server, stop the jobs (re-queued), close zenoh.
        stack.callback(server.stop)
        stack.callback(manager.close)
        stack.callback(server.request_stop)
        server.start()
        log.info("API on %s, %d feed(s)", server.url, len(manager.list()))
        yield RunningService(settings, transport, manager, server, jobs)
