"""The engine: one :class:`Stabilizer` per feed, composing the stages.

    frame -> prepare (gray, resize) -> sensor (gyro rows, rectified image; with an IMU)
          -> short-term estimate S_i (KLT, or the gyro's) -> combiner.advance
          -> registration R_i (registration modes) -> combiner.update -> sanity
          -> rows from the image (rolling shutter without IMU) -> render

A feed without IMU samples (``add_imu`` never called) and without a rolling-shutter
camera model runs exactly the 2D engine; the sensor stages are in ``inertial.py``,
``rowbands.py``, ``sensor.py`` and ``rotation_modes.py``.

Which parts are used is decided once from the :class:`EngineConfig` through the
registries (``fitting.FITTERS``, ``geometry.SPACES``, ``modes.COMBINERS``,
``render.WARPERS``); nothing branches on the method afterwards. Directions and
coordinate spaces: docs/CONVENTIONS.md.

``process`` never raises for bad content (black, uniform, noise, covered frames, too
few features, a frame of another size); it raises ``ValueError`` only for arrays that
are not frames at all (wrong dtype or shape).

A frame of another size rebuilds the engine at that size. When it shows the same view at
another resolution (the same processing image, :meth:`Stabilizer._same_view`: e.g. a
camera switching between 1080p and 720p) the reference, trajectory and lock carry on, the
last warp (and a rolling-shutter reference's shape) scaled to the new size, so the output
view does not jump; otherwise (another aspect ratio, a processing image of another size)
that frame starts a new reference (``reference_reset``, counted).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from service.arrays import U8, Matrix
from service.engine.config import LIVE_GYRO, EngineConfig, Motion, RollingShutterSource
from service.engine.direct import DirectRegistration
from service.engine.estimators import Estimate, RegistrationEstimator, ShortTermEstimator
from service.engine.fitting import fitters_for
from service.engine.geometry import (
    SPACES,
    Scaling,
    corner_offsets,
    identity_warp,
    max_corner_distance,
)
from service.engine.image import Gray, grey_std, normalize_local, prepare, proc_size
from service.engine.inertial import GyroFrame, Inertial
from service.engine.lens import Lens
from service.engine.modes import Combiner, make_combiner
from service.engine.render import Warper, make_warper
from service.engine.result import Counters, FrameResult, LockState, StageTimings
from service.engine.rotation_modes import ROTATION_COMBINERS, PlanCombiner, RotationCombiner
from service.engine.rowbands import ImageShutter
from service.engine.sensor import Geometry, RowMaps, rectify_proc
from service.engine.state import StateError, decode_attrs, encode_attrs
from service.engine.tracking import LKTracker
from service.engine.warps import Warp, image_corners, quad_is_degenerate
from service.gyro.calibration import CalibrationEstimate
from service.gyro.imu import ImuBatch, ImuBuffer, PushReport

Frame = U8
"""(H, W, 3) uint8 BGR, (H, W, 4) BGRA or (H, W) uint8 gray."""

# Below this processing size the estimators cannot work (LK window, pyramid): coast.
_MIN_PROC_SIDE = 32
# A reference flatter than this (grey-level standard deviation) holds nothing to register
# to, not even for ECC: it is replaced by the next frame that does.
MIN_DIRECT_STD = 2.0
# render-side memory, rebuilt from the config on restore (see Stabilizer.export_state)
_NOT_EXPORTED = frozenset({"_warper"})
# per-frame values rebuilt before their next use, exported as None (the rectified images of
# the last frame: half a megabyte of a gyro feed's state)
_TRANSIENT = frozenset({"_seen"})


@dataclass(frozen=True, slots=True)
class Prepared:
    """A frame's processing images, (h, w) uint8 each: ``gray`` the grey frame at processing
    resolution (what a viewer or a quality meter looks at), ``features`` what the trackers
    see (``gray`` photometrically normalised, or ``gray`` itself). ms: time it took."""

    gray: Gray
    features: Gray
    full: tuple[int, int]
    ms: float


def _then(second: RowMaps | None, first: RowMaps | None) -> RowMaps | None:
    """Rows ``second`` after ``first`` (both indexed by the sensor row; the second's rows
    are those of the first's output, within a pixel of it)."""
    if second is None or first is None:
        return second if first is None else first
    return RowMaps(first.ys, second.at(first.ys) @ first.mats)


def _quat(r: Rotation) -> tuple[float, float, float, float]:
    x, y, z, w = (float(v) for v in r.as_quat())
    return (x, y, z, w)


def check_frame(frame: Frame) -> tuple[int, int]:
    """(W, H) of a frame; ValueError when the array is not a uint8 image."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise ValueError("frame must be a uint8 numpy array")
    if frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] not in (1, 3, 4)):
        raise ValueError("frame must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)")
    if frame.shape[0] < 2 or frame.shape[1] < 2:
        raise ValueError("frame must be at least 2x2")
    return int(frame.shape[1]), int(frame.shape[0])


@dataclass(frozen=True, slots=True)
class _Kept:
    """The parts of an engine that hold its reference, kept through a rebuild: the
    registration (the reference's image, corners and ground-plane record), the short-term
    estimator (the last frame), the direct fallback's reference and the image rolling
    shutter's reference rows; ``scaling``: the frame size they were built at (all but the
    shutter work in processing px only)."""

    reg: RegistrationEstimator
    short: ShortTermEstimator
    direct: DirectRegistration | None
    shutter: ImageShutter | None
    scaling: Scaling


class Stabilizer:
    """Registration + stabilization engine for one feed (frame size learned on frame 0).

    Public state: ``lock`` (LockState), ``counters`` (Counters), ``reference_index`` (the
    index of the current reference frame, -1 before the first frame), ``config``.
    """

    def __init__(self, config: EngineConfig | None = None) -> None:
        self._config = config or EngineConfig()
        self.counters = Counters()
        self.lock = LockState.LOST
        self.reference_index = -1
        self._index = -1
        self._size: tuple[int, int] | None = None
        self._pending_reset = False
        self._needs_build = False
        self._carry = False  # the pending rebuild keeps the reference (reconfigure)
        self._weak_reference = False
        self._streak = 0
        self._unsearched = 0  # lost frames since the last whole search (_searches)
        self._direct_failed_at: int | None = None  # frame of the last failed direct fallback
        self._last_warp: Matrix = np.eye(3)
        self._last_short: Matrix = np.eye(3)  # the short-term jump test's inertia reference
        self._last_raw_short: Matrix | None = None
        self._lens: Lens | None = None
        self._direct: DirectRegistration | None = None
        self._direct_used = False
        self._direct_last = False  # the last frame's accepted registration was direct
        self._warper: Warper = make_warper(self._config.border)
        # sensor stages (inertial.py, rowbands.py): None on a plain 2D feed
        self._imu: ImuBuffer | None = None
        self._inertial: Inertial | None = None
        self._shutter: ImageShutter | None = None
        self._rotation: RotationCombiner | None = None
        self._gyro_rows = False
        self._gyro: GyroFrame | None = None
        self._accepted_reg: Matrix | None = None
        self._refine = False
        self._seen: Prepared | None = None
        self._plan: Rotation | None = None
        # frame indices whose rendering must start afresh (render may run on another thread)
        self._fresh_at: set[int] = set()

    @property
    def config(self) -> EngineConfig:
        return self._config

    @property
    def last_calibration(self) -> CalibrationEstimate | None:
        """The online calibration's current estimate (None without IMU or calibration)."""
        return None if self._inertial is None else self._inertial.estimate

    @property
    def calibration_ms(self) -> float:
        """Wall time spent in the online calibration so far (tracks + EKF), ms."""
        return 0.0 if self._inertial is None else self._inertial.calibration_ms

    @property
    def imu(self) -> ImuBuffer | None:
        """The feed's IMU buffer (None until the first :meth:`add_imu`)."""
        return self._imu

    def imu_needed_until(self, ts: float) -> float | None:
        """Until when (gyro clock, s) the IMU samples must reach for the frame stamped
        ``ts`` to be covered; None while this is no IMU feed (no batch yet)."""
        return None if self._inertial is None else self._inertial.needed_until(ts)

    def imu_lead_s(self) -> float:
        """How far past a frame's last row (s) the engine reads IMU samples: the gyro
        low-pass's reach (``gyro.lowpass_hz``; 0 without it, or while this is no IMU feed).
        A live feed's hold for lagging samples adds it to ``input.imu_hold_ms``."""
        return 0.0 if self._inertial is None else self._inertial.lead_s

    # -- sensor input -------------------------------------------------------------------
    def add_imu(self, batch: ImuBatch) -> PushReport:
        """IMU samples of the feed: gyro clock (s), rad/s in gyro axes (docs/CONVENTIONS.md,
        "Gyro, rolling shutter and 3D rotation"). Never raises; refused samples are counted
        in the report and ``imu.counters``. The first batch makes this an IMU feed: gyro
        rows, the gyro settings and the online calibration from the next frame on (a feed
        that already ran restarts its reference there, as :meth:`reconfigure` does)."""
        if self._imu is None:
            self._imu = ImuBuffer()
            if self._size is not None:
                self._needs_build = True
                self._pending_reset = True
                self._carry = False
        return self._imu.push(batch)

    def reset_imu_clock(self) -> None:
        """The feed's clock restarted (frames and samples come on an earlier clock, e.g. a
        publisher replaying a recording from its own timestamps): the IMU buffer forgets
        every sample, counted in ``imu.counters.clock_resets``, and the gyro chain its
        last frame's times. The reference, the trajectory, the orientation and the
        calibration are kept; the next frame's gyro rows come from the new clock's
        samples. A no-op before the first IMU batch."""
        if self._imu is None:
            return
        self._imu.reset_clock()
        if self._inertial is not None:
            self._inertial.restart_clock()

    def attach_imu(self, buffer: ImuBuffer) -> None:
        """Use ``buffer`` as the feed's IMU (e.g. one holding a recorded clip's whole log,
        ``service.offline``); otherwise as the first :meth:`add_imu`."""
        if self._imu is None and self._size is not None:
            self._needs_build = True
            self._pending_reset = True
            self._carry = False
        self._imu = buffer

    def set_plan(self, orientations: Rotation) -> None:
        """gyro-regression: the virtual camera orientations by frame index (a scipy
        ``Rotation`` of N, in the engine's gyro world: the first frame's camera), made
        offline from this clip (``service.offline``)."""
        self._plan = orientations
        if isinstance(self._rotation, PlanCombiner):
            self._rotation.plan = orientations

    # -- control ------------------------------------------------------------------------
    def reset_reference(self) -> None:
        """The next processed frame becomes the reference.

        On that frame the output is the input itself (warp = identity,
        ``reference_reset=True``, lock LOCKED when the frame has enough corners); filters and
        trajectory restart there, so the output view jumps once to the new reference view.
        """
        self._pending_reset = True
        self._carry = False

    def reconfigure(self, config: EngineConfig) -> None:
        """Apply a new config without losing the feed.

        Border and sanity-bound changes apply from the next frame and keep the state
        (the registration gate's new values apply from the next reference). Any other
        change rebuilds the estimators on the next frame. A change of the method or the
        filter alone, between settings that register (every one but raw, stabkal and the
        gyro-only ones) and in one warp space, keeps the reference: the new settings
        register that frame to the same reference frame, their filter starting at the
        last output's warp, so the output view does not jump (``reference_reset`` stays
        false). Any other rebuild (tracker, camera, rolling shutter, gyro settings other
        than :data:`LIVE_GYRO`, the direct fallback, or a switch between rigid and
        perspective or to or from a setting that does not register) restarts the
        reference, as :meth:`reset_reference` describes. An IMU feed's online calibration
        carries on from its estimate so far through a rebuild (as through a change of the
        frame size, scaled to it), unless the camera model changed: then it starts from
        the new one.
        """
        old = self._config
        self._config = config
        if config.border != old.border:
            self._warper = make_warper(config.border)
        live = {k: getattr(old.gyro, k) for k in LIVE_GYRO}
        live_gyro = config.gyro.model_copy(update=live) == old.gyro
        if (config.method, config.tracker, config.filter, config.camera, config.direct) != (
            old.method,
            old.tracker,
            old.filter,
            old.camera,
            old.direct,
        ) or (config.rolling_shutter, live_gyro) != (old.rolling_shutter, True):
            # the reference's images and points were made with these: while they stay, it can
            made_with = (config.tracker, config.camera, config.rolling_shutter, config.direct)
            keeps = live_gyro and (*made_with, config.method.space) == (
                old.tracker,
                old.camera,
                old.rolling_shutter,
                old.direct,
                old.method.space,
            )
            pending = self._needs_build or self._pending_reset
            self._carry = keeps and (self._carry if pending else True)
            self._needs_build = True
            self._pending_reset = True
        elif self._size is not None:
            self._set_bounds(self._size)
            if self._inertial is not None:
                self._inertial.reconfigure(config.gyro)

    # -- state (failover) ---------------------------------------------------------------
    def export_state(self) -> dict[str, Any]:
        """The whole registration state as plain JSON-able values (:mod:`service.engine.
        state`): config, reference images at processing resolution, estimators, trajectory,
        Kalman filter, lock, counters. An engine given it by :meth:`restore_state`
        continues exactly as this one would. The border's render memory (KEEP) is not part
        of it. Raises StateError when the state holds something that cannot be exported
        (e.g. an offline gyro-regression plan). An IMU feed's state also holds its
        calibration filter and those of its buffered IMU samples a later frame can still
        read (``Inertial.needed_from``: about 2.5 s, of the buffer's 10 s retention)."""
        attrs = {k: v for k, v in vars(self).items() if k not in _NOT_EXPORTED}
        substitute: dict[int, object] = {}
        start = self._inertial.needed_from() if self._inertial is not None else None
        if self._imu is not None and start is not None:
            substitute[id(self._imu)] = self._imu.since(start)
        return encode_attrs(
            {k: None if k in _TRANSIENT else v for k, v in attrs.items()}, substitute=substitute
        )

    def restore_state(self, state: dict[str, Any]) -> None:
        """Continue from an :meth:`export_state` (of any process). Raises StateError when
        the state is malformed (this engine is then unchanged)."""
        attrs = decode_attrs(state)
        config = attrs.get("_config")
        if not isinstance(config, EngineConfig):
            raise StateError("engine state without a config")
        vars(self).update(attrs)
        self._warper = make_warper(config.border)

    # -- stages -------------------------------------------------------------------------
    def prepare(self, frame: Frame) -> Prepared:
        """Grayscale + resize to processing resolution (pure; safe on a worker thread)."""
        t0 = time.perf_counter()
        full = check_frame(frame)
        gray = prepare(frame, proc_size(*full, self._config.tracker.proc_width))
        return Prepared(gray, self._features(gray), full, (time.perf_counter() - t0) * 1e3)

    def _features(self, gray: Gray) -> Gray:
        """What the trackers see of a processing image (``Prepared.features``)."""
        tracker = self._config.tracker
        if not tracker.photometric:
            return gray
        return normalize_local(gray, tracker.photometric_sigma, tracker.photometric_floor)

    def process(self, frame: Frame, render: bool = True, ts: float | None = None) -> FrameResult:
        """Estimate (and by default render) one frame; see the module docstring. ``ts``: the
        frame's timestamp (camera clock, s; default index / ``gyro.fps``), used with an IMU."""
        res = self.estimate(frame, ts=ts)
        return self.render(frame, res) if render else res

    def render(self, frame: Frame, res: FrameResult) -> FrameResult:
        """``res`` with ``output``: ``frame`` warped by ``res.warp`` at full resolution."""
        t0 = time.perf_counter()
        if res.index in self._fresh_at:  # a new reference: KEEP starts from black
            self._fresh_at.discard(res.index)
            self._warper.reset()
        sensor = res.geometry if res.geometry is not None else res.lens
        out = self._warper.render(frame, res.warp, sensor)
        ms = (time.perf_counter() - t0) * 1e3
        return replace(res, output=out, timings=replace(res.timings, render_ms=ms))

    def estimate(
        self,
        frame: Frame,
        prepared: Prepared | None = None,
        ts: float | None = None,
        behind: bool = False,
    ) -> FrameResult:
        """Everything but rendering. ``prepared``: this frame's :meth:`prepare` if done;
        ``ts``: its timestamp (see :meth:`process`); ``behind``: a live feed's newer frame
        already waits, so the work that may wait does: the online calibration's burst
        pairs (``gyro.calibration_burst``) are left for frames that come in time."""
        full = check_frame(frame)
        if (
            prepared is None
            or prepared.full != full
            or prepared.gray.shape != self._proc_shape(full)
        ):
            prepared = self.prepare(frame)
        self._index += 1
        if full != self._size or self._needs_build:
            resized = self._size is not None and full != self._size
            if resized:
                self.counters.size_changes += 1
            carry = self._carry or (resized and not self._pending_reset)
            kept = self._kept_parts(full) if carry else None
            self._carry = False
            self._build(full)
            if kept is not None and self._resume(kept):
                return self._finish(self._track(self._sense(prepared, ts, behind)), prepared)
            self._fresh_at.add(self._index)
            first = self.reference_index < 0
            seen = self._sense(prepared, ts, behind)
            counted = (self._pending_reset or resized) and not first
            res = self._start_reference(seen, counted=counted)
        elif self._pending_reset:
            self._fresh_at.add(self._index)
            res = self._start_reference(self._sense(prepared, ts, behind), counted=True)
        elif self._weak_reference:
            res = self._start_reference(
                self._sense(prepared, ts, behind), counted=False, weak_retry=True
            )
        else:
            res = self._track(self._sense(prepared, ts, behind))
        return self._finish(res, prepared)

    # -- internals ----------------------------------------------------------------------
    def _kept_parts(self, full: tuple[int, int]) -> _Kept | None:
        """What holds the reference, when a rebuild may keep it (:meth:`reconfigure`, a
        new frame size): a reference that registers, and at a new size one seen the same
        way, the whole view at another resolution (:meth:`_same_view`)."""
        if self._size is None or self.reference_index < 0 or self._weak_reference:
            return None
        if not (self._usable and self._registers()):
            return None
        if full != self._size and not self._same_view(full):
            return None
        return _Kept(self._reg, self._short, self._direct, self._shutter, self._scaling)

    def _same_view(self, full: tuple[int, int]) -> bool:
        """Whether frames of size ``full`` show what the current size shows, at another
        resolution: the same processing image (so the same aspect ratio, and both at least
        ``tracker.proc_width`` wide: the estimators' reference and last frame stay valid as
        they are; so do the rolling-shutter rows' reference corners, and the reference's
        shape is scaled, ``ImageShutter.adopt``)."""
        assert self._size is not None
        return self._proc_shape(full) == self._proc_shape(self._size)

    def _resume(self, kept: _Kept) -> bool:
        """Continue on the kept reference with the new settings: their combiner starts at
        the last output's warp (at a new frame size, that warp at the new size). False when
        the new setting does not register (the reference then restarts)."""
        if not self._registers():
            return False
        resized = kept.scaling.full != self._size
        if resized and not self._adopt_shutter(kept):
            return False
        self._reg, self._short, self._direct = kept.reg, kept.short, kept.direct
        if resized:  # the same processing px, other full-res px
            self._reg.use_lens(self._estimator_lens)
            self._short.use_lens(self._estimator_lens)

            def rescaled(m: Matrix) -> Matrix:
                return self._scaling.to_full(kept.scaling.to_proc(m))

            self._last_warp = rescaled(self._last_warp)
            self._last_short = rescaled(self._last_short)
            if self._last_raw_short is not None:
                self._last_raw_short = rescaled(self._last_raw_short)
        elif kept.shutter is not None and self._shutter is not None:
            self._shutter = kept.shutter
        self._pending_reset = False
        self._resync(self._last_warp)
        return True

    def _adopt_shutter(self, kept: _Kept) -> bool:
        """At a new frame size: the new rolling-shutter rows go on with the kept ones'
        reference (scaled to the new size); False when they cannot (one side has none)."""
        if kept.shutter is None or self._shutter is None:
            return kept.shutter is None and self._shutter is None
        return self._shutter.adopt(kept.shutter, self._scaling.a_inv @ kept.scaling.a)

    def _registers(self) -> bool:
        """Whether the built setting registers to a reference (not raw, stabkal, gyro-only)."""
        return self._combiner.uses_registration and self._rotation is None

    def _proc_shape(self, full: tuple[int, int]) -> tuple[int, int]:
        pw, ph = proc_size(*full, self._config.tracker.proc_width)
        return ph, pw

    def _build(self, full: tuple[int, int]) -> None:
        cfg = self._config
        self._size = full
        w, h = full
        pw, ph = proc_size(w, h, cfg.tracker.proc_width)
        self._scaling = Scaling(full, (pw, ph))
        self._usable = min(pw, ph) >= _MIN_PROC_SIDE
        self._space = cfg.method.space
        self._identity: Warp = identity_warp(self._space, w, h)
        self._lens = Lens.of(cfg.camera, self._scaling)
        est_lens = self._build_sensor(cfg)
        tracker = LKTracker(cfg.tracker)
        tcfg = cfg.tracker
        fitters = fitters_for(
            self._space,
            tcfg.ransac_threshold,
            tcfg.refine_iters,
            tcfg.short_fit,
            cfg.loss.min_ratio,
        )
        self._short = ShortTermEstimator(cfg.tracker, tracker, fitters.short, est_lens)
        self._reg = RegistrationEstimator(cfg.tracker, tracker, fitters.registration, est_lens)
        self._direct = DirectRegistration(cfg.direct) if cfg.direct.enabled else None
        rotation = ROTATION_COMBINERS.get(cfg.method.mode)
        self._rotation = None if rotation is None else rotation(self._identity, full, cfg)
        if isinstance(self._rotation, PlanCombiner):
            self._rotation.plan = self._plan
        self._combiner: Combiner = (
            make_combiner(self._identity, full, cfg) if self._rotation is None else self._rotation
        )
        self._needs_build = False
        self._reseed_min = cfg.tracker.reseed_min
        self._set_bounds(full)

    def _build_sensor(self, cfg: EngineConfig) -> Lens | None:
        """The sensor stages of this feed (module docstring); returns the lens the estimators
        must map their points through (None when they see rectified, ideal images)."""
        source = cfg.rolling_shutter.source
        prev = self._inertial  # its calibration carries on, unless the camera model is new
        if prev is not None and prev.configured_camera != cfg.camera:
            prev = None
        self._gyro = None
        self._accepted_reg = None
        self._inertial = None
        self._shutter = None
        if self._imu is not None:
            start = prev.carried() if prev is not None else None
            self._inertial = Inertial(cfg, self._scaling, self._imu, start=start)
        self._gyro_rows = self._inertial is not None and source in (
            RollingShutterSource.AUTO,
            RollingShutterSource.GYRO,
        )
        self._gyro_motion = cfg.method.motion is Motion.GYRO and self._inertial is not None
        image_rows = source is RollingShutterSource.IMAGE or (
            source is RollingShutterSource.AUTO and self._inertial is None
        )
        self._refine = False
        if image_rows and cfg.camera.rolling and self._usable:
            self._shutter = ImageShutter(cfg.rolling_shutter, self._scaling, self._lens)
        elif self._gyro_rows and cfg.camera.rolling and self._usable:
            # gyro rows, refined by the image's bands on the rectified images (AUTO: what
            # the gyro cannot see, the translation) or (GYRO) the reference's linear shape
            self._refine = source is RollingShutterSource.AUTO
            self._shutter = ImageShutter(
                cfg.rolling_shutter, self._scaling, None, rows=self._refine
            )
        return self._estimator_lens

    @property
    def _estimator_lens(self) -> Lens | None:
        """The lens the estimators map their points through: None on an IMU feed (they see
        images rectified to ideal px, :meth:`_sense`)."""
        return None if self._inertial is not None else self._lens

    def _sense(self, prep: Prepared, ts: float | None, behind: bool) -> Prepared:
        """The gyro's view of this frame and the image the estimators see: the raw
        processing image, or with an IMU that image rectified (lens, gyro rows)."""
        inertial = self._inertial
        if inertial is None:
            return prep
        t0 = time.perf_counter()
        t = float(ts) if ts is not None else self._index / self._config.gyro.fps
        self._gyro = gf = inertial.advance(t, prep.gray, behind)
        if self._rotation is not None:
            self._rotation.observe(gf, self._index - max(self.reference_index, 0))
        rows = gf.rows if self._gyro_rows else None
        geom = Geometry(self._scaling.full, self._lens, rows)
        seen = prep
        estimates = self._combiner.uses_trajectory or self._combiner.uses_registration
        if estimates and not (geom.plain and self._lens is None) and self._usable:
            gray = rectify_proc(prep.gray, geom, self._scaling.a)
            seen = Prepared(gray, self._features(gray), prep.full, prep.ms)
        self._sensor_ms = (time.perf_counter() - t0) * 1e3
        self._seen = seen
        return self._seen

    def _finish(self, res: FrameResult, raw: Prepared) -> FrameResult:
        """The frame's applied map (geometry), calibration and sensor counters."""
        t0 = time.perf_counter()
        ms = getattr(self, "_sensor_ms", 0.0)
        self._sensor_ms = 0.0
        size = self._size_or_fail()
        rows: RowMaps | None = None
        post: RowMaps | None = None
        c = self.counters
        gf = self._gyro
        if gf is not None:
            c.imu_frames += gf.ok
            c.imu_uncovered += not gf.ok
            if self._gyro_rows:
                rows = gf.rows
        shutter = self._shutter
        if shutter is not None:
            seen = self._seen if self._refine else None  # rectified by the gyro
            img = raw.features if seen is None else seen.features
            if res.reference_reset or self.reference_index == self._index:
                shutter.set_reference(img)
            elif self._accepted_reg is not None:
                fitted = shutter.frame_rows(img, self._accepted_reg, res.warp)
                c.rolling_fits += fitted is not None
                rows = _then(fitted, rows)
            post = shutter.post()
        self._accepted_reg = None
        calibration = None
        if self._inertial is not None:
            c.calibration_updates = self._inertial.updates
            c.calibration_deferred = self._inertial.deferred
            calibration = self._inertial.estimate
        warp, corners = res.warp, res.corners
        if self._rotation is not None and self.reference_index == self._index:
            warp = self._rotation.update(None).warp.to_matrix()  # the crop from frame 0 on
            corners = corner_offsets(warp, *size)
            self._last_warp = warp
        ms += (time.perf_counter() - t0) * 1e3
        return replace(
            res,
            warp=warp,
            corners=corners,
            geometry=Geometry(size, self._lens, rows, post),
            calibration=calibration,
            orientation=None if gf is None else _quat(gf.orientation),
            timings=replace(res.timings, sensor_ms=ms),
        )

    def _set_bounds(self, full: tuple[int, int]) -> None:
        w, h = full
        self._max_shift = self._config.loss.max_corner_shift * math.hypot(w, h)
        self._max_jump = self._config.loss.max_short_jump * math.hypot(w, h)
        self._area = float((w - 1) * (h - 1))

    def _start_reference(
        self, prep: Prepared, counted: bool, weak_retry: bool = False
    ) -> FrameResult:
        t0 = time.perf_counter()
        self._pending_reset = False
        if self._usable:
            self._reg.set_reference(prep.features)
            self._short.reset(prep.features)
            if self._direct is not None:
                self._direct.set_reference(prep.gray)
        self._combiner.reset(self._identity)
        self._last_warp = np.eye(3)
        self._last_short = np.eye(3)
        self._last_raw_short = None
        self._streak = 0
        self._direct_failed_at = None
        self._direct_last = False
        needs_reg = self._combiner.uses_registration
        few = self._reg.reference_corners < self._config.loss.min_inliers
        # a texture-poor reference is usable when the direct fallback can register to it
        blank = self._direct is None or grey_std(prep.gray) < MIN_DIRECT_STD
        weak = needs_reg and (not self._usable or (few and blank))
        if weak_retry and not weak:
            counted = True  # a featureless reference was replaced by a usable frame
        self._weak_reference = weak
        self.reference_index = self._index
        if counted:
            self.counters.reference_resets += 1
        lock = LockState.LOST if weak else (LockState.LOCKED if needs_reg else LockState.COASTING)
        self._set_lock(lock, reacquired=False)
        ms = (time.perf_counter() - t0) * 1e3
        return FrameResult(
            lens=self._lens,
            index=self._index,
            warp=np.eye(3),
            corners=np.zeros((4, 2)),
            lock=lock,
            registration_ok=not weak and needs_reg,
            reference_reset=counted,
            timings=StageTimings(prepare_ms=prep.ms, track_ms=ms),
        )

    def _to_warp(self, m_proc: NDArray[np.float64] | None) -> Warp | None:
        if m_proc is None:
            return None
        try:
            warp = SPACES[self._space](self._scaling.to_full(m_proc), *self._size_or_fail())
        except (ValueError, np.linalg.LinAlgError):
            return None
        return None if warp.is_degenerate() else warp

    def _size_or_fail(self) -> tuple[int, int]:
        assert self._size is not None
        return self._size

    def _enough(self, est: Estimate) -> bool:
        """Does ``est`` have enough inliers (``loss.min_inliers``) to be a registration?"""
        return est.matrix is not None and est.inliers >= self._config.loss.min_inliers

    def _tight(self, est: Estimate) -> bool:
        """Is ``est`` (with enough inliers) a registration at all, before the gate and
        strength: a share of its tracked points among them (``loss.min_ratio``), fitting
        it tightly (``loss.max_spread_px``)? A frame that shows nothing of the reference
        fails: its tracks stay near where they start, so a few of them always agree,
        loosely, with a fit near the start pose (the prediction, the last accepted
        registration), which the gate would then accept, and the view would follow
        wherever the prediction drifts."""
        loss = self._config.loss
        if est.inliers < loss.min_ratio * est.tracked:
            return False
        return est.spread is None or est.spread <= loss.max_spread_px

    def _strong(self, est: Estimate) -> bool:
        """The registration's own support outweighs the trajectory (LossConfig)."""
        loss = self._config.loss
        return (
            est.matrix is not None
            and est.inliers >= loss.strong_inliers
            and est.inliers >= loss.strong_ratio * max(est.tracked, 1)
        )

    def _register(
        self, prep: Prepared, guesses: list[Warp], weak: bool
    ) -> tuple[Estimate, Warp | None, bool]:
        """Registration of this frame: (estimate, warp or None, strong).

        ``guesses`` (frame i -> reference, best first: the combiner's prediction, then its
        last accepted registration); the reference pose itself (identity) is always a
        hypothesis too. The first attempt starts from the prediction (LK on the base level
        of a pre-warped frame; the full pyramid when ``weak``: the prediction lacks this
        frame's short-term step). While no attempt is *strong* (:meth:`_strong`), the next
        hypothesis is tried (the prediction with the full pyramid, the other guesses, the
        reference pose); the attempt with the most inliers wins. It is also strong when it
        is *corroborated*: an attempt started from a distinctly different pose (farther
        than ``loss.gate_px``) converged to the same registration (within half that), which
        a false optimum of a wrong initialisation (repetitive texture, a moving object)
        does not do. A strong first attempt (the normal case) costs nothing more, and
        re-acquisition never depends on the prediction alone. While lost, that search
        runs on every ``loss.lost_search_every``-th frame only (:meth:`_searches`); the
        frames between try the first attempt alone.

        After a frame the direct fallback registered (ground too poor for KLT), a first
        attempt without the inliers goes to the direct fallback at once: on such ground
        every other KLT hypothesis fails the same way (about half of a frame's cost at
        720p), and the rest of the search runs only when the direct fallback fails too.
        """
        w, h = self._size_or_fail()
        poses = [g.to_matrix() for g in guesses] + [np.eye(3)]  # last: the reference pose
        starts = list(poses)  # every attempt's start (frame -> reference, full res)
        search = self._searches()

        def attempts() -> Iterator[tuple[int, Matrix | None, bool]]:
            """(start index, proc-px guess or None for the reference pose, full pyramid)."""
            plan: list[tuple[int, bool]] = []
            if guesses:
                plan.append((0, weak))
                if not weak:
                    plan.append((0, True))
            plan += [(k, True) for k in range(1, len(poses))]
            for k, full in plan if search else plan[:1]:
                yield k, None if k == len(poses) - 1 else self._scaling.to_proc(poses[k]), full
            if not search:
                return
            # None strong: the pose-free hypothesis (descriptor matching against the
            # reference) seeds one more attempt, so re-acquisition needs no prediction.
            seed = self._reg.global_guess(prep.features)
            if seed is not None:
                starts.append(self._scaling.to_full(seed))
                yield len(starts) - 1, seed, True

        found: list[tuple[int, Estimate, Warp]] = []
        best: tuple[int, Estimate, Warp] | None = None
        reported = Estimate(None, 0, 0)  # the counts of the best attempt, for the result
        loose = False  # an attempt had the inliers but not the fit (not the ground: no ECC)
        for n, (k, guess, full) in enumerate(attempts()):
            est = self._reg.estimate(prep.features, guess, full_pyramid=full)
            if est.inliers > reported.inliers or reported.matrix is None:
                reported = est
            if not self._enough(est):
                if n == 0 and search and self._direct_last:
                    direct = self._register_direct(prep, poses, reported)
                    if direct[1] is not None:
                        return direct
                continue
            if not self._tight(est):
                loose = True
                continue
            warp = self._to_warp(est.matrix)
            if warp is None:
                continue
            found.append((k, est, warp))
            if best is None or est.inliers > best[1].inliers:
                best = (k, est, warp)
            if self._strong(best[1]) or self._corroborated(best, found, starts, w, h):
                return best[1], best[2], True
        if best is None and search and not loose:
            return self._register_direct(prep, poses, reported)
        if best is None:
            return reported, None, False
        return best[1], best[2], False

    def _searches(self) -> bool:
        """Does this frame get the whole re-acquisition search? Every frame while locked or
        coasting (a gust, an occluder: re-lock at once). While lost (more than
        ``loss.lost_after`` frames without an accepted registration: the camera looks
        elsewhere, or the reference view is gone) every ``loss.lost_search_every``-th
        frame that shows an image, and the first one after a blank (the view is back)."""
        loss = self._config.loss
        if self._streak <= loss.lost_after or self._unsearched >= loss.lost_search_every - 1:
            self._unsearched = 0
            return True
        self._unsearched += 1
        self.counters.searches_skipped += 1
        return False

    def _register_direct(
        self, prep: Prepared, starts: list[Matrix], reported: Estimate
    ) -> tuple[Estimate, Warp | None, bool]:
        """No KLT registration, and no attempt that had the inliers but fit loosely (that
        frame shows some other view, not texture-poor ground): the direct (ECC)
        fallback, on the raw grey processing image (ECC is invariant to gain and offset),
        from each of ``starts`` (frame -> reference, full res: prediction, last accepted,
        reference pose) until one reaches the strong correlation; the best correlation
        wins. Once it has failed, it waits ``loss.lost_search_every`` frames before it is
        tried again, until a registration is accepted, a blank passes or a new reference
        is taken: a view that is gone fails it every time, at 100-400 ms an attempt (on
        every coasting frame, as the search runs), while ground too poor for KLT is
        registered by it on every frame and never waits."""
        if self._direct is None:
            return reported, None, False
        failed = self._direct_failed_at
        if failed is not None and self._index - failed < self._config.loss.lost_search_every:
            return reported, None, False
        cfg = self._config.direct
        self.counters.direct_attempts += 1
        best: tuple[float, Matrix] | None = None
        for start in starts:
            est = self._direct.estimate(prep.gray, self._scaling.to_proc(start))
            if (
                est.matrix is not None
                and est.cc >= cfg.min_cc
                and (best is None or est.cc > best[0])
            ):
                best = (est.cc, est.matrix)
            if best is not None and best[0] >= cfg.strong_cc:
                break
        warp = None if best is None else self._to_warp(best[1])
        if best is None or warp is None:
            self._direct_failed_at = self._index
            return reported, None, False
        self._direct_used = True
        return Estimate(best[1], reported.tracked, reported.inliers), warp, best[0] >= cfg.strong_cc

    def _corroborated(
        self,
        best: tuple[int, Estimate, Warp],
        found: list[tuple[int, Estimate, Warp]],
        starts: list[Matrix],
        w: int,
        h: int,
    ) -> bool:
        """Another attempt from a distinctly different start reached the same registration."""
        gate = self._config.loss.gate_px
        k0, _, w0 = best
        m0 = w0.to_matrix()
        for k, _, warp in found:
            if k == k0 or max_corner_distance(starts[k], starts[k0], w, h) <= gate:
                continue
            if max_corner_distance(warp.to_matrix(), m0, w, h) <= 0.5 * gate:
                return True
        return False

    def _track(self, prep: Prepared) -> FrameResult:
        t0 = time.perf_counter()
        short = Estimate(None, 0, 0)
        s_warp: Warp | None = None
        # a blank frame (covered lens, a dropped picture) holds no image to track: tracks
        # into it land anywhere and a few agree by chance, so nothing is estimated from it
        seen = self._usable and grey_std(prep.gray) >= MIN_DIRECT_STD
        if not seen:  # search when it is back, the direct fallback too
            self._unsearched = self._config.loss.lost_search_every
            self._direct_failed_at = None
        if self._usable and self._combiner.uses_trajectory and self._gyro_motion:
            gyro_step = None if self._gyro is None else self._gyro.step
            if gyro_step is not None:
                s_warp = self._to_warp(self._scaling.to_proc(gyro_step))
        elif seen and self._combiner.uses_trajectory:
            short = self._short.estimate(prep.features)
            s_warp = self._plausible(self._to_warp(short.matrix))
        t1 = time.perf_counter()
        reg = Estimate(None, 0, 0)
        r_warp: Warp | None = None
        attempted = False
        try:
            self._combiner.advance(s_warp)
            strong = False
            self._direct_used = False
            if self._combiner.uses_registration and self._usable:
                attempted = True
                if seen:
                    reg, r_warp, strong = self._register(
                        prep, self._combiner.registration_guesses(), weak=s_warp is None
                    )
            t2 = time.perf_counter()
            step = self._combiner.update(r_warp, strong)
            warp, accepted = step.warp.to_matrix(), step.accepted
            self._direct_last = accepted and self._direct_used
            if accepted:
                self._reg.learn(reg)
                self._direct_failed_at = None
            if accepted and r_warp is not None:
                self._accepted_reg = r_warp.to_matrix()  # the image rows' base (rowbands.py)
            pts = reg.inlier_pts
            if accepted and pts is not None and 0 < self._reseed_min <= pts.shape[0]:
                self._short.reseed(pts)
        except (ValueError, np.linalg.LinAlgError):
            # The state left the group (degenerate element): restart it at the last warp.
            t2 = time.perf_counter()
            warp, accepted = self._last_warp, False
            self._direct_last = False
            self._resync(warp)
            self.counters.rejected_warps += 1
        if attempted and not accepted:
            self.counters.rejected_registrations += 1
        if accepted and self._direct_used:
            self.counters.direct_registrations += 1
        if not self._sane(warp):
            warp = self._last_warp
            self._resync(warp)
            self.counters.rejected_warps += 1
        self._last_warp = warp
        t3 = time.perf_counter()
        self._update_lock(accepted)
        return FrameResult(
            lens=self._lens,
            index=self._index,
            warp=warp.copy(),
            corners=corner_offsets(warp, *self._size_or_fail()),
            lock=self.lock,
            short_tracked=short.tracked,
            short_inliers=short.inliers,
            reg_tracked=reg.tracked,
            reg_inliers=reg.inliers,
            registration_ok=accepted,
            estimator=("direct" if self._direct_used else "klt") if attempted and seen else "none",
            timings=StageTimings(
                prepare_ms=prep.ms,
                track_ms=(t1 - t0) * 1e3,
                register_ms=(t2 - t1) * 1e3,
                filter_ms=(t3 - t2) * 1e3,
            ),
        )

    def _plausible(self, s_warp: Warp | None) -> Warp | None:
        """The short-term estimate, or None when it jumps implausibly from the last one.

        Consecutive inter-frame motions of a real camera differ little (inertia); a jump of
        more than ``loss.max_short_jump`` x the frame diagonal at the corners means the
        estimate followed a moving object (e.g. a car crossing a low-texture view), unless
        the previous raw estimate made the same jump: a motion that persists is the
        camera's own (a gust), and the inertia reference follows it.
        """
        if s_warp is None:
            self._last_raw_short = None
            return None
        m = s_warp.to_matrix()
        w, h = self._size_or_fail()
        previous, self._last_raw_short = self._last_raw_short, m
        if max_corner_distance(m, self._last_short, w, h) > self._max_jump and (
            previous is None or max_corner_distance(m, previous, w, h) > self._max_jump
        ):
            self.counters.rejected_motions += 1
            return None
        self._last_short = m
        return s_warp

    def _resync(self, warp: Matrix) -> None:
        try:
            self._combiner.resync(SPACES[self._space](warp, *self._size_or_fail()))
        except (ValueError, np.linalg.LinAlgError):
            self._combiner.reset(self._identity)

    def _sane(self, warp: Matrix) -> bool:
        """Sanity bounds of an applied warp: finite, convex, bounded shift and area change."""
        if not np.all(np.isfinite(warp)) or abs(warp[2, 2]) < 1e-12:
            return False
        w, h = self._size_or_fail()
        c = image_corners(w, h)
        hom = c @ warp[:, :2].T + warp[:, 2]
        if np.any(hom[:, 2] <= 1e-9):
            return False
        quad = hom[:, :2] / hom[:, 2:3]
        if quad_is_degenerate(quad, self._area):
            return False
        shift = np.hypot(*(quad - c).T).max()
        x, y = quad[:, 0], quad[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        ratio = area / self._area
        bound = self._config.loss.max_area_ratio
        return bool(shift <= self._max_shift and 1.0 / bound <= ratio <= bound)

    def _update_lock(self, accepted: bool) -> None:
        if not self._combiner.uses_registration:
            self._set_lock(LockState.COASTING, reacquired=False)
            return
        if accepted:
            reacquired = self.lock is not LockState.LOCKED
            self._streak = 0
            self._set_lock(LockState.LOCKED, reacquired=reacquired)
            return
        self._streak += 1
        lost = self._streak > self._config.loss.lost_after
        self._set_lock(LockState.LOST if lost else LockState.COASTING, reacquired=False)

    def _set_lock(self, lock: LockState, reacquired: bool) -> None:
        self.lock = lock
        c = self.counters
        c.frames += 1
        if lock is LockState.LOCKED:
            c.locked += 1
        elif lock is LockState.COASTING:
            c.coasting += 1
        else:
            c.lost += 1
        if reacquired:
            c.reacquired += 1
