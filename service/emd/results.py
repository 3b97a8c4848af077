"""Values the offline stabilizer returns. Frozen; arrays are never modified after creation.

Directions, units and coordinate spaces: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix as Mat3


@dataclass(frozen=True, slots=True)
class NeighbourLink:
    """A neighbour of frame t that qualified for the adaptive temporal range.

    offset: k - t (negative: an earlier frame). ratio: the SIFT match ratio (share of the
    ratio-test matches that are MSAC inliers). homography: (3, 3) float64, frame-t px ->
    frame-k px (full resolution).
    """

    offset: int
    ratio: float
    homography: Mat3


@dataclass(frozen=True, slots=True)
class FrameMotion:
    """Pass 1's result for frame t.

    ok: the motion to frame t-1 was estimated (False on frame 0 and on failures, where the
    motion is the identity). to_previous: (3, 3) similarity, frame-t px -> frame-(t-1) px.
    homography: (3, 3), the MSAC homography frame t -> frame t-1 (identity when not ok).
    cell_residual: (rows, cols, 2) px, per cell where frame t-1 sees the cell's content
    minus where ``to_previous`` puts it (Eq. 1's local motion, in frame t-1's px).
    saliency: (rows, cols) in [0, 1], Psi_i of frame t. features: SIFT keypoints of frame t;
    matches / inliers: of the pair (t, t-1). back_links: neighbours t-1, t-2, ... of the
    adaptive range (completion only), nearest first, contiguous.
    """

    index: int
    ok: bool
    to_previous: Mat3
    homography: Mat3
    cell_residual: NDArray[np.float64]
    saliency: NDArray[np.float64]
    features: int = 0
    matches: int = 0
    inliers: int = 0
    back_links: tuple[NeighbourLink, ...] = ()


@dataclass(frozen=True, slots=True)
class Analysis:
    """Pass 1 over a clip. width, height: full-res px; proc: (w, h) SIFT image size.

    seconds: wall-clock time of pass 1 (decoding by the source included).
    """

    width: int
    height: int
    proc: tuple[int, int]
    motions: tuple[FrameMotion, ...]
    seconds: float = 0.0

    @property
    def n_frames(self) -> int:
        return len(self.motions)

    @property
    def failed_frames(self) -> int:
        """Frames after the first whose motion could not be estimated."""
        return sum(1 for m in self.motions[1:] if not m.ok)


@dataclass(frozen=True, slots=True)
class SignalFit:
    """The IMF-ratio optimisation of one 1-D signal (Eq. 3-4).

    alphas: (K,) the ratios, residue last (for a segmented signal, their mean over the
    segments). objective: Eq. 4 at ``alphas`` (summed over segments). gap: primal minus
    dual objective (about 0 at the optimum: the LP's certificate; the largest over
    segments). segments: how many LPs were solved (1 unless the signal is longer than
    ``SignalConfig.lp_segment``).
    """

    alphas: NDArray[np.float64]
    objective: float
    gap: float
    segments: int = 1

    @property
    def n_imfs(self) -> int:
        return int(self.alphas.shape[0])


@dataclass(frozen=True, slots=True)
class Plan:
    """The optimised paths and every frame's warp.

    original, smoothed: (N, 4) the global path S_t and its final smoothed version as
    (scale, angle rad, x px, y px), x and y the displacement of the frame centre.
    offsets, smoothed_offsets: (N, rows, cols, 2) px, per-cell deviations of the bundled
    paths from the global one, after Eq. 1 / after temporal smoothing.
    vertices: (N, rows + 1, cols + 1, 2) float64, for each output mesh vertex the input px
    it samples (output px -> input px, the B_t of the paper). warps: (N, 3, 3), a homography
    fitted to the vertices, input px -> output px (the project's applied-warp convention).
    fits: the IMF-ratio fits of the four global components, in that order.
    """

    original: NDArray[np.float64]
    smoothed: NDArray[np.float64]
    offsets: NDArray[np.float64]
    smoothed_offsets: NDArray[np.float64]
    vertices: NDArray[np.float64]
    warps: NDArray[np.float64]
    fits: tuple[SignalFit, ...]
    seconds: float = 0.0


@dataclass(frozen=True, slots=True)
class RenderedFrame:
    """One output frame of pass 2.

    image: (H, W, 3) uint8 BGR. missing: share of the output the input frame does not
    cover. filled: share filled from neighbours; extrapolated: share filled by
    extrapolation (both 0 without completion). neighbours_used: frames that contributed.
    completion_seconds: wall-clock time spent completing this frame.
    """

    index: int
    image: NDArray[np.uint8]
    missing: float
    filled: float = 0.0
    extrapolated: float = 0.0
    neighbours_used: int = 0
    completion_seconds: float = 0.0


@dataclass(frozen=True, slots=True)
class Report:
    """A whole run: frame counts, shares averaged over frames, wall-clock seconds per stage
    (render_seconds includes completion_seconds; both passes include the source's own
    decoding time)."""

    frames: int
    failed_frames: int
    mean_missing: float
    mean_filled: float
    mean_extrapolated: float
    analysis_seconds: float
    plan_seconds: float
    render_seconds: float
    completion: bool
    completion_seconds: float = 0.0

    @property
    def seconds(self) -> float:
        return self.analysis_seconds + self.plan_seconds + self.render_seconds

    @property
    def fps(self) -> float:
        """Frames per wall-clock second of the whole run (both passes and the plan)."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")
