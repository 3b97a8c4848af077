"""Per-frame result values. Failures are data, never exceptions."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from service.engine.lens import Lens
from service.engine.sensor import Geometry
from service.engine.warps import apply_matrix

if TYPE_CHECKING:
    from service.gyro.calibration import CalibrationEstimate


class LockState(StrEnum):
    """How the output is tied to the reference view.

    LOCKED: the registration to the reference was accepted on this frame.
    COASTING: registration failed; the warp follows the short-term trajectory.
    LOST: coasting for longer than ``LossConfig.lost_after`` frames.
    """

    LOCKED = "locked"
    COASTING = "coasting"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class StageTimings:
    """Wall-clock time of each stage of one ``process()`` call, in milliseconds."""

    prepare_ms: float = 0.0  # resize + grayscale
    track_ms: float = 0.0  # short-term KLT + fit
    register_ms: float = 0.0  # registration KLT + RANSAC
    filter_ms: float = 0.0  # Kalman + composition
    render_ms: float = 0.0  # full-resolution warp
    sensor_ms: float = 0.0  # gyro rows, rectified processing image, RS fits, calibration

    @property
    def total_ms(self) -> float:
        return (
            self.prepare_ms
            + self.track_ms
            + self.register_ms
            + self.filter_ms
            + self.render_ms
            + self.sensor_ms
        )


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What the engine did with one frame.

    warp: (3, 3) float64, maps input full-resolution pixels to output pixels (with a
    ``lens``: ideal, undistorted input px to ideal output px).
    corners: (4, 2) float64, displacement of the input corners (TL, TR, BR, BL) under ``warp``.
    output: (H, W, C) uint8 rendered frame, or None when rendering was not requested.
    lens: the feed's lens when it has one (docs/CONVENTIONS.md, "Camera model").
    geometry: the frame's sensor geometry (lens, rolling-shutter rows, the reference's own
    rolling shutter): with ``warp`` it is the applied map (docs/CONVENTIONS.md, "The
    applied map"); None on results made outside the engine (then the lens alone).
    calibration: the online camera-gyro calibration's estimate and uncertainties (feeds
    with an IMU and ``gyro.calibrate``).
    orientation: with an IMU, the middle-row camera's orientation (camera -> world, the
    first frame's camera; quaternion x, y, z, w) chained from the gyro.
    """

    index: int
    warp: NDArray[np.float64]
    corners: NDArray[np.float64]
    lock: LockState
    short_tracked: int = 0
    short_inliers: int = 0
    reg_tracked: int = 0
    reg_inliers: int = 0
    registration_ok: bool = False
    reference_reset: bool = False
    estimator: str = "none"  # the registration's estimator: "klt", "direct" (ECC) or "none"
    timings: StageTimings = field(default_factory=StageTimings)
    output: NDArray[np.uint8] | None = None
    lens: Lens | None = field(default=None, repr=False, compare=False)
    geometry: Geometry | None = field(default=None, repr=False, compare=False)
    calibration: CalibrationEstimate | None = field(default=None, repr=False, compare=False)
    orientation: tuple[float, float, float, float] | None = None  # gyro: mid-row camera -> world

    def map_points(self, pts: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 2) input sensor px (full res) -> output px: what the rendered frame shows
        where (the applied map: lens, rows, ``warp``, post)."""
        if self.geometry is not None:
            return self.geometry.map_points(self.warp, np.asarray(pts, dtype=np.float64))
        ideal = pts if self.lens is None else self.lens.ideal(pts)
        return apply_matrix(self.warp, ideal)

    def scalars(self) -> dict[str, int | bool | str]:
        """The per-frame scalar fields, as reports and the wire meta carry them:
        index, lock (its value), registration_ok, reference_reset and the four counts."""
        return {
            "index": self.index,
            "lock": self.lock.value,
            "registration_ok": self.registration_ok,
            "reference_reset": self.reference_reset,
            "estimator": self.estimator,
            "short_tracked": self.short_tracked,
            "short_inliers": self.short_inliers,
            "reg_tracked": self.reg_tracked,
            "reg_inliers": self.reg_inliers,
        }


@dataclass(slots=True)
class Counters:
    """Running counters of one engine instance."""

    frames: int = 0
    locked: int = 0
    coasting: int = 0
    lost: int = 0
    reacquired: int = 0
    reference_resets: int = 0
    size_changes: int = 0
    rejected_registrations: int = 0
    rejected_warps: int = 0
    rejected_motions: int = 0  # short-term estimates rejected as implausible jumps
    direct_attempts: int = 0  # frames where KLT found no registration and ECC was tried
    direct_registrations: int = 0  # registrations accepted from the direct (ECC) estimator
    searches_skipped: int = 0  # lost frames that tried the prediction only (lost_search_every)
    imu_frames: int = 0  # frames whose exposure the IMU covered
    imu_uncovered: int = 0  # frames of an IMU feed it did not cover (no gyro rows / step)
    calibration_updates: int = 0  # accepted online calibration updates
    calibration_deferred: int = 0  # calibration burst pairs left out: the feed was behind
    rolling_fits: int = 0  # image-only rolling-shutter fits (row-band mixtures)
