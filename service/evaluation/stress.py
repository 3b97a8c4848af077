"""The stress sweep: every setting on the simulator's seeded sky-hard clips, against the
exact ground truth of each (rolling shutter and lens included).

Errors are measured per frame on the registration error grid
(``service.quality.grid_points``): ``|W_i(p) - G_i(p)|`` in full-res px, ``G_i`` the
clip's exact map of sensor px to the reference view (``SyntheticClip.true_points``),
``W_i`` the engine's map of sensor px to output px (``FrameResult.map_points``: the lens
and the applied warp). Frames on which the ground cannot be registered by anyone (a
blank frame, or less than ``min_ground`` of the image showing ground) are *unobservable*:
they are counted and reported, and left out of mean, p95, max, drift and jitter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from service.arrays import F64, U8
from service.engine import EngineConfig, FrameResult, Method, Stabilizer
from service.evaluation.clips import Source
from service.evaluation.meter import Timing
from service.evaluation.runner import lockstep
from service.quality.registration import grid_points, summarize_registration
from service.sim import SyntheticClip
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


def sweep_source(item: SweepClip, texture: U8 | None = None) -> Source:
    """A :class:`Source` of a sweep clip, over ``texture`` (None: procedural)."""
    cfg = item.config if texture is None else replace(item.config, texture=texture)
    clip = SyntheticClip(cfg)
    return Source(
        item.name,
        "synthetic",
        cfg.width,
        cfg.height,
        cfg.fps,
        cfg.n_frames,
        clip=clip,
        reference=clip.background(0),
    )


def score_clip(
    source: Source,
    methods: Sequence[Method],
    min_ground: float = MIN_GROUND,
    engine: EngineConfig | None = None,
) -> list[ClipScore]:
    """Run ``methods`` in lockstep on a synthetic ``source`` and score each; ``engine``:
    the configuration they share (each with its own method; default: the defaults)."""
    clip = source.clip
    assert clip is not None, "the stress sweep needs a synthetic clip"
    pts = grid_points(source.width, source.height)
    base = engine or EngineConfig()
    stabs = {m.value: Stabilizer(base.model_copy(update={"method": m})) for m in methods}
    timings = {m.value: Timing() for m in methods}
    mapped: dict[str, list[F64]] = {m.value: [] for m in methods}
    locks: dict[str, list[bool]] = {m.value: [] for m in methods}
    truth: list[F64] = []
    visible: list[bool] = []

    def before(i: int, frame: U8) -> None:
        truth.append(clip.true_points(i, pts))
        masks = clip.masks(i)
        visible.append(not masks.blank and float(masks.ground.mean()) >= min_ground)

    def observe(name: str, i: int, frame: U8, res: FrameResult) -> None:
        mapped[name].append(res.map_points(pts))
        locks[name].append(res.lock.value == "locked")

    lockstep(source.frames(), stabs, observe, timings, before=before)
    keep = np.asarray(visible, dtype=bool)
    t = np.asarray(truth)
    out = []
    for name in stabs:
        vectors = np.asarray(mapped[name]) - t  # (n, g, 2)
        per_frame = np.linalg.norm(vectors, axis=2).mean(axis=1)
        seen = vectors[keep] if keep.any() else vectors
        summary = summarize_registration(seen, source.fps)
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
            )
        )
    return out
