"""Rolling shutter without an IMU (service/engine/rowbands.py): the row-band mixture
recovers a known wobble from correspondences, moving objects do not bias it, and on the
simulator's rolling-shutter clip the engine with the camera's readout given lands well
below the single-homography error."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.arrays import F64
from service.engine import EngineConfig, Method, Stabilizer, rowbands
from service.engine.config import RollingShutterConfig
from service.engine.geometry import Scaling
from service.engine.rowbands import (
    N_PARAMS,
    BandFit,
    ImageShutter,
    ReferenceShape,
    _gram,
    _point_blocks,
    band_weights,
    fit_bands,
    perturbation,
    to_pixels,
)
from service.engine.warps import apply_matrix
from service.evaluation.stress import camera_config
from service.quality.registration import grid_points
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H = 1280, 720
BASE = np.array([[1.0, 0.002, 4.0], [-0.002, 1.0, -3.0], [0.0, 0.0, 1.0]])


def wobble(y: F64) -> F64:
    """(N, 8) a smooth per-row perturbation: shifts of ~2 px varying along the rows."""
    t = (np.asarray(y) - (H - 1) / 2.0) / H
    d = np.zeros((len(t), 8))
    scale = W / 2.0
    d[:, 2] = 2.0 * (np.sin(5.0 * t) - np.sin(5.0 * t).mean()) / scale
    d[:, 5] = 1.5 * (np.cos(4.0 * t) - np.cos(4.0 * t).mean()) / scale
    return d


def correspondences(n: int, seed: int, noise: float) -> tuple[F64, F64]:
    rng = np.random.default_rng(seed)
    src = np.column_stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)])
    m = to_pixels(perturbation(wobble(src[:, 1])), np.array([(W - 1) / 2, (H - 1) / 2]), W / 2)
    hom = np.einsum("ij,njk,nk->ni", BASE, m, np.column_stack([src, np.ones(n)]))
    dst = hom[:, :2] / hom[:, 2:3] + rng.normal(0.0, noise, (n, 2))
    return src, dst


def _wobble_errors(fit: BandFit | None) -> tuple[F64, F64]:
    """Over a grid: the distance (px) of the fitted row maps from the true ones, and of no
    correction (the single homography) from the true ones."""
    assert fit is not None
    probe = grid_points(W, H)
    m_true = to_pixels(perturbation(wobble(probe[:, 1])), fit.centre, fit.scale)
    m_fit = fit.row_maps(H).at(probe[:, 1])
    ones = np.column_stack([probe, np.ones(len(probe))])
    p_true = np.einsum("nij,nj->ni", m_true, ones)
    p_fit = np.einsum("nij,nj->ni", m_fit, ones)
    true = p_true[:, :2] / p_true[:, 2:]
    err = np.linalg.norm(true - p_fit[:, :2] / p_fit[:, 2:], axis=1)
    return err, np.linalg.norm(true - probe, axis=1)


def _wobble_error(fit: BandFit | None) -> float:
    return float(_wobble_errors(fit)[0].mean())


def test_mixture_recovers_a_known_wobble() -> None:
    src, dst = correspondences(800, 0, 0.2)
    # a fifth of the tracks on moving objects, 10-40 px off
    rng = np.random.default_rng(1)
    bad = rng.random(len(src)) < 0.2
    dst[bad] += rng.uniform(10, 40, (int(bad.sum()), 2)) * rng.choice([-1, 1], (int(bad.sum()), 2))
    fit = fit_bands(src, dst, src[:, 1], BASE, (W, H), RollingShutterConfig())
    assert fit is not None
    err, single = _wobble_errors(fit)
    # the wobble is ~2 px; noise 0.2 px over 800 tracks: the fit is within a tenth of it
    assert single.mean() > 1.0
    assert err.mean() < 0.1 * single.mean()
    assert fit.inliers < len(src) - 0.9 * bad.sum()  # the moving objects were cut


def test_noisy_tracks_are_weighed_by_their_measured_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tracks in low light are noisier than ``track_sigma_px`` (0.3 px): weighed as if they
    were that good, the fit follows their noise. Measured from the fit's residuals, the
    noise sets the balance with the prior, as a fit told the true noise does (300 tracks,
    5 draws each: 1.2 px noise 0.237 px error, 0.336 px with the fixed 0.3; 2 px: 0.32
    against 0.54)."""
    cfg = RollingShutterConfig()
    measured, told, fixed = [], [], []
    for seed in range(5):
        src, dst = correspondences(300, seed, 1.2)
        measured.append(_wobble_error(fit_bands(src, dst, src[:, 1], BASE, (W, H), cfg)))
        true_cfg = RollingShutterConfig(track_sigma_px=1.2)
        told.append(_wobble_error(fit_bands(src, dst, src[:, 1], BASE, (W, H), true_cfg)))
        with monkeypatch.context() as m:  # the noise never measured: the floor alone
            m.setattr(rowbands, "RAYLEIGH_MEDIAN", np.inf)
            fixed.append(_wobble_error(fit_bands(src, dst, src[:, 1], BASE, (W, H), cfg)))
    assert np.mean(measured) <= 1.05 * np.mean(told), (measured, told)
    assert np.mean(measured) <= 0.8 * np.mean(fixed), (measured, fixed)


@pytest.mark.parametrize("size", [(1920, 1080), (640, 360), (854, 480), (1280, 722)])
def test_the_reference_shape_at_another_resolution_is_the_same_shape(
    size: tuple[int, int],
) -> None:
    """A reference's shape carried to frames of another resolution (the same view through
    a camera's scaler ``s``, pixel-centre exact) maps every point as the original does,
    seen through ``s``: ``post'(s p) = s post(p)`` (measured within 1e-4 px; carried
    unscaled, 1.8-4.5 px off, and 0.024 px for 2 more rows), also for scalings that are
    not uniform (854x480, 1280x722)."""
    src, dst = correspondences(800, 0, 0.05)
    fit = fit_bands(src, dst, src[:, 1], BASE, (W, H), RollingShutterConfig(), gauge=False)
    assert fit is not None
    shape = ReferenceShape((W, H))
    reg = np.array([[1.0, 0.01, 3.0], [0.0, 1.004, -2.0], [0.0, 0.0, 1.0]])  # skew, stretch
    for _ in range(3):
        shape.add(fit, reg)
    s = np.asarray(np.linalg.inv(Scaling(size, (W, H)).a), np.float64)  # (W, H) px -> size px
    before, after = shape.post(), shape.rescaled(s, size).post()
    assert before is not None and after is not None
    p = grid_points(W, H)
    q = apply_matrix(s, p)
    want = apply_matrix(s, before.apply(p))
    err = np.linalg.norm(after.apply(q) - want, axis=1)
    moved = np.linalg.norm(before.apply(p) - p, axis=1)
    assert moved.mean() * size[0] / W > 1.0  # the shape moves points by px
    assert err.max() < 0.002 * size[0] / W, err.max()


def test_rows_from_the_image_do_not_adopt_a_shutter_that_fitted_none() -> None:
    """A shutter that fits rows cannot go on with one that only kept the reference's
    linear shape (rows corrected by the gyro): it has no reference corners to track, so
    the engine starts a new reference instead."""
    cfg = RollingShutterConfig()
    old, new = Scaling((W, H), (576, 324)), Scaling((1920, 1080), (576, 324))
    s = new.a_inv @ old.a
    linear_only = ImageShutter(cfg, old, None, rows=False)
    assert not ImageShutter(cfg, new, None).adopt(linear_only, s)
    assert not ImageShutter(cfg, new, None, rows=False).adopt(ImageShutter(cfg, old, None), s)
    assert ImageShutter(cfg, new, None, rows=False).adopt(linear_only, s)


def single_homography_bound(clip: SyntheticClip, frames: range) -> float:
    """Mean over frames of the best single homography's error against the truth."""
    gx, gy = np.meshgrid(np.linspace(0, clip.config.width - 1, 33), np.linspace(0, H - 1, 19))
    dense = np.column_stack([gx.ravel(), gy.ravel()])
    out = []
    for i in frames:
        truth = clip.true_points(i, dense)
        m, _ = cv2.findHomography(dense, truth, 0)
        out.append(float(np.linalg.norm(apply_matrix(m, dense) - truth, axis=1).mean()))
    return float(np.mean(out))


@pytest.mark.slow
def test_image_only_rolling_shutter_beats_one_homography_per_frame() -> None:
    """The simulator's rolling-shutter preset (30 ms readout, 2-4 px vibration at 8-20 Hz,
    720p), 120 frames: reglpos-per with the readout given vs the best single homography
    per frame (a bound no per-frame homography can beat) and vs the engine without it."""
    clip = SyntheticClip(SceneConfig.rolling_shutter())
    pts = grid_points(W, H)
    cam = camera_config(clip.calibration)
    stabs = {
        "image": Stabilizer(EngineConfig(method=Method.REGLPOS_PER, camera=cam)),
        "plain": Stabilizer(EngineConfig(method=Method.REGLPOS_PER)),
    }
    err: dict[str, list[float]] = {k: [] for k in stabs}
    n = 120
    for i in range(n):
        frame = clip.frame(i)
        truth = clip.true_points(i, pts)
        for k, stab in stabs.items():
            res = stab.process(frame, render=False)
            err[k].append(float(np.linalg.norm(res.map_points(pts) - truth, axis=1).mean()))
    bound = single_homography_bound(clip, range(1, n, 4))
    image, plain = np.mean(err["image"][1:]), np.mean(err["plain"][1:])
    assert stabs["image"].counters.rolling_fits >= n - 5
    assert plain > bound  # the plain engine registers to the reference's own wobble
    assert image < 0.8 * bound < plain


def test_the_gram_of_the_band_rows_equals_the_dense_product() -> None:
    """``_gram`` sums the per-point 8x8 blocks (their upper triangles, the band pairs k <= l)
    without forming the (2N, 8K) rows."""
    rng = np.random.default_rng(3)
    n, k = 300, 10
    centres = np.linspace(0.0, 1079.0, k)
    wts = band_weights(rng.uniform(0.0, 1079.0, n), centres)
    jb = rng.normal(size=(n, 2, N_PARAMS))
    a = (wts[:, None, :, None] * jb[:, :, None, :]).reshape(-1, k * N_PARAMS)
    got = _gram(wts, _point_blocks(jb), chunk=64)
    np.testing.assert_allclose(got, a.T @ a, rtol=1e-12, atol=1e-12)
