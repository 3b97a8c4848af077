"""The per-frame meta message of a feed, as a pure function of what the worker knows."""

from __future__ import annotations

import numpy as np

from service.camera_model import CalibrationPrior, CameraConfig
from service.engine.result import FrameResult
from service.gyro.calibration import CalibrationEstimate
from service.transport import CalibrationReport, CalibrationStdReport, FrameMeta, Message
from service.transport.wire import DecodedFrame


def correction_px(result: FrameResult) -> float:
    """Mean displacement (px) of the frame corners under the applied warp."""
    return float(np.mean(np.linalg.norm(result.corners, axis=1)))


def _triple(v: object) -> tuple[float, float, float]:
    a, b, c = (float(x) for x in np.asarray(v, dtype=np.float64).reshape(3))
    return a, b, c


def calibration_report(est: CalibrationEstimate | None) -> CalibrationReport | None:
    """The wire / stats form of the engine's calibration estimate (None stays None)."""
    if est is None:
        return None
    cam, sd = est.camera, est.std
    cx, cy = cam.principal_point
    x, y, z, w = (float(v) for v in cam.cam_from_gyro)
    return CalibrationReport(
        f_px=float(cam.f),
        cx_px=float(cx),
        cy_px=float(cy),
        readout_s=float(cam.readout_s),
        delay_s=float(cam.gyro_delay_s),
        gyro_bias=_triple(cam.gyro_bias),
        cam_from_gyro=(x, y, z, w),
        std=CalibrationStdReport(
            f_px=float(sd.f_px),
            cx_px=float(sd.cx_px),
            cy_px=float(sd.cy_px),
            readout_s=float(sd.readout_s),
            delay_s=float(sd.delay_s),
            gyro_bias=_triple(sd.bias),
            rot_deg=_triple(sd.rot_deg),
        ),
        updates=int(est.updates),
        frozen=bool(est.frozen),
        gyro_noise=None if est.gyro_noise is None else float(est.gyro_noise),
    )


def adopted_camera(
    camera: CameraConfig, cal: CalibrationReport, size: tuple[int, int] | None
) -> CameraConfig:
    """``camera`` with the calibrated quantities of ``cal`` (focal, principal point,
    readout, gyro delay, bias, camera-gyro rotation) and their uncertainties
    (``calibration_std``: the next calibration starts from them), at the frame ``size``
    (w, h) they were estimated at (None: unknown, left as it was); the lens and the field
    of view stay.
    Validated as a new model (ValueError when an estimate is outside the model's bounds)."""
    sd = cal.std
    update = {
        "focal_px": cal.f_px,
        "cx": cal.cx_px,
        "cy": cal.cy_px,
        "readout_s": cal.readout_s,
        "gyro_delay_s": cal.delay_s,
        "gyro_bias": cal.gyro_bias,
        "cam_from_gyro": cal.cam_from_gyro,
        **({"size": size} if size is not None else {}),
        "calibration_std": CalibrationPrior.of_std(
            f_px=sd.f_px,
            c_px=(sd.cx_px, sd.cy_px),
            readout_s=sd.readout_s,
            delay_s=sd.delay_s,
            bias=sd.gyro_bias,
            rot_deg=sd.rot_deg,
        ),
    }
    return CameraConfig.model_validate({**camera.model_dump(mode="json"), **update})


def build_meta(
    *,
    feed: str,
    index: int,
    result: FrameResult,
    frame: DecodedFrame,
    message: Message,
    reference_index: int | None,
    engine_ms: float,
    latency_ms: float,
    mpvd: float | None,
    gyro: bool = False,
    calibration: CalibrationReport | None = None,
    worker: str | None = None,
) -> FrameMeta:
    """The meta of docs/WIRE.md for processed frame number ``index`` of ``feed``.

    result: the engine's result; frame: the decoded input (its attachment gives the source
    index and timestamp); message: the received sample (reception time); reference_index:
    the engine's reference frame (None before it has one); engine_ms: engine time of this
    frame; latency_ms: receive -> publish; mpvd: the feed's running mpvd, or None;
    gyro: the IMU covered the frame; calibration: the online calibration, or None; worker:
    the cluster worker that processed it (None in a single process).
    """
    fields: dict[str, object] = {
        **result.scalars(),
        # the meta's index counts the feed's processed frames, not the engine's
        "feed": feed,
        "index": index,
        "source_index": frame.header.index,
        "source_ts": frame.header.ts,
        "received_ts": message.received,
        "width": frame.width,
        "height": frame.height,
        "warp": result.warp.tolist(),
        "corners": result.corners.tolist(),
        "correction_px": correction_px(result),
        "reference_index": reference_index,
        "engine_ms": engine_ms,
        "latency_ms": latency_ms,
        "mpvd": mpvd,
        "gyro": gyro,
        "calibration": calibration,
    }
    if worker is not None:
        fields["worker"] = worker
    return FrameMeta.model_validate(fields)
