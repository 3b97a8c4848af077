"""The applied map as a value (service/engine/sensor.py): the forward chain and its
inverse agree, the render map is that inverse, strips are one remap, and a plain feed
keeps cv2.warpPerspective bit for bit."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.arrays import F64, U8
from service.engine import EngineConfig, Stabilizer
from service.engine.config import CameraConfig
from service.engine.geometry import Scaling
from service.engine.lens import Lens
from service.engine.render import make_warper
from service.engine.sensor import Geometry, RowMaps, homography_rows, rectify_proc, remap_coarse
from service.engine.warps import apply_matrix
from service.sim.synthetic import SyntheticClip

W, H = 640, 360
K = np.array([[560.0, 0.0, 319.5], [0.0, 560.0, 179.5], [0.0, 0.0, 1.0]])
WARP = np.array([[1.01, 0.004, -3.0], [-0.003, 0.995, 2.0], [1e-6, -2e-6, 1.0]])


def wobble_rows(amplitude_rad: float = 0.004) -> RowMaps:
    """Per-row rotations of a vibrating rolling-shutter camera (row -> middle row)."""
    ys = np.linspace(0.0, H - 1.0, 17)
    phase = (ys - (H - 1) / 2.0) / H * 2.0  # rad of a 20 Hz-like wobble over the readout
    vec = np.stack([np.sin(phase), 0.6 * np.sin(2 * phase), 0.2 * phase], 1) * amplitude_rad
    rot = Rotation.from_rotvec(vec).as_matrix()
    return RowMaps(ys, homography_rows(K, rot))


def lens() -> Lens:
    cam = CameraConfig(focal_px=560.0, distortion=(-0.12, 0.01, 0.0, 0.0, 0.0))
    out = Lens.of(cam, Scaling((W, H), (W, H)))
    assert out is not None
    return out


def points(n: int = 200, seed: int = 0) -> F64:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(10, W - 11, n), rng.uniform(10, H - 11, n)])


@pytest.mark.parametrize("with_lens", [False, True])
def test_forward_and_inverse_chain_agree(with_lens: bool) -> None:
    post = RowMaps(np.array([0.0, H - 1.0]), np.stack([np.eye(3), np.eye(3)]) + 1e-4)
    geom = Geometry((W, H), lens() if with_lens else None, wobble_rows(), post)
    p = points()
    out = geom.map_points(WARP, p)
    back = geom.source_points(WARP, out)
    assert np.abs(back - p).max() < 1e-3  # fixed point on the row (2 steps)
    assert np.abs(geom.sensor(geom.ideal(p)) - p).max() < 1e-3


def test_render_map_is_the_inverse_chain() -> None:
    geom = Geometry((W, H), lens(), wobble_rows())
    rmap = geom.remap_map(WARP)
    out = points(50, seed=1)
    expect = geom.source_points(WARP, out)
    x, y = np.round(out[:, 0]).astype(int), np.round(out[:, 1]).astype(int)
    got = rmap[y, x].astype(np.float64)
    expect = geom.source_points(WARP, np.column_stack([x, y]).astype(np.float64))
    assert np.abs(got - expect).max() < 0.03  # bilinear coarse grid, 16 px nodes


@pytest.mark.parametrize("channels", [1, 3])
def test_strips_equal_one_remap(channels: int) -> None:
    rng = np.random.default_rng(2)
    frame: U8 = rng.integers(0, 256, (H, W, channels), dtype=np.uint8)
    if channels == 1:
        frame = frame[:, :, 0]
    geom = Geometry((W, H), None, wobble_rows())
    step = geom.render_step
    coarse = geom.coarse_map(WARP, step)
    strips = remap_coarse(frame, coarse, step, cv2.BORDER_CONSTANT, strip=64)
    whole = remap_coarse(frame, coarse, step, cv2.BORDER_CONSTANT, strip=10 * H)
    full = cv2.remap(frame, geom.remap_map(WARP), None, cv2.INTER_LINEAR)
    assert np.array_equal(strips, whole)
    assert np.array_equal(whole, full)


def test_plain_geometry_renders_with_warp_perspective() -> None:
    rng = np.random.default_rng(3)
    frame: U8 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    warper = make_warper(EngineConfig().border)
    plain = warper.render(frame, WARP, Geometry((W, H)))
    ref = cv2.warpPerspective(
        frame, np.linalg.inv(WARP), (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    assert np.array_equal(plain, ref)
    p = points()
    assert np.array_equal(Geometry((W, H)).map_points(WARP, p), apply_matrix(WARP, p))


def test_feed_without_imu_or_readout_is_the_2d_engine(small_clip: SyntheticClip) -> None:
    """No IMU, no readout: plain geometry, the render is warpPerspective of the warp, and
    map_points is the warp: exactly the engine before the sensor stages."""
    stab = Stabilizer(EngineConfig())
    for i in range(12):
        frame = small_clip.frame(i)
        res = stab.process(frame)
        assert res.geometry is not None and res.geometry.plain and res.geometry.lens is None
        assert res.calibration is None and res.orientation is None
        ref = cv2.warpPerspective(
            frame,
            np.linalg.inv(res.warp),
            (frame.shape[1], frame.shape[0]),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        )
        assert res.output is not None and np.array_equal(res.output, ref)
    c = stab.counters
    assert (c.imu_frames, c.imu_uncovered, c.calibration_updates, c.rolling_fits) == (0,) * 4


def test_rectified_processing_image_undoes_the_rows() -> None:
    """A frame drawn with a wobble (each row from its own rotation) and rectified by the
    same rows matches the frame without it."""
    rng = np.random.default_rng(4)
    noise = rng.integers(0, 256, (H // 4, W // 4), dtype=np.uint8)
    scene: U8 = np.asarray(cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC), np.uint8)
    rows = wobble_rows()
    geom = Geometry((W, H), None, rows)
    # sensor pixel s shows the scene at ideal(s) (the middle-row view)
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ideal = geom.ideal(np.column_stack([gx.ravel(), gy.ravel()])).reshape(H, W, 2)
    wobbled: U8 = np.asarray(
        cv2.remap(scene, ideal.astype(np.float32), None, cv2.INTER_LINEAR), np.uint8
    )
    back = rectify_proc(wobbled, geom, np.eye(3))
    inner = (slice(20, H - 20), slice(20, W - 20))
    before = np.abs(wobbled.astype(int) - scene)[inner].mean()
    after = np.abs(back.astype(int) - scene)[inner].mean()
    assert after < 0.25 * before


def test_quality_view_is_the_applied_map() -> None:
    """The measures' processing-resolution view (service.quality.view) follows the whole
    applied map: with a plain geometry it is the warp's view bit for bit; with rows it is
    the rows' correction of the downsized frame."""
    from service.quality.view import MetricWarper

    rng = np.random.default_rng(5)
    noise = rng.integers(0, 256, (H // 8, W // 8, 3), dtype=np.uint8)
    frame: U8 = np.asarray(cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC), np.uint8)
    mw = MetricWarper((W, H), proc_width=320)
    plain = mw(frame, WARP, Geometry((W, H)))
    ref = mw(frame, WARP)
    assert np.array_equal(plain.gray, ref.gray) and np.array_equal(plain.valid, ref.valid)
    geom = Geometry((W, H), None, wobble_rows())
    view = mw(frame, np.eye(3), geom)
    small = mw.downsize(frame)
    expect = rectify_proc(small, geom, mw.scaling.a)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(view.gray.astype(int) - expect)[inner].mean() < 1.0
    assert view.valid[inner].all()
