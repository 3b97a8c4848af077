"""Typed engine configuration.

The engine's settings are the compositions of one set of parts (see
``docs/CONVENTIONS.md``). A :class:`Method` names a (warp space, mode) pair; the
paper's evaluation settings are all members of it. The configuration is a frozen
pydantic model so the service can validate, persist and PATCH it as JSON; the
engine itself only reads it.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field


class Space(StrEnum):
    """Warp space the estimators and filters work in."""

    RIGID = "rigid"  # 2D similarity quartet (tx, ty, alpha, s)
    PERSPECTIVE = "perspective"  # homography as 4-corner displacements


class Mode(StrEnum):
    """How short-term trajectory and reference registration are combined."""

    RAW = "raw"  # identity warp: the input, untouched
    STAB_KAL = "stabkal"  # Eq. (3): Kalman-smoothed short-term trajectory
    REG_LPOS = "reglpos"  # Eq. (1): registration, initialised at the last position
    REG_KAL = "regkal"  # registration, Kalman-filtered and Kalman-initialised
    COMBI = "combi"  # Eq. (13): the hybrid registration + stabilization


class Method(StrEnum):
    """The settings of the paper's evaluation (Section 5.3)."""

    RAW = "raw"
    STABKAL_RIG = "stabkal-rig"
    STABKAL_PER = "stabkal-per"
    REGLPOS_RIG = "reglpos-rig"
    REGLPOS_PER = "reglpos-per"
    REGKAL_RIG = "regkal-rig"
    REGKAL_PER = "regkal-per"
    COMBI_RIG = "combi-rig"
    COMBI_PER = "combi-per"

    @property
    def mode(self) -> Mode:
        return Mode(self.value.split("-")[0])

    @property
    def space(self) -> Space:
        return Space.RIGID if self.value.endswith("-rig") else Space.PERSPECTIVE


class BorderMode(StrEnum):
    """What the output shows where the warped input has no pixels."""

    BLACK = "black"
    REPLICATE = "replicate"
    KEEP = "keep"  # pixels of the previous output persist
    MOSAIC = "mosaic"  # a registered background of the reference view fills the border


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TrackerConfig(_Frozen):
    """Feature detection and KLT tracking, at the processing resolution."""

    proc_width: int = Field(576, ge=128, le=1920, description="processing width in px (grayscale)")
    max_corners: int = Field(200, ge=8, le=2000, description="Shi-Tomasi corners per frame")
    quality_level: float = Field(0.01, gt=0.0, lt=1.0, description="Shi-Tomasi quality level")
    min_distance: float = Field(8.0, ge=1.0, le=100.0, description="min corner spacing, proc px")
    lk_window: int = Field(21, ge=5, le=63, description="LK window side, proc px")
    lk_levels: int = Field(3, ge=0, le=6, description="LK pyramid levels above the base")
    reg_best_points: int = Field(
        100, ge=8, le=2000, description="registration keeps the best N points by LK error"
    )
    ransac_threshold: float = Field(
        3.0, gt=0.0, le=20.0, description="RANSAC reprojection threshold, proc px"
    )
    prewarp: bool = Field(
        True,
        description="registration warps the frame into the reference view by the predicted "
        "registration before LK (robust to yaw and altitude changes); false = the paper: the "
        "prediction only places the LK initial flow",
    )
    refine_iters: int = Field(
        1,
        ge=0,
        le=10,
        description="least-squares re-fits on the tight inlier core after LMedS/RANSAC; "
        "0 = the paper's estimators as they are",
    )
    reseed_min: int = Field(
        40,
        ge=0,
        le=2000,
        description="after an accepted registration with at least this many inliers, the "
        "short-term tracker follows those inliers (static background) into the next frame "
        "instead of its own corners; 0 = never (the paper)",
    )
    parallax_px: float = Field(
        0.15,
        ge=0.0,
        le=10.0,
        description="a reference corner whose residual under the accepted registrations is "
        "consistently biased by more than this (proc px, a running mean over about 10 "
        "accepted frames) lies off the ground plane (a roof: parallax) and is left out of "
        "the fit until it agrees again; 0 = never (the paper)",
    )
    photometric: bool = Field(
        True,
        description="local contrast normalisation of the processing image before tracking "
        "(service.engine.image.normalize_local): registration to a fixed reference holds "
        "through illumination swings, cloud shadows and exposure steps; false = raw grey",
    )
    photometric_sigma: float = Field(
        8.0, ge=1.0, le=64.0, description="scale of the local normalisation, proc px"
    )
    photometric_floor: float = Field(
        4.0, ge=0.0, le=64.0, description="noise floor of the local normalisation, grey levels"
    )
    redetect_below: float = Field(
        0.6,
        ge=0.0,
        le=1.0,
        description="short-term corners are reused between frames and re-detected when the "
        "surviving inliers drop below this share of max_corners; 1.0 = every frame (paper)",
    )


class FilterConfig(_Frozen):
    """Kalman filter and feedback parameters."""

    process_noise: float = Field(
        0.3,
        gt=0.0,
        le=1e3,
        description="Kalman process noise variance per frame (state units); only the ratio "
        "to measurement_noise matters: 0.3 gives a steady-state gain ~0.42 per frame",
    )
    measurement_noise: float = Field(
        1.0, gt=0.0, le=1e6, description="Kalman measurement noise variance (state units)"
    )
    decay: float = Field(
        0.02, ge=0.0, le=1.0, description="perspective feedback term delta: share of F(d) fed back"
    )


class LossConfig(_Frozen):
    """When a registration is rejected and the engine coasts on the short-term trajectory."""

    min_inliers: int = Field(12, ge=4, le=1000, description="min registration inliers to accept")
    lost_after: int = Field(25, ge=1, le=100000, description="coasting frames before 'lost'")
    gate_px: float = Field(
        25.0,
        gt=0.0,
        le=1e4,
        description="reject a registration whose frame corners land farther than this from "
        "the filter's prediction (full-res px)",
    )
    rebase_px: float = Field(
        3.0,
        gt=0.0,
        le=1e4,
        description="a strong registration farther than this from the filter's prediction "
        "(full-res px, frame corners) restarts the trajectory on it instead of being fused: "
        "the trajectory jumped (it followed an occluder or a car), the registration did not",
    )
    strong_inliers: int = Field(
        50,
        ge=4,
        le=2000,
        description="a registration with at least this many RANSAC inliers (and "
        "strong_ratio of its tracked points) is trusted over the short-term trajectory: "
        "re-acquisition does not depend on the trajectory's state",
    )
    strong_ratio: float = Field(
        0.75,
        gt=0.0,
        le=1.0,
        description="share of the registration's tracked points that must be inliers for "
        "it to count as strong",
    )
    snap_after: int = Field(
        5,
        ge=1,
        le=10000,
        description="after this many consecutive gated registrations, accept the next one "
        "and re-initialise the filter on it (re-acquisition after a long coast)",
    )
    max_short_jump: float = Field(
        0.01,
        gt=0.0,
        le=10.0,
        description="reject a short-term motion whose frame corners differ from the previous "
        "frame's motion by more than this share of the frame diagonal (a real camera has "
        "inertia; such a jump means the tracker followed a moving object)",
    )
    max_corner_shift: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        description="sanity bound of an applied warp: max corner displacement as a share "
        "of the frame diagonal",
    )
    max_area_ratio: float = Field(
        3.0,
        gt=1.0,
        le=100.0,
        description="sanity bound of an applied warp: max area change factor of the frame",
    )


class CameraConfig(_Frozen):
    """The feed's camera: pinhole intrinsics and OpenCV lens distortion, at the feed's
    full resolution (docs/CONVENTIONS.md, "Camera model"). With a lens (any non-zero
    distortion coefficient) the estimators and filters work in undistorted (ideal)
    coordinates and the output is the undistorted, stabilized view, rendered in one remap.
    """

    focal_px: float | None = Field(
        None, gt=0.0, le=1e6, description="focal length in full-res px; None: from fov_deg"
    )
    fov_deg: float = Field(
        60.0, gt=1.0, lt=179.0, description="nominal horizontal field of view (no focal_px)"
    )
    cx: float | None = Field(None, description="principal point x, px; None: image centre")
    cy: float | None = Field(None, description="principal point y, px; None: image centre")
    distortion: tuple[float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        description="OpenCV distortion coefficients (k1, k2, p1, p2, k3); zeros: no lens",
    )

    @property
    def has_lens(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    def matrix(self, width: int, height: int) -> NDArray[np.float64]:
        """(3, 3) K for a (width, height) frame: focal (or from fov_deg), principal point
        (or the image centre ``((W - 1) / 2, (H - 1) / 2)``)."""
        f = self.focal_px or (width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        cx = (width - 1) / 2.0 if self.cx is None else self.cx
        cy = (height - 1) / 2.0 if self.cy is None else self.cy
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


class EngineConfig(_Frozen):
    """Everything one feed's engine needs; JSON round-trips through the service."""

    method: Method = Field(Method.COMBI_PER, description="evaluation setting to run")
    border: BorderMode = Field(BorderMode.BLACK, description="border policy of the rendered frame")
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    filter: FilterConfig = Field(default_factory=FilterConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
