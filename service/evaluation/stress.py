"""The stress sweep: every setting on the simulator's seeded sky-hard clips, against the
exact ground truth of each (rolling shutter and lens included).

Errors are measured per frame on the registration error grid
(``service.quality.grid_points``): ``|M_i(p) - G_i(p)|`` in full-res px, ``G_i`` the
clip's exact map of sensor px to the reference view (``SyntheticClip.true_points``),
``M_i`` the applied map (``FrameResult.map_points``: lens, rolling-shutter rows, warp).
Each engine is configured with the clip's camera model, as an operator would enter it:
intrinsics, lens distortion and readout time (``camera_config``); the gyro settings also
get the clip's IMU log and its gyro calibration. Frames on which the ground cannot be
registered by anyone (a blank frame, or less than ``min_ground`` of the image showing
ground) are *unobservable*: they are counted and reported, and left out of mean, p95, max,
drift and jitter.

On a compressed clip the decoded frame does not show the ground where the camera saw it:
a starved or coarsely quantised P-frame copies blocks from the previous frame with motion
vectors that only approximate the motion, so its content sits a fraction of a pixel (at
low bitrates several pixels) off its true place. An image-only engine registers what the
image shows, and the output a viewer sees stands still exactly when it follows the
decoded content. So compressed clips are also scored *against the content*: ``D_i``, the codec's
displacement (:func:`codec_displacement`, the homography from the uncompressed render to
the decoded frame), carries each grid point to where the decoded frame shows it, and the
content error is ``|M_i(D_i(p)) - G_i(p)|``: how far the output shows the ground from its
reference place. Both are reported; the ground-truth error stays the headline figure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from service.arrays import F64, U8
from service.camera_model import CameraConfig
from service.engine import EngineConfig, FrameResult, Method, Stabilizer
from service.engine.image import to_gray
from service.engine.warps import apply_matrix
from service.evaluation.clips import Source, synthetic_source
from service.evaluation.meter import Timing
from service.evaluation.runner import lockstep
from service.gyro.imu import ImuBatch, ImuBuffer, ImuBufferConfig
from service.quality.registration import grid_points, summarize_registration
from service.sim import SyntheticClip
from service.sim.imu import Calibration
from service.sim.sweep import SweepClip

MIN_GROUND = 0.5
"""A frame is observable when at least this share of it shows the static ground."""


@dataclass(frozen=True)
class ClipScore:
    """One setting on one clip (full-res px; drift px/min; lock share in [0, 1])."""

    clip: str
    method: str
    frames: int
    observable: int
    mean_px: float
    p95_px: float
    max_px: float
    drift_px_per_min: float
    jitter_rms_px: float
    lock_share: float
    fps: float
    per_frame: F64 = field(repr=False, compare=False)
    per_row: F64 = field(repr=False, compare=False)
    """(rows,) mean error of each grid row over the observable frames: the per-row error
    (every row of a rolling-shutter frame has its own pose)."""
    row_ys: F64 = field(repr=False, compare=False)
    """(rows,) sensor y of those grid rows (full-res px)."""
    content_mean_px: float = math.nan
    """Mean, max and jitter of the error against the decoded content (module docstring);
    the ground-truth figures on a clip without compression."""
    content_max_px: float = math.nan
    content_jitter_rms_px: float = math.nan
    codec_px: float = 0.0
    """Mean displacement of the decoded content from its true place over the observable
    frames (full-res px; 0 without compression)."""
    codec_fallbacks: int = 0
    """Observable frames whose codec displacement did not converge (taken as none)."""


_EDGE = 4
"""Pixels along each edge left out of the codec displacement fit (at its scale)."""


def codec_displacement(clean: U8, decoded: U8, scale: float | None = None) -> F64 | None:
    """The homography (3, 3), sensor px, that carries content from where the uncompressed
    render ``clean`` shows it to where the ``decoded`` frame shows it: ECC
    (``cv2.findTransformECC``, homography model, edges left out) on the grey images
    area-averaged by ``scale`` (default: to 640 px wide, never up). None when ECC does not
    converge. Precision on a known warp: 0.006 px max over the grid at 640x360 (full
    scale), 0.06 px at 1280x720 (half scale). One homography is the content's motion only
    while the codec moves it smoothly; a starved stream (packets of a few hundred bytes,
    nearly every block skipped) moves blocks apart, and then the fit is an average that
    can be far below the blocks' own displacement: on the last frame of the sweep's s43
    (2.7 Mbit/s after two noise blanks), 4.8 px, where a local flow (DIS, or LK with a
    41 px window) shows the decoded ground a median 13-14 px from its true place."""
    a, b = to_gray(clean), to_gray(decoded)
    if a.shape != b.shape:
        raise ValueError("clean and decoded frames differ in size")
    h, w = a.shape
    scale = min(1.0, 640.0 / w) if scale is None else scale
    if not 0.0 < scale <= 1.0:
        raise ValueError("scale must be in (0, 1]")
    size = (max(4 * _EDGE, round(w * scale)), max(4 * _EDGE, round(h * scale)))
    sx, sy = size[0] / w, size[1] / h
    small = [
        np.asarray(cv2.resize(g, size, interpolation=cv2.INTER_AREA), dtype=np.float32)
        for g in (a, b)
    ]
    inner = np.zeros(small[0].shape, np.uint8)  # the frame's edge pixels bias the fit
    inner[_EDGE:-_EDGE, _EDGE:-_EDGE] = 255
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-7)
    try:
        _, fit = cv2.findTransformECC(
            small[0],
            small[1],
            np.eye(3, dtype=np.float32),
            cv2.MOTION_HOMOGRAPHY,
            criteria,
            inner,
            5,
        )
    except cv2.error:
        return None
    warp = np.asarray(fit, dtype=np.float64)
    # pixel centres: x_small = (x + 0.5) * s - 0.5
    to_small = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    d = np.linalg.inv(to_small) @ warp @ to_small
    return np.asarray(d / d[2, 2], dtype=np.float64)


def sweep_source(item: SweepClip, texture: U8 | None = None) -> Source:
    """A :class:`Source` of a sweep clip, over ``texture`` (None: procedural)."""
    cfg = item.config if texture is None else replace(item.config, texture=texture)
    return synthetic_source(item.name, cfg)


def camera_config(cal: Calibration, gyro: bool = False) -> CameraConfig:
    """The camera model of a clip as an operator enters it: focal, principal point, lens,
    readout time; with ``gyro`` also the gyro delay and the camera-gyro rotation."""
    k = cal.k
    extra: dict[str, object] = {}
    if gyro:
        w, x, y, z = cal.cam_from_gyro_wxyz
        extra = {"gyro_delay_s": cal.gyro_delay_s, "cam_from_gyro": (x, y, z, w)}
    return CameraConfig.model_validate(
        {
            "focal_px": float(k[0, 0]),
            "cx": float(k[0, 2]),
            "cy": float(k[1, 2]),
            "distortion": tuple(float(c) for c in cal.distortion),
            "readout_s": cal.readout_s,
            **extra,
        }
    )


def gyro_engine(clip: SyntheticClip, method: Method) -> Stabilizer:
    """A gyro setting on ``clip``: its camera model and its whole IMU log attached."""
    return _engine(clip, method, True, None)


def _engine(
    clip: SyntheticClip, method: Method, camera: bool, base: EngineConfig | None
) -> Stabilizer:
    config = (base or EngineConfig()).model_copy(update={"method": method})
    if not camera:
        return Stabilizer(config)
    gyro = method.needs_imu
    model = camera_config(clip.calibration, gyro)
    stab = Stabilizer(config.model_copy(update={"camera": model}))
    if gyro:
        log = clip.imu()
        buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))  # the whole log at once
        buf.push(ImuBatch(log.t, log.gyro, log.accel))
        stab.attach_imu(buf)
    return stab


def score_clip(
    source: Source,
    methods: Sequence[Method],
    min_ground: float = MIN_GROUND,
    camera: bool = True,
    engine: EngineConfig | None = None,
    rows: int = 9,
) -> list[ClipScore]:
    """Run ``methods`` in lockstep on a synthetic ``source`` and score each. ``camera``:
    configure each engine with the clip's camera model (``camera_config``); False: the
    engine's default model (a pinhole of nominal field of view, global shutter).
    ``engine``: the configuration they share otherwise (each with its own method).
    ``rows``: rows of the 16-column error grid (9: the registration grid; more for a finer
    per-row profile, ``ClipScore.per_row``)."""
    clip = source.clip
    assert clip is not None, "the stress sweep needs a synthetic clip"
    nx = 16
    pts = grid_points(source.width, source.height, nx, rows)
    stabs = {m.value: _engine(clip, m, camera, engine) for m in methods}
    timings = {m.value: Timing() for m in methods}
    mapped: dict[str, list[F64]] = {m.value: [] for m in methods}
    locks: dict[str, list[bool]] = {m.value: [] for m in methods}
    shown: dict[str, list[F64]] = {m.value: [] for m in methods}
    truth: list[F64] = []
    visible: list[bool] = []
    content: list[F64] = []  # where the decoded frame shows each grid point
    fallbacks = 0

    def before(i: int, frame: U8) -> None:
        nonlocal fallbacks
        truth.append(clip.true_points(i, pts))
        masks = clip.masks(i)
        visible.append(not masks.blank and float(masks.ground.mean()) >= min_ground)
        d = None
        if clip.config.compressed and visible[-1]:
            d = codec_displacement(clip.raw_frame(i), frame)
            fallbacks += d is None
        content.append(pts if d is None else apply_matrix(d, pts))

    def observe(name: str, i: int, frame: U8, res: FrameResult) -> None:
        mapped[name].append(res.map_points(pts))
        shown[name].append(res.map_points(content[i]))
        locks[name].append(res.lock.value == "locked")

    lockstep(source.frames(), stabs, observe, timings, before=before, ts=clip.frame_time)
    keep = np.asarray(visible, dtype=bool)
    t = np.asarray(truth)
    moved = np.linalg.norm(np.asarray(content) - pts, axis=2).mean(axis=1)
    codec_px = float(moved[keep].mean()) if keep.any() else 0.0
    out = []
    for name in stabs:
        vectors = np.asarray(mapped[name]) - t  # (n, g, 2)
        per_frame = np.linalg.norm(vectors, axis=2).mean(axis=1)
        seen = vectors[keep] if keep.any() else vectors
        summary = summarize_registration(seen, source.fps)
        on_content = np.asarray(shown[name]) - t
        felt = summarize_registration(on_content[keep] if keep.any() else on_content, source.fps)
        row_err = np.linalg.norm(seen, axis=2).reshape(len(seen), rows, nx).mean(axis=(0, 2))
        out.append(
            ClipScore(
                clip=source.name,
                method=name,
                frames=len(per_frame),
                observable=int(keep.sum()),
                mean_px=summary.mean_px,
                p95_px=summary.p95_px,
                max_px=summary.max_px,
                drift_px_per_min=summary.drift_px_per_min,
                jitter_rms_px=summary.jitter_rms_px,
                lock_share=float(np.mean(locks[name])),
                fps=timings[name].fps,
                per_frame=per_frame,
                per_row=np.asarray(row_err, dtype=np.float64),
                row_ys=np.asarray(pts[::nx, 1], dtype=np.float64),
                content_mean_px=felt.mean_px,
                content_max_px=felt.max_px,
                content_jitter_rms_px=felt.jitter_rms_px,
                codec_px=codec_px,
                codec_fallbacks=fallbacks,
            )
        )
    return out
