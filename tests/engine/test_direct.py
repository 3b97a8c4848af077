"""The direct (ECC) registration: on its own (known shifts, a view that is gone), and how
the engine calls it on ground too poor for KLT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.arrays import F32, U8, Matrix
from service.engine import EngineConfig, Stabilizer
from service.engine.config import DirectConfig
from service.engine.direct import PROBE_MARGIN, DirectRegistration
from service.engine.estimators import Estimate, RegistrationEstimator
from service.sim import SyntheticClip
from tests.fixtures import smooth_ground, texture_poor_scene

W, H = 576, 324


def _ground(seed: int) -> U8:
    """Texture-poor ground at the processing size."""
    return smooth_ground(seed, (W, H))


class _Counted(DirectRegistration):
    """Records the pyramid level of every ECC run."""

    def __init__(self, cfg: DirectConfig) -> None:
        super().__init__(cfg)
        self.levels: list[int] = []

    def _ecc(self, level: int, img: F32, warp: Matrix, mask: U8 | None) -> tuple[float, Matrix]:
        self.levels.append(level)
        return super()._ecc(level, img, warp, mask)


def test_a_shifted_reference_is_registered_on_every_level() -> None:
    cfg = DirectConfig()
    reg = _Counted(cfg)
    ground = _ground(1)
    reg.set_reference(ground)
    shift = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, -2.0]])
    frame = cv2.warpAffine(ground, shift, (W, H), borderMode=cv2.BORDER_REFLECT)
    est = reg.estimate(np.asarray(frame, np.uint8), None)
    assert est.matrix is not None and est.cc >= cfg.strong_cc, est
    assert 1 in reg.levels
    # frame -> reference undoes the shift
    corner = est.matrix @ np.array([100.0, 100.0, 1.0])
    np.testing.assert_allclose(corner[:2] / corner[2], [97.0, 102.0], atol=0.2)


def test_a_view_that_is_gone_is_given_up_at_the_coarse_level() -> None:
    """Another ground: the coarse level ends far below ``min_cc``, so the finer levels
    (three quarters of the cost of a start) are not run."""
    cfg = DirectConfig()
    reg = _Counted(cfg)
    reg.set_reference(_ground(1))
    est = reg.estimate(_ground(2), None)
    assert est.matrix is None
    assert est.cc < cfg.min_cc - PROBE_MARGIN, est
    assert reg.levels == [0]


def test_after_a_direct_frame_the_klt_search_is_not_repeated(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On ground too poor for KLT every hypothesis fails alike: after a frame the direct
    fallback registered, a first KLT attempt without the inliers goes to ECC at once.
    Before, each frame made 5 KLT attempts and an ORB pass first, about half its cost."""
    calls: list[int] = []
    original = RegistrationEstimator.estimate

    def counted(
        self: RegistrationEstimator, img: U8, guess: Matrix | None, full_pyramid: bool = False
    ) -> Estimate:
        calls.append(1)
        return original(self, img, guess, full_pyramid)

    monkeypatch.setattr(RegistrationEstimator, "estimate", counted)
    cfg = texture_poor_scene(20, 3.0)
    clip = SyntheticClip(cfg)
    stab = Stabilizer(EngineConfig())
    attempts, estimators = [], []
    for i in range(len(clip)):
        before = len(calls)
        estimators.append(stab.process(clip.frame(i), render=False).estimator)
        attempts.append(len(calls) - before)
    assert estimators[1:] == ["direct"] * (len(clip) - 1), estimators
    assert attempts[1] > 1  # the first direct frame: the whole search ran before ECC
    assert max(attempts[2:]) == 1, attempts
