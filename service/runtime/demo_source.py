"""The demo's camera: the publishing loop (``service.media.publish``) in a thread with its
own zenoh session.

It connects to the demo service's loopback endpoint as a separate peer, so frames take
the same path as from a real camera (encode, zenoh, decode), paced at the clip's rate.
"""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path

from service.media.publish import PublisherConfig, PublishReport, publish
from service.transport import ZenohOptions

log = logging.getLogger(__name__)

SYNTHETIC_CLIP_FRAMES = 3000  # 2 minutes at 25 fps before the clip loops


class PublisherError(RuntimeError):
    """The demo's source cannot be used (e.g. the --input file does not open)."""


class DemoPublisher:
    """Runs one publisher until stopped. A context manager; ``failed`` reports a crash."""

    def __init__(self, config: PublisherConfig, description: str) -> None:
        self.config = config
        self._description = description
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-publisher", daemon=True)
        self.failed: str | None = None
        self.report: PublishReport | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, endpoint: str, key: str) -> DemoPublisher:
        """The publisher of ``stillpoint demo``'s flags, connecting to ``endpoint``."""
        zenoh = ZenohOptions(mode="peer", connect=(endpoint,), multicast_scouting=False)
        if args.input is not None:
            path = Path(args.input)
            if not path.is_file():
                raise PublisherError(f"--input {path}: no such file")
            config = PublisherConfig(source=str(path), key=key, loop=args.loop, zenoh=zenoh)
            text = f"video file {path}" + (" (looping)" if args.loop else "")
            return cls(config, text)
        config = PublisherConfig(
            source=f"synthetic:{args.preset}",
            key=key,
            fps=args.fps,
            loop=True,
            size=(args.width, args.height),
            clip_frames=SYNTHETIC_CLIP_FRAMES,
            seed=args.seed,
            zenoh=zenoh,
            replay_mb=0.0,  # 2 minutes of 720p JPEG (about 590 MB) are not worth holding
        )
        text = (
            f"synthetic hovering drone, {args.width}x{args.height} @ {args.fps:g} fps "
            f"(preset {args.preset}, seed {args.seed}, looping every "
            f"{SYNTHETIC_CLIP_FRAMES / args.fps:.0f} s)"
        )
        return cls(config, text)

    def describe(self) -> str:
        return self._description

    def _run(self) -> None:
        try:
            self.report = publish(self.config, stop=self._stop)
        except Exception as exc:  # reported to the demo loop, which stops cleanly
            log.debug("publisher failed", exc_info=True)
            self.failed = f"publisher: {exc}"

    def __enter__(self) -> DemoPublisher:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        self._thread.join(10.0)
