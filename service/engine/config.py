"""Typed engine configuration.

The engine's settings are the compositions of one set of parts (see
``docs/CONVENTIONS.md``). A :class:`Method` names a (warp space, mode) pair; the
paper's evaluation settings are all members of it. The configuration is a frozen
pydantic model so the service can validate, persist and PATCH it as JSON; the
engine itself only reads it.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from service.camera_model import NOMINAL_FOV_DEG, CameraConfig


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
    SLERP = "slerp"  # gyro only: IIR-SLERP smoothing of the 3D rotation
    UKF = "ukf"  # gyro only: constant-velocity UKF on the 3D rotation
    REGRESSION = "regression"  # gyro only, offline: constrained manifold regression


class Motion(StrEnum):
    """Where the short-term motion ``S_i`` comes from."""

    KLT = "klt"  # KLT tracks between consecutive frames + a robust fit
    GYRO = "gyro"  # the rotation-induced homography K R K^-1 of the integrated gyro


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
    # with an IMU (docs/CONVENTIONS.md, "Gyro in the engine")
    COMBI_PER_GYRO = "combi-per-gyro"  # Combi with the gyro's S_i
    REGKAL_PER_GYRO = "regkal-per-gyro"  # RegKal coasting on the gyro's S_i
    GYRO_SLERP = "gyro-slerp"
    GYRO_UKF = "gyro-ukf"
    GYRO_REGRESSION = "gyro-regression"  # offline only (stillpoint stabilize --imu)

    @property
    def mode(self) -> Mode:
        return Mode(
            self.value.split("-")[-1]
            if self.value.startswith("gyro-")
            else self.value.split("-")[0]
        )

    @property
    def space(self) -> Space:
        return Space.RIGID if self.value.endswith("-rig") else Space.PERSPECTIVE

    @property
    def motion(self) -> Motion:
        """The short-term motion source (the gyro-only modes use no ``S_i``)."""
        return Motion.GYRO if self.value.endswith("-gyro") else Motion.KLT

    @property
    def needs_imu(self) -> bool:
        """Whether the setting needs the feed's IMU (without samples it coasts on none)."""
        return self.motion is Motion.GYRO or self.value.startswith("gyro-")


class BorderMode(StrEnum):
    """What the output shows where the warped input has no pixels."""

    BLACK = "black"
    REPLICATE = "replicate"
    KEEP = "keep"  # pixels of the previous output persist
    MOSAIC = "mosaic"  # a registered background of the reference view fills the border


class ShortFit(StrEnum):
    """Robust estimator of the perspective short-term motion (``TrackerConfig.short_fit``)."""

    RANSAC = "ransac"
    LMEDS = "lmeds"  # the paper's (Section 5.2)


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TrackerConfig(_Frozen):
    """Feature detection and KLT tracking, at the processing resolution."""

    proc_width: int = Field(576, ge=128, le=1920, description="processing width in px (grayscale)")
    max_corners: int = Field(200, ge=8, le=2000, description="Shi-Tomasi corners per frame")
    quality_level: float = Field(0.01, gt=0.0, lt=1.0, description="Shi-Tomasi quality level")
    noise_corners: float = Field(
        5.0,
        ge=0.0,
        le=100.0,
        description="a reference corner whose Shi-Tomasi response is below this many times "
        "the reference's median response may be its noise (noise alone reaches 3-5 times "
        "it; the corners of textured views stand far above); where most of a reference's "
        "corners are, a weak corner's track counts only where it matches its reference "
        "patch (tracking.MATCH_RATIO), so texture-poor ground with sensor noise goes to "
        "the direct fallback instead of loose fits through its noise; 0 = every track "
        "counts",
    )
    min_distance: float = Field(8.0, ge=1.0, le=100.0, description="min corner spacing, proc px")
    lk_window: int = Field(21, ge=5, le=63, description="LK window side, proc px")
    lk_levels: int = Field(3, ge=0, le=6, description="LK pyramid levels above the base")
    reg_best_points: int = Field(
        100, ge=8, le=2000, description="registration keeps the best N points by LK error"
    )
    ransac_threshold: float = Field(
        3.0, gt=0.0, le=20.0, description="RANSAC reprojection threshold, proc px"
    )
    short_fit: ShortFit = Field(
        ShortFit.RANSAC,
        description="robust estimator of the perspective short-term motion: ransac "
        "(ransac_threshold; then the refit on the inlier core) or lmeds (the paper); the "
        "rigid short-term fit is least squares either way",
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
    min_ratio: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="share of a registration's tracked points that must be its inliers "
        "for it to count at all (fewer: the frame shows nothing of the reference)",
    )
    max_spread_px: float = Field(
        1.5,
        gt=0.0,
        le=100.0,
        description="a registration whose inliers lie farther than this from it (median, "
        "processing px) is no registration: the frame shows nothing of the reference "
        "(its LK tracks stay near where they start, and a loose fit through some of them "
        "would follow the prediction wherever it drifts)",
    )
    lost_after: int = Field(25, ge=1, le=100000, description="coasting frames before 'lost'")
    lost_search_every: int = Field(
        5,
        ge=1,
        le=1000,
        description="while lost, the whole re-acquisition search (every start pose, the "
        "descriptor match against the reference, the direct fallback) runs on every n-th "
        "frame, and the frames between try the prediction only; a failed direct fallback "
        "waits n frames before it is tried again, coasting too: a camera that looks "
        "elsewhere for minutes costs a few locked frames' worth a frame, not the whole "
        "search, and re-locks at most n - 1 frames after the reference view returns "
        "(1: the whole search every frame)",
    )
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


class DirectConfig(_Frozen):
    """Direct (ECC) registration: the fallback when KLT finds no registration (texture-poor
    ground, most corners covered)."""

    enabled: bool = Field(True, description="try ECC when no KLT registration is found")
    width: int = Field(576, ge=64, le=1920, description="ECC finest level width, px")
    iterations: int = Field(40, ge=5, le=500, description="ECC iterations on the finest level")
    min_cc: float = Field(
        0.8, gt=0.0, le=1.0, description="correlation coefficient a direct registration needs"
    )
    strong_cc: float = Field(
        0.97,
        gt=0.0,
        le=1.0,
        description="correlation coefficient at which a direct registration is strong "
        "(trusted over the trajectory, like a strong KLT registration)",
    )


class RollingShutterSource(StrEnum):
    """Where the per-row correction of a rolling-shutter camera comes from."""

    AUTO = "auto"  # the gyro on frames its samples cover, else the image
    GYRO = "gyro"  # the gyro only (frames it does not cover: no correction)
    IMAGE = "image"  # the image only (a mixture of homographies over row bands)
    OFF = "off"  # no correction (a global-shutter model of a rolling-shutter camera)


class RollingShutterConfig(_Frozen):
    """Per-row correction of a rolling-shutter camera (``camera.readout_s`` > 0), folded
    into the one render remap (docs/CONVENTIONS.md, "The applied map")."""

    source: RollingShutterSource = Field(
        RollingShutterSource.AUTO, description="gyro, image, auto (gyro when it covers the frame)"
    )
    bands: int = Field(10, ge=2, le=64, description="image: row bands of the homography mixture")
    points: int = Field(
        800, ge=24, le=4000, description="image: reference corners tracked for the mixture"
    )
    lk_window: int = Field(15, ge=5, le=63, description="image: LK window of those tracks, proc px")
    track_sigma_px: float = Field(
        0.3,
        gt=0.0,
        le=10.0,
        description="image: least track noise per coordinate, full-res px (the fit measures "
        "it from its residuals)",
    )
    shift_px: float = Field(
        8.0, gt=0.0, le=1e3, description="image: prior scale of a band's shift, full-res px"
    )
    linear_px: float = Field(
        1.0,
        gt=0.0,
        le=1e3,
        description="image: prior scale of a band's linear and projective terms (px they move "
        "the frame's edge)",
    )
    curvature_px: float = Field(
        1.5,
        gt=0.0,
        le=1e3,
        description="image: prior scale of the second difference of neighbouring bands, px "
        "(the wobble is smooth in time)",
    )
    min_sigma_px: float = Field(
        0.1, gt=0.0, le=10.0, description="image: floor of the robust sigma of the outlier cut"
    )
    outlier_px: float = Field(
        6.0,
        gt=0.0,
        le=1e3,
        description="image: tracks farther than this from the registration are moving objects "
        "(px at 1280 px width, scaled with the frame)",
    )


class GyroConfig(_Frozen):
    """The gyro in the engine (docs/CONVENTIONS.md, "Gyro in the engine"): the online
    calibration of the camera model and the gyro-only settings' smoothing and crop."""

    calibrate: bool = Field(
        True,
        description="estimate f, cx, cy, t_r, t_d, b_g and q_c online (the EKF) from tracks and "
        "the gyro, starting at the camera model",
    )
    freeze: bool = Field(
        False, description="keep the calibration's current estimate (stop updating it)"
    )
    lowpass_hz: float = Field(
        0.0,
        ge=0.0,
        le=1000.0,
        description="low-pass cutoff of the gyro rate before its rotations are integrated, Hz "
        "(0: off; live): for a gyro on a vibrating mount, set just above the camera's "
        "vibration (24 to 30 for 8-20 Hz: the closer, the more of the gyro's white noise it "
        "removes); each frame then waits 1.5 / cutoff s longer for its samples (50 ms at "
        "30 Hz, 62.5 at 24)",
    )
    calibrate_every: int = Field(
        3,
        ge=1,
        le=1000,
        description="one calibration update every N frame pairs (after the burst)",
    )
    calibration_burst: int = Field(
        250,
        ge=0,
        le=100_000,
        description="the first frame pairs (of a feed, or after a size change) are all "
        "calibrated while the estimate has not converged (service.engine.inertial.CONVERGED), "
        "then every calibrate_every-th: about 10 s at 25 fps from a rough start, at about 3x "
        "the engine's per-frame CPU meanwhile on a 1080p gyro feed; a live feed's frame "
        "that finds a newer one waiting takes no burst update (counted as "
        "calibration_deferred), so the burst lasts as many calibrated pairs, over more time",
    )
    calibration_tracks: int = Field(
        120, ge=8, le=2000, description="corners tracked per calibration pair"
    )
    track_sigma_px: float = Field(
        0.5, gt=0.0, le=20.0, description="calibration track noise per coordinate, full-res px"
    )
    bias_walk: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="the calibration's random walk of b_g, rad/s/sqrt(s): b_g is the apparent "
        "rotation rate the gyro misses, its bias plus the image motion of the camera's "
        "translation that no rotation-only pair can tell from it (a hovering camera's "
        "velocity over its altitude); a slower walk pushes that motion into q_c",
    )
    calibration_form: str = Field(
        "auto",
        pattern="^(auto|common|rotation|triplets)$",
        description="the calibration's measurement form (service.gyro.measurement.Constraint): "
        "auto, common (coplanarity, any translation), rotation (no parallax), triplets",
    )
    calibration_gyro_noise: float | None = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="the gyro's white noise in the calibration, rad/s/sqrt(Hz): 0 (default) "
        "takes the gyro as exact; null measures it from the samples and fits its errors in "
        "the variables (a noisy gyro otherwise pulls f low: docs/CONVENTIONS.md, 'A noisy "
        "gyro biases f low')",
    )
    zoom: float = Field(
        1.1, ge=1.0, le=4.0, description="gyro-only: output focal / input focal (the crop)"
    )
    margin_px: float = Field(
        4.0, ge=0.0, le=500.0, description="gyro-only: black-border margin of the crop, px"
    )
    slerp_alpha: float = Field(
        0.95, ge=0.0, lt=1.0, description="gyro-slerp: weight of the previous estimate"
    )
    ukf_accel_std: float = Field(
        0.5, gt=0.0, le=1e3, description="gyro-ukf: angular acceleration noise, rad/s^2"
    )
    ukf_meas_std_deg: float = Field(
        1.0, gt=0.0, le=90.0, description="gyro-ukf: orientation measurement noise, deg"
    )
    regression_alpha: float = Field(
        50.0, gt=0.0, le=1e7, description="gyro-regression: weight of the first differences"
    )
    fps: float = Field(
        25.0, gt=0.0, le=1e4, description="frame rate when frames carry no timestamps"
    )


LIVE_GYRO = ("freeze", "lowpass_hz")
"""The gyro settings a running feed takes without a rebuild (the reference stays)."""


class EngineConfig(_Frozen):
    """Everything one feed's engine needs; JSON round-trips through the service."""

    method: Method = Field(Method.COMBI_PER, description="evaluation setting to run")
    border: BorderMode = Field(BorderMode.BLACK, description="border policy of the rendered frame")
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    filter: FilterConfig = Field(default_factory=FilterConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    direct: DirectConfig = Field(default_factory=DirectConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    rolling_shutter: RollingShutterConfig = Field(default_factory=RollingShutterConfig)
    gyro: GyroConfig = Field(default_factory=GyroConfig)


__all__ = [
    "NOMINAL_FOV_DEG",
    "BorderMode",
    "CameraConfig",
    "DirectConfig",
    "EngineConfig",
    "FilterConfig",
    "GyroConfig",
    "LossConfig",
    "Method",
    "Mode",
    "Motion",
    "RollingShutterConfig",
    "RollingShutterSource",
    "Space",
    "TrackerConfig",
]
