"""Bad content never raises, never yields NaN/Inf, and every applied warp is sane.

Covers black, uniform, noise and nearly featureless frames, a covered camera (the
background disappears and comes back), a featureless first frame, a frame of another
size, tiny frames, gray / BGRA input, reference resets and live reconfiguration.
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest

from service.engine import BorderMode, EngineConfig, LockState, Method, Stabilizer
from service.engine.geometry import max_corner_distance
from service.quality import registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H = 640, 360
DIAG = math.hypot(W, H)


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.calm(width=W, height=H, n_frames=160, seed=21, n_cars=20))


@pytest.fixture(scope="module")
def frames(clip: SyntheticClip) -> list[np.ndarray]:
    return [clip.frame(i) for i in range(len(clip))]


def bad_frames() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    one_dot = np.zeros((H, W, 3), np.uint8)
    one_dot[100:103, 200:203] = 255  # < 4 features
    return [
        np.zeros((H, W, 3), np.uint8),
        np.full((H, W, 3), 255, np.uint8),
        np.full((H, W, 3), 128, np.uint8),
        rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        one_dot,
    ]


def assert_sane(warp: np.ndarray, size: tuple[int, int] = (W, H)) -> None:
    assert warp.shape == (3, 3) and warp.dtype == np.float64
    assert np.all(np.isfinite(warp))
    w, h = size
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    hom = np.c_[c, np.ones(4)] @ warp.T
    assert np.all(hom[:, 2] > 0)
    quad = hom[:, :2] / hom[:, 2:]
    assert np.hypot(*(quad - c).T).max() <= 0.5 * math.hypot(w, h) + 1e-6


@pytest.mark.parametrize("method", list(Method))
def test_bad_content_never_raises(frames: list[np.ndarray], method: Method) -> None:
    stab = Stabilizer(EngineConfig(method=method))
    seq = frames[:10] + bad_frames() + frames[10:20] + bad_frames()[::-1] + frames[20:30]
    for f in seq:
        res = stab.process(f)
        assert_sane(res.warp)
        assert res.output is not None and res.output.shape == f.shape
        assert np.all(np.isfinite(res.corners))
    assert stab.counters.frames == len(seq)


def test_covered_camera_coasts_and_reacquires(
    clip: SyntheticClip, frames: list[np.ndarray]
) -> None:
    """Frames 60-89 covered (black): CombiPer coasts, goes LOST, re-locks when the
    background returns and is back within the perspective tolerance within a second."""
    cfg = EngineConfig(method=Method.COMBI_PER)
    stab = Stabilizer(cfg)
    covered = range(60, 90)
    locks, warps = [], []
    for i, f in enumerate(frames):
        res = stab.process(np.zeros_like(f) if i in covered else f, render=False)
        locks.append(res.lock)
        warps.append(res.warp)
        assert_sane(res.warp)
    assert all(lock is LockState.LOCKED for lock in locks[:60])
    assert locks[60] is LockState.COASTING
    assert locks[89] is LockState.LOST  # 30 > lost_after = 25 frames
    assert all(lock is LockState.LOCKED for lock in locks[115:])
    assert stab.counters.reacquired >= 1
    assert stab.counters.rejected_registrations >= 30
    after = registration_error(
        warps[115:], [clip.homography(i) for i in range(115, len(frames))], (W, H), 25.0
    )
    assert after.mean_px <= 0.1, after


def test_a_camera_that_looks_elsewhere_is_searched_for_at_a_bounded_rate(
    clip: SyntheticClip, frames: list[np.ndarray]
) -> None:
    """Frames 30-69 show nothing of the reference (a fresh noise image each: the camera
    looks elsewhere): the engine coasts, goes LOST after ``lost_after`` (5 here) frames, and
    from then on runs the whole re-acquisition search (every start pose, the descriptor
    match, the direct fallback) on every ``lost_search_every``-th frame only (5: the
    other four try the prediction alone, counted in ``searches_skipped``; none with 1).
    When the reference view returns it re-locks within 5 frames and registers as
    before (0.15 px mean against the truth; at a processing width of 320, which keeps
    the search on noise affordable in a test)."""
    rng = np.random.default_rng(3)
    elsewhere = range(30, 70)
    shown = list(frames[:80])
    for i in elsewhere:
        noise = rng.integers(0, 256, (H, W), dtype=np.uint8)
        shown[i] = np.repeat(noise[:, :, None], 3, axis=2)

    def run(every: int, n: int = 80) -> tuple[list[LockState], list[np.ndarray], list[int]]:
        cfg = EngineConfig()
        loss = cfg.loss.model_copy(update={"lost_search_every": every, "lost_after": 5})
        tracker = cfg.tracker.model_copy(update={"proc_width": 320})
        stab = Stabilizer(cfg.model_copy(update={"loss": loss, "tracker": tracker}))
        locks, warps, skipped = [], [], []
        for f in shown[:n]:
            res = stab.process(f, render=False)
            locks.append(res.lock)
            warps.append(res.warp)
            skipped.append(stab.counters.searches_skipped)
        return locks, warps, skipped

    locks, warps, skipped = run(5)
    lost = [i for i in elsewhere if locks[i] is LockState.LOST]
    assert lost and lost[0] <= 30 + 7 and lost[-1] == elsewhere[-1]
    searched = len(lost) - (skipped[lost[-1]] - skipped[lost[0] - 1])
    assert len(lost) / 5 <= searched <= len(lost) / 5 + 1
    assert run(1, n=lost[0] + 10)[2][-1] == 0
    back = next(i for i in range(70, 80) if locks[i] is LockState.LOCKED)
    assert back < 75
    truth = [clip.homography(i) for i in range(back, 80)]
    assert registration_error(warps[back:], truth, (W, H), 25.0).mean_px <= 0.15


def test_a_failing_direct_fallback_waits_while_the_view_is_gone(
    frames: list[np.ndarray],
) -> None:
    """Frames 10-29 show nothing of the reference (noise: the camera looks elsewhere). The
    engine coasts, and every coasting frame gets the whole search; the direct (ECC)
    fallback fails on each and costs more than the rest of the search, so once
    failed it waits ``lost_search_every`` frames (5) before it is tried again. Without
    the wait (1) it runs on most coasting frames. The view's return is registered at once
    either way."""
    rng = np.random.default_rng(3)
    gone = list(np.repeat(rng.integers(0, 256, (20, H, W, 1), dtype=np.uint8), 3, axis=3))
    shown = frames[:10] + gone + frames[30:36]

    def run(every: int) -> tuple[list[int], list[LockState]]:
        cfg = EngineConfig()
        loss = cfg.loss.model_copy(update={"lost_search_every": every})
        stab = Stabilizer(cfg.model_copy(update={"loss": loss}))
        attempts, locks = [], []
        for f in shown:
            locks.append(stab.process(f, render=False).lock)
            attempts.append(stab.counters.direct_attempts)
        return attempts, locks

    attempts, locks = run(5)
    assert all(lock is LockState.COASTING for lock in locks[10:30])
    tried = [i for i in range(10, 30) if attempts[i] > attempts[i - 1]]
    assert tried, attempts
    assert all(b - a >= 5 for a, b in itertools.pairwise(tried)), tried
    assert all(lock is LockState.LOCKED for lock in locks[30:]), locks[30:]
    eager, _ = run(1)
    assert eager[29] - eager[9] > len(tried), (eager, tried)


def test_another_scene_is_never_taken_for_the_reference(
    clip: SyntheticClip, frames: list[np.ndarray]
) -> None:
    """Frames 20-79 show another textured ground (the camera looks elsewhere; cars
    drive there too): not one of them is taken for the reference, and the output holds
    still on the trajectory (within 20 px of where it was; 8.6 measured) instead of
    following a drifting prediction. Before, about half of their tracks always agreed
    loosely with a fit near the start pose (1-3.6 px off it, where the same ground fits
    within 0.6): the engine reported them LOCKED and the output wandered 115 px. The
    reference view back at frame 80: locked at once, registered as before (0.1 px
    mean)."""
    rng = np.random.default_rng(11)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (600, 800)).astype(np.float32), (0, 0), 2.0)
    ground = cv2.normalize(cv2.resize(noise, (2400, 1800)), None, 0, 255, cv2.NORM_MINMAX)
    texture = cv2.cvtColor(ground.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    other = SyntheticClip(
        SceneConfig.calm(width=W, height=H, n_frames=60, seed=7, texture=texture, n_cars=10)
    )
    shown = frames[:20] + [other.frame(i) for i in range(60)] + frames[20:40]
    stab = Stabilizer(EngineConfig())
    locks, warps = [], []
    for f in shown:
        res = stab.process(f, render=False)
        locks.append(res.lock)
        warps.append(res.warp)
    assert all(lock is LockState.LOCKED for lock in locks[:20])
    assert not any(lock is LockState.LOCKED for lock in locks[20:80])
    held = max(max_corner_distance(w, warps[19], W, H) for w in warps[20:80])
    assert held < 20.0, held  # 8.6 px: the trajectory over the other ground
    assert all(lock is LockState.LOCKED for lock in locks[80:])
    truth = [clip.homography(i) for i in range(20, 40)]
    assert registration_error(warps[80:], truth, (W, H), 25.0).mean_px <= 0.1


def test_featureless_first_frame_is_replaced(clip: SyntheticClip, frames: list[np.ndarray]) -> None:
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    for _ in range(3):
        res = stab.process(np.zeros_like(frames[0]))
        assert res.lock is LockState.LOST and np.array_equal(res.warp, np.eye(3))
    for i in range(0, 40):
        res = stab.process(frames[i], render=False)
    assert stab.reference_index == 3  # the first textured frame
    assert res.lock is LockState.LOCKED
    truth = np.linalg.inv(clip.homography(0)) @ clip.homography(39)  # frame 39 -> frame 0
    err = registration_error([res.warp], [truth / truth[2, 2]], (W, H), 25.0)
    assert err.mean_px <= 0.1


def test_frame_of_another_size_restarts(frames: list[np.ndarray]) -> None:
    stab = Stabilizer(EngineConfig())
    for f in frames[:10]:
        stab.process(f)
    small = np.ascontiguousarray(frames[10][::2, ::2])
    res = stab.process(small)
    assert stab.counters.size_changes == 1
    assert np.array_equal(res.warp, np.eye(3)) and res.output is not None
    assert res.output.shape == small.shape
    assert stab.reference_index == 10
    for f in frames[11:20]:
        assert_sane(stab.process(np.ascontiguousarray(f[::2, ::2])).warp, (W // 2, H // 2))
    res = stab.process(frames[20])  # and back
    assert stab.counters.size_changes == 2 and np.array_equal(res.warp, np.eye(3))


def test_tiny_gray_and_bgra_frames() -> None:
    stab = Stabilizer(EngineConfig())
    rng = np.random.default_rng(1)
    for shape in [(8, 8), (8, 8, 3), (2, 2), (40, 30, 4), (40, 30, 1), (360, 640)]:
        f = rng.integers(0, 256, shape, dtype=np.uint8)
        res = stab.process(f)
        assert np.all(np.isfinite(res.warp))
        assert res.output is not None and res.output.shape == f.shape


def test_not_an_image_is_a_value_error() -> None:
    stab = Stabilizer(EngineConfig())
    for bad in (np.zeros((10, 10), np.float32), np.zeros((10, 10, 2), np.uint8), np.zeros(5)):
        with pytest.raises(ValueError):
            stab.process(bad)  # type: ignore[arg-type]
    assert stab.counters.frames == 0


def test_reset_reference_on_demand(clip: SyntheticClip, frames: list[np.ndarray]) -> None:
    stab = Stabilizer(EngineConfig())
    for f in frames[:30]:
        stab.process(f, render=False)
    stab.reset_reference()
    res = stab.process(frames[30])
    assert res.reference_reset and np.array_equal(res.warp, np.eye(3))
    assert res.output is not None and np.array_equal(res.output, frames[30])
    assert stab.reference_index == 30 and stab.counters.reference_resets == 1
    warps = [stab.process(f, render=False).warp for f in frames[31:80]]
    # registered to frame 30 now: truth = (frame 30 <- reference) @ (reference <- frame i)
    h30_inv = np.linalg.inv(clip.homography(30))
    truths = [h30_inv @ clip.homography(i) for i in range(31, 80)]
    err = registration_error(warps, [t / t[2, 2] for t in truths], (W, H), 25.0)
    assert err.mean_px <= 0.1, err


def test_reconfigure(frames: list[np.ndarray]) -> None:
    stab = Stabilizer(EngineConfig())
    for f in frames[:20]:
        stab.process(f)
    before = stab.reference_index
    stab.reconfigure(stab.config.model_copy(update={"border": BorderMode.REPLICATE}))
    res = stab.process(frames[20])
    assert stab.reference_index == before and not res.reference_reset
    assert res.registration_ok
    stab.reconfigure(EngineConfig(method=Method.COMBI_RIG))
    res = stab.process(frames[21])
    assert res.reference_reset and stab.reference_index == 21
    for f in frames[22:40]:
        res = stab.process(f)
        assert_sane(res.warp)
    assert res.lock is LockState.LOCKED


def test_border_policies(frames: list[np.ndarray]) -> None:
    """A known shift: BLACK leaves zeros, REPLICATE the edge pixels, KEEP the previous
    output where the new frame has no pixels."""
    shifted = np.eye(3)
    shifted[0, 2] = 20.0  # input px -> output px: 20 px to the right
    from service.engine.render import make_warper

    f0, f1 = frames[0], frames[1]
    black = make_warper(BorderMode.BLACK).render(f1, shifted)
    assert np.all(black[:, :19] == 0) and np.array_equal(black[:, 20:], f1[:, :-20])
    rep = make_warper(BorderMode.REPLICATE).render(f1, shifted)
    assert np.array_equal(rep[:, :20], np.repeat(f1[:, :1], 20, axis=1))
    keep = make_warper(BorderMode.KEEP)
    first = keep.render(f0, np.eye(3))
    assert np.array_equal(first, f0)
    second = keep.render(f1, shifted)
    assert np.array_equal(second[:, :19], f0[:, :19])  # previous output persists
    assert np.array_equal(second[:, 20:], f1[:, :-20])
    assert np.array_equal(first, f0)  # the earlier output was not modified
