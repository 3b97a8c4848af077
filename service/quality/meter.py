"""fd, mpvd and fgr of a whole output video (offline CLI, benchmarks, evaluation)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.arrays import F64, U8
from service.engine.sensor import Geometry
from service.quality.measures import (
    FdParams,
    ForegroundRatio,
    FrameDisplacement,
    RunningMean,
    StreamingMpvd,
)
from service.quality.vibe import ViBe
from service.quality.view import PROC_WIDTH, MetricWarper, WarpedFrame


@dataclass(frozen=True, slots=True)
class QualitySummary:
    """Means over a sequence: fd in full-res px, mpvd in gray levels (0..255), fgr in [0, 1].
    Frames where a measure is undefined (fd: nothing tracked; mpvd/fgr: first frame) are left
    out of its mean."""

    n_frames: int
    fd: float
    mpvd: float
    fgr: float


class QualityMeter:
    """fd, mpvd and fgr of an output video, fed one (input frame, applied warp) at a time.

    The first frame fed is the reference of fd (its warped view) and initialises ViBe.
    ``fgr=False`` skips ViBe (the most expensive of the three)."""

    def __init__(
        self,
        full_size: tuple[int, int],
        proc_width: int = PROC_WIDTH,
        *,
        fgr: bool = True,
        seed: int = 0,
        fd_params: FdParams | None = None,
    ) -> None:
        self.warper = MetricWarper(full_size, proc_width)
        self._fd_params = fd_params
        self._fd: FrameDisplacement | None = None
        self._fd_stats = RunningMean()
        self._mpvd = StreamingMpvd()
        self._fgr = ForegroundRatio(ViBe(seed=seed)) if fgr else None
        self.n_frames = 0
        self.fd_values: list[float] = []
        self.mpvd_values: list[float] = []
        self.fgr_values: list[float] = []

    def reset_reference(self) -> None:
        """The next frame fed becomes the fd reference (e.g. after ``Stabilizer.reset_reference``);
        mpvd and fgr carry on."""
        self._fd = None

    def update(self, frame: U8, warp: F64 | None, geometry: Geometry | None = None) -> WarpedFrame:
        """Add one frame: (H, W[, 3]) uint8 input and its applied (3, 3) warp (None = id);
        ``geometry``: the frame's sensor geometry (``FrameResult.geometry``), so the view is
        the applied map."""
        view = self.warper(frame, warp, geometry)
        self.update_warped(view)
        return view

    def update_warped(self, view: WarpedFrame) -> None:
        """Add one already-warped processing-resolution view."""
        if self._fd is None:
            self._fd = FrameDisplacement(
                view.gray, view.valid, px_scale=1.0 / self.warper.scale, params=self._fd_params
            )
        fd = self._fd(view.gray, view.valid)
        self._fd_stats.add(fd)
        self.fd_values.append(fd)
        self.mpvd_values.append(self._mpvd.update(view.gray, view.valid))
        if self._fgr is not None:
            self.fgr_values.append(self._fgr.update(view.gray, view.valid))
        self.n_frames += 1

    def summary(self) -> QualitySummary:
        fgr = self._fgr.mean if self._fgr is not None else math.nan
        return QualitySummary(self.n_frames, self._fd_stats.mean, self._mpvd.mean, fgr)
