"""The calibration EKF's measurements: the rolling-shutter coplanarity constraint on a pair
of frames' tracks, in its three forms, with analytic Jacobians (calibration.py's docstring
derives them; conventions: docs/CONVENTIONS.md, "Gyro, rolling shutter and 3D rotation").

Every function takes the state ``x`` in SI units (layout below) and returns whitened rows:
residuals with unit noise and their Jacobians in the EKF's internal units (``SCALE``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer

# state layout and internal units (internal = SI / scale)
I_F, I_CX, I_CY, I_TR, I_TD = 0, 1, 2, 3, 4
I_B = slice(5, 8)
I_TH = slice(8, 11)
DIM = 11
SCALE = np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3])


class Constraint(StrEnum):
    """How the coplanarity of the normals ``n_k`` is used as a measurement."""

    COMMON = "common"  # epipolar distances in px, the translation direction T eliminated
    TRIPLETS = "triplets"  # the thesis: det[n_i | n_j | n_k] = 0 per disjoint triplet
    ROTATION = "rotation"  # no parallax (distant scene, hovering): reprojection, 2 px rows
    AUTO = "auto"  # per pair: ROTATION when its rows show no parallax, else COMMON


@dataclass(frozen=True, slots=True)
class Normals:
    """Coplanarity normals of N tracks and their derivatives, at one state.

    n: (N, 3) ``a_k x b_k``; dn_dx: (N, 3, DIM) w.r.t. the state, internal units;
    dn_dz: (N, 3, 4) w.r.t. the track's pixels (u0, v0, u1, v1); sigma: px.
    """

    n: F64
    dn_dx: F64
    dn_dz: F64
    sigma: float
    a0: F64  # (N, 3) bearings of the first frame's points, reference camera frame
    reproj: F64 | None = None  # (N, 2) whitened reprojection residual (ROTATION only)
    reproj_dx: F64 | None = None  # (N, 2, DIM) its Jacobian, internal units
    reproj_dg: F64 | None = None  # (N, 2, 3) its derivative by the gyro's error, per rad
    spans: F64 | None = None  # (N, 2) each track's exposure times (t_k, t'_k), gyro clock, s
    epi: Epipolar | None = None  # what the epipolar distance needs (COMMON only)


@dataclass(frozen=True, slots=True)
class Epipolar:
    """Pieces of the point-to-epipolar-line distance in the second frame (COMMON).

    c1: (N, 3, 3) camera at t'_k -> reference; da0: (N, 3, DIM) d a0 / d x (SI);
    da0_duv: (N, 3, 2); dcv: v (N, 3) -> (N, 3, DIM) d (C1 v) / d x (rotation parameters);
    u1: (N, 2) undistorted px of the second points; f, cx, cy: the intrinsics used.
    """

    c1: F64
    da0: F64
    da0_duv: F64
    dcv: Callable[[F64], F64]
    u1: F64
    f: float
    cx: float
    cy: float


def normals(
    x: F64,
    rotation: Callable[[F64], Rotation],
    t0: float,
    t1: float,
    p0: F64,
    p1: F64,
    imu: ImuBuffer,
    cam: CameraModel,
    constraint: Constraint,
    sigma_px: float,
    hold_principal_point: bool = False,
    correction: F64 | None = None,
    rate_lowpass_hz: float = 0.0,
) -> Normals | None:
    """The normals ``n_k = a_k x b_k`` at state x (SI) with analytic Jacobians.

    correction: (N, 3) rotation vectors, ROTATION rows only: the error of each track's
    integrated gyro rotation, in the camera at t'_k, that the rows are linearised at
    (``d = Exp(delta_k) C1^T a0``; calibration.py, ``GyroErrors``); rate_lowpass_hz: the
    low-pass of the rate the rows' time derivatives (t_d, t_r) read (0: the samples')."""
    h_img = float(cam.height)
    f, cx, cy, tr, td = x[I_F], x[I_CX], x[I_CY], x[I_TR], x[I_TD]
    bias = x[I_B]
    r_cg = rotation(x).as_matrix()
    n = p0.shape[0]
    pts = np.concatenate([p0, p1])
    rows = pts[:, 1]
    t_frame = np.concatenate([np.full(n, t0), np.full(n, t1)])
    times = t_frame + td + tr * rows / h_img
    t_ref = t0 + td + 0.5 * tr
    g = imu.orientations(times, bias, t_ref)
    w = imu.gyro_at(times, rate_lowpass_hz)
    if g is None or w is None:
        return None
    gm = g.as_matrix()  # (2N, 3, 3) gyro at t -> gyro at t_ref
    if correction is not None:  # C1 -> C1 Exp(-delta): G1 -> G1 Exp(-R_cg^T delta)
        gm[n:] = gm[n:] @ Rotation.from_rotvec(-correction @ r_cg).as_matrix()
    # (the products below are batched matmuls and hand-written crosses: the update runs
    # them on ~100-track arrays on every calibrated pair, where einsum's and np.cross's
    # per-call overhead was most of the calibration's cost)
    rg = r_cg @ gm
    c = rg @ r_cg.T  # (2N, 3, 3) camera at t -> camera at t_ref
    w_cam = (w - bias) @ r_cg.T  # (2N, 3) camera-frame rate
    m, dm_dk, dm_duv = bearings(pts, f, cx, cy, cam)
    a = _apply(c, m)

    # d a / d x, (2N, 3, DIM), SI units
    da = np.zeros((2 * n, 3, DIM))
    da[:, :, I_F : I_CY + 1] = c @ dm_dk
    wxm = _apply(c, cross(w_cam, m))  # d a / d t = C (w x m)
    da[:, :, I_TD] = wxm
    da[:, :, I_TR] = wxm * (rows / h_img)[:, None]
    m_g = m @ r_cg  # R_cg^T m
    dt_ref = (times - t_ref)[:, None, None]
    da[:, :, I_B] = dt_ref * (rg @ skew(m_g))
    da[:, :, I_TH] = c @ skew(m) - skew(a)
    if hold_principal_point:
        da[:, :, I_CX] = da[:, :, I_CY] = 0.0
    da_duv = c @ dm_duv  # (2N, 3, 2)

    a0, a1 = a[:n], a[n:]
    nk = cross(a0, a1)  # (N, 3)
    # d n / d x = da0 x a1 - da1 x a0, column-wise
    dn = cross_columns(da[:n], a1) - cross_columns(da[n:], a0)
    dn_z = np.concatenate(  # (N, 3, 4): u0, v0, u1, v1
        [cross_columns(da_duv[:n], a1), -cross_columns(da_duv[n:], a0)], axis=2
    )
    if not np.isfinite(nk).all() or not np.isfinite(dn).all():
        return None
    c1 = c[n:]

    def dcv_fn(v: F64) -> F64:
        """d (C1 v) / d x for fixed v (N, 3): the rotation parameters' columns (SI)."""
        out = np.zeros((n, 3, DIM))
        wxv = _apply(c1, cross(w_cam[n:], v))
        out[:, :, I_TD] = wxv
        out[:, :, I_TR] = wxv * (rows[n:] / h_img)[:, None]
        out[:, :, I_B] = dt_ref[n:] * (rg[n:] @ skew(v @ r_cg))
        out[:, :, I_TH] = c1 @ skew(v) - skew(_apply(c1, v))
        return out

    epi = None
    if constraint in (Constraint.COMMON, Constraint.AUTO):
        u1 = m[n:, :2] * f + np.array([cx, cy])
        epi = Epipolar(c1, da[:n], da_duv[:n], dcv_fn, u1, f, cx, cy)
    if constraint not in (Constraint.ROTATION, Constraint.AUTO):
        return Normals(nk, dn * SCALE, dn_z, sigma_px, a0, epi=epi)

    # no parallax: the first frame's point, rotated into the second frame's camera at the
    # row time of its track, reprojects onto the tracked pixel: r = project(C1^T a0) - u1
    c1t = np.swapaxes(c1, 1, 2)
    d = _apply(c1t, a0)  # C1^T a0, camera at t'_k
    dd = c1t @ (da[:n] - dcv_fn(d))  # d d / d x (SI)
    proj, dp_dd, dp_dk = projection(d, f, cx, cy, cam)
    dp = dp_dd @ dd
    dp[:, :, I_F : I_CY + 1] += dp_dk
    if hold_principal_point:
        dp[:, :, I_CX] = dp[:, :, I_CY] = 0.0
    j0 = dp_dd @ c1t @ da_duv[:n]  # d p / d u0, (N, 2, 2)
    cov = sigma_px**2 * (np.eye(2) + j0 @ np.swapaxes(j0, 1, 2))
    chol = np.linalg.cholesky(cov)
    res = np.asarray(np.linalg.solve(chol, (proj - p1)[:, :, None])[:, :, 0], np.float64)
    jac = np.asarray(np.linalg.solve(chol, dp * SCALE), np.float64)
    # a gyro error delta (camera at t'_k) turns d into Exp(delta) d = d - [d]x delta
    jac_g = np.asarray(np.linalg.solve(chol, -(dp_dd @ skew(d))))
    if not (np.isfinite(res).all() and np.isfinite(jac).all() and np.isfinite(jac_g).all()):
        return None
    spans = np.stack([times[:n], times[n:]], axis=1)
    return Normals(nk, dn * SCALE, dn_z, sigma_px, a0, res, jac, jac_g, spans, epi)


def projection(
    d: F64, f: float, cx: float, cy: float, template: CameraModel
) -> tuple[F64, F64, F64]:
    """Pixels (N, 2) of directions d (N, 3), d p / d d (N, 2, 3), d p / d (f, cx, cy)
    (N, 2, 3). Analytic without distortion, central differences through OpenCV with it."""
    n = d.shape[0]
    if not template.has_distortion:
        xy = d[:, :2] / d[:, 2:3]
        p = xy * f + np.array([cx, cy])
        dpd = np.zeros((n, 2, 3))
        dpd[:, 0, 0] = dpd[:, 1, 1] = f / d[:, 2]
        dpd[:, :, 2] = -f * xy / d[:, 2:3]
        dk = np.zeros((n, 2, 3))
        dk[:, :, 0] = xy
        dk[:, 0, 1] = dk[:, 1, 2] = 1.0
        return p, dpd, dk

    def proj(ff: float, ccx: float, ccy: float, v: F64) -> F64:
        return template.model_copy(update={"focal_px": ff, "cx": ccx, "cy": ccy}).project(v)

    p = proj(f, cx, cy, d)
    eps_d = 1e-6 * np.abs(d[:, 2:3])
    cols = []
    for k in range(3):
        e = np.zeros((1, 3))
        e[0, k] = 1.0
        cols.append((proj(f, cx, cy, d + eps_d * e) - proj(f, cx, cy, d - eps_d * e)) / (2 * eps_d))
    dpd = np.stack(cols, axis=2)
    eps = 1e-2
    dk = np.stack(
        [
            (proj(f + eps, cx, cy, d) - proj(f - eps, cx, cy, d)) / (2 * eps),
            (proj(f, cx + eps, cy, d) - proj(f, cx - eps, cy, d)) / (2 * eps),
            (proj(f, cx, cy + eps, d) - proj(f, cx, cy - eps, d)) / (2 * eps),
        ],
        axis=2,
    )
    return p, dpd, dk


def triplet_rows(nm: Normals, triplets: NDArray[np.int64]) -> tuple[F64, F64]:
    """The thesis's measurement: ``det[n_i | n_j | n_k]`` per triplet, whitened by its
    effective noise ``J sigma^2 J^T`` (J = d det / d pixels): (h (M,), H (M, DIM))."""
    i, j, k = triplets[:, 0], triplets[:, 1], triplets[:, 2]
    n, dn, dz = nm.n, nm.dn_dx, nm.dn_dz
    ni, nj, nk = n[i], n[j], n[k]
    cof_i, cof_j, cof_k = np.cross(nj, nk), np.cross(nk, ni), np.cross(ni, nj)
    h = np.einsum("mi,mi->m", ni, cof_i)
    H = (
        np.einsum("mi,mij->mj", cof_i, dn[i])
        + np.einsum("mi,mij->mj", cof_j, dn[j])
        + np.einsum("mi,mij->mj", cof_k, dn[k])
    )
    jz = np.concatenate(
        [
            np.einsum("mi,mij->mj", cof_i, dz[i]),
            np.einsum("mi,mij->mj", cof_j, dz[j]),
            np.einsum("mi,mij->mj", cof_k, dz[k]),
        ],
        axis=1,
    )
    sd = nm.sigma * np.linalg.norm(jz, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return h / sd, H / sd[:, None]


def rotation_rows(nm: Normals) -> tuple[F64, F64]:
    """No-parallax measurement: the first frame's bearing, rotated by the gyro into the
    camera at the second point's row time, reprojects onto the tracked pixel. Two rows per
    track in px, whitened by ``sigma^2 (I + J0 J0^T)`` (J0 = d p / d u0): (r (N, 2),
    H (N, 2, DIM)). Valid when the translation between the two exposures is negligible
    against the depth (parallax below the track noise)."""
    assert nm.reproj is not None and nm.reproj_dx is not None
    return nm.reproj, nm.reproj_dx


def plane_normal(n: F64, wts: F64) -> F64:
    """Unit vector T minimising sum w_k (T . n_k)^2: the translation direction (3,)."""
    _, vecs = np.linalg.eigh((n * wts[:, None]).T @ n)
    return np.asarray(vecs[:, 0], dtype=np.float64)


def common_rows(nm: Normals, keep: NDArray[np.bool_]) -> EpiRows | None:
    """Whitened point-to-epipolar-line distances of every track (N,), their Jacobians
    (N, DIM) and T-derivatives (N, 3), with T the best plane normal of the kept normals.

    The plane through the camera centre containing T and ``a_k`` has the normal
    ``nu = C1^T (T x a_k)`` in the camera at t'_k; its image is the epipolar line, and the
    residual is the signed distance (undistorted px) of the tracked point ``u'_k`` from it:

        r_k = (nu_x (u'_x - cx) + nu_y (u'_y - cy) + f nu_z) / |nu_xy|

    Affine in ``u'_k`` with a unit normal, so the second point's noise does not correlate
    with the Jacobian; the first point's enters through the smooth ``a_k``. Noise variance
    ``sigma^2 (1 + |d r / d u_k|^2)``."""
    if keep.sum() < 3 or nm.epi is None:
        return None
    e = nm.epi
    t = plane_normal(nm.n[keep], np.ones(int(keep.sum())))
    tt = np.broadcast_to(t, nm.a0.shape)
    w = cross(tt, nm.a0)  # T x a0
    c1t = np.swapaxes(e.c1, 1, 2)
    nu = _apply(c1t, w)
    norm = np.linalg.norm(nu[:, :2], axis=1)
    if not np.all(norm > 0):
        return None
    du = e.u1 - np.array([e.cx, e.cy])
    r = (nu[:, 0] * du[:, 0] + nu[:, 1] * du[:, 1] + e.f * nu[:, 2]) / norm
    dr_dnu = np.stack(
        [
            du[:, 0] / norm - r * nu[:, 0] / norm**2,
            du[:, 1] / norm - r * nu[:, 1] / norm**2,
            e.f / norm,
        ],
        axis=1,
    )
    # d nu / d x = C1^T (T x d a0) + d (C1^T) w = C1^T (T x d a0) - C1^T dcv(nu)
    t_da0 = -cross_columns(e.da0, tt)
    dnu = c1t @ (t_da0 - e.dcv(nu))
    dr_c1t = (dr_dnu[:, None, :] @ c1t)[:, 0]  # dr_dnu C1^T, (N, 3)
    H = np.asarray((dr_dnu[:, None, :] @ dnu)[:, 0], np.float64)
    H[:, I_F] += nu[:, 2] / norm
    H[:, I_CX] -= nu[:, 0] / norm
    H[:, I_CY] -= nu[:, 1] / norm
    if np.all(e.da0[:, :, I_CX] == 0.0):  # principal point held
        H[:, I_CX] = H[:, I_CY] = 0.0
    dr_du0 = (dr_c1t[:, None, :] @ -cross_columns(e.da0_duv, tt))[:, 0]
    sd = nm.sigma * np.sqrt(1.0 + np.sum(dr_du0**2, axis=1))
    # d r / d T = dr_dnu C1^T (-[a0]x)
    dr_dt = -(dr_c1t[:, None, :] @ skew(nm.a0))[:, 0]
    return EpiRows(r / sd, H * SCALE / sd[:, None], t, dr_dt / sd[:, None])


@dataclass(frozen=True, slots=True)
class EpiRows:
    r: F64  # (N,) whitened residuals
    H: F64  # (N, DIM) whitened Jacobian, internal units
    t: F64  # (3,) the plane normal (translation direction)
    dt: F64  # (N, 3) whitened d r / d T


def common_projected(nm: Normals, keep: NDArray[np.bool_]) -> tuple[F64, F64] | None:
    """All kept tracks' epipolar distances with the translation direction T eliminated:
    projected onto the orthogonal complement of their derivative with respect to T's two
    degrees of freedom (first-order elimination of the nuisance, as in MSCKF). K tracks
    give K - 2 independent unit-noise rows."""
    rows = common_rows(nm, keep)
    if rows is None:
        return None
    basis = np.linalg.svd(rows.t.reshape(1, 3))[2][1:].T  # (3, 2), orthonormal, _|_ T
    a = rows.dt[keep] @ basis  # (K, 2)
    q, _ = np.linalg.qr(a, mode="complete")
    q_perp = q[:, 2:]
    return q_perp.T @ rows.r[keep], q_perp.T @ rows.H[keep]


def skew(v: F64) -> F64:
    """(N, 3) -> (N, 3, 3) cross-product matrices: skew(v) @ u = v x u."""
    out = np.zeros((v.shape[0], 3, 3))
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out[:, 0, 1], out[:, 0, 2] = -z, y
    out[:, 1, 0], out[:, 1, 2] = z, -x
    out[:, 2, 0], out[:, 2, 1] = -y, x
    return out


def cross(u: F64, v: F64) -> F64:
    """Row-wise u x v of (N, 3) arrays (np.cross, without its per-call axis handling)."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def cross_columns(u: F64, v: F64) -> F64:
    """Every column of u (N, 3, K) crossed with v (N, 3): (N, 3, K)."""
    return cross(u, v[:, :, None])


def _apply(m: F64, v: F64) -> F64:
    """(N, 3, 3) matrices times (N, 3) vectors: (N, 3)."""
    return np.asarray((m @ v[:, :, None])[:, :, 0], np.float64)


def bearings(
    pts: F64, f: float, cx: float, cy: float, template: CameraModel
) -> tuple[F64, F64, F64]:
    """Undistorted bearings m = K^-1 u (N, 3, z = 1), dm/d(f, cx, cy) (N, 3, 3), dm/d(u, v)
    (N, 3, 2). Analytic without distortion, central differences through OpenCV's
    undistortion with it."""
    n = pts.shape[0]
    if not template.has_distortion:
        xy = (pts - np.array([cx, cy])) / f
        m = np.concatenate([xy, np.ones((n, 1))], axis=1)
        dk = np.zeros((n, 3, 3))
        dk[:, 0, 0] = -xy[:, 0] / f
        dk[:, 1, 0] = -xy[:, 1] / f
        dk[:, 0, 1] = -1.0 / f
        dk[:, 1, 2] = -1.0 / f
        duv = np.zeros((n, 3, 2))
        duv[:, 0, 0] = duv[:, 1, 1] = 1.0 / f
        return m, dk, duv

    def norm(ff: float, ccx: float, ccy: float, p: F64) -> F64:
        cam = template.model_copy(update={"focal_px": ff, "cx": ccx, "cy": ccy})
        return cam.normalize(p)

    m = norm(f, cx, cy, pts)
    eps = 1e-2
    dk = np.stack(
        [
            (norm(f + eps, cx, cy, pts) - norm(f - eps, cx, cy, pts)) / (2 * eps),
            (norm(f, cx + eps, cy, pts) - norm(f, cx - eps, cy, pts)) / (2 * eps),
            (norm(f, cx, cy + eps, pts) - norm(f, cx, cy - eps, pts)) / (2 * eps),
        ],
        axis=2,
    )
    ex, ey = np.array([eps, 0.0]), np.array([0.0, eps])
    duv = np.stack(
        [
            (norm(f, cx, cy, pts + ex) - norm(f, cx, cy, pts - ex)) / (2 * eps),
            (norm(f, cx, cy, pts + ey) - norm(f, cx, cy, pts - ey)) / (2 * eps),
        ],
        axis=2,
    )
    return m, dk, duv
