"""The per-feed camera model (docs/CONVENTIONS.md, "Camera model"): one model for the
engine (``service.engine.config`` re-exports it as ``EngineConfig.camera``) and the gyro
system (``service.gyro.camera.CameraModel`` is it at a frame size). It lives outside both
packages so that either can import it without the other.
"""

from __future__ import annotations

import math
from typing import Annotated, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

QuatPart = Annotated[float, Field(ge=-1.0, le=1.0)]  # a unit quaternion's component
LensCoef = Annotated[float, Field(ge=-10.0, le=10.0)]  # beyond any real lens of this model
Rate = Annotated[float, Field(ge=-35.0, le=35.0)]  # rad/s: a MEMS gyro's range (2000 deg/s)
Dimension = Annotated[int, Field(ge=1, le=16384)]  # px: a frame's width or height

NOMINAL_FOV_DEG = 60.0
"""The one default horizontal field of view of a camera whose focal length is not set."""
MAX_GYRO_DELAY_S = 2.0
"""The largest gyro delay ``|t_d|`` a camera model takes, s."""


CALIBRATED_FIELDS = (
    "focal_px",
    "fov_deg",
    "cx",
    "cy",
    "readout_s",
    "gyro_delay_s",
    "gyro_bias",
    "cam_from_gyro",
    "size",
)
"""The fields of :class:`CameraConfig` whose uncertainties :class:`CalibrationPrior`
describes, and the frame size the pixel values among them are given at."""


class CalibrationPrior(BaseModel):
    """How well the calibrated values of a camera model are known: one standard deviation
    each, as the online calibration reported them when they were adopted (``POST
    /feeds/{id}/calibration``). A restarted or moved feed's calibration starts from them
    (above small floors, and without the rough start's warm-up) instead of a rough start's
    uncertainties. A feed PATCH that changes a calibrated value without giving these
    clears them (they described other values)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    f_px: float = Field(..., gt=0.0, le=1e5, description="focal length, px")
    c_px: float = Field(..., gt=0.0, le=1e4, description="principal point (the larger axis), px")
    readout_s: float = Field(..., gt=0.0, le=0.2, description="readout time t_r, s")
    delay_s: float = Field(..., gt=0.0, le=MAX_GYRO_DELAY_S, description="gyro delay t_d, s")
    bias: float = Field(..., gt=0.0, le=35.0, description="gyro bias (the largest axis), rad/s")
    rot_deg: float = Field(
        ..., gt=0.0, le=90.0, description="camera-gyro rotation q_c (the largest axis), degrees"
    )

    @classmethod
    def of_std(
        cls,
        *,
        f_px: float,
        c_px: tuple[float, float],
        readout_s: float,
        delay_s: float,
        bias: tuple[float, float, float],
        rot_deg: tuple[float, float, float],
    ) -> CalibrationPrior:
        """From a calibration's standard deviations (per axis where it has axes): the
        larger axis of each, above a tiny floor (a prior is positive). ValueError beyond
        the fields' bounds."""
        tiny = 1e-9
        return cls(
            f_px=max(f_px, tiny),
            c_px=max(*c_px, tiny),
            readout_s=max(readout_s, tiny),
            delay_s=max(delay_s, tiny),
            bias=max(*bias, tiny),
            rot_deg=max(*rot_deg, tiny),
        )


class CameraConfig(BaseModel):
    """The feed's camera, the one camera model of the engine and the gyro system, at the
    feed's full resolution (docs/CONVENTIONS.md, "Camera model"): pinhole intrinsics,
    OpenCV lens distortion, the rolling-shutter readout and the camera-gyro calibration.
    The frame size is learned from the first frame; ``service.gyro.CameraModel`` is this
    model at a size.

    With a lens (any non-zero distortion coefficient) the estimators and filters work in
    undistorted (ideal) coordinates and the output is the undistorted, stabilized view,
    rendered in one remap. With ``readout_s`` > 0 every row is corrected to the frame's
    middle-row pose in the same remap: from the gyro when the feed has an IMU, else from
    the image (``EngineConfig.rolling_shutter``). Units: px, s, rad/s.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    focal_px: float | None = Field(
        None, gt=0.0, le=1e6, description="focal length in full-res px; None: from fov_deg"
    )
    fov_deg: float = Field(
        NOMINAL_FOV_DEG,
        gt=1.0,
        lt=179.0,
        description="nominal horizontal field of view, degrees (used only without focal_px)",
    )
    cx: float | None = Field(None, description="principal point x, px; None: image centre")
    cy: float | None = Field(None, description="principal point y, px; None: image centre")
    distortion: tuple[LensCoef, LensCoef, LensCoef, LensCoef, LensCoef] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        description="OpenCV distortion coefficients (k1, k2, p1, p2, k3); zeros: no lens",
    )
    readout_s: float = Field(
        0.0,
        ge=0.0,
        le=0.2,
        description="rolling-shutter readout time t_r, s: row 0 to row h; 0 = global shutter",
    )
    gyro_delay_s: float = Field(
        0.0,
        ge=-MAX_GYRO_DELAY_S,
        le=MAX_GYRO_DELAY_S,
        description="t_d, s: gyro-clock time of row 0 minus the frame's timestamp",
    )
    gyro_bias: tuple[Rate, Rate, Rate] = Field(
        (0.0, 0.0, 0.0), description="gyro bias b_g, rad/s, gyro axes (subtracted from readings)"
    )
    cam_from_gyro: tuple[QuatPart, QuatPart, QuatPart, QuatPart] = Field(
        (0.0, 0.0, 0.0, 1.0),
        description=(
            "rotation q_c, v_cam = R_cg v_gyro, unit quaternion (x, y, z, w); normalised on"
            " input, so each component lies in [-1, 1] and at least one has |q| >= 0.5"
            " (true of every unit quaternion)"
        ),
        # the schema states the whole rule: not every component inside (-0.5, 0.5)
        json_schema_extra={
            "not": {"items": {"type": "number", "exclusiveMinimum": -0.5, "exclusiveMaximum": 0.5}}
        },
    )

    size: tuple[Dimension, Dimension] | None = Field(
        None,
        description="frame size (w, h) px at which focal_px, cx and cy are given: frames of "
        "another size scale them (a stream scaled from the same sensor), as lens profiles "
        "do; null: they are at whatever size the frames come",
    )
    calibration_std: CalibrationPrior | None = Field(
        None,
        description="uncertainties of the calibrated values (f, c, t_r, t_d, b_g, q_c) when "
        "they came from the online calibration; null: a rough start",
    )

    @field_validator("distortion", "gyro_bias")
    @classmethod
    def _finite(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("non-finite value")
        return v

    @field_validator("cam_from_gyro")
    @classmethod
    def _unit_quaternion(
        cls, q: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        a = np.asarray(q, dtype=np.float64)
        if float(np.max(np.abs(a))) < 0.5:
            raise ValueError("cam_from_gyro: a unit quaternion has a component with |q| >= 0.5")
        n = float(np.linalg.norm(a))
        a = a / n
        if a[3] < 0.0:  # canonical sign: w >= 0
            a = -a
        return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))

    @model_validator(mode="after")
    def _principal_point_finite(self) -> Self:
        for v in (self.cx, self.cy):
            if v is not None and not math.isfinite(v):
                raise ValueError("principal point must be finite")
        return self

    @property
    def has_lens(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    @property
    def rolling(self) -> bool:
        """Whether the sensor has a rolling shutter (``readout_s`` > 0)."""
        return self.readout_s > 0.0

    def at(self, width: int, height: int) -> CameraConfig:
        """This model for frames of (width, height) px: with a ``size`` that differs,
        ``focal_px`` scaled by the width ratio, ``cx`` and ``cy`` by the width and height
        ratios about pixel centres (``x -> (x + 0.5) s - 0.5``), the uncertainties of
        ``calibration_std`` in px with them, and ``size`` set to the new one; otherwise
        itself. Distortion (in normalised coordinates), readout and gyro values do not
        depend on the size. A crop (another aspect ratio) is scaled the same way: the
        model cannot tell it from a scaled stream."""
        if self.size is None or self.size == (width, height):
            return self
        sx, sy = width / self.size[0], height / self.size[1]
        update: dict[str, object] = {"size": (width, height)}
        if self.focal_px is not None:
            update["focal_px"] = self.focal_px * sx
        if self.cx is not None:
            update["cx"] = (self.cx + 0.5) * sx - 0.5
        if self.cy is not None:
            update["cy"] = (self.cy + 0.5) * sy - 0.5
        if self.calibration_std is not None:
            sd = self.calibration_std
            update["calibration_std"] = sd.model_copy(
                update={"f_px": sd.f_px * sx, "c_px": sd.c_px * max(sx, sy)}
            )
        return self.model_copy(update=update)

    def focal(self, width: int) -> float:
        """Focal length, px, for frames ``width`` px wide: ``focal_px`` (scaled from
        ``size``), else from ``fov_deg``."""
        if self.focal_px is not None:
            return self.focal_px * (1.0 if self.size is None else width / self.size[0])
        return (width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    def matrix(self, width: int, height: int) -> NDArray[np.float64]:
        """(3, 3) K for a (width, height) frame: focal (or from fov_deg), principal point
        (or the image centre ``((W - 1) / 2, (H - 1) / 2)``), scaled from ``size`` (:meth:`at`)."""
        cam = self.at(width, height)
        f = cam.focal(width)
        cx = (width - 1) / 2.0 if cam.cx is None else cam.cx
        cy = (height - 1) / 2.0 if cam.cy is None else cam.cy
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
