"""Frame sources for publishers: a video file, a URL, a camera, or a synthetic clip.

A :class:`FrameSource` yields (H, W, 3) uint8 BGR frames one at a time (``read`` gives
None at the end); ``live`` sources (cameras, streams) are paced by the device itself and
never rewound. ``open_source`` maps a source spec to one:

- ``synthetic`` / ``synthetic:<preset>``: a hovering-drone clip of :mod:`service.sim`
  (presets :data:`SYNTHETIC_PRESETS`), with its IMU log (:meth:`SyntheticSource.imu`;
  frame i is stamped ``i / fps`` on the same clock), its wind drift answering within
  ``DRIFT_RESPONSE_S`` as a real drone's does (:class:`SyntheticSource`);
- a camera index (``0``), an RTSP/HTTP URL or a video file path: ``cv2.VideoCapture``.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from service.arrays import U8
from service.gyro.imu import ImuBatch
from service.sim import SceneConfig, SyntheticClip
from service.sim.synthetic import DRIFT_RESPONSE_S

SYNTHETIC_PRESETS = ("calm", "heavy_traffic", "windy", "rolling_shutter")


class FrameSource(Protocol):
    """Frames of one video: ``read`` gives (H, W, 3) uint8 BGR or None at the end."""

    fps: float
    live: bool  # paced by the device itself (camera, stream), never rewound

    def read(self) -> U8 | None: ...

    def rewind(self) -> bool: ...

    def close(self) -> None: ...


class CaptureSource:
    """A file, URL or camera through ``cv2.VideoCapture``; raises OSError if it won't open."""

    def __init__(self, spec: str) -> None:
        self.live = spec.isdigit() or "://" in spec
        target: int | str = int(spec) if spec.isdigit() else spec
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            raise OSError(f"cannot open video source {spec!r}")
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if 1.0 <= fps <= 240.0 else 25.0

    def read(self) -> U8 | None:
        ok, frame = self._cap.read()
        return np.asarray(frame, dtype=np.uint8) if ok and frame is not None else None

    def rewind(self) -> bool:
        return not self.live and bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0))

    def close(self) -> None:
        self._cap.release()


class SyntheticSource:
    """A deterministic synthetic hovering-drone clip (:class:`service.sim.SyntheticClip`),
    streamed as a camera with its IMU would be.

    Every preset's wind drift answers within ``DRIFT_RESPONSE_S`` here (the sky-hard
    presets' own setting). The legacy presets (calm, heavy_traffic, windy) keep the raw
    OU drift for the figures of the tests and benchmarks that render them directly, but
    that drone jumps 3 px per frame at 25 fps (windy, 1280x720: 7 m/s median velocity,
    over 200 m/s^2) where the gyro sees nothing. The feed's online calibration took that
    for rotation: ``stillpoint demo`` reported f 1464 +- 3 px after 106 s, where the
    truth is 1108.5 px. Offline, on 20 s of the windy clip, the raw drift ended at 1546 +-
    6 px and the 0.5 s response at 1116 +- 2.5 px."""

    live = False

    def __init__(
        self, preset: str, width: int, height: int, n_frames: int, fps: float, seed: int
    ) -> None:
        if preset not in SYNTHETIC_PRESETS:
            raise ValueError(f"unknown synthetic preset {preset!r}; one of {SYNTHETIC_PRESETS}")
        factory = getattr(SceneConfig, preset)
        self._clip = SyntheticClip(
            factory(
                width=width,
                height=height,
                n_frames=n_frames,
                fps=fps,
                seed=seed,
                drift_response_s=DRIFT_RESPONSE_S,
            )
        )
        self.fps = fps
        self._n = n_frames
        self._i = 0

    def read(self) -> U8 | None:
        if self._i >= self._n:
            return None
        frame = self._clip.frame(self._i)
        self._i += 1
        return frame

    def rewind(self) -> bool:
        self._i = 0
        return True

    def imu(self) -> ImuBatch:
        """The clip's IMU log: gyro-clock times (frame i is at ``i / fps`` on the camera
        clock, the gyro clock runs ``gyro_delay_s`` ahead), gyro rad/s, accelerometer."""
        log = self._clip.imu()
        return ImuBatch(log.t, log.gyro, log.accel)

    def close(self) -> None:
        pass


def open_source(
    spec: str,
    *,
    size: tuple[int, int] = (1280, 720),
    n_frames: int = 750,
    fps: float | None = None,
    seed: int = 0,
) -> FrameSource:
    """The source of ``spec`` (see the module docstring); ``size`` (W, H), ``n_frames``,
    ``fps`` (default 25) and ``seed`` shape synthetic clips only. Raises OSError (cannot
    open) or ValueError (unknown preset)."""
    if spec == "synthetic" or spec.startswith("synthetic:"):
        preset = spec.partition(":")[2] or "calm"
        return SyntheticSource(preset, size[0], size[1], n_frames, fps or 25.0, seed)
    return CaptureSource(spec)
