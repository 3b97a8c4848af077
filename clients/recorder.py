"""Record a stabilized feed: ``python -m clients.recorder FEED out.mp4``.

Subscribes to ``<prefix>/stabilized`` and ``<prefix>/meta`` (prefix ``stillpoint/<FEED>``
unless ``--prefix``), writes the frames to an mp4 and one CSV row per meta message
(columns and format: :mod:`service.media.record`). Stops at ``--max-frames``,
``--duration`` or Ctrl-C. Exit status 1 when nothing arrived (no such feed running, or
zenoh not reachable: a peer does not fail to connect), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from clients.common import add_zenoh_arguments, stop_on_signals, zenoh_options
from service.argtypes import positive
from service.feeds.models import FEED_ID_PATTERN
from service.media.record import RecorderConfig, record
from service.transport import TransportError


def _feed_id(text: str) -> str:
    if re.fullmatch(FEED_ID_PATTERN, text) is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a feed id ({FEED_ID_PATTERN})")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.recorder", description=__doc__)
    parser.add_argument("feed", type=_feed_id, help="feed id")
    parser.add_argument("output", type=Path, help="mp4 file to write")
    parser.add_argument("--prefix", help="output prefix (default stillpoint/<feed>)")
    parser.add_argument("--csv", type=Path, help="meta CSV (default: OUTPUT with .csv)")
    parser.add_argument(
        "--fps", type=positive(float), default=25.0, help="mp4 frame rate (default 25)"
    )
    parser.add_argument("--max-frames", type=positive(int), help="stop after N frames")
    parser.add_argument("--duration", type=positive(float), help="stop after S seconds")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """CLI entry: parse ``argv``, record, print a one-line summary. Returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = RecorderConfig(
        feed=args.feed,
        output=args.output,
        prefix=args.prefix,
        csv_path=args.csv,
        fps=args.fps,
        max_frames=args.max_frames,
        duration_s=args.duration,
        zenoh=zenoh_options(args),
    )
    try:
        with stop_on_signals() as signalled:
            report = record(config, stop=stop or signalled)
    except (OSError, TransportError) as exc:
        print(f"recorder: {exc}", file=sys.stderr)
        return 1
    print(
        f"recorded {report.frames} frames and {report.metas} meta rows to {config.output} "
        f"and {config.resolved_csv} in {report.seconds:.1f} s (dropped {report.dropped}, "
        f"rejected {report.rejected})",
        flush=True,
    )
    if report.frames == 0 and report.metas == 0:
        print(
            f"recorder: nothing arrived on {config.resolved_prefix}/stabilized or /meta "
            f"(is the feed running, and zenoh reachable at {config.zenoh.where}?)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
