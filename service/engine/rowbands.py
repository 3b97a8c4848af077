"""Rolling shutter without an IMU: a mixture of homographies over row bands, fitted from
the image (docs/CONVENTIONS.md, "Rolling shutter from the image").

A rolling-shutter frame exposes its rows one after another, so under vibration each row
band sees the scene through its own homography. Around the engine's registration ``R``
(frame ideal px -> reference ideal px, one homography per frame) the rows are modelled as

    H(y) = R N^-1 P(delta(y)) N,   delta(y) = sum_k w_k(y) delta_k

with ``N`` the normalisation of the frame (centre, half-width), ``P(delta)`` the identity
plus the 8 homography parameters ``delta``, and ``w_k`` Gaussian weights of the row y over
``bands`` band centres (normalised to sum to 1). The per-band parameters come from one
linear least-squares problem on the point correspondences (the residuals ``r - R(p)``
linearised in ``delta``), regularised by the second differences of neighbouring bands
(the wobble is smooth in time), by a weak pull to zero, and by a gauge that makes the
row-average of ``delta`` zero (``R`` keeps the frame's pose: the filters stay untouched).
Robust: points farther than ``outlier_px`` from ``R`` (moving objects) are left out, then
those farther than 3 robust sigmas from the fit, twice. The data are weighed by the
tracks' noise measured from the residuals of the fit before (at least ``track_sigma_px``):
in low light the tracks are noisier, and weighed as if they were not they pull the
bands into their noise (SYNTHETIC sweep clip s21, every effect at once, 720p: 1.158 ->
1.120 px mean; s43: 1.608 -> 1.446; the nine rolling-shutter clips without low light
unchanged).

The reference frame has its own rolling-shutter distortion, and the reference view is the
ideal global-shutter camera at its middle row. A frame's fitted ``delta_i(y)`` measures its
own wobble plus the reference's (the registration maps to the reference *image*): to first
order ``delta_i(y) = q_i(y) + shape_0(y)``. The wobble ``q_i`` of a vibrating camera is
zero-mean over time, so the running mean of ``delta_i`` over the accepted frames converges
to ``shape_0``; the output is corrected by ``post(y) = N^-1 P(-(shape_0(y) - shape_0(mid))) N``
(reference rows), which leaves the reference's middle row in place. A static row pattern
common to every frame is unobservable from images alone (it is indistinguishable from the
scene): this zero-mean prior is what fixes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from service.arrays import F64, Matrix, Points
from service.engine.config import RollingShutterConfig
from service.engine.geometry import Scaling
from service.engine.image import Gray
from service.engine.lens import Lens
from service.engine.sensor import RowMaps
from service.engine.warps import apply_matrix

N_PARAMS = 8
_MIN_POINTS = 24
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
"""The median of the norm of a 2D Gaussian vector of unit sigma per coordinate."""


def band_weights(y: F64, centres: F64) -> F64:
    """(N, K) Gaussian weights of rows y (N,) over band centres (K,), sigma = the spacing,
    normalised per row."""
    sigma = float(centres[1] - centres[0]) if centres.shape[0] > 1 else 1e9
    d = (np.asarray(y, np.float64).reshape(-1, 1) - centres.reshape(1, -1)) / sigma
    w = np.exp(-0.5 * d * d)
    return np.asarray(w / w.sum(axis=1, keepdims=True), dtype=np.float64)


def _basis(pn: F64) -> F64:
    """(N, 2, 8) d P(delta) pn / d delta at normalised points pn (N, 2), delta = 0."""
    x, y = pn[:, 0], pn[:, 1]
    z, o = np.zeros_like(x), np.ones_like(x)
    bx = np.stack([x, y, o, z, z, z, -x * x, -x * y], axis=1)
    by = np.stack([z, z, z, x, y, o, -x * y, -y * y], axis=1)
    return np.stack([bx, by], axis=1)


def _jacobian(m: Matrix, p: F64) -> F64:
    """(N, 2, 2) Jacobian of the homography m at points p (N, 2)."""
    hom = np.concatenate([p, np.ones((p.shape[0], 1))], axis=1) @ m.T
    z = hom[:, 2:3]
    q = hom[:, :2] / z
    j = (m[None, :2, :2] - q[:, :, None] * m[None, 2:3, :2]) / z[:, :, None]
    return np.asarray(j, dtype=np.float64)


def perturbation(delta: F64) -> F64:
    """(M, 3, 3) ``P(delta)`` of parameters (M, 8)."""
    d = np.asarray(delta, np.float64).reshape(-1, N_PARAMS)
    m = np.zeros((d.shape[0], 3, 3))
    m[:, 0, :] = d[:, 0:3]
    m[:, 1, :] = d[:, 3:6]
    m[:, 2, :2] = d[:, 6:8]
    return np.asarray(m + np.eye(3)[None], dtype=np.float64)


@dataclass(frozen=True, slots=True)
class BandFit:
    """One frame's mixture: band centres (K,) full-res rows, parameters (K, 8) in the
    normalised frame, the normalisation (centre (2,), scale), the inliers used."""

    centres: F64
    delta: F64
    centre: F64
    scale: float
    inliers: int

    @property
    def shape(self) -> F64:
        """(K, 8) the parameters with their row-average removed: the wobble alone."""
        return np.asarray(self.delta - _row_mean(self.centres) @ self.delta, np.float64)

    def params(self, y: F64) -> F64:
        """(N, 8) delta at rows y."""
        return np.asarray(band_weights(y, self.centres) @ self.delta, dtype=np.float64)

    def row_maps(self, height: int, samples: int = 33, sign: float = 1.0) -> RowMaps:
        """The per-row homographies ``N^-1 P(sign delta(y)) N`` (px) at ``samples`` rows."""
        ys = np.linspace(0.0, height - 1.0, samples)
        return RowMaps(ys, to_pixels(perturbation(sign * self.params(ys)), self.centre, self.scale))

    def rescaled(self, s: Matrix, size: tuple[int, int]) -> BandFit:
        """The same mixture on frames of ``size``, the same view scaled by ``s`` (px -> px,
        an axis-aligned scaling: a camera's scaler)."""
        centre, scale = frame_normalisation(size)
        a = _normalised(s, (self.centre, self.scale), (centre, scale))
        centres = s[1, 1] * self.centres + s[1, 2]
        return BandFit(centres, conjugated(self.delta, a), centre, scale, self.inliers)


def frame_normalisation(size: tuple[int, int]) -> tuple[F64, float]:
    """``N`` of frames of ``size``: (centre ``((w - 1) / 2, (h - 1) / 2)``, half-width)."""
    w, h = size
    return np.array([(w - 1) / 2.0, (h - 1) / 2.0]), w / 2.0


def _norm(centre: F64, scale: float) -> F64:
    """``N``: frame px -> the normalised frame."""
    return np.array(
        [[1.0 / scale, 0.0, -centre[0] / scale], [0.0, 1.0 / scale, -centre[1] / scale], [0, 0, 1]]
    )


def to_pixels(p: F64, centre: F64, scale: float) -> F64:
    """(M, 3, 3) normalised-frame homographies -> px: ``N^-1 P N``."""
    n = _norm(centre, scale)
    out = np.linalg.inv(n) @ p @ n  # matmul broadcasts; a 3-operand einsum was 10x slower
    return np.asarray(out / out[:, 2:3, 2:3], dtype=np.float64)


def _normalised(s: Matrix, old: tuple[F64, float], new: tuple[F64, float]) -> F64:
    """``A = N' s N^-1``: the scaling ``s`` (px -> px) between two normalised frames. The
    identity for a uniform pixel-centre scaling (``Scaling``): the normalised frame (centre
    ``(w - 1) / 2``, half-width ``w / 2``) does not depend on the resolution."""
    return np.asarray(_norm(*new) @ s @ np.linalg.inv(_norm(*old)), dtype=np.float64)


def conjugated(delta: F64, a: F64) -> F64:
    """(..., 8) the parameters of ``A P(delta) A^-1`` for an affine ``A`` (exact when ``A``
    has no offset, the identity for ``A = I``): linear in ``delta``, so running sums of
    parameters convert alike."""
    d = np.asarray(delta, np.float64)
    c = a @ (perturbation(d) - np.eye(3)) @ np.linalg.inv(a)
    out = np.concatenate([c[:, 0, :], c[:, 1, :], c[:, 2, :2]], axis=1)
    return np.asarray(out.reshape(d.shape), dtype=np.float64)


def fit_bands(
    src: F64,
    dst: F64,
    rows: F64,
    base: Matrix,
    size: tuple[int, int],
    cfg: RollingShutterConfig,
    gauge: bool = True,
) -> BandFit | None:
    """Fit the mixture around ``base`` to correspondences: ``src`` (N, 2) frame ideal px
    exposed at sensor rows ``rows`` (N,), ``dst`` (N, 2) reference ideal px; None with too
    few points. Full-res px throughout. ``gauge``: the row-average of the perturbation is
    zero (the base keeps the frame's pose); False: the bands also correct the base (only
    the prior holds them)."""
    w, h = size
    centres = np.linspace(0.0, h - 1.0, cfg.bands)
    centre, scale = frame_normalisation(size)
    ok = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1) & np.isfinite(rows)
    src, dst, rows = src[ok], dst[ok], rows[ok]
    if src.shape[0] < _MIN_POINTS:
        return None
    # a moving object is far from the single homography; the wobble is a few px at most
    e = dst - apply_matrix(base, src)  # (N, 2) residual of the single homography
    keep = np.linalg.norm(e, axis=1) <= cfg.outlier_px * w / 1280.0
    # the per-point pieces of the normal equations, once for the three reweightings
    jb = np.matmul(_jacobian(base, src), _basis((src - centre) / scale)) * scale  # (N, 2, 8)
    wts = band_weights(rows, centres)  # (N, K)
    blocks = _point_blocks(jb)  # (N, 36)
    jte = np.einsum("nip,ni->np", jb, e)  # (N, 8) jb_n^T e_n
    delta = np.zeros((cfg.bands, N_PARAMS))
    noise = cfg.track_sigma_px
    for _ in range(3):
        if keep.sum() < _MIN_POINTS:
            return None
        delta = _solve(wts[keep], blocks[keep], jte[keep], centres, scale, cfg, gauge, noise)
        res = _residuals(src, dst, wts, base, centre, scale, delta)
        median = float(np.median(res[keep]))
        sigma = max(1.4826 * median, cfg.min_sigma_px)
        keep = res <= 3.0 * sigma
        # the tracks' noise per coordinate, measured: the median of the norm of a 2D
        # Gaussian residual is 1.1774 sigma (low light, blur: noisier tracks, more prior)
        noise = max(cfg.track_sigma_px, median / RAYLEIGH_MEDIAN)
    return BandFit(centres, delta, centre, scale, int(keep.sum()))


def _solve(
    wts: F64,
    blocks: F64,
    jte: F64,
    centres: F64,
    scale: float,
    cfg: RollingShutterConfig,
    gauge: bool,
    sig: float,
) -> F64:
    """The mixture's parameters (K, 8) from the kept points' band weights (N, K), Gram
    blocks (N, 36, ``_point_blocks``) and ``jb_n^T e_n`` (N, 8), with the priors; ``sig``:
    the tracks' noise per coordinate (px)."""
    k = centres.shape[0]
    ata = _gram(wts, blocks) / sig**2
    # a^T e, a = the (2N, 8K) rows w_nk jb_n: per band, the weighted sum of jb_n^T e_n
    atb = (wts.T @ jte).reshape(-1) / sig**2
    reg = _prior(
        tuple(float(c) for c in centres),
        scale,
        cfg.shift_px,
        cfg.linear_px,
        cfg.curvature_px,
        gauge,
    )
    sol = np.linalg.solve(ata + reg, atb)
    return np.asarray(sol.reshape(k, N_PARAMS), dtype=np.float64)


@lru_cache(maxsize=16)
def _prior(
    centres: tuple[float, ...],
    scale: float,
    shift_px: float,
    linear_px: float,
    curvature_px: float,
    gauge: bool,
) -> F64:
    """(8K, 8K) the priors' normal matrix (read-only; the same for every frame of a feed)."""
    k = len(centres)
    # prior scale of each parameter as the displacement (px) it makes at the frame's edge
    lin, shift = linear_px, shift_px
    tau = np.array([lin, lin, shift, lin, lin, shift, 0.5 * lin, 0.5 * lin])
    lam = (scale / tau) ** 2  # per parameter, px^-2 per unit^2
    reg = np.zeros((k * N_PARAMS, k * N_PARAMS))
    if k >= 3:
        d2 = np.zeros((k - 2, k))
        for j in range(k - 2):
            d2[j, j : j + 3] = (1.0, -2.0, 1.0)
        smooth = (scale / curvature_px) ** 2
        reg += np.kron(d2.T @ d2, np.diag(np.full(N_PARAMS, smooth)))
    reg += np.kron(np.eye(k), np.diag(lam))
    if gauge:  # the row-average of delta is zero (the base keeps the frame's pose)
        g = np.kron(_row_mean(np.array(centres)).reshape(1, -1), np.eye(N_PARAMS))  # (8, 8K)
        reg += 1e6 * g.T @ np.diag(lam) @ g
    reg.setflags(write=False)
    return reg


def _row_mean(centres: F64) -> F64:
    """(K,) the bands' weights averaged over the rows (delta's row-average = this @ delta)."""
    return np.asarray(
        band_weights(np.linspace(centres[0], centres[-1], 64), centres).mean(axis=0), np.float64
    )


_UPPER = np.triu_indices(N_PARAMS)  # the 36 entries of a symmetric 8 x 8 block


def _point_blocks(jb: F64) -> F64:
    """(N, 36) the upper triangles of the points' ``jb_n^T jb_n`` (Jacobians (N, 2, 8))."""
    g = np.matmul(jb.transpose(0, 2, 1), jb)  # (N, 8, 8)
    return np.asarray(g[:, _UPPER[0], _UPPER[1]], dtype=np.float64)


def _gram(wts: F64, blocks: F64, chunk: int = 96) -> F64:
    """``a^T a`` of the (2N, 8K) rows ``a = w_nk jb_n`` (band weights (N, K), the points'
    ``jb_n^T jb_n`` as ``_point_blocks`` (N, 36)) without forming ``a``: block (k, l) is
    ``sum_n w_nk w_nl jb_n^T jb_n``. Both symmetries are used: block (l, k) is block (k, l)
    and every block is symmetric, so 55 x 36 sums are made instead of 100 x 64 (K = 10).
    Summed over chunks of points: small products stay on one BLAS thread (a threaded
    800 x 80 product took 50 ms instead of 0.4 on a loaded 2-core machine)."""
    n, k = wts.shape
    ku, lu = np.triu_indices(k)
    ww = wts[:, ku] * wts[:, lu]  # (N, K (K + 1) / 2)
    out = np.zeros((ku.shape[0], blocks.shape[1]))
    for j in range(0, n, chunk):
        out += ww[j : j + chunk].T @ blocks[j : j + chunk]
    sym = np.empty((ku.shape[0], N_PARAMS, N_PARAMS))
    sym[:, _UPPER[0], _UPPER[1]] = out
    sym[:, _UPPER[1], _UPPER[0]] = out
    full = np.empty((k, k, N_PARAMS, N_PARAMS))
    full[ku, lu] = sym
    full[lu, ku] = sym
    return np.asarray(
        full.transpose(0, 2, 1, 3).reshape(k * N_PARAMS, k * N_PARAMS), dtype=np.float64
    )


def _residuals(
    src: F64,
    dst: F64,
    wts: F64,
    base: Matrix,
    centre: F64,
    scale: float,
    delta: F64,
) -> F64:
    """(N,) distances of ``base N^-1 P(delta(y_n)) N src_n`` from ``dst_n``, px (band
    weights ``wts`` (N, K) of the points' rows)."""
    d = wts @ delta  # (N, 8)
    x, y = ((src - centre) / scale).T
    u = (1.0 + d[:, 0]) * x + d[:, 1] * y + d[:, 2]  # P(d_n) applied, normalised frame
    v = d[:, 3] * x + (1.0 + d[:, 4]) * y + d[:, 5]
    h = d[:, 6] * x + d[:, 7] * y + 1.0
    pix = np.stack([scale * u + centre[0] * h, scale * v + centre[1] * h, h], axis=1)  # N^-1
    hom = pix @ base.T
    q = hom[:, :2] / hom[:, 2:3]
    return np.asarray(np.linalg.norm(q - dst, axis=1), dtype=np.float64)


def anisotropy(reg: Matrix, size: tuple[int, int]) -> tuple[float, float]:
    """(skew k, vertical stretch e) of the registration at the reference's centre: its
    Jacobian there written as ``U Q`` (Q a rotation, U upper triangular), ``U / U_00 =
    [[1, k], [0, 1 + e]]``: the part of a rolling shutter's linear distortion (a shear from
    horizontal motion, a stretch from vertical motion) that a camera's own motion does not
    make."""
    w, h = size
    c = np.array([[(w - 1) / 2.0, (h - 1) / 2.0]])
    try:
        p = apply_matrix(np.linalg.inv(reg), c)
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    j = _jacobian(reg, p)[0]
    # RQ of a 2x2 by hand: U = J Q^T with Q the rotation taking J's second row to +y
    a, b = j[1]
    n = float(np.hypot(a, b))
    if n < 1e-12 or not np.isfinite(j).all():
        return 0.0, 0.0
    q = np.array([[b, -a], [a, b]]) / n
    u = j @ q.T
    if abs(u[0, 0]) < 1e-12:
        return 0.0, 0.0
    return float(u[0, 1] / u[0, 0]), float(u[1, 1] / u[0, 0] - 1.0)


class ReferenceShape:
    """Running means over a reference's accepted frames of the fitted band parameters and
    of the registrations' anisotropy: the reference's own rolling-shutter shape (module
    docstring)."""

    def __init__(self, size: tuple[int, int]) -> None:
        self._size = size
        self._sum: F64 | None = None
        self._lin = np.zeros(2)
        self._n = 0
        self._fit: BandFit | None = None

    @property
    def frames(self) -> int:
        return self._n

    def add(self, fit: BandFit | None, reg: Matrix) -> None:
        """One accepted frame: its mixture (None: the linear part only, e.g. rows already
        corrected by the gyro) and its registration (frame -> reference, ideal px)."""
        if fit is not None:
            self._sum = fit.shape if self._sum is None else self._sum + fit.shape
            self._fit = fit
        self._lin = self._lin + np.asarray(anisotropy(reg, self._size))
        self._n += 1

    def rescaled(self, s: Matrix, size: tuple[int, int]) -> ReferenceShape:
        """The same reference's shape on frames of ``size``, the same view scaled by ``s``
        (px -> px, axis-aligned): the band parameters live in the normalised frame; the
        skew scales with the axes' ratio (to first order), the stretch does not."""
        out = ReferenceShape(size)
        out._n = self._n
        out._lin = self._lin * np.array([s[0, 0] / s[1, 1], 1.0])
        if self._fit is not None:
            out._fit = self._fit.rescaled(s, size)
            if self._sum is not None:  # the same frames' parameters, converted alike
                a = _normalised(s, (self._fit.centre, self._fit.scale), frame_normalisation(size))
                out._sum = conjugated(self._sum, a)
        return out

    def post(self, samples: int = 33) -> RowMaps | None:
        """``post(y)`` (reference rows -> ideal reference view), None before any frame."""
        if self._n == 0:
            return None
        h = self._size[1]
        ym = (h - 1) / 2.0
        ys = np.linspace(0.0, h - 1.0, samples)
        k, e = self._lin / self._n
        lin = np.array([[1.0, k, -k * ym], [0.0, 1.0 + e, -e * ym], [0.0, 0.0, 1.0]])
        mats = np.repeat(np.linalg.inv(lin)[None], samples, axis=0)
        f = self._fit
        if self._sum is not None and f is not None:
            mean = self._sum / self._n
            d = band_weights(ys, f.centres) @ mean
            d = d - band_weights(np.array([ym]), f.centres) @ mean
            mats = mats @ to_pixels(perturbation(-d), f.centre, f.scale)
        return RowMaps(ys, np.asarray(mats / mats[:, 2:3, 2:3], dtype=np.float64))


class ImageShutter:
    """Rolling shutter from the image for one feed at one size: per accepted frame the
    mixture around the engine's registration (the frame's rows), and the reference's own
    shape (the output's ``post``)."""

    def __init__(
        self,
        cfg: RollingShutterConfig,
        scaling: Scaling,
        lens: Lens | None,
        rows: bool = True,
    ) -> None:
        self._cfg = cfg
        self._size = scaling.full
        self._tracker = BandTracker(cfg, scaling, lens) if rows else None
        self._shape = ReferenceShape(self._size)
        self.fits = 0

    def set_reference(self, raw: Gray) -> None:
        if self._tracker is not None:
            self._tracker.set_reference(raw)
        self._shape = ReferenceShape(self._size)

    def adopt(self, kept: ImageShutter, s: Matrix) -> bool:
        """Go on with the reference of ``kept``, the same feed's shutter on frames of
        another resolution showing the same view (``s``: their px -> this one's px; the
        same processing image, ``Stabilizer._same_view``): the reference's processing
        image and corners carry over as they are, its shape is scaled to this size.
        False (nothing adopted) when one of them fits rows and the other does not."""
        if (self._tracker is None) != (kept._tracker is None):
            return False
        if self._tracker is not None and kept._tracker is not None:
            self._tracker.adopt(kept._tracker)
        self._shape = kept._shape.rescaled(s, self._size)
        self.fits = kept.fits
        return True

    def frame_rows(self, raw: Gray, reg: Matrix, applied: Matrix | None = None) -> RowMaps | None:
        """The rows of the frame ``raw`` (proc) whose registration (full-res ideal px, frame
        -> reference) ``reg`` was accepted, relative to the ``applied`` warp (default
        ``reg``): the bands also correct the applied warp's own error, with the reference's
        800 dense tracks (a registration per row band); None when too few tracks. Without
        the band tracker (rows corrected otherwise) only the reference's linear shape is
        updated."""
        if self._tracker is None:
            self._shape.add(None, reg)
            return None
        corr = self._tracker.correspondences(raw, reg)
        if corr is None:
            return None
        src, rows, dst = corr
        base = reg if applied is None else applied
        fit = fit_bands(src, dst, rows, base, self._size, self._cfg, gauge=False)
        if fit is None:
            return None
        self._shape.add(fit, reg)
        self.fits += 1
        return fit.row_maps(self._size[1])

    def post(self) -> RowMaps | None:
        return self._shape.post()


class BandTracker:
    """The correspondences of the mixture: the reference's corners (more and denser than
    the registration's, for every row band) tracked into the frame pre-warped by the
    accepted registration (LK on the base level only: the residual is the wobble)."""

    def __init__(self, cfg: RollingShutterConfig, scaling: Scaling, lens: Lens | None) -> None:
        self._cfg = cfg
        self._s = scaling
        self._lens = lens
        self._ref: Gray | None = None
        self._ref_pts: Points = np.empty((0, 2), np.float32)
        self._ref_ideal: F64 = np.empty((0, 2))

    def set_reference(self, gray: Gray) -> None:
        self._ref = gray
        pts = cv2.goodFeaturesToTrack(
            gray, self._cfg.points, 0.005, max(3.0, gray.shape[1] / 96.0), blockSize=5
        )
        self._ref_pts = (
            np.empty((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)
        )
        self._ref_ideal = self._ideal(self._ref_pts)

    def adopt(self, kept: BandTracker) -> None:
        """The reference of ``kept`` (the same processing image at another full size)."""
        self._ref, self._ref_pts = kept._ref, kept._ref_pts
        self._ref_ideal = self._ideal(self._ref_pts)

    def _ideal(self, pts: Points) -> F64:
        """Processing px -> full-res ideal px."""
        full = apply_matrix(self._s.a_inv, pts.astype(np.float64))
        return full if self._lens is None else self._lens.ideal(full)

    def correspondences(self, gray: Gray, reg: Matrix) -> tuple[F64, F64, F64] | None:
        """(frame ideal px, frame sensor rows, reference ideal px) full res, for the frame
        ``gray`` (proc) registered by ``reg`` (full-res ideal px, frame -> reference)."""
        if self._ref is None or self._ref_pts.shape[0] < _MIN_POINTS:
            return None
        s, lens = self._s, self._lens
        h, w = self._ref.shape
        try:
            to_frame = np.asarray(np.linalg.inv(s.to_proc(reg)), dtype=np.float64)
        except np.linalg.LinAlgError:
            return None
        if lens is None:
            warped = cv2.warpPerspective(
                gray, to_frame, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            )
        else:
            rmap = lens.remap_map(to_frame, (w, h), proc=True, dst_sensor=True)
            warped = cv2.remap(gray, rmap, None, cv2.INTER_LINEAR)
        win = self._cfg.lk_window
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            self._ref, warped, self._ref_pts, None, winSize=(win, win), maxLevel=1
        )
        if p1 is None:
            return None
        ok = st.reshape(-1) == 1
        q = p1.reshape(-1, 2).astype(np.float64)
        ok &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        # with a lens: the map that drew the warped image, sampled at the tracked points
        sensor_proc = apply_matrix(to_frame, q) if lens is None else _sample(rmap, q)
        sensor = apply_matrix(s.a_inv, sensor_proc)
        ideal = sensor if lens is None else lens.ideal(sensor)
        return ideal[ok], sensor[ok, 1], self._ref_ideal[ok]


def _sample(rmap: np.ndarray, pts: F64) -> F64:
    """Bilinear samples (N, 2) of a (h, w, 2) map at points (N, 2)."""
    x = np.clip(pts[:, 0], 0, rmap.shape[1] - 1.001)
    y = np.clip(pts[:, 1], 0, rmap.shape[0] - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    m = rmap.astype(np.float64)
    top = m[y0, x0] * (1 - fx) + m[y0, x0 + 1] * fx
    bot = m[y0 + 1, x0] * (1 - fx) + m[y0 + 1, x0 + 1] * fx
    return np.asarray(top * (1 - fy) + bot * fy, dtype=np.float64)
