"""Offline manifold regression: constraints hold, the objective falls monotonically, both
solvers reach the same optimum and the two-metric projection needs far fewer iterations."""

from __future__ import annotations

import numpy as np

from service.gyro.regression import RegressionConfig, Solver, objective, solve
from service.gyro.smoothing import BorderConstraint
from service.gyro.synthetic import RigSpec, SyntheticRig


def test_constraints_and_monotone_objective() -> None:
    rig = SyntheticRig(RigSpec(duration_s=10.0))
    cam = rig.spec.camera
    meas = rig.orientation(np.array([cam.mid_time(rig.frame_time(i)) for i in range(300)]))
    r0 = BorderConstraint(cam, 1.05).ball_radius()
    results = {}
    for solver in Solver:
        cfg = RegressionConfig(alpha=50.0, r0=r0, solver=solver, max_iter=3000)
        res = solve(meas, cfg)
        obj = np.array([it.objective for it in res.log])
        assert np.all(np.diff(obj) < 0.0), "objective must fall at every accepted iteration"
        assert max(it.max_violation for it in res.log) <= 1e-12
        dist = (meas.inv() * res.rotations).magnitude()
        assert dist.max() <= r0 + 1e-12
        assert np.isclose(obj[-1], objective(res.rotations, meas, cfg.alpha))
        results[solver] = res
    gp, tm = results[Solver.GRADIENT_PROJECTION], results[Solver.TWO_METRIC]
    assert gp.converged and tm.converged
    # same optimum (a strictly geodesically convex problem for these small radii)
    f_gp, f_tm = gp.log[-1].objective, tm.log[-1].objective
    assert abs(f_gp - f_tm) <= 1e-4 * f_tm
    # the constraint is active somewhere: smoothing wants more than r0 allows
    assert (meas.inv() * tm.rotations).magnitude().max() > 0.99 * r0
    assert len(tm.log) * 5 < len(gp.log)
