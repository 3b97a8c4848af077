"""The direct (ECC) registration on its own: known shifts, and a view that is gone."""

from __future__ import annotations

import cv2
import numpy as np

from service.arrays import F32, U8, Matrix
from service.engine.config import DirectConfig
from service.engine.direct import PROBE_MARGIN, DirectRegistration
from tests.fixtures import smooth_ground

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

