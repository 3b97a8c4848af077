"""``stillpoint demo``: the embedded default, one command and nothing else to run.

One process: a zenoh session in peer mode on loopback (``tcp/127.0.0.1:7447``, multicast
off: no router needed), the feed manager with a ``demo`` feed, the REST API on
``127.0.0.1:8000``, and a publisher streaming a synthetic hovering-drone clip (or the
video file given with ``--input``) to ``stillpoint/demo/raw`` at its frame rate through
its own zenoh session, exactly as a camera would. Prints where to look and one stats line
per feed every ``--stats-every`` seconds; Ctrl-C (or SIGTERM) stops the publisher, the
API, the feeds and zenoh, in that order.
"""

from __future__ import annotations

import argparse
import atexit
import secrets
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from service.argtypes import at_least, positive
from service.engine.config import EngineConfig, Method
from service.runtime.serve import configure_logging, settings_error
from service.runtime.signals import StopSignal
from service.runtime.threads import limit_threads
from service.settings import Settings

if TYPE_CHECKING:  # the API and feed stack is imported in run(), after the workers start
    from service.cluster.local import LocalWorkers
    from service.feeds import FeedSpec, FeedStats
    from service.runtime.service import RunningService

DEMO_FEED = "demo"
PRESETS = ("calm", "windy", "heavy_traffic")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from service.sim.synthetic import MIN_SIDE

    port, side = at_least(int, 1), at_least(int, MIN_SIDE)
    parser.add_argument("--port", type=port, default=8000, help="REST API port (127.0.0.1)")
    parser.add_argument("--zenoh-port", type=port, default=7447, help="zenoh port (127.0.0.1)")
    parser.add_argument("--input", type=Path, help="stream this video file instead")
    parser.add_argument("--loop", action="store_true", help="loop --input at its end")
    parser.add_argument("--width", type=side, default=1280, help="synthetic clip width, px")
    parser.add_argument("--height", type=side, default=720, help="synthetic clip height, px")
    parser.add_argument(
        "--fps", type=positive(float), default=25.0, help="synthetic clip frame rate"
    )
    parser.add_argument("--preset", choices=PRESETS, default="windy", help="synthetic scene")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    parser.add_argument(
        "--method", choices=[m.value for m in Method], default=Method.COMBI_PER.value
    )
    parser.add_argument(
        "--stats-every", type=positive(float), default=2.0, help="seconds between lines"
    )
    parser.add_argument(
        "--duration", type=positive(float), help="stop by itself after this many seconds"
    )
    parser.add_argument("--log-level", default="WARNING", help="service log level")


def demo_settings(args: argparse.Namespace, api_key: str) -> Settings:
    """The service settings of the demo: loopback peer, in-memory feeds, dev mode; batch
    job results in a temporary folder removed at exit (like the feeds, nothing of a demo
    stays behind in the working directory)."""
    results = Path(tempfile.mkdtemp(prefix="stillpoint-demo-results-"))
    atexit.register(shutil.rmtree, results, ignore_errors=True)
    return Settings(
        zenoh_mode="peer",
        zenoh_listen=(f"tcp/127.0.0.1:{args.zenoh_port}",),
        zenoh_connect=(),
        zenoh_multicast_scouting=False,
        state_file=None,
        feeds_file=None,
        results_dir=results,
        api_host="127.0.0.1",
        api_port=args.port,
        api_key=api_key,
        dev_mode=True,
        log_level=args.log_level,
    )


def _fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def stats_line(s: FeedStats) -> str:
    """One human line of a feed's rolling stats."""
    return (
        f"[{time.strftime('%H:%M:%S')}] {s.id:<10} {s.fps:5.1f} fps  "
        f"latency p50 {_fmt(s.latency_ms_p50, ' ms')} p99 {_fmt(s.latency_ms_p99, ' ms')}  "
        f"frames {s.frames_processed}  dropped {s.frames_dropped}  "
        f"rejected {s.frames_rejected}  state {s.state.value}  lock {s.lock or '-'}  "
        f"correction {_fmt(s.mean_correction_px, ' px')}  mpvd {_fmt(s.mpvd, '', 2)}"
        + (f"  worker {s.worker}" if s.worker else "")
    )


def banner(svc: RunningService, spec: FeedSpec, api_key: str, source: str) -> str:
    url = svc.api_url
    endpoint = svc.settings.zenoh_listen[0]
    mode = svc.transport.options.mode  # with worker processes, the router of the workers
    workers = svc.settings.workers
    feeds_run = f"{workers} worker process(es)" if workers > 0 else "this process (threads)"
    return "\n".join(
        [
            "Stillpoint demo",
            f"  API        {url}   (OpenAPI docs: {url}/docs)",
            f"  dashboard  {url}/",
            f"  snapshot   {url}/feeds/{spec.id}/snapshot.jpg   (input: ?which=raw)",
            f"  stats      {url}/feeds/{spec.id}/stats   metrics: {url}/metrics",
            f"  API key    {api_key}   (X-API-Key header for POST/PATCH/DELETE; dev only)",
            f"  zenoh      {mode} on {endpoint} (multicast scouting off; connect there)",
            f"  feeds in   {feeds_run}",
            f"    raw        {spec.resolved_input_key}",
            f"    stabilized {spec.stabilized_key}",
            f"    meta       {spec.meta_key}",
            f"  source     {source}",
            "  try        python -m clients.control --url "
            f"{url} --api-key {api_key} feeds update {spec.id} --method stabkal-per",
            "Ctrl-C to stop.",
        ]
    )


def _print_stats(svc: RunningService) -> None:
    from service.feeds import FeedNotFoundError

    for spec in svc.manager.list():
        try:
            print(stats_line(svc.manager.stats(spec.id)), flush=True)
        except FeedNotFoundError:  # deleted meanwhile
            continue


WORKER_START_S = 60.0
"""How long the demo waits for its feed's worker (a process with worker processes)."""


def _wait_running(svc: RunningService, feed_id: str, stop: StopSignal) -> bool:
    """Whether the feed's stage threads run (with worker processes: once every local worker
    is live and the feed's owner runs it), within WORKER_START_S; True at once for
    in-process feeds."""
    from service.api.protocols import ProblemSource, WorkerHealthSource

    manager = svc.manager
    if not isinstance(manager, WorkerHealthSource):
        return True
    deadline = time.monotonic() + WORKER_START_S
    while time.monotonic() < deadline:
        starting = isinstance(manager, ProblemSource) and manager.problems()
        if not starting and manager.workers_alive().get(feed_id):
            return True
        if stop.wait(0.2):
            return True  # Ctrl-C: the caller stops
    return False


def run(args: argparse.Namespace) -> int:
    api_key = secrets.token_urlsafe(18)
    try:
        settings = demo_settings(args, api_key)
    except ValidationError as exc:
        print(settings_error(exc), file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    # before the workers start (DemoPublisher.from_args says the same, but only after the
    # heavy imports that the workers' own start is meant to overlap)
    if args.input is not None and not Path(args.input).is_file():
        print(f"stillpoint demo: --input {args.input}: no such file", file=sys.stderr)
        return 1
    from service.cluster.local import start_local_workers

    with StopSignal() as stop:
        # the local workers first, as serve does: their imports overlap the ones below
        workers = start_local_workers(settings)
        try:
            return _run(args, settings, api_key, stop, workers)
        finally:
            if workers is not None:  # closed with the service, unless it never started
                workers.close()


def _run(
    args: argparse.Namespace,
    settings: Settings,
    api_key: str,
    stop: StopSignal,
    workers: LocalWorkers | None,
) -> int:
    limit_threads(settings.blas_threads, settings.opencv_threads, settings.workers == 0)
    from service.feeds import FeedSpec, FeedStoreError
    from service.runtime.demo_source import DemoPublisher, PublisherError
    from service.runtime.server import ServerStartError
    from service.runtime.service import running_service
    from service.transport import TransportError

    spec = FeedSpec(id=DEMO_FEED, engine=EngineConfig(method=Method(args.method)))
    deadline = None if args.duration is None else time.monotonic() + args.duration
    try:
        publisher = DemoPublisher.from_args(
            args, endpoint=settings.zenoh_listen[0], key=spec.resolved_input_key
        )
        with running_service(settings, workers=workers) as svc:
            svc.manager.create(spec)
            if not _wait_running(svc, spec.id, stop):
                print("stillpoint demo: no feed worker started in time", file=sys.stderr)
                return 1
            with publisher:
                print(banner(svc, spec, api_key, publisher.describe()), flush=True)
                next_line = time.monotonic() + args.stats_every
                while not stop.wait(0.1):
                    now = time.monotonic()
                    if deadline is not None and now >= deadline:
                        break
                    if not svc.server.running:
                        print("stillpoint demo: the API server stopped", file=sys.stderr)
                        return 1
                    if publisher.failed is not None:
                        print(f"stillpoint demo: {publisher.failed}", file=sys.stderr)
                        return 1
                    if now >= next_line:
                        _print_stats(svc)
                        next_line = now + args.stats_every
            print("stopping...", flush=True)
    except (TransportError, FeedStoreError, ServerStartError, PublisherError) as exc:
        print(f"stillpoint demo: {exc}", file=sys.stderr)
        return 1
    print("stillpoint demo stopped", flush=True)
    return 0
