"""Bundled per-cell paths and their spatial structure consistency (Section IV.B, Eq. 1-2).

Every cell's path shares the global path's linear part (its motion model is the global
similarity plus a per-cell translation), so a cell path differs from the global one only
by an offset ``e_i(t)`` (px, in reference-frame coordinates) and ``||D_i - D_j||`` of Eq. 1
is ``||e_i - e_j||``. Conventions: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from service.arrays import F64

Offsets = F64  # (N, rows, cols, 2) px

#: the 8-neighbourhood Omega(i) of Eq. 1 as (drow, dcol)
NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def accumulate_offsets(linear: NDArray[np.float64], residuals: Offsets) -> Offsets:
    """e_i(t) from the per-cell residual motions: ``e_i(t) = e_i(t-1) + L_{t-1} r_i(t)``.

    linear: (N, 2, 2), the linear part of the global path S_t. residuals: (N, rows, cols, 2)
    px, r_i(t) in frame t-1's px (row 0 is ignored: frame 0 has no previous frame).
    This is the translation difference of ``S_i(t) = S_i(t-1) Tr(r_i(t)) T_t`` and
    ``S(t) = S(t-1) T_t``.
    """
    n = residuals.shape[0]
    step = np.zeros_like(residuals)
    if n > 1:
        step[1:] = np.einsum("tab,tijb->tija", linear[:-1], residuals[1:])
    return np.asarray(np.cumsum(step, axis=0), dtype=np.float64)


def consistency_weights(saliency: NDArray[np.float64], lam: float) -> NDArray[np.float64]:
    """Pair weights w_ij = lam (Psi_i + Psi_j) of each cell's 8 neighbours, 0 where absent.

    saliency: (N, rows, cols). Returns (N, rows, cols, 8) in the order of ``NEIGHBOURS``.
    Each unordered pair appears in both cells' sums of Eq. 1, hence Psi_i + Psi_j.
    """
    n, rows, cols = saliency.shape
    w = np.zeros((n, rows, cols, 8))
    for k, (dr, dc) in enumerate(NEIGHBOURS):
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        own = saliency[:, r0:r1, c0:c1]
        other = saliency[:, r0 + dr : r1 + dr, c0 + dc : c1 + dc]
        w[:, r0:r1, c0:c1, k] = lam * (own + other)
    return w


def spatial_consistency(
    offsets: Offsets, saliency: NDArray[np.float64], lam: float, iters: int
) -> Offsets:
    """Minimiser of Eq. 1 over every frame at once, by Jacobi iteration (Eq. 2).

    ``min sum_i ||D_i - S_i||^2 + lam Psi_i sum_{j in Omega(i)} ||D_i - D_j||^2``; setting
    the gradient to zero gives ``D_i = (S_i + sum_j w_ij D_j) / (1 + sum_j w_ij)`` with
    ``w_ij = lam (Psi_i + Psi_j)``; a missing neighbour contributes nothing (the paper's
    ``D_j = D_i``). Jacobi starts at ``D^(0) = S`` and converges (the system is strictly
    diagonally dominant). offsets: (N, rows, cols, 2), one 2-vector per cell and frame
    (the planner passes the per-frame local motions r_i(t)); saliency: (N, rows, cols).
    """
    if iters == 0 or lam == 0.0:
        return offsets.copy()
    _, rows, cols, _ = offsets.shape
    w = consistency_weights(saliency, lam)
    denom = 1.0 + w.sum(axis=3)
    d = offsets.copy()
    for _ in range(iters):
        acc = offsets.copy()
        for k, (dr, dc) in enumerate(NEIGHBOURS):
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            nb = d[:, r0 + dr : r1 + dr, c0 + dc : c1 + dc]
            acc[:, r0:r1, c0:c1] += w[:, r0:r1, c0:c1, k, None] * nb
        d = acc / denom[..., None]
    return d


def consistency_energy(
    d: Offsets, offsets: Offsets, saliency: NDArray[np.float64], lam: float
) -> float:
    """Eq. 1 summed over frames: the data term plus the neighbour consistency term."""
    _, rows, cols, _ = d.shape
    data = float(((d - offsets) ** 2).sum())
    smooth = 0.0
    for dr, dc in NEIGHBOURS:
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        diff = d[:, r0:r1, c0:c1] - d[:, r0 + dr : r1 + dr, c0 + dc : c1 + dc]
        smooth += float((saliency[:, r0:r1, c0:c1, None] * diff**2).sum())
    return data + lam * smooth


def vertex_offsets(cells: Offsets) -> NDArray[np.float64]:
    """Per-vertex mean of the adjacent cells' values.

    cells: (N, rows, cols, 2); returns (N, rows + 1, cols + 1, 2).
    """
    pad = np.pad(cells, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    return np.asarray(
        0.25 * (pad[:, :-1, :-1] + pad[:, 1:, :-1] + pad[:, :-1, 1:] + pad[:, 1:, 1:]),
        dtype=np.float64,
    )


def mesh_samples(
    base: NDArray[np.float64],
    path: NDArray[np.float64],
    offsets: Offsets,
    smoothed_offsets: Offsets,
    vertices: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Input px sampled by every output mesh vertex: ``B_i(t) = S_i(t)^-1 C_i(t)``.

    base: (N, 3, 3), the global warp ``B_t = S_t^-1 C_t`` (output px -> input px). path:
    (N, 3, 3), S_t. offsets / smoothed_offsets: e_i(t) / its smoothed value. vertices:
    (rows+1, cols+1, 2) output px. Since the cells share S_t's linear part L_t,
    ``B_i(v) = B_t(v) + L_t^-1 (e~_i - e_i)``; a vertex takes the mean over its cells.
    Returns (N, rows+1, cols+1, 2) px.
    """
    v = vertices.reshape(-1, 2)
    homo = np.einsum("tab,vb->tva", base[:, :2, :2], v) + base[:, None, :2, 2]
    w = np.einsum("tb,vb->tv", base[:, 2, :2], v) + base[:, None, 2, 2]
    global_part = (homo / w[..., None]).reshape((base.shape[0], *vertices.shape))
    delta = vertex_offsets(smoothed_offsets - offsets)
    lin_inv = np.linalg.inv(path[:, :2, :2])
    local = np.einsum("tab,tijb->tija", lin_inv, delta)
    return np.asarray(global_part + local, dtype=np.float64)
