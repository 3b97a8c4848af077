"""Path optimisation between the two passes: from pass 1's motions to every frame's warp.

1. The global path ``S_t = S_{t-1} T_t`` (T_t: frame t -> t-1) as the 4D signal
   (scale, angle, x, y), x and y the displacement of the frame centre.
2. The bundled cell paths' offsets e_i(t), made spatially consistent by Eq. 1-2 (solved on
   the per-frame local motions, see ``plan_paths``).
3. Temporal smoothing of every signal: EMD, IMF ratios (Eq. 4), feature-centric Eq. 5.
   The global path's four components are smoothed once. The cells' offsets (N x 2RC px,
   spatially smooth after Eq. 1, hence nearly low-rank) are smoothed through their leading
   principal temporal modes (SVD; ``mesh.max_modes``, ``mesh.mode_energy``): each mode is
   a motion signal through the same EMD / Eq. 4 / Eq. 5, and every cell's smoothed offset
   is the same combination of the smoothed modes as its offset is of the modes. This costs
   a dozen EMDs and LPs per clip instead of 2RC + 4 = 132 (about 30 ms each), and
   neighbouring cells are smoothed alike; the modes left out (< 0.5 % of the energy) stay
   unsmoothed, i.e. they are followed, not removed.
4. ``C_t`` from the smoothed signals and ``B_i(t) = S_i(t)^-1 C_i(t)`` at every vertex.
Conventions: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from service.emd.config import EmdConfig
from service.emd.errors import EmdError
from service.emd.geometry import mesh_vertices, scale_angle, similarity
from service.emd.mesh import accumulate_offsets, mesh_samples, spatial_consistency
from service.emd.render import sample_mesh
from service.emd.results import Analysis, Plan, SignalFit
from service.emd.signal import smooth_signal
from service.emd.smoothing import feature_centric

Progress = Callable[[float], None]


def global_path(to_previous: NDArray[np.float64], centre: NDArray[np.float64]) -> tuple[
    NDArray[np.float64], NDArray[np.float64]
]:  # fmt: skip
    """(S (N, 3, 3), signal (N, 4)) of the chained path, frame t -> frame 0 px.

    to_previous: (N, 3, 3) similarities T_t (row 0 ignored). The angle is accumulated (not
    wrapped) so the signal is continuous through +-pi.
    """
    n = to_previous.shape[0]
    paths = np.empty((n, 3, 3))
    sig = np.empty((n, 4))
    s, angle, cur = 1.0, 0.0, np.eye(3)
    for t in range(n):
        if t > 0:
            cur = cur @ to_previous[t]
            ds, da = scale_angle(to_previous[t])
            s, angle = s * ds, angle + da
        paths[t] = cur
        moved = cur[:2, :2] @ centre + cur[:2, 2]
        sig[t] = (s, angle, moved[0] - centre[0], moved[1] - centre[1])
    return paths, sig


def path_from_signal(sig: NDArray[np.float64], centre: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3, 3) similarities from (N, 4) (scale, angle, x, y): the inverse of the above."""
    return np.stack([similarity(s, a, centre, np.array([x, y])) for s, a, x, y in sig])


def _smooth(
    sig: NDArray[np.float64], cfg: EmdConfig, unit: float
) -> tuple[NDArray[np.float64], SignalFit]:
    """One signal through Eq. 4 and, if enabled, Eq. 5 (``unit``: px per signal unit)."""
    t_hat, fit = smooth_signal(sig, cfg.signal)
    sm = cfg.smoothing
    if sm.enabled:
        t_hat = feature_centric(sig, t_hat, sm.window, sm.sigma / unit, sm.weight, sm.literal)
    return t_hat, fit


def offset_modes(
    offsets: NDArray[np.float64], max_modes: int, energy: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(modes (N, r) px, basis (r, 2RC) orthonormal rows) of the cells' offsets (N, R, C, 2):
    the leading r principal temporal modes, r <= max_modes, fewer once ``energy`` is held."""
    x = offsets.reshape(offsets.shape[0], -1)
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    e = s**2
    if float(e.sum()) <= 1e-18:
        return np.zeros((x.shape[0], 0)), np.zeros((0, x.shape[1]))
    r = int(np.searchsorted(np.cumsum(e) / e.sum(), energy) + 1)
    r = max(1, min(r, max_modes, s.shape[0]))
    return u[:, :r] * s[:r], vt[:r]


def smooth_offsets(offsets: NDArray[np.float64], cfg: EmdConfig) -> NDArray[np.float64]:
    """The cells' offsets after temporal smoothing of their principal modes (module doc)."""
    modes, basis = offset_modes(offsets, cfg.mesh.max_modes, cfg.mesh.mode_energy)
    x = offsets.reshape(offsets.shape[0], -1).copy()
    for k in range(modes.shape[1]):
        unit = float(np.abs(basis[k]).max())  # cell px per unit of the mode
        smoothed, _ = _smooth(modes[:, k], cfg, unit)
        x += np.outer(smoothed - modes[:, k], basis[k])
    return x.reshape(offsets.shape)


def plan_paths(analysis: Analysis, cfg: EmdConfig, progress: Progress | None = None) -> Plan:
    """The smoothed paths and every frame's mesh warp for a clip analysed by pass 1."""
    t0 = time.perf_counter()
    w, h = analysis.width, analysis.height
    rows, cols = cfg.mesh.rows, cfg.mesh.cols
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    motions = analysis.motions
    n = len(motions)
    to_prev = np.stack([m.to_previous for m in motions])
    paths, sig = global_path(to_prev, centre)
    residual = np.stack([m.cell_residual for m in motions])
    if residual.shape[1:3] != (rows, cols):
        raise EmdError(
            f"the analysis has a {residual.shape[1]}x{residual.shape[2]} mesh, the "
            f"configuration {rows}x{cols}: plan with the configuration that analysed"
        )
    saliency = np.stack([m.saliency for m in motions])
    # Eq. 1-2 on the per-frame local motions, then chained: with a saliency map that
    # changes from frame to frame, solving on the chained paths (hundreds of px apart
    # after a few seconds of parallax) turns every change of the weights into a jump of
    # the paths; on the increments the same change moves them by a fraction of a pixel.
    # With constant weights both are the same (Eq. 1's solution is linear in S).
    residual = spatial_consistency(residual, saliency, cfg.mesh.consistency, cfg.mesh.jacobi_iters)
    offsets = accumulate_offsets(paths[:, :2, :2], residual)

    half_diag = 0.5 * math.hypot(w, h)
    units = (half_diag, half_diag, 1.0, 1.0)  # px per unit of scale, angle, x, y
    smoothed = np.empty_like(sig)
    fits: list[SignalFit] = []
    for c in range(4):
        smoothed[:, c], fit = _smooth(sig[:, c], cfg, units[c])
        fits.append(fit)
        if progress is not None:
            progress((c + 1) / 5)
    smoothed_offsets = smooth_offsets(offsets, cfg)
    if progress is not None:
        progress(1.0)

    target = path_from_signal(smoothed, centre)
    base = np.linalg.inv(paths) @ target  # B_t = S_t^-1 C_t: output px -> input px
    verts = mesh_vertices(w, h, rows, cols)
    samples = mesh_samples(base, paths, offsets, smoothed_offsets, verts)
    warps = np.stack([_fit_warp(samples[t], verts) for t in range(n)])
    if cfg.render.neutral_zoom:
        samples, warps = neutral_zoom(samples, warps, verts, centre)
    return Plan(
        original=sig,
        smoothed=smoothed,
        offsets=offsets,
        smoothed_offsets=smoothed_offsets,
        vertices=samples,
        warps=warps,
        fits=tuple(fits),
        seconds=time.perf_counter() - t0,
    )


def neutral_zoom(
    samples: NDArray[np.float64],
    warps: NDArray[np.float64],
    verts: NDArray[np.float64],
    centre: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The plan's vertex samples (N, R+1, C+1, 2) and warps (N, 3, 3) after one zoom
    ``Z`` about ``centre`` for the whole clip, ``W'_t = Z W_t``, chosen so that the
    geometric mean of the warps' scales is 1. The new output vertex v reads the input
    where the old output read ``Z^-1 v = centre + g (v - centre)``."""
    scales = np.array([scale_angle(w / w[2, 2])[0] for w in warps])
    g = float(np.exp(np.mean(np.log(np.clip(scales, 1e-6, None)))))
    if not math.isfinite(g) or abs(g - 1.0) < 1e-9:
        return samples, warps
    xs = centre[0] + g * (np.asarray(verts[0, :, 0]) - centre[0])
    ys = centre[1] + g * (np.asarray(verts[:, 0, 1]) - centre[1])
    out = np.stack([sample_mesh(samples[t], verts, xs, ys) for t in range(samples.shape[0])])
    zoom = np.array(
        [[1 / g, 0.0, centre[0] * (1 - 1 / g)], [0.0, 1 / g, centre[1] * (1 - 1 / g)], [0, 0, 1]]
    )
    return np.asarray(out, dtype=np.float64), np.asarray(zoom @ warps, dtype=np.float64)


def _fit_warp(samples: NDArray[np.float64], verts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares homography input px -> output px through the mesh's vertices."""
    src = samples.reshape(-1, 2)
    dst = verts.reshape(-1, 2)
    hom, _ = cv2.findHomography(src, dst, 0)
    if hom is None:
        return np.eye(3)
    return np.asarray(hom / hom[2, 2], dtype=np.float64)
