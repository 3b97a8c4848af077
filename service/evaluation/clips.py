"""The evaluation's inputs: synthetic ground-truth clips over real orthophotos, real clips.

A :class:`Source` is what every method of one clip sees: frames by index, the ground truth
``H_i`` (frame i -> reference px) where it exists, and the clean reference view (frame 0
rendered from the texture without cars, noise or flicker) for the image-based residual.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from service.arrays import U8, Matrix
from service.media.shared import load_texture
from service.media.video import probe, read_frames
from service.sim.synthetic import SceneConfig, SyntheticClip

Profile = Literal["calm", "heavy_traffic", "windy", "low_altitude", "rolling_shutter"]


@dataclass(frozen=True, slots=True)
class SyntheticSpec:
    """A synthetic clip: the simulator's preset ``profile`` over the orthophoto ``texture``.

    texture: a file name in ``shared/aerial/``, a path, or None (procedural texture).
    gsd_m: the orthophoto's ground sampling distance (m/px): when given, the reference view
    is ``gsd_m * width`` metres wide (one texel per px, cars to the photo's scale).
    scene: further ``SceneConfig`` fields, as (name, value) pairs (e.g. ``("n_cars", 30)``).
    """

    name: str
    profile: Profile
    width: int
    height: int
    n_frames: int
    texture: str | None  # file name in shared/aerial/, a path, or None (procedural)
    fps: float = 25.0
    seed: int = 0
    gsd_m: float | None = None
    scene: tuple[tuple[str, Any], ...] = ()

    @property
    def kind(self) -> str:
        return "synthetic"

    def config(self, texture: U8 | None) -> SceneConfig:
        """The scene of this spec over ``texture`` (None: procedural)."""
        kwargs: dict[str, Any] = {
            "width": self.width,
            "height": self.height,
            "n_frames": self.n_frames,
            "fps": self.fps,
            "seed": self.seed,
            "texture": texture,
            **dict(self.scene),
        }
        if self.gsd_m is not None and texture is not None:
            kwargs["ground_width_m"] = self.gsd_m * self.width
        preset: Any = getattr(SceneConfig, self.profile)
        config: SceneConfig = preset(**kwargs)
        return config


@dataclass(frozen=True, slots=True)
class RealSpec:
    """A real clip from shared/media/ (no ground truth), at most ``max_frames`` frames."""

    name: str
    file: str
    max_frames: int | None = None

    @property
    def kind(self) -> str:
        return "real"


ClipSpec = SyntheticSpec | RealSpec

_TEX_MAIN = "campus_roundabout_orthophoto_cropped_2612x3940.jpg"
_TEX_PARK = "park_loop_road_parking_dji_4000x2250.jpg"
_TEX_URBAN = "urban_street_parking_kite_2304x1536.jpg"

_REAL_ALL = [
    RealSpec("real-meshflow-shaky", "handheld_shaky_meshflow_640x360.avi"),
    RealSpec("real-meshflow-small", "handheld_shaky_meshflow_small_320x180.avi"),
    RealSpec("real-phone-short", "handheld_phone_realshort_320x240.mp4"),
    RealSpec("real-pan-bag", "handheld_pan_bag_pysot_480x360.avi"),
    RealSpec("real-cockatoo", "handheld_closeup_cockatoo_1280x720.mp4"),
    RealSpec("real-topdown-parking", "topdown_parkinglot_intel_768x432.mp4"),
    RealSpec("real-mav-euroc", "mav_euroc_v101_cam0_752x480_lossless.mp4"),
]


def quick_suite() -> list[ClipSpec]:
    """Short, small clips (a few minutes on 2 cores), plus one short 1080p throughput clip."""
    return [
        SyntheticSpec("syn-calm", "calm", 640, 360, 80, _TEX_MAIN, seed=1),
        SyntheticSpec("syn-traffic", "heavy_traffic", 640, 360, 80, _TEX_URBAN, seed=2),
        SyntheticSpec("syn-windy", "windy", 640, 360, 120, _TEX_PARK, seed=3),
        SyntheticSpec("syn-windy-1080p", "windy", 1920, 1080, 40, _TEX_MAIN, seed=4),
        # 30 ms readout, 2-4 px vibration at 8-20 Hz, a MEMS gyro: the gyro settings' clip
        SyntheticSpec("syn-rolling-shutter", "rolling_shutter", 640, 360, 80, _TEX_MAIN, seed=6),
        RealSpec("real-meshflow-small", "handheld_shaky_meshflow_small_320x180.avi", 80),
        RealSpec("real-topdown-parking", "topdown_parkinglot_intel_768x432.mp4", 80),
        RealSpec("real-mav-euroc", "mav_euroc_v101_cam0_752x480_lossless.mp4", 80),
    ]


def full_suite() -> list[ClipSpec]:
    """1080p profiles of 1-2 min, a 10 min 720p clip, and every real clip present."""
    return [
        SyntheticSpec("syn-calm", "calm", 1920, 1080, 1500, _TEX_MAIN, seed=1),
        SyntheticSpec("syn-traffic", "heavy_traffic", 1920, 1080, 1500, _TEX_URBAN, seed=2),
        SyntheticSpec("syn-windy", "windy", 1920, 1080, 3000, _TEX_PARK, seed=3),
        SyntheticSpec("syn-long-720p", "windy", 1280, 720, 15000, _TEX_MAIN, seed=5),
        SyntheticSpec(
            "syn-rolling-shutter", "rolling_shutter", 1920, 1080, 1500, _TEX_MAIN, seed=6
        ),
        *_REAL_ALL,
    ]


class Source:
    """Frames of one clip, with ground truth when synthetic.

    width, height: px. fps: frames/s. n_frames: frames evaluated.
    """

    def __init__(
        self,
        name: str,
        kind: str,
        width: int,
        height: int,
        fps: float,
        n_frames: int,
        clip: SyntheticClip | None = None,
        reference: NDArray[np.uint8] | None = None,
        path: Path | None = None,
    ) -> None:
        self.name, self.kind = name, kind
        self.clip = clip
        self.width, self.height, self.fps, self.n_frames = width, height, fps, n_frames
        self._clip = clip
        self._reference = reference
        self.path = path

    @property
    def has_ground_truth(self) -> bool:
        return self._clip is not None

    def ground_truths(self, n: int) -> list[Matrix]:
        """(3, 3) float64 frame-i px -> reference px for i < n; ValueError for a real clip."""
        if self._clip is None:
            raise ValueError(f"{self.name} has no ground truth")
        return [self._clip.homography(i) for i in range(n)]

    def ground_truth(self, i: int) -> Matrix | None:
        """(3, 3) float64 frame-i px -> reference px, or None for a real clip."""
        return None if self._clip is None else self._clip.homography(i)

    @property
    def clean_reference(self) -> NDArray[np.uint8] | None:
        """(H, W, 3) uint8 BGR: frame 0 without cars, noise or flicker (synthetic only)."""
        return self._reference

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """The clip's frames, (H, W, 3) uint8 BGR, in order."""
        if self._clip is not None:
            for i in range(self.n_frames):
                yield self._clip.frame(i)
        else:
            assert self.path is not None
            yield from read_frames(self.path, self.n_frames)


def texture_path(name: str, shared: Path | None) -> Path:
    """A texture named by a spec: a file of ``shared/aerial/``, else a path as given."""
    if shared is not None and (shared / "aerial" / name).is_file():
        return shared / "aerial" / name
    return Path(name)


def open_source(spec: ClipSpec, shared: Path | None) -> Source:
    """Build the :class:`Source` of a spec; raises FileNotFoundError when its file is missing
    (``shared`` None: only procedural synthetic clips and explicit paths can be opened)."""
    if isinstance(spec, SyntheticSpec):
        tex = None if spec.texture is None else load_texture(texture_path(spec.texture, shared))
        return synthetic_source(spec.name, spec.config(tex))
    if shared is None:
        raise FileNotFoundError(f"{spec.file}: shared materials not found")
    return video_source(spec.name, shared / "media" / spec.file, spec.max_frames)


def synthetic_source(name: str, config: SceneConfig) -> Source:
    """The :class:`Source` of a synthetic clip of ``config``. The clip uses a caller texture
    unchanged, so frame 0's texture warp re-renders the reference view without the
    per-frame additions (cars, noise, flicker)."""
    clip = SyntheticClip(config)
    return Source(
        name,
        "synthetic",
        config.width,
        config.height,
        config.fps,
        config.n_frames,
        clip=clip,
        reference=clip.background(0),
    )


def video_source(name: str, path: Path, max_frames: int | None = None) -> Source:
    """A real clip from any video file (no ground truth), at most ``max_frames`` frames;
    raises FileNotFoundError when it is missing."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    w, h, fps, _ = probe(path)
    count = sum(1 for _ in read_frames(path, max_frames))  # containers misreport counts
    return Source(name, "real", w, h, fps, count, path=path)
