"""Sensor truth: lens distortion, rolling shutter, the sensor maps and ``true_points``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.sim.lens import distort, pixels_to_rays, rays_to_pixels
from service.sim.render import GroundMaps, rays_to_plane
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H = 640, 360
BARREL = (-0.12, 0.01, 0.0005, -0.0003, 0.0)


def _clip(**kw: object) -> SyntheticClip:
    base: dict[str, object] = {
        "width": W,
        "height": H,
        "n_frames": 40,
        "seed": 2,
        "n_cars": 0,
        "noise": 0.0,
        "drift_m": 3.0,
        "drift_tau_s": 2.0,
    }
    return SyntheticClip(SceneConfig.calm(**{**base, **kw}))


def _grid(step: int = 1) -> np.ndarray:
    u, v = np.meshgrid(np.arange(0.0, W, step), np.arange(0.0, H, step))
    return np.column_stack([u.ravel(), v.ravel()])


def test_distortion_truth_matches_opencv() -> None:
    """Our exact inverse agrees with cv2.undistortPoints (iterated to convergence), and
    cv2.projectPoints maps our rays back onto the sensor pixels they came from."""
    clip = _clip(distortion=BARREL)
    k = clip.intrinsics
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(0, W - 1, 500), rng.uniform(0, H - 1, 500)])
    rays = pixels_to_rays(px, k, BARREL)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    cv_rays = cv2.undistortPoints(px[:, None], k, np.array(BARREL), None, None, criteria=crit)
    assert np.abs(cv_rays[:, 0] - rays).max() < 1e-7
    obj = np.column_stack([rays, np.ones(len(rays))])
    back, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, np.array(BARREL))
    assert np.abs(back[:, 0] - px).max() < 1e-8
    assert np.abs(rays_to_pixels(rays, k, BARREL) - px).max() < 1e-8
    # barrel: the corners see further out than an ideal pinhole would
    corner = pixels_to_rays(np.array([[0.0, 0.0]]), k, BARREL)
    ideal = (np.array([0.0, 0.0]) - k[:2, 2]) / k[0, 0]
    assert np.linalg.norm(corner) > 1.03 * np.linalg.norm(ideal)
    assert np.abs(distort(corner, BARREL)[0] - ideal).max() < 1e-12


@pytest.mark.parametrize(
    "kw",
    [
        {"distortion": BARREL},
        {"readout_s": 0.03, "vibration_px": (2.0, 4.0)},
        {"distortion": BARREL, "readout_s": 0.03, "vibration_px": (3.0, 4.0), "gusts": 1},
        {"readout_s": 0.03, "roof_cover": 0.2, "roof_height_m": (5.0, 20.0)},  # ground part
    ],
)
def test_sensor_maps_agree_with_true_points(kw: dict[str, object]) -> None:
    """The upsampled coarse-grid map that renders frame i is within 0.01 texel of the exact
    per-pixel truth (true_points taken back to texture coordinates) over the whole frame."""
    clip = _clip(**kw)
    eff = clip._effects
    assert eff.grid is not None
    a = np.linalg.inv(clip.texture_to_image(0))  # reference px -> texels
    for i in (5, 33):
        gm = GroundMaps(
            eff.grid,
            clip.path,
            clip.frame_time(i),
            clip.config.readout_s,
            clip._texel_m,
            clip._tex_origin,
        )
        ref = clip.true_points(i, _grid())
        q = np.column_stack([ref, np.ones(len(ref))]) @ a.T
        exact = (q[:, :2] / q[:, 2:3]).reshape(H, W, 2)
        err = np.abs(gm.texel.astype(np.float64) - exact).max()  # the ground map, no roofs
        assert err < 0.01, err
    assert clip.texels_per_px == pytest.approx(1.0, rel=0.2)  # texels ~ px: 0.01 texel ~ 0.01 px


@pytest.mark.parametrize(
    "kw",
    [{}, {"distortion": BARREL, "readout_s": 0.03, "vibration_px": (2.0, 4.0)}],
)
def test_rendering_agrees_with_true_points_under_lk(kw: dict[str, object]) -> None:
    """LK between a clean render of frame i and the reference view pulled back through
    ``true_points`` finds no systematic offset: median < 0.05 px per axis, as for the
    legacy homography render (LK's own bias there is ~0.03 px, its noise ~0.05 px per
    point; a 0.3 px error shows as 0.3)."""
    clip = _clip(**kw)
    ref = clip.reference_view()
    for i in (12, 30):
        dense = clip.true_points(i, _grid()).reshape(H, W, 2).astype(np.float32)
        expected = cv2.cvtColor(cv2.remap(ref, dense, None, cv2.INTER_LINEAR), cv2.COLOR_BGR2GRAY)
        img = cv2.cvtColor(clip.frame(i), cv2.COLOR_BGR2GRAY)
        pts = cv2.goodFeaturesToTrack(img, 300, 0.01, 8).reshape(-1, 2)
        inner = (pts[:, 0] > 20) & (pts[:, 0] < W - 20) & (pts[:, 1] > 20) & (pts[:, 1] < H - 20)
        pts = np.ascontiguousarray(pts[inner])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        lk, st, _ = cv2.calcOpticalFlowPyrLK(
            img,
            expected,
            pts,
            pts.copy(),
            winSize=(15, 15),
            maxLevel=0,
            flags=flags,
            criteria=crit,
        )
        d = (lk - pts)[st.ravel() == 1]
        assert len(d) > 100
        assert np.abs(np.median(d, axis=0)).max() < 0.05


def test_global_shutter_truth_is_the_homography() -> None:
    clip = _clip(vibration_px=(2.0, 3.0))
    pts = _grid(7)
    for i in (0, 17, 39):
        q = np.column_stack([pts, np.ones(len(pts))]) @ clip.homography(i).T
        assert np.abs(q[:, :2] / q[:, 2:3] - clip.true_points(i, pts)).max() < 1e-6
    assert np.allclose(clip.homography(0), np.eye(3), atol=1e-12)


def test_rolling_shutter_truth_differs_from_the_homography_by_the_row_time() -> None:
    """Rows away from the middle see the camera later/earlier: true_points - H_i p equals
    the image velocity of p times its row's time offset (to first order), and is 0 on the
    middle row; row_homographies reproduce true_points exactly."""
    tr = 0.03
    # a smooth yaw turn only (the OU wind is rough at frame rate), so a Taylor expansion in
    # the row time holds; frame i at the fastest turn
    still = {"drift_m": 0.0, "altitude_std_m": 0.0, "sway_deg": 0.0, "jitter_deg": 0.0}
    clip = _clip(
        readout_s=tr,
        yaw_std_deg=0.0,
        yaw_events=1,
        yaw_event_deg=30.0,
        yaw_event_s=1.0,
        n_frames=60,
        **still,
    )
    _, rates = clip.path.angles(clip.middle_row_times())
    i = int(np.argmax(np.abs(rates[:, 2])))
    ys = np.array([0.0, H / 4, (H - 1) / 2.0, 3 * H / 4, H - 1.0])
    pts = np.array([[x, y] for y in ys for x in (60.0, W / 2, W - 60.0)])
    truth = clip.true_points(i, pts)
    hom = np.column_stack([pts, np.ones(len(pts))])
    q = hom @ clip.homography(i).T
    from_h = q[:, :2] / q[:, 2:3]
    # expected: the reference position of p's ground point moves with the pose's time
    t_mid = clip.middle_row_times()[i]
    eps = 1e-4
    rays = pixels_to_rays(pts, clip.intrinsics, clip.distortion)

    def ref_at(t: float) -> np.ndarray:
        ground, _ = rays_to_plane(clip.path, rays, np.full(len(pts), t))
        r = np.column_stack([ground, np.ones(len(pts))]) @ clip.ground_to_image(0).T
        return np.asarray(r[:, :2] / r[:, 2:3])

    ahead, here, behind = ref_at(t_mid + eps), ref_at(t_mid), ref_at(t_mid - eps)
    velocity = (ahead - behind) / (2 * eps)  # ref px / s
    accel = (ahead - 2 * here + behind) / eps**2  # ref px / s^2
    dt = (clip.row_times(i, pts[:, 1]) - t_mid)[:, None]
    expected = velocity * dt + 0.5 * accel * dt**2  # Taylor, to second order
    diff = truth - from_h
    mid = np.isclose(pts[:, 1], (H - 1) / 2.0)
    assert np.abs(diff[mid]).max() < 1e-6
    far = np.abs(dt[:, 0]) > 0.01
    assert np.abs(diff[far]).max() > 0.5  # a visible rolling-shutter effect
    assert np.abs(diff - expected).max() < 0.02 * np.abs(expected).max() + 1e-3
    rows = clip.row_homographies(i)
    for p, t in zip(hom, truth, strict=True):
        if float(p[1]).is_integer():  # row homographies are per integer sensor row
            r = rows[int(p[1])] @ p
            assert np.abs(r[:2] / r[2] - t).max() < 1e-6
