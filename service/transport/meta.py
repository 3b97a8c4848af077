"""The per-frame meta message published on ``<prefix>/meta`` (docs/WIRE.md, "Meta")."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

META_SCHEMA = "stillpoint.meta/1"
META_ENCODING = f"application/json;{META_SCHEMA}"


class CalibrationStdReport(BaseModel):
    """One standard deviation of each calibration estimate (same units as the estimate)."""

    f_px: float
    cx_px: float
    cy_px: float
    readout_s: float
    delay_s: float
    gyro_bias: tuple[float, float, float] = Field(..., description="rad/s per gyro axis")
    rot_deg: tuple[float, float, float] = Field(
        ..., description="camera-gyro rotation q_c, degrees per axis"
    )


class CalibrationReport(BaseModel):
    """The online camera-gyro calibration (docs/CONVENTIONS.md, "Camera model"): the current
    estimate of f, c_x, c_y, t_r, t_d, b_g, q_c and their uncertainties."""

    f_px: float = Field(..., description="focal length f, full-res px")
    cx_px: float = Field(..., description="principal point c_x, full-res px")
    cy_px: float = Field(..., description="principal point c_y, full-res px")
    readout_s: float = Field(..., description="rolling-shutter readout t_r, s")
    delay_s: float = Field(..., description="gyro delay t_d, s (gyro clock minus frame ts)")
    gyro_bias: tuple[float, float, float] = Field(..., description="gyro bias b_g, rad/s")
    cam_from_gyro: tuple[float, float, float, float] = Field(
        ..., description="camera-gyro rotation q_c, quaternion (x, y, z, w)"
    )
    std: CalibrationStdReport
    updates: int = Field(..., description="accepted calibration updates")
    frozen: bool = Field(..., description="the estimate is frozen (engine.gyro.freeze)")
    gyro_noise: float | None = Field(
        None,
        description="the gyro's white noise density measured from its samples, "
        "rad/s/sqrt(Hz) (null until measured); engine.gyro.calibration_gyro_noise",
    )


class FrameMeta(BaseModel):
    """One JSON object per processed frame. Units: px, ms, seconds since the Unix epoch.

    warp: (3, 3) row-major, maps input full-resolution px to output px.
    corners: (4, 2) displacement (dx, dy) of the input corners TL, TR, BR, BL under warp.
    """

    # Readers ignore fields they do not know, so the schema can grow compatibly.
    model_config = ConfigDict(extra="ignore")

    schema_: str = Field(META_SCHEMA, alias="schema")
    feed: str
    index: int = Field(..., description="frames processed by this feed so far, from 0")
    source_index: int | None = Field(None, description="index from the frame's attachment")
    source_ts: float | None = Field(None, description="timestamp from the frame's attachment")
    received_ts: float = Field(..., description="when the service received the frame")
    width: int
    height: int
    warp: list[list[float]]
    corners: list[list[float]]
    correction_px: float = Field(..., description="mean corner displacement, px")
    lock: str
    registration_ok: bool
    reference_reset: bool
    estimator: str = Field("none", description="registration estimator: klt, direct, none")
    reference_index: int | None = None
    short_tracked: int = 0
    short_inliers: int = 0
    reg_tracked: int = 0
    reg_inliers: int = 0
    engine_ms: float = Field(..., description="Stabilizer.process wall time, ms")
    latency_ms: float = Field(..., description="receive -> publish inside the service, ms")
    mpvd: float | None = Field(None, description="running mean pixel value difference")
    gyro: bool = Field(False, description="the IMU covered this frame: gyro rows and motion")
    calibration: CalibrationReport | None = Field(
        None, description="the online camera-gyro calibration (null without IMU)"
    )
    worker: str | None = Field(
        None, description="the cluster worker that processed the frame (absent: one process)"
    )

    def to_json_bytes(self) -> bytes:
        return self.model_dump_json(by_alias=True).encode()

    @classmethod
    def from_json_bytes(cls, data: bytes) -> FrameMeta:
        return cls.model_validate_json(data)
