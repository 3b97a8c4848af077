"""Ground-truth recovery on a synthetic handheld clip (conftest ``shaky``).

Tolerances, derived: SIFT keypoints at the processing resolution (320 px for a 480 px
frame, 1.5 full px per proc px) localise to ~0.1 proc px; with ~300 MSAC inliers the
frame-to-frame similarity is then good to ~0.01-0.02 full px at the corners (measured
0.011 px mean on a 640x360 clip), and the chained path, a random walk of those errors over
72 steps, to sqrt(72) x 0.02 ~ 0.2 px. We allow 0.3 px mean and 0.6 px worst corner error.
The stabilized output is judged against the truth by the RMS second difference of its
camera path (px/frame^2): the input's jitter (5 px RMS per axis) gives ~10 px/frame^2; an
output that kept even a fifth of it would exceed 2; we require < 0.25 x the input's.
"""

from __future__ import annotations

import numpy as np

from service.emd.geometry import apply
from service.emd.planner import path_from_signal

from .conftest import Analysed

CORNERS_PX_MEAN = 0.3
CORNERS_PX_MAX = 0.6


def _corners(w: int, h: int) -> np.ndarray:
    return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)


def test_every_frame_is_estimated(shaky: Analysed) -> None:
    assert shaky.analysis.failed_frames == 0
    assert min(m.inliers for m in shaky.analysis.motions[1:]) >= 50


def test_recovers_the_true_path(shaky: Analysed) -> None:
    w, h = shaky.analysis.width, shaky.analysis.height
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    est = path_from_signal(shaky.plan.original, centre)
    c = _corners(w, h)
    err = np.array(
        [
            np.linalg.norm(apply(est[t], c) - apply(shaky.clip.path(t), c), axis=1).mean()
            for t in range(len(shaky.frames))
        ]
    )
    assert err.mean() < CORNERS_PX_MEAN, err.mean()
    assert err.max() < CORNERS_PX_MAX, err.max()


def test_frame_to_frame_motion_matches_the_truth(shaky: Analysed) -> None:
    c = _corners(shaky.analysis.width, shaky.analysis.height)
    for t in range(1, len(shaky.frames)):
        truth = np.linalg.inv(shaky.clip.path(t - 1)) @ shaky.clip.path(t)
        est = shaky.analysis.motions[t].to_previous
        assert np.linalg.norm(apply(est, c) - apply(truth, c), axis=1).max() < 0.15


def _accel(path: np.ndarray, w: int, h: int) -> float:
    """RMS second difference (px/frame^2) of the frame centre under (N, 3, 3) paths."""
    c = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
    moved = path @ c
    xy = moved[:, :2] / moved[:, 2:3]
    return float(np.sqrt((np.diff(xy, n=2, axis=0) ** 2).sum(axis=1).mean()))


def test_output_path_is_smooth_and_follows_the_trend(shaky: Analysed) -> None:
    w, h = shaky.analysis.width, shaky.analysis.height
    n = len(shaky.frames)
    truth = np.stack([shaky.clip.path(t) for t in range(n)])
    # output camera path: output px -> input px (W_t^-1) -> frame 0 px (true S_t)
    out = truth @ np.linalg.inv(shaky.plan.warps)
    a_in, a_out = _accel(truth, w, h), _accel(out, w, h)
    assert a_in > 5.0
    assert a_out < 0.25 * a_in, (a_in, a_out)
    # the output keeps the pan: its centre ends within 25 px of the trend's
    trend = np.stack([shaky.clip.smooth_path(t) for t in range(n)])
    c = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
    end_out, end_trend = out[-1] @ c, trend[-1] @ c
    assert np.linalg.norm(end_out[:2] / end_out[2] - end_trend[:2] / end_trend[2]) < 25.0


def test_mesh_warps_stay_close_to_a_homography(shaky: Analysed) -> None:
    """The vertices' fitted homography reproduces them within 1 px (a planar scene has no
    parallax, so the cells must not bend the image)."""
    from service.emd.geometry import mesh_vertices

    w, h = shaky.analysis.width, shaky.analysis.height
    verts = mesh_vertices(w, h, 8, 8).reshape(-1, 2)
    for t in range(0, len(shaky.frames), 7):
        samples = shaky.plan.vertices[t].reshape(-1, 2)
        back = apply(np.linalg.inv(shaky.plan.warps[t]), verts)
        assert np.abs(back - samples).max() < 1.0
