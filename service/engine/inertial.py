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
from service.camera_model import MAX_GYRO_DELAY_S, CalibrationPrior, CameraConfig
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
from service.gyro.imu import ImuBuffer, lowpass_reach_s
from service.gyro.measurement import Constraint
from service.gyro.motion import camera_rotations

ROW_BANDS = 16
"""Rows sampled per frame for the gyro's per-row rotations (then linear in between)."""
MAX_EXTRAPOLATION_S = 0.005
"""Rows up to this far beyond the samples held take the orientation at the nearest sample
(the first rows of a log's first frame): at 0.5 rad/s, 2.5 mrad at most."""
KEEP_MARGIN_S = 0.5
"""Samples kept before the earliest time a later frame can ask for (``needed_from``)."""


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

    # the defaults of a state exported before these attributes existed
    _informed = False
    configured_camera: CameraConfig | None = None
    deferred = 0

    def __init__(
        self,
        cfg: EngineConfig,
        scaling: Scaling,
        imu: ImuBuffer,
        fps: float | None = None,
        start: CameraConfig | None = None,
    ) -> None:
        """``start``: the camera to begin from instead of ``cfg.camera`` (a rebuilt feed's
        calibration so far, :meth:`carried`)."""
        self._cfg = cfg.gyro
        self._scaling = scaling
        self.imu = imu
        self.configured_camera = cfg.camera  # the feed's model (a rebuild carries on if same)
        w, h = scaling.full
        self._configured = CameraModel.of(start if start is not None else cfg.camera, w, h)
        self._informed = self._configured.calibration_std is not None  # not a rough start
        self.camera = self._configured
        self._calibrator: OnlineCalibrator | None = None
        self._estimate: CalibrationEstimate | None = None
        if cfg.gyro.calibrate:
            form = Constraint(cfg.gyro.calibration_form)
            self._calibrator = OnlineCalibrator(
                self._configured, calibration_config(cfg, form, self._configured)
            )
            if cfg.gyro.freeze:
                self._calibrator.freeze()
            self._estimate = self._calibrator.estimate()
        self._r = Rotation.identity()
        self._t_mid: float | None = None
        self._prev_orientation: Rotation | None = None
        self._prev_gray: Gray | None = None
        self._prev_t: float | None = None
        self._pairs = 0
        self.updates = 0
        self.deferred = 0  # burst pairs left out because the feed was behind
        self.covered = 0
        self.uncovered = 0
        self.calibration_ms = 0.0

    def reconfigure(self, cfg: GyroConfig) -> None:
        """The live switches: ``freeze`` and ``lowpass_hz`` (the rest needs a rebuild)."""
        self._cfg = cfg
        if self._calibrator is not None:
            if cfg.freeze:
                self._calibrator.freeze()
            else:
                self._calibrator.unfreeze()
            self._estimate = self._calibrator.estimate()

    def restart(self) -> None:
        """A new reference: the orientation chain restarts there (calibration kept)."""
        self._prev_orientation = None

    def restart_clock(self) -> None:
        """The frames' clock restarted: forget the last frame's times (its middle row, the
        calibration's previous frame), so the next frame neither integrates nor pairs
        across the reset. The orientation and the calibration are kept."""
        self._t_mid = None
        self._prev_orientation = None
        self._prev_gray = None
        self._prev_t = None

    @property
    def estimate(self) -> CalibrationEstimate | None:
        """The calibration's estimate and uncertainties (None without calibration), as of
        its last update, freeze or unfreeze: kept current on the engine's thread."""
        return self._estimate

    def carried(self) -> CameraConfig | None:
        """The calibration so far, as the camera a rebuilt feed starts from: the estimate
        at this frame size (``size`` set, so another size scales it) with its
        uncertainties as ``calibration_std``. None without a calibration, before the first
        update of a rough start, or when an uncertainty is beyond the model's bounds."""
        est = self.estimate
        if est is None or (est.updates == 0 and not self._informed):
            return None
        cam, sd = est.camera, est.std
        try:
            prior = CalibrationPrior.of_std(
                f_px=sd.f_px,
                c_px=(sd.cx_px, sd.cy_px),
                readout_s=sd.readout_s,
                delay_s=sd.delay_s,
                bias=sd.bias,
                rot_deg=sd.rot_deg,
            )
        except ValueError:
            return None
        return cam.config.model_copy(
            update={"size": (cam.width, cam.height), "calibration_std": prior}
        )

    def needed_until(self, t: float) -> float:
        """The latest gyro-clock time the samples must reach for the frame stamped ``t``
        to be covered: its last row's exposure (less the extrapolation allowed), and with
        the gyro low-pass (``gyro.lowpass_hz``) the samples its filter reads after it."""
        cam = self.camera
        return float(cam.row_time(t, cam.height - 1.0)) - MAX_EXTRAPOLATION_S + self.lead_s

    @property
    def lead_s(self) -> float:
        """How far past a frame's last row (s) its rotations read samples: the gyro
        low-pass's reach (0 without it)."""
        return lowpass_reach_s(self._cfg.lowpass_hz)

    def needed_from(self) -> float | None:
        """The earliest gyro-clock time a later frame can still ask for (None before the
        first frame): the last frame's row 0 under any delay the camera model allows, or
        the calibration's current one if that is larger still (frames come in order; the
        next one integrates from the last one's rows), less :data:`KEEP_MARGIN_S`. Samples
        before it are never read again."""
        if self._prev_t is None:
            return None
        delay = min(-MAX_GYRO_DELAY_S, self.camera.gyro_delay_s)
        return self._prev_t + delay - KEEP_MARGIN_S - self.lead_s

    def advance(self, t: float, raw: Gray, behind: bool = False) -> GyroFrame:
        """The frame stamped ``t`` (camera clock, s) with raw processing image ``raw``;
        ``behind``: a newer frame already waits (a live feed), so this pair takes no
        calibration update of the burst's (:meth:`_calibrate`)."""
        cam = self.camera
        ys = np.linspace(0.0, cam.height - 1.0, ROW_BANDS + 1)
        t_mid = cam.mid_time(t)
        times = cam.row_time(t, ys)
        prev_mid = self._t_mid
        query = times if prev_mid is None else np.concatenate([times, [prev_mid]])
        c = camera_rotations(
            self.imu, cam, self._clamp(query), float(self._clamp(t_mid)), self._cfg.lowpass_hz
        )
        self._t_mid = t_mid
        rows: RowMaps | None = None
        step: Matrix | None = None
        k = cam.K
        if c is not None:
            rows = RowMaps(ys, homography_rows(k, c[: ys.shape[0]].as_matrix()))
            if prev_mid is not None:  # c[-1]: previous middle row -> this middle row
                self._r = self._r * c[-1].inv()
                if self._prev_orientation is not None:
                    step = homography_rows(k, c[-1].as_matrix()[None])[0]
            self._prev_orientation = self._r
            self.covered += 1
        else:
            self._prev_orientation = None
            self.uncovered += 1
        self._calibrate(t, raw, behind)
        start = self.needed_from()
        if start is not None:  # older samples can never be read: from now on they are late
            self.imu.commit(start)
        return GyroFrame(self._r, rows, step, cam)

    def _clamp(self, times: F64 | float) -> F64:
        """Times within :data:`MAX_EXTRAPOLATION_S` beyond the samples, moved onto them."""
        arr = np.asarray(times, dtype=np.float64)
        span = self.imu.span
        if span is None:
            return arr
        lo, hi = span
        near = (arr >= lo - MAX_EXTRAPOLATION_S) & (arr <= hi + MAX_EXTRAPOLATION_S)
        return np.asarray(np.where(near, np.clip(arr, lo, hi), arr), dtype=np.float64)

    # -- calibration -----------------------------------------------------------------
    def _calibrate(self, t: float, raw: Gray, behind: bool) -> None:
        """One update on the pair (previous frame, this one) when it is due: every
        ``calibrate_every``-th pair, and in the burst (the first ``calibration_burst``
        pairs, while not converged) every pair, but the pairs of the burst that come while
        the feed is ``behind`` are left out (``deferred``): the burst then lasts longer
        in pairs, never in updates, and uses the time the frames leave, not theirs."""
        cal = self._calibrator
        prev, t0 = self._prev_gray, self._prev_t
        self._prev_gray, self._prev_t = raw, t
        if cal is None or cal.frozen or prev is None or t0 is None or prev.shape != raw.shape:
            return
        self._pairs += 1
        regular = self._pairs % self._cfg.calibrate_every == 0
        burst = self._pairs - self.deferred <= self._cfg.calibration_burst and not _converged(
            cal.estimate()
        )
        if not regular and (not burst or behind):
            self.deferred += int(burst)
            return
        t_start = cv2.getTickCount()
        pair = self._track(prev, raw, t0, t)
        if pair is not None and cal.update(pair, self.imu).ok:
            self.updates += 1
            self.camera = cal.camera
            # here, on the engine's thread: the stats read the cached estimate from theirs,
            # and computing it there could meet the calibrator halfway through an update
            self._estimate = cal.estimate()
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


CONVERGED = {"f_rel": 1e-3, "delay_s": 1e-4, "readout_s": 2e-4, "rot_deg": 0.1}
"""The calibration's own standard deviations below which it counts as converged: the
burst (``gyro.calibration_burst``, every frame pair) ends early, and later pairs are
taken every ``calibrate_every``-th. On the 1080p rolling-shutter clip
(bench.gyro_engine_bench, section 3, from a rough start) every third pair from the start
left q_c at 0.83 deg and t_d at 0.19 ms after 20 s; the burst reaches 0.21 deg and
0.02 ms after 10 s (with ``gyro.bias_walk``: docs/CONVENTIONS.md, "Gyro in the engine")."""


PRIOR_SCALE = 1.0
"""A calibrated camera model's start: its calibration's reported uncertainties times this.
Restarted from an adopted estimate (10 s of the 1080p bench clip), 1.0 kept f within
0.06 %, t_r within 0.06 ms, t_d within 0.05 ms and q_c within 0.30 deg over the next 6 s;
2.0 let q_c swing to 0.56 deg, and the rough start's uncertainties took f to 1.3 % and t_r
to 0.9 ms off within half a second."""


def calibration_config(cfg: EngineConfig, form: Constraint, cam: CameraModel) -> CalibrationConfig:
    """The calibration EKF of a feed: the track noise, form and bias walk of ``cfg.gyro``;
    from a rough start's uncertainties, or with ``camera.calibration_std`` (an adopted
    calibration) from those, above small floors and without the warm-up."""
    base = CalibrationConfig(
        sigma_px=cfg.gyro.track_sigma_px,
        constraint=form,
        bias_walk=cfg.gyro.bias_walk,
        gyro_noise=cfg.gyro.calibration_gyro_noise,
    )
    prior = cam.calibration_std
    if prior is None:
        return base
    k = PRIOR_SCALE
    return base.model_copy(
        update={
            "init_f_rel": min(max(k * prior.f_px / cam.f, 1e-3), 1.0),
            "init_c_px": min(max(k * prior.c_px, 1.0), 1e3),
            "init_readout_s": min(max(k * prior.readout_s, 1e-4), 0.2),
            "init_delay_s": min(max(k * prior.delay_s, 1e-4), 1.0),
            "init_bias": min(max(k * prior.bias, 1e-3), 1.0),
            "init_rot_deg": min(max(k * prior.rot_deg, 0.05), 90.0),
            "warmup_updates": 0,
        }
    )


def _converged(estimate: CalibrationEstimate) -> bool:
    std, cam = estimate.std, estimate.camera
    return (
        std.f_px <= CONVERGED["f_rel"] * cam.f
        and std.delay_s <= CONVERGED["delay_s"]
        and std.readout_s <= CONVERGED["readout_s"]
        and max(std.rot_deg) <= CONVERGED["rot_deg"]
    )


def _to_full(s: Scaling, pts: np.ndarray) -> F64:
    p = np.asarray(pts, dtype=np.float64)
    return np.asarray(p @ s.a_inv[:2, :2].T + s.a_inv[:2, 2], dtype=np.float64)
