"""fd, mpvd, fgr and ground-truth registration error against hand-computed cases."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.engine.image import proc_size
from service.engine.warps import apply_matrix
from service.quality import (
    MetricWarper,
    QualityMeter,
    StreamingMpvd,
    frame_displacement,
    grid_points,
    mpvd,
    registration_error,
    registration_error_vectors,
)
from service.sim.synthetic import SceneConfig, SyntheticClip


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> NDArray[np.uint8]:
    rng = np.random.default_rng(seed)
    img = np.asarray(
        cv2.resize(rng.uniform(0, 255, (h // 8, w // 8)).astype(np.float32), (w, h)), np.float32
    )
    img += cv2.GaussianBlur(rng.uniform(-60, 60, (h, w)).astype(np.float32), (0, 0), 1.5)
    return np.asarray(np.clip(img, 0, 255), dtype=np.uint8)


def _shift(img: np.ndarray, dx: float, dy: float) -> NDArray[np.uint8]:
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return np.asarray(cv2.warpAffine(img, m, (img.shape[1], img.shape[0])), dtype=np.uint8)


# ------------------------------------------------------------------------------------ fd
def test_fd_of_a_known_shift() -> None:
    ref = _texture()
    cur = _shift(ref, 3.0, 4.0)  # every background point moves by 5 px
    valid = np.zeros(ref.shape, bool)
    valid[4:, 3:] = True
    assert frame_displacement(ref, cur, current_valid=valid) == pytest.approx(5.0, abs=0.05)
    # reported in full-res px: images at half resolution -> twice the displacement
    scaled = frame_displacement(ref, cur, current_valid=valid, px_scale=2.0)
    assert scaled == pytest.approx(10.0, abs=0.1)
    assert frame_displacement(ref, ref) == pytest.approx(0.0, abs=1e-3)


def test_fd_median_ignores_a_minority_of_movers() -> None:
    ref = _texture(seed=1)
    cur = ref.copy()
    cur[20:80, 20:100] = _shift(ref, 6.0, 0.0)[20:80, 20:100]  # a moving patch, ~6% area
    assert frame_displacement(ref, cur) == pytest.approx(0.0, abs=0.05)


def test_fd_is_nan_without_corners() -> None:
    flat = np.full((120, 160), 100, np.uint8)
    assert math.isnan(frame_displacement(flat, flat))


# ---------------------------------------------------------------------------------- mpvd
def test_mpvd_hand_computed() -> None:
    a = np.array([[0, 10], [20, 30]], np.uint8)
    b = np.array([[5, 10], [20, 0]], np.uint8)
    assert mpvd(a, b) == pytest.approx((5 + 0 + 0 + 30) / 4)
    valid_b = np.array([[True, True], [True, False]])
    assert mpvd(a, b, None, valid_b) == pytest.approx(5 / 3)
    valid_a = np.array([[False, True], [True, True]])
    assert mpvd(a, b, valid_a, valid_b) == pytest.approx(0.0)
    assert math.isnan(mpvd(a, b, np.zeros((2, 2), bool), valid_b))
    assert mpvd(a, a) == 0.0


def test_mpvd_constant_offset_and_streaming_mean() -> None:
    base = _texture()
    base = np.asarray(np.clip(base, 0, 200), np.uint8)
    stream = StreamingMpvd()
    assert math.isnan(stream.update(base))
    assert stream.update(base) == 0.0
    assert stream.update(base + 10) == pytest.approx(10.0)
    assert stream.mean == pytest.approx(5.0)


# --------------------------------------------------------------------- warped view / meter
def test_metric_warper_translation_and_valid_mask() -> None:
    full = _texture(360, 640)
    warper = MetricWarper((640, 360), proc_width=320)
    assert warper.proc_size == (320, 180) == proc_size(640, 360, 320)
    view = warper(full, np.array([[1.0, 0.0, 40.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    # 40 full-res px -> 20 processing px of black border on the left
    assert not view.valid[:, :20].any() and view.valid[:, 21:].all()
    ref = warper(full, None).gray
    assert np.abs(view.gray[:, 30:].astype(int) - ref[:, 10:-20]).mean() < 2.0


def test_metric_warper_follows_the_pixel_centre_convention() -> None:
    """The proc-res view of (frame, W) must be the full-res output downsized: a zoom about
    the origin exposes the half-pixel offset of cv2.resize (docs/CONVENTIONS.md), which a
    plain ``diag(s, s, 1)`` conjugation gets wrong by (1 - s) / 2 * (k - 1) proc px."""
    full = np.asarray(cv2.GaussianBlur(_texture(360, 640), (0, 0), 6.0), np.uint8)  # smooth
    warper = MetricWarper((640, 360), proc_width=160)  # s = 1/4
    zoom = np.diag([2.0, 2.0, 1.0])  # input px -> output px: 2x about the top-left pixel
    # geometry: A (W p) == A W A^-1 (A p) for full-res points p, A the resize map
    a = warper.scaling.a
    p = np.array([[10.0, 20.0], [300.0, 100.0], [600.0, 340.0]])
    lhs = apply_matrix(a @ zoom, p)
    rhs = apply_matrix(warper.to_proc(zoom) @ a, p)
    assert np.abs(lhs - rhs).max() < 1e-9
    naive = np.diag([0.25, 0.25, 1.0]) @ zoom @ np.diag([4.0, 4.0, 1.0])
    assert np.abs(apply_matrix(naive @ a, p) - lhs).max() > 0.3  # what the test catches
    # pixels: the view equals the downsized full-resolution render (interpolation only)
    out = cv2.warpPerspective(full, zoom, (640, 360), flags=cv2.INTER_LINEAR)
    expected = cv2.resize(out, (160, 90), interpolation=cv2.INTER_AREA).astype(float)
    view = warper(full, zoom)
    inner = view.valid & (np.arange(160)[None, :] < 70) & (np.arange(90)[:, None] < 40)
    shifted = cv2.warpPerspective(
        warper.downsize(full), naive, (160, 90), flags=cv2.INTER_LINEAR
    ).astype(float)
    good = np.abs(view.gray.astype(float) - expected)[inner].mean()
    bad = np.abs(shifted - expected)[inner].mean()
    assert good < 0.6 * bad


def test_quality_meter_perfect_registration_beats_raw() -> None:
    cfg = SceneConfig.windy(width=384, height=216, n_frames=150, seed=2, n_cars=16)
    clip = SyntheticClip(cfg)
    ideal = QualityMeter((384, 216), proc_width=192)
    raw = QualityMeter((384, 216), proc_width=192)
    for frame, h in clip:
        ideal.update(frame, h)
        raw.update(frame, None)
    good, bad = ideal.summary(), raw.summary()
    assert good.n_frames == bad.n_frames == 150
    assert good.fd < 0.5 < bad.fd  # full-res px
    assert good.mpvd < bad.mpvd
    assert good.fgr < bad.fgr
    assert 0.0 < good.fgr < 0.2 and 0.0 < good.mpvd < 255.0


def test_quality_meter_reset_reference_restarts_fd() -> None:
    full = _texture(360, 640)
    moved = _shift(full, 10.0, 0.0)
    meter = QualityMeter((640, 360), proc_width=320)
    meter.update(full, None)
    meter.update(moved, None)
    assert meter.fd_values[-1] == pytest.approx(10.0, abs=0.2)  # full-res px
    meter.reset_reference()
    meter.update(moved, None)
    meter.update(moved, None)
    assert meter.fd_values[-2:] == pytest.approx([0.0, 0.0], abs=0.05)
    assert meter.summary().n_frames == 4


# ------------------------------------------------------------------ registration error
def _translate(dx: float, dy: float) -> NDArray[np.float64]:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def test_grid_points_are_cell_centres() -> None:
    pts = grid_points(160, 90, 16, 9)
    assert pts.shape == (144, 2)
    assert pts[0] == pytest.approx([4.5, 4.5])
    assert pts[-1] == pytest.approx([154.5, 84.5])


def test_constant_translation_error() -> None:
    rng = np.random.default_rng(0)
    truths = [_translate(*rng.uniform(-20, 20, 2)) for _ in range(100)]
    warps = [_translate(0.6, -0.8) @ h for h in truths]  # 1 px off everywhere
    s = registration_error(warps, truths, (1920, 1080), fps=25.0)
    assert s.n_frames == 100
    assert s.mean_px == pytest.approx(1.0) and s.p95_px == pytest.approx(1.0)
    assert s.max_px == pytest.approx(1.0)
    assert s.drift_px_per_min == pytest.approx(0.0, abs=1e-9)
    assert s.jitter_rms_px == pytest.approx(0.0, abs=1e-9)
    assert s.per_frame.shape == (100,)


def test_scale_error_about_the_centre_hand_computed() -> None:
    """W = scale 1.01 about the image centre c, H = identity: |e(p)| = 0.01 |p - c|."""
    w, h = 1920, 1080
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    scale = _translate(*c) @ np.diag([1.01, 1.01, 1.0]) @ _translate(*-c)
    s = registration_error([scale] * 10, [np.eye(3)] * 10, (w, h), fps=25.0)
    expected = float(np.mean(0.01 * np.linalg.norm(grid_points(w, h) - c, axis=1)))
    assert s.mean_px == pytest.approx(expected, rel=1e-9)
    assert 3.0 < expected < 7.0


def test_linear_drift_and_alternating_jitter() -> None:
    fps, n = 25.0, 1500  # one minute
    t_min = np.arange(n) / fps / 60.0
    drift = 0.5 * t_min  # 0.5 px/min along x, starting at 0
    jitter = 0.3 * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-0.3 px along y
    warps = [_translate(d, j) for d, j in zip(drift, jitter, strict=True)]
    s = registration_error(warps, [np.eye(3)] * n, (640, 360), fps=fps)
    assert s.drift_px_per_min == pytest.approx(0.5, rel=0.01)
    # 51-frame window, half-width 25 (odd): around frame i it holds 25 samples of e_i's sign
    # and 26 of the other, so slow = -e_i / 51 and |fast| = 0.3 * 52 / 51 (interior frames)
    assert s.jitter_rms_px == pytest.approx(0.3 * 52 / 51, rel=0.01)
    assert s.slow_end_px == pytest.approx(0.5 * (n - 26) / fps / 60.0, rel=0.05)


def test_error_vectors_shape_and_mismatch() -> None:
    e = registration_error_vectors([np.eye(3)] * 3, [_translate(1, 0)] * 3, (160, 90), 4, 3)
    assert e.shape == (3, 12, 2)
    assert e[..., 0] == pytest.approx(-1.0) and e[..., 1] == pytest.approx(0.0)
    with pytest.raises(ValueError):
        registration_error_vectors([np.eye(3)] * 3, [np.eye(3)] * 2, (160, 90))
