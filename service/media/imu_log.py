"""Recorded IMU logs and frame timestamps for the offline CLI (``stillpoint stabilize --imu``).

An IMU log is a text table, one sample per line: ``t, gx, gy, gz[, ax, ay, az]``, comma-
or whitespace-separated, ``#`` comments and one non-numeric header line allowed. ``t`` is
the gyro clock (seconds, or nanoseconds with ``time_scale=1e-9``: EuRoC's ``imu0`` files);
gyro in rad/s and accelerometer in m/s^2, IMU axes (docs/CONVENTIONS.md, "Gyro, rolling
shutter and 3D rotation"). A timestamps file holds one frame time per line (first column,
the same clock unit; further columns, e.g. EuRoC's ``cam0/data.csv`` file names, are
ignored), in frame order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.arrays import F64
from service.gyro.imu import ImuBatch


class ImuLogError(ValueError):
    """The file is not a table of IMU samples or timestamps."""


def _table(path: Path, min_cols: int, max_cols: int | None = None) -> F64:
    rows: list[list[float]] = []
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as exc:  # a video or a binary log given by mistake
        raise ImuLogError(f"{path}: not a text table (byte {exc.start} is not text)") from None
    for n, line in enumerate(text.splitlines()):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.replace(",", " ").split()[:max_cols]
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            if rows or n > 1:  # only a header line may be non-numeric
                raise ImuLogError(f"{path}: line {n + 1} is not numeric") from None
    if not rows:
        raise ImuLogError(f"{path}: no samples")
    width = min(len(r) for r in rows)
    if width < min_cols:
        raise ImuLogError(f"{path}: need {min_cols} columns, found {width}")
    return np.asarray([r[:width] for r in rows], dtype=np.float64)


def read_imu_log(path: Path, time_scale: float = 1.0, t0: float = 0.0) -> ImuBatch:
    """The samples of an IMU log as one batch; times ``t * time_scale - t0`` s."""
    a = _table(path, 4)
    accel = a[:, 4:7] if a.shape[1] >= 7 else None
    return ImuBatch(a[:, 0] * time_scale - t0, a[:, 1:4], accel)


def read_timestamps(path: Path, time_scale: float = 1.0, t0: float = 0.0) -> F64:
    """(N,) frame timestamps ``t * time_scale - t0`` s, in frame order."""
    return np.asarray(_table(path, 1, max_cols=1)[:, 0] * time_scale - t0, dtype=np.float64)
