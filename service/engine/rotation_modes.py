"""The gyro-only settings: 3D-rotation smoothing of the camera's orientation (IIR-SLERP,
UKF, the offline manifold regression's plan), each with the black-border projection
(``service.gyro.smoothing``). They register nothing: the output follows the camera's
slow rotation, as StabKal does for the 2D trajectory.

The output is a virtual global-shutter pinhole (focal ``zoom * f``, the principal point)
oriented ``R^`` (smoothed, camera -> world); with ``stab = R^-1 R^`` (virtual -> the frame's
middle-row camera) the applied warp, ideal middle-row px -> output px, is the homography

    W = K_out stab^-1 K^-1

and the per-row rolling-shutter homographies come before it (``sensor.Geometry``).
Registry: :data:`ROTATION_COMBINERS` (Mode -> factory); the stabilizer feeds each frame's
:class:`~service.engine.inertial.GyroFrame` to :meth:`RotationCombiner.observe`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import Matrix
from service.engine.config import EngineConfig, Mode, Space
from service.engine.geometry import SPACES
from service.engine.inertial import GyroFrame
from service.engine.modes import Step
from service.engine.warps import Warp
from service.gyro.camera import CameraModel
from service.gyro.rectify import output_matrix
from service.gyro.smoothing import (
    BorderConstraint,
    SlerpConfig,
    SlerpSmoother,
    SmoothResult,
    UkfConfig,
    UkfSmoother,
)


class Smoother(Protocol):
    border: BorderConstraint | None

    def update(self, r_meas: Rotation) -> SmoothResult: ...

    def reset(self) -> None: ...


class RotationCombiner:
    """A gyro-only mode: ``observe`` the frame's orientation, ``update`` gives the warp.

    Frames the IMU did not cover keep the last stabilising rotation (the output follows
    the frame as it was). The border constraint follows the calibrated focal length."""

    uses_registration = False
    uses_trajectory = False

    def __init__(
        self,
        identity: Warp,
        size: tuple[int, int],
        cfg: EngineConfig,
        smoother: Callable[[BorderConstraint | None], Smoother],
    ) -> None:
        self._size = size
        self._cfg = cfg.gyro
        self._smoother = smoother(None)
        self._border_f = 0.0
        self._camera: CameraModel | None = None
        self._stab = Rotation.identity()
        self.beta = 1.0
        self._identity = identity

    def reset(self, identity: Warp) -> None:
        self._identity = identity
        self._smoother.reset()
        self._stab = Rotation.identity()
        self.beta = 1.0

    def observe(self, frame: GyroFrame, index: int) -> None:
        """The gyro's view of the frame the next :meth:`update` is for."""
        cam = frame.camera
        self._camera = cam
        if abs(cam.f - self._border_f) > 1e-3 * cam.f:
            self._smoother.border = BorderConstraint(cam, self._cfg.zoom, self._cfg.margin_px)
            self._border_f = cam.f
        if not frame.ok:
            return
        res = self._smooth(frame, index)
        if res is not None:
            self._stab, self.beta = res.stab, res.beta

    def _smooth(self, frame: GyroFrame, index: int) -> SmoothResult | None:
        return self._smoother.update(frame.orientation)

    def advance(self, short: Warp | None) -> None:
        return None

    def registration_guesses(self) -> list[Warp]:
        return []

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        if self._camera is None:
            return Step(self._identity, False)
        w = applied_warp(self._camera, self._stab, self._cfg.zoom)
        try:
            return Step(SPACES[Space.PERSPECTIVE](w, *self._size), False)
        except (ValueError, np.linalg.LinAlgError):
            return Step(self._identity, False)

    def resync(self, applied: Warp) -> None:
        return None


def applied_warp(camera: CameraModel, stab: Rotation, zoom: float) -> Matrix:
    """``W = K_out stab^-1 K^-1``: the frame's middle-row ideal px -> output px."""
    k = camera.K
    w = output_matrix(camera, zoom) @ stab.inv().as_matrix() @ np.linalg.inv(k)
    return np.asarray(w / w[2, 2], dtype=np.float64)


class PlanCombiner(RotationCombiner):
    """gyro-regression: the virtual orientations come from a plan made offline (the
    manifold regression over the whole clip's measured orientations), by frame index."""

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        super().__init__(identity, size, cfg, lambda b: SlerpSmoother(SlerpConfig(alpha=0.0), b))
        self.plan: Rotation | None = None

    def _smooth(self, frame: GyroFrame, index: int) -> SmoothResult | None:
        plan = self.plan
        if plan is None or not 0 <= index < len(plan):
            return None
        r_hat = plan[index]
        return SmoothResult(r_hat, frame.orientation.inv() * r_hat, 1.0)


def _slerp(identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> RotationCombiner:
    g = cfg.gyro
    return RotationCombiner(
        identity, size, cfg, lambda b: SlerpSmoother(SlerpConfig(alpha=g.slerp_alpha), b)
    )


def _ukf(identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> RotationCombiner:
    g = cfg.gyro
    ukf = UkfConfig(accel_std=g.ukf_accel_std, meas_std_deg=g.ukf_meas_std_deg, fps=g.fps)
    return RotationCombiner(identity, size, cfg, lambda b: UkfSmoother(ukf, b))


ROTATION_COMBINERS: dict[Mode, Callable[[Warp, tuple[int, int], EngineConfig], RotationCombiner]]
ROTATION_COMBINERS = {Mode.SLERP: _slerp, Mode.UKF: _ukf, Mode.REGRESSION: PlanCombiner}


__all__ = ["ROTATION_COMBINERS", "PlanCombiner", "RotationCombiner", "applied_warp"]
