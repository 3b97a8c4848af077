"""The gyro in the engine (docs/CONVENTIONS.md, "Gyro in the engine"): per frame, the
camera's orientation, the per-row rolling-shutter homographies and the rotation-induced
short-term motion, from the feed's IMU samples; alongside, at a bounded rate, the online
calibration of the camera model (the EKF of ``service.gyro.calibration``).

The engine stays pure: samples arrive through ``Stabilizer.add_imu`` into an
:class:`~service.gyro.imu.ImuBuffer`; nothing here does I/O. Rotations use the current
calibration estimate (``t_r``, ``t_d``, ``b_g``, ``q_c`` and the intrinsics); the lens that
defines the ideal coordinates stays the configured one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import F64, Matrix
from service.engine.config import EngineConfig, GyroConfig
from service.engine.geometry import Scaling
from service.engine.image import Gray
from service.engine.sensor import RowMaps, homography_rows
from service.gyro.calibration import (
    CalibrationConfig,
    CalibrationEstimate,
    OnlineCalibrator,
    TrackPair,
)
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer
from service.gyro.motion import OrientationTracker

ROW_BANDS = 16
"""Rows sampled per frame for the gyro's per-row rotations (then linear in between)."""


@dataclass(frozen=True, slots=True)
class GyroFrame:
    """The gyro's view of one frame.

    orientation: the middle-row camera -> world (the first frame's camera);
    rows: per-row ideal-px homographies, row y -> middle row (None: not covered);
    step: ``S_i`` (3, 3), previous frame's middle-row ideal px -> this frame's (None: the
    IMU did not cover both); camera: the camera model the rotations used.
    """

    orientation: Rotation
    rows: RowMaps | None
    step: Matrix | None
    camera: CameraModel

    @property
    def ok(self) -> bool:
        return self.rows is not None


class Inertial:
    """Orientation chain, row rotations and online calibration of one feed at one size."""

    def __init__(
        self, cfg: EngineConfig, scaling: Scaling, imu: ImuBuffer, fps: float | None = None
    ) -> None:
        self._cfg = cfg.gyro
        self._scaling = scaling
        self.imu = imu
        w, h = scaling.full
        self._configured = CameraModel.of(cfg.camera, w, h)
        self.camera = self._configured
        self._calibrator: OnlineCalibrator | None = None
        if cfg.gyro.calibrate:
            self._calibrator = OnlineCalibrator(
                self._configured, CalibrationConfig(sigma_px=cfg.gyro.track_sigma_px)
            )
            if cfg.gyro.freeze:
                self._calibrator.freeze()
        self._tracker = OrientationTracker()
        self._prev_orientation: Rotation | None = None
        self._prev_gray: Gray | None = None
        self._prev_t: float | None = None
        self._pairs = 0
        self.updates = 0
        self.covered = 0
        self.uncovered = 0
        self.calibration_ms = 0.0

    def reconfigure(self, cfg: GyroConfig) -> None:
        """The live switches: ``freeze`` (the rest needs a rebuild)."""
        self._cfg = cfg
        if self._calibrator is not None:
            if cfg.freeze:
                self._calibrator.freeze()
            else:
                self._calibrator.unfreeze()

    def restart(self) -> None:
        """A new reference: the orientation chain restarts there (calibration kept)."""
        self._tracker.reset()
        self._prev_orientation = None

    @property
    def estimate(self) -> CalibrationEstimate | None:
        """The calibration's estimate and uncertainties (None without calibration)."""
        return None if self._calibrator is None else self._calibrator.estimate()

    def advance(self, t: float, raw: Gray) -> GyroFrame:
        """The frame stamped ``t`` (camera clock, s) with raw processing image ``raw``."""
        cam = self.camera
        fm = self._tracker.advance(self.imu, cam, t, ROW_BANDS)
        rows: RowMaps | None = None
        step: Matrix | None = None
        k = cam.K
        if fm.rows is not None:
            rows = RowMaps(fm.rows.ys, homography_rows(k, fm.rows.mats))
            prev = self._prev_orientation
            if prev is not None:
                rel = (fm.orientation.inv() * prev).as_matrix()  # cam i-1 -> cam i
                step = homography_rows(k, rel[None])[0]
            self._prev_orientation = fm.orientation
            self.covered += 1
        else:
            self._prev_orientation = None
            self.uncovered += 1
        self._calibrate(t, raw)
        return GyroFrame(fm.orientation, rows, step, cam)

    # -- calibration -----------------------------------------------------------------
    def _calibrate(self, t: float, raw: Gray) -> None:
        cal = self._calibrator
        prev, t0 = self._prev_gray, self._prev_t
        self._prev_gray, self._prev_t = raw, t
        if cal is None or cal.frozen or prev is None or t0 is None or prev.shape != raw.shape:
            return
        self._pairs += 1
        if self._pairs % self._cfg.calibrate_every:
            return
        t_start = cv2.getTickCount()
        pair = self._track(prev, raw, t0, t)
        if pair is not None and cal.update(pair, self.imu).ok:
            self.updates += 1
            self.camera = cal.camera
        self.calibration_ms += (cv2.getTickCount() - t_start) / cv2.getTickFrequency() * 1e3

    def _track(self, a: Gray, b: Gray, ta: float, tb: float) -> TrackPair | None:
        """KLT tracks a -> b (forward-backward checked) as full-res sensor px."""
        n = self._cfg.calibration_tracks
        p0 = cv2.goodFeaturesToTrack(a, n, 0.01, max(4.0, a.shape[1] / 40.0), blockSize=7)
        if p0 is None or len(p0) < 8:
            return None
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), criteria=crit)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=(21, 21), criteria=crit)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        ok = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < 0.3)
        if ok.sum() < 8:
            return None
        s = self._scaling
        full0 = _to_full(s, p0.reshape(-1, 2)[ok])
        full1 = _to_full(s, p1.reshape(-1, 2)[ok])
        return TrackPair(ta, tb, full0, full1)


def _to_full(s: Scaling, pts: np.ndarray) -> F64:
    p = np.asarray(pts, dtype=np.float64)
    return np.asarray(p @ s.a_inv[:2, :2].T + s.a_inv[:2, 2], dtype=np.float64)
