"""A change of the frame size mid-stream (a camera or encoder switching resolution): the
same view at another resolution keeps the reference, so the output view does not jump;
a view that is not the same (another aspect ratio, a processing image of another size)
restarts it, and says so.

Ground truth: the clip is rendered at 960x540 and ``clip.homography(i)`` maps its frame i
to frame 0, the reference. A frame shown at (w, h) is that frame resized as a camera's
scaler does (``cv2.resize``, pixel-centre aligned), so its truth at (w, h) is
``S H S^-1`` with ``S`` the pixel-centre scaling 960x540 -> (w, h) (``Scaling.a``). The
windy clip drifts (frame 30 is several px from frame 0's view), so a restarted reference
would jump by that much.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine import EngineConfig, Method, Stabilizer
from service.engine.geometry import Scaling
from service.engine.warps import apply_matrix
from service.evaluation.stress import camera_config
from service.quality import registration_error
from service.quality.registration import grid_points
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, FPS = 960, 540, 25.0
N = 75
COMBI = EngineConfig(method=Method.COMBI_PER)


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N, seed=5, n_cars=30))


@pytest.fixture(scope="module")
def frames(clip: SyntheticClip) -> list[np.ndarray]:
    return [clip.frame(i) for i in range(N)]


def shown(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``frame`` as a camera sends it at ``size`` (its scaler: area down, linear up)."""
    if size == (W, H):
        return frame
    inter = cv2.INTER_AREA if size[0] < W else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(frame, size, interpolation=inter), dtype=np.uint8)


def truth(clip: SyntheticClip, i: int, size: tuple[int, int]) -> np.ndarray:
    s = Scaling((W, H), size).a
    m = s @ clip.homography(i) @ np.linalg.inv(s)
    return np.asarray(m / m[2, 2])


def run(
    frames: list[np.ndarray], sizes: list[tuple[int, int]], cfg: EngineConfig = COMBI
) -> tuple[Stabilizer, list[np.ndarray], list[bool]]:
    stab = Stabilizer(cfg)
    warps, resets = [], []
    for frame, size in zip(frames, sizes, strict=True):
        res = stab.process(shown(frame, size), render=False)
        assert res.warp.shape == (3, 3)
        warps.append(res.warp)
        resets.append(res.reference_reset)
    return stab, warps, resets


def error_px(
    clip: SyntheticClip, warps: list[np.ndarray], sizes: list[tuple[int, int]], lo: int, hi: int
) -> float:
    """Mean registration error over frames lo..hi-1 (all of one size), in 960x540 px."""
    size = sizes[lo]
    assert all(s == size for s in sizes[lo:hi])
    truths = [truth(clip, i, size) for i in range(lo, hi)]
    err = registration_error(warps[lo:hi], truths, size, FPS).mean_px
    return float(err * W / size[0])


def drift_px(clip: SyntheticClip, i: int) -> float:
    return float(registration_error([np.eye(3)], [clip.homography(i)], (W, H), FPS).mean_px)


def test_the_same_view_at_another_resolution_keeps_the_reference(
    clip: SyntheticClip, frames: list[np.ndarray]
) -> None:
    """960x540, then 1280x720 from frame 25, then 640x360 from frame 50 (each 576x324 at
    processing resolution): the reference stays frame 0, no reset is counted, and every
    frame keeps registering to it, the frame of each switch too, within combi-per's own
    tolerance (0.1 px mean, tests/engine/test_stabilizer.py; here in 960x540 px; measured
    0.02-0.03), where a restart would have jumped by the clip's drift (10 and 60 px)."""
    sizes = [(W, H)] * 25 + [(1280, 720)] * 25 + [(640, 360)] * 25
    assert min(drift_px(clip, 25), drift_px(clip, 50)) > 3.0  # a restart would show
    stab, warps, resets = run(frames, sizes)
    assert stab.counters.size_changes == 2
    assert stab.reference_index == 0 and stab.counters.reference_resets == 0
    assert not any(resets)
    for switch in (25, 50):
        assert error_px(clip, warps, sizes, switch, switch + 1) < 0.1
    for lo, hi in ((1, 25), (25, 50), (50, N)):
        assert error_px(clip, warps, sizes, lo, hi) < 0.1


def test_the_same_view_with_a_lens_keeps_the_reference() -> None:
    """The barrel-lens clip with its camera model given at 960x540 (``size``): at 1280x720
    the model is scaled to the frames, the estimators map their points through it, and
    the registration error stays within combi-per's tolerance (0.1 px; measured 0.04
    before the switch, 0.02 after)."""
    clip = SyntheticClip(SceneConfig.barrel(width=W, height=H, n_frames=50, seed=3))
    camera = camera_config(clip.calibration).model_copy(update={"size": (W, H)})
    cfg = COMBI.model_copy(update={"camera": camera})
    sizes = [(W, H)] * 25 + [(1280, 720)] * 25
    frames = [clip.frame(i) for i in range(50)]
    stab, warps, resets = run(frames, sizes, cfg)
    assert stab.reference_index == 0 and not any(resets)
    assert error_px(clip, warps, sizes, 1, 25) < 0.1
    assert error_px(clip, warps, sizes, 25, 50) < 0.1


OTHER_VIEWS = [
    ("another aspect ratio", (720, 540)),  # a crop: 576x432 at processing resolution
    ("a smaller processing image", (480, 270)),  # below tracker.proc_width: 480x270
]


@pytest.mark.parametrize(("what", "size"), OTHER_VIEWS, ids=[v[0] for v in OTHER_VIEWS])
def test_another_view_restarts_the_reference(
    frames: list[np.ndarray], what: str, size: tuple[int, int]
) -> None:
    sizes = [(W, H)] * 25 + [size] * 10
    stab, warps, resets = run(frames[:35], sizes)
    assert resets[25] and not any(resets[:25]) and not any(resets[26:])
    assert stab.reference_index == 25 and stab.counters.reference_resets == 1
    assert np.allclose(warps[25], np.eye(3))


def test_the_same_view_with_image_rolling_shutter_rows_keeps_the_reference() -> None:
    """With the readout given and no IMU the rows are fitted from the image
    (service/engine/rowbands.py) around the reference's own rolling-shutter shape: at
    1280x720 the reference's corners carry over (processing px) and its shape is scaled,
    so every frame keeps registering, row by row, to the same reference. Error against
    the clip's per-row truth, in 960x540 px: measured 0.31 before the switch, 0.27 at it
    and 0.22 after, as without a switch (0.22); the restart this replaced jumped to 4.4 px
    and stayed at 3.75."""
    n = 50
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=H, n_frames=n, seed=2))
    cfg = COMBI.model_copy(update={"camera": camera_config(clip.calibration)})
    sizes = [(W, H)] * 25 + [(1280, 720)] * 25
    stab = Stabilizer(cfg)
    errors, resets = [], []
    for i, size in enumerate(sizes):
        res = stab.process(shown(clip.frame(i), size), render=False)
        resets.append(res.reference_reset)
        s = Scaling((W, H), size).a  # 960x540 px -> size px
        pts = grid_points(*size)
        want = apply_matrix(s, clip.true_points(i, apply_matrix(np.linalg.inv(s), pts)))
        err = np.linalg.norm(res.map_points(pts) - want, axis=1).mean()
        errors.append(float(err) * W / size[0])
    assert stab.reference_index == 0 and not any(resets)
    assert stab.counters.rolling_fits >= n - 3  # the rows fitted on every frame
    e = np.array(errors)
    assert e[25] < 0.5 and e[26:].mean() < 0.35, e
