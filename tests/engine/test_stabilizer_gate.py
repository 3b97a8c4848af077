"""The registration gate and the short-term plausibility check.

Unit tests of :class:`service.engine.modes.Gate`'s verdicts, and an end-to-end check that
a jump of the short-term estimate (here: a frame from far later in the clip spliced in,
as a tracker captured by a moving object would produce) is rejected, and that the
registration then carries the output (REBASE) within the usual tolerance.
"""

from __future__ import annotations

import numpy as np

from service.engine import EngineConfig, LossConfig, Method, Stabilizer
from service.engine.modes import Gate, Verdict
from service.engine.warps import CornerHomography
from service.quality import registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip
from tests.fixtures import CapturedTracker

W, H = 640, 360


def shifted(dx: float, dy: float = 0.0) -> CornerHomography:
    return CornerHomography(W, H, np.tile([dx, dy], (4, 1)))


def test_gate_verdicts() -> None:
    ident = shifted(0.0)
    gate = Gate(LossConfig(gate_px=10.0, snap_after=2), W, H, ident)
    # close to the prediction: fused
    assert gate.check(shifted(1.0), shifted(3.0), shifted(3.0)) is Verdict.ACCEPT
    # far from the prediction but the registration agrees with the last accepted one
    assert gate.check(shifted(40.0), shifted(5.0), shifted(5.0)) is Verdict.REBASE
    # far from both: rejected; a consistent run of rejections re-acquires (snap_after=2)
    far = [shifted(100.0 + k) for k in range(4)]
    assert gate.check(ident, far[0], far[0]) is Verdict.REJECT
    assert gate.check(ident, far[1], far[1]) is Verdict.REJECT
    assert gate.check(ident, far[2], far[2]) is Verdict.REBASE
    # inconsistent rejections never re-acquire
    gate = Gate(LossConfig(gate_px=10.0, snap_after=2), W, H, ident)
    for k in range(8):
        z = shifted(100.0 + 50.0 * (k % 2), 50.0 * k)
        assert gate.check(ident, z, z) is Verdict.REJECT


def test_short_term_jump_is_rejected_and_registration_carries() -> None:
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=80, seed=5, n_cars=20))
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    warps = [stab.process(clip.frame(0), render=False).warp]
    stab._short = CapturedTracker(stab._short, {30, 31, 32, 50}, 60.0)  # type: ignore[assignment]
    before = stab.counters.rejected_motions
    for i in range(1, len(clip)):
        res = stab.process(clip.frame(i), render=False)
        assert res.registration_ok, i
        warps.append(res.warp)
    assert stab.counters.rejected_motions - before >= 4
    truths = [clip.homography(i) for i in range(len(clip))]
    err = registration_error(warps, truths, (W, H), 25.0)
    assert err.max_px <= 0.3, err  # every frame registered, the faulty ones included
