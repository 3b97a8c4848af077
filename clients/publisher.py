"""Publish a video to zenoh at its frame rate: ``python -m clients.publisher SOURCE``.

SOURCE is a video file, an RTSP/HTTP URL, a camera index (``0``), or ``synthetic`` /
``synthetic:<preset>`` (a hovering-drone clip of ``service.sim``; presets calm,
heavy_traffic, windy; see ``service.media.sources``). Frames go to ``--key`` (default
``stillpoint/demo/raw``) as JPEG (default) or raw gray8/bgr8/i420 with the attachment of
docs/WIRE.md. Files and synthetic clips are paced at their frame rate (or ``--fps``);
cameras and streams at the rate they deliver. ``--loop`` restarts a file or clip at its
end, and from the second pass on puts the first pass's encoded frames again while they
fit ``--replay-mb`` (256 MB: about 1300 synthetic 720p JPEG frames), so a clip is
rendered once. The loop itself is ``service.media.publish``.

IMU (docs/WIRE.md, "IMU"): ``--imu LOG`` streams an IMU log (EuRoC's ``imu0/data.csv``
layout, or any ``t, gx, gy, gz[, ax, ay, az]`` table) paced with the frames on
``--imu-key`` (default: the key's parent + ``/imu``, the feed's default), with
``--timestamps FILE`` for the frame times on the log's clock and ``--time-scale 1e-9``
for nanosecond clocks (EuRoC). A synthetic clip sends its simulated IMU unless
``--no-imu``. Example (EuRoC)::

    python -m clients.publisher cam0.mp4 --key stillpoint/euroc/raw \
        --imu imu0/data.csv --timestamps cam0/data.csv --time-scale 1e-9
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from clients.common import add_zenoh_arguments, stop_on_signals, zenoh_options
from service.argtypes import at_least, between, positive
from service.media.publish import DEFAULT_KEY, PublisherConfig, publish
from service.transport import TransportError
from service.transport.wire import FrameEncoding


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(w), int(h)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.publisher", description=__doc__)
    parser.add_argument(
        "source", nargs="?", default="synthetic", help="file, URL, index, synthetic"
    )
    parser.add_argument(
        "--key", default=DEFAULT_KEY, help=f"key expression (default {DEFAULT_KEY})"
    )
    parser.add_argument("--fps", type=positive(float), help="publish rate (default: the source's)")
    parser.add_argument("--loop", action="store_true", help="restart at the end of the source")
    parser.add_argument(
        "--replay-mb",
        type=between(float, 0.0, 1e6),
        default=256.0,
        metavar="MB",
        help="--loop: keep the first pass's encoded frames while they fit MB and put them "
        "again on later passes (the source is read, rendered and encoded once; 0: never)",
    )
    parser.add_argument(
        "--encoding", choices=[e.value for e in FrameEncoding], default=FrameEncoding.JPEG.value
    )
    parser.add_argument(
        "--jpeg-quality", type=between(int, 10, 100), default=85, metavar="Q", help="10 to 100"
    )
    parser.add_argument("--max-frames", type=positive(int), help="stop after N frames")
    parser.add_argument("--size", type=_size, default=(1280, 720), help="synthetic WxH")
    parser.add_argument(
        "--clip-frames", type=positive(int), default=750, help="synthetic clip length"
    )
    parser.add_argument("--seed", type=int, default=0, help="synthetic clip seed")
    parser.add_argument(
        "--wait-subscriber",
        type=at_least(float, 0.0),
        default=0.0,
        metavar="S",
        help="wait for a subscriber",
    )
    parser.add_argument(
        "--imu", type=Path, default=None, help="IMU log: t, gx, gy, gz[, ax, ay, az] per line"
    )
    parser.add_argument(
        "--timestamps", type=Path, default=None, help="frame times, one per line (log clock)"
    )
    parser.add_argument(
        "--time-scale",
        type=positive(float),
        default=1.0,
        help="unit of the IMU log and timestamp clocks in s (1e-9: nanoseconds, EuRoC)",
    )
    parser.add_argument("--imu-key", default=None, help="IMU key (default: <key parent>/imu)")
    parser.add_argument("--no-imu", action="store_true", help="do not send a synthetic clip's IMU")
    add_zenoh_arguments(parser)
    return parser


def config_from_args(args: argparse.Namespace) -> PublisherConfig:
    return PublisherConfig(
        source=args.source,
        key=args.key,
        fps=args.fps,
        loop=args.loop,
        encoding=FrameEncoding(args.encoding),
        jpeg_quality=args.jpeg_quality,
        max_frames=args.max_frames,
        size=args.size,
        clip_frames=args.clip_frames,
        seed=args.seed,
        wait_subscriber_s=args.wait_subscriber,
        zenoh=zenoh_options(args),
        imu=args.imu,
        timestamps=args.timestamps,
        time_scale=args.time_scale,
        imu_key=args.imu_key,
        send_imu=not args.no_imu,
        replay_mb=args.replay_mb,
    )


def main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """CLI entry: parse ``argv``, publish, print a one-line summary. Returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = config_from_args(args)
    try:
        with stop_on_signals() as signalled:
            event = stop or signalled
            report = publish(config, stop=event)
    except (OSError, ValueError, TransportError) as exc:
        print(f"publisher: {exc}", file=sys.stderr)
        return 1
    imu = (
        f", {report.imu_samples} IMU samples in {report.imu_batches} batches to "
        f"{config.resolved_imu_key}"
        if report.imu_batches
        else ""
    )
    unheard = f", {report.unheard} while no subscriber matched" if report.unheard else ""
    print(
        f"published {report.frames} frames to {config.key} in {report.seconds:.1f} s "
        f"({report.fps:.1f} fps){imu}{unheard}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
