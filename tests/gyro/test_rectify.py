"""Rolling-shutter rectification: a rendered wobbly frame comes back with straight lines;
the coarse map matches the dense one; no IMU = the frame unchanged."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer
from service.gyro.motion import RowRotations, row_rotations
from service.gyro.rectify import Rectifier, RectifyConfig

W, H, F = 640, 360, 500.0
LINES_X = np.arange(60, 600, 60)


def _camera(distortion: bool) -> CameraModel:
    d = (-0.15, 0.03, 0.0005, -0.0003, 0.0) if distortion else (0.0,) * 5
    return CameraModel(width=W, height=H, focal_px=F, distortion=d, readout_s=0.03)


def _wobble(ys: np.ndarray) -> np.ndarray:
    """Row-y camera -> mid-row camera: a 20 Hz yaw/roll vibration sampled by a 30 ms readout
    (0.6 of a period over the frame), 0.015 rad amplitude (7.5 px at f = 500)."""
    phase = 2 * np.pi * 20.0 * 0.03 * (ys / H - 0.5)
    ang = 0.015 * (np.sin(phase + 0.4) - np.sin(0.4))
    rv = np.stack([0.2 * ang, ang, 0.3 * ang], axis=1)
    return np.asarray(Rotation.from_rotvec(rv).as_matrix())


def _scene() -> np.ndarray:
    """Global-shutter undistorted view at the mid-row pose: dark vertical lines on white."""
    img = np.full((H, W), 235, np.uint8)
    for x in LINES_X:
        cv2.line(img, (int(x), -10), (int(x), H + 10), 20, 3, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def _render_rs(cam: CameraModel) -> np.ndarray:
    """Each RS pixel (row y) sees the scene through its own pose: scene px = K M(y) d_row."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
    d_row = cam.normalize(pts)
    m = _wobble(pts[:, 1])
    d_mid = np.einsum("nij,nj->ni", m, d_row)
    p = d_mid[:, :2] / d_mid[:, 2:3] * F + np.array(cam.principal_point)
    mx = p[:, 0].reshape(H, W).astype(np.float32)
    my = p[:, 1].reshape(H, W).astype(np.float32)
    return np.asarray(cv2.remap(_scene(), mx, my, cv2.INTER_CUBIC, borderValue=235))


def _line_residual(img: np.ndarray) -> float:
    """rms distance (px) of each line's per-row darkness centroid from its best straight line."""
    dark = 255.0 - img.astype(np.float64)
    res = []
    rows = np.arange(20, H - 20)
    for x0 in LINES_X:
        cents = []
        for y in rows:
            xs = np.arange(int(x0) - 14, int(x0) + 15)
            wgt = np.clip(dark[y, xs] - 40.0, 0.0, None)
            cents.append(np.sum(wgt * xs) / np.sum(wgt))
        pts = np.stack([np.asarray(cents), rows.astype(np.float64)], axis=1)
        a = np.polyfit(pts[:, 1], pts[:, 0], 1)
        res.append(pts[:, 0] - np.polyval(a, pts[:, 1]))
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


@pytest.mark.parametrize("distortion", [False, True])
def test_rectification_straightens_lines(distortion: bool) -> None:
    cam = _camera(distortion)
    rs = _render_rs(cam)
    ys = np.linspace(0, H - 1, 33)
    rows = RowRotations(ys, _wobble(ys))
    rect = Rectifier(cam, RectifyConfig(grid_step=16))
    out = rect.warp(rs, rows)
    # the same one-pass warp without the per-row rotations: lens undistortion only
    undistorted = rect.warp(rs, RowRotations.identity(H))
    before = _line_residual(undistorted)
    after = _line_residual(out)
    # The wobble bends lines by up to 7.5 px (about 1.7 px rms around a straight fit); after
    # rectification what is left is the centroid noise of a 3 px anti-aliased line
    # resampled twice (a few hundredths of a px) plus the band interpolation of the
    # rotation (< 0.01 px) and the coarse map (< 0.02 px at step 16).
    assert before > 1.0
    print(f"line residual before {before:.3f} px, after {after:.3f} px")
    assert after < 0.1, (before, after)
    scene = _scene()
    interior = (slice(30, H - 30), slice(30, W - 30))
    diff = np.abs(out[interior].astype(int) - scene[interior].astype(int))
    assert diff.mean() < 3.0


def test_coarse_map_matches_dense() -> None:
    cam = CameraModel(
        width=1280,
        height=720,
        focal_px=900.0,
        distortion=(-0.2, 0.05, 0.0, 0.0, 0.0),
        readout_s=0.03,
    )
    ys = np.linspace(0, 719, 33)
    rows = RowRotations(ys, _wobble(ys * H / 720))
    stab = Rotation.from_rotvec([0.01, -0.008, 0.004])
    rect = Rectifier(cam, RectifyConfig(grid_step=32, zoom=1.1))
    full, _ = rect.maps(rows, stab)
    yy, xx = np.mgrid[0:720:9, 0:1280:9]
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    dense = rect.source_points(pts, rows, stab)
    err = np.abs(full[yy.ravel(), xx.ravel()] - dense).max()
    # bilinear interpolation of a smooth map: step^2 / 8 x its second derivative
    assert err < 0.15, err


def test_no_imu_leaves_the_frame_unchanged() -> None:
    cam = CameraModel(width=W, height=H, focal_px=F)
    assert row_rotations(ImuBuffer(), cam, 1.0) is None
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    out = Rectifier(cam).warp(frame, RowRotations.identity(H))
    assert np.array_equal(out, frame)


def test_strips_and_bgra_are_bit_identical_to_one_whole_remap() -> None:
    cam = CameraModel(
        width=W, height=H, focal_px=F, distortion=(-0.15, 0.03, 0.0, 0.0, 0.0), readout_s=0.03
    )
    ys = np.linspace(0, H - 1, 17)
    rows = RowRotations(ys, _wobble(ys))
    stab = Rotation.from_rotvec([0.004, -0.003, 0.002])
    rng = np.random.default_rng(2)
    frame = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    ref = Rectifier(cam, RectifyConfig(zoom=1.05, strip_rows=0, four_channel=False))
    m1, _ = ref.maps(rows, stab)
    want = cv2.remap(frame, m1, None, cv2.INTER_LINEAR)
    for strip_rows in (0, 64, 100, 256):
        for four in (True, False):
            rect = Rectifier(
                cam, RectifyConfig(zoom=1.05, strip_rows=strip_rows, four_channel=four)
            )
            assert np.array_equal(rect.warp(frame, rows, stab), want), (strip_rows, four)
    gray = np.ascontiguousarray(frame[:, :, 1])
    got = Rectifier(cam, RectifyConfig(zoom=1.05)).warp(gray, rows, stab)
    assert np.array_equal(got, cv2.remap(gray, m1, None, cv2.INTER_LINEAR))
