"""ECC image alignment against a fixed template, inverse compositional.

The enhanced correlation coefficient (Evangelidis & Psarakis, "Parametric image alignment
using enhanced correlation coefficient maximization", PAMI 2008) of OpenCV's
``cv2.findTransformECC``, homography motion, solved in the *inverse compositional* form of
Baker & Matthews ("Lucas-Kanade 20 years on", IJCV 2004). OpenCV's solver is forward
additive: every iteration warps the image's gradients and rebuilds the 8 Jacobian
images and the 8 x 8 Hessian, about 6.3 ms an iteration at 576 x 324 on this project's
machine. Here the roles swap: the Jacobian is the template's, at the identity, computed once
per template (the reference, which stays fixed for hours); an iteration warps the image,
projects the error on that Jacobian and composes the inverse of the update, about 1.1 ms. The
Hessian is rebuilt only when the set of pixels used changes (the frame's border sweeping
across the template, a new movers mask).

Both solve the same problem (maximise the correlation coefficient over homographies, with
the same photometric invariance to a gain and an offset). Near the template they land
about equally close to the truth: on 24 pairs of texture-poor ground (576 x 324, random
homographies of about 3 px, noise 0-6 grey levels) 0.061 px mean corner error for this
solver, 0.106 for OpenCV's (tests/engine/test_ecc.py). Far from it this one converges more
slowly (the template's Jacobian no longer describes the frame), which is why the direct
fallback hands a solution that is not strong to OpenCV's solver. The conventions are
OpenCV's: both images smoothed by a 3 x 3 Gaussian, central-difference
gradients, the image's mask warped with it (nearest) and eroded by one pixel so that no
pixel beside the border counts, the same stopping rule (the change of the correlation
below ``eps``, checked before each iteration; the last update is kept) and the same returned
correlation (that of the last iteration's start).

The warp is the template -> image map (``cv2.findTransformECC``'s ``warpMatrix``, used with
``WARP_INVERSE_MAP``): template px x is compared with image px ``warp(x)``. The update is
parameterised in coordinates centred on the template and scaled by its half size, so the 8
Jacobian columns have the same magnitude and the Hessian stays well conditioned in float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32, U8, Matrix
from service.engine.geometry import max_corner_distance

_SMOOTH = (3, 3)
"""The Gaussian both images are smoothed with (``cv2.findTransformECC``'s gaussFiltSize)."""
MIN_PIXELS = 64
"""Fewer usable pixels than this (the image and the template barely overlap): no solution."""
_MARGIN = np.ones((5, 5), np.uint8)
"""The support is the usable pixels less a 2-px margin, kept while the warp moves less
than that: its Hessian is not rebuilt on every iteration as the border moves."""
_STILL_PX = 1.0
"""While the warp's corners stay this close to where the support was checked, no pixel of
the support can have left the image (it keeps a 2-px margin): the mask is not warped."""
_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_NEAREST = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP


@dataclass(frozen=True, slots=True, eq=False)
class EccTemplate:
    """A template prepared once for :func:`align`: its smoothed pixels (flat, float32), its
    steepest-descent images at the identity ((8, N) float32, one row a parameter, its
    pixels row-major) and the frame of the update parameters (``norm``: template px ->
    centred, scaled)."""

    shape: tuple[int, int]
    pixels: F32
    jacobian: F32
    inside: U8
    """(h, w) uint8, 1 where the template's gradient is defined (all but a 1-px border)."""
    norm: Matrix
    norm_inv: Matrix
    gram: Matrix
    """J J^T over the inside pixels, (8, 8) float64; a support's is this less the pixels
    it leaves out (a few per cent: the frame's border, the movers), a small product."""
    jacobian_sum: NDArray[np.float64]
    """J summed over the inside pixels, (8,)."""

    @classmethod
    def of(cls, template: U8 | F32) -> EccTemplate:
        """Prepare ``template`` ((h, w) grey image, uint8 or float32)."""
        h, w = template.shape
        t = np.asarray(cv2.GaussianBlur(np.asarray(template, np.float32), _SMOOTH, 0), np.float32)
        gx = np.asarray(cv2.Sobel(t, cv2.CV_32F, 1, 0, ksize=1), np.float32).ravel() * 0.5
        gy = np.asarray(cv2.Sobel(t, cv2.CV_32F, 0, 1, ksize=1), np.float32).ravel() * 0.5
        s = 0.5 * max(w, h)
        cx, cy = 0.5 * (w - 1), 0.5 * (h - 1)
        norm = np.array([[1.0 / s, 0.0, -cx / s], [0.0, 1.0 / s, -cy / s], [0.0, 0.0, 1.0]])
        u = np.tile(((np.arange(w) - cx) / s).astype(np.float32), h)
        v = np.repeat(((np.arange(h) - cy) / s).astype(np.float32), w)
        # d(template px)/d(update) = s * d(centred coordinates)/d(update)
        gx *= np.float32(s)
        gy *= np.float32(s)
        a = gx * u + gy * v
        jac = np.stack([gx * u, gx * v, gx, gy * u, gy * v, gy, -a * u, -a * v])
        inside = np.zeros((h, w), np.uint8)
        inside[1:-1, 1:-1] = 1
        jac = np.ascontiguousarray(jac, dtype=np.float32)
        used = np.asarray(jac[:, inside.ravel() > 0], np.float64)
        return cls(
            (h, w),
            t.ravel(),
            jac,
            inside,
            norm,
            np.linalg.inv(norm),
            np.asarray(used @ used.T, np.float64),
            np.asarray(used.sum(axis=1), np.float64),
        )


@dataclass(slots=True)
class _Support:
    """The pixels an iteration uses, and what depends only on them and the template."""

    mask: U8  # (h, w) 0/1
    weight: F32  # the same, flat
    count: float
    template: F32  # zero-mean over the support, 0 outside
    template_sq: float
    projected: np.ndarray  # J^T template, (8,) float64
    hessian_inv: Matrix


def _support(tpl: EccTemplate, mask: U8) -> _Support | None:
    """``mask``: (h, w) 0/1, inside the template's ``inside``."""
    flat = mask.ravel()
    left_out = np.flatnonzero(tpl.inside.ravel() > flat)
    weight = flat.astype(np.float32)
    count = float(weight.sum())
    if count < MIN_PIXELS:
        return None
    jac = tpl.jacobian
    mean_t = float(np.dot(tpl.pixels, weight)) / count
    zt = (tpl.pixels - np.float32(mean_t)) * weight
    # the Jacobian of the zero-mean template: J - mean(J) over the support
    out = np.asarray(jac[:, left_out], np.float64)
    mu = (tpl.jacobian_sum - out.sum(axis=1)) / count
    hess = tpl.gram - out @ out.T - count * np.outer(mu, mu)
    try:
        hinv = np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(hinv)):
        return None
    return _Support(
        mask,
        weight,
        count,
        zt,
        float(np.dot(zt, zt)),
        np.asarray(jac @ zt, np.float64),
        np.asarray(hinv, np.float64),
    )


def align(
    tpl: EccTemplate,
    image: F32,
    warp: Matrix,
    mask: U8 | None,
    iterations: int,
    eps: float,
) -> tuple[float, Matrix]:
    """Maximise the correlation of ``image`` warped by ``warp`` with the template.

    image: (H, W) float32 (any size). warp: (3, 3) template px -> image px, the start.
    mask: (H, W) uint8 in image coordinates, nonzero where the image may be used (None:
    all of it). Returns (correlation coefficient, warp); the coefficient is -1 when the
    images do not overlap enough or the solution diverged (OpenCV raises there).
    """
    h, w = tpl.shape
    img = np.asarray(cv2.GaussianBlur(np.asarray(image, np.float32), _SMOOTH, 0), np.float32)
    usable = np.ones(img.shape, np.uint8) if mask is None else (mask > 0).astype(np.uint8)
    usable = np.asarray(cv2.erode(usable, np.ones((3, 3), np.uint8)), np.uint8)
    m = np.asarray(warp, np.float64)
    sup: _Support | None = None
    at = m  # the warp the support was taken at
    rho, last = -1.0, -eps
    for _ in range(iterations):
        if abs(rho - last) < eps:
            break
        if sup is None or max_corner_distance(at, m, w, h) > _STILL_PX:
            seen = np.asarray(cv2.warpPerspective(usable, m, (w, h), flags=_NEAREST), np.uint8)
            seen &= tpl.inside
            if sup is None or bool(np.any(sup.mask > seen)):  # a pixel used left the image
                sup = _support(tpl, np.asarray(cv2.erode(seen, _MARGIN), np.uint8))
                if sup is None:
                    return -1.0, m
            at = m
        warped = np.asarray(cv2.warpPerspective(img, m, (w, h), flags=_FLAGS), np.float32).ravel()
        mean_i = float(np.dot(warped, sup.weight)) / sup.count
        zi = (warped - np.float32(mean_i)) * sup.weight
        zi_sq = float(np.dot(zi, zi))
        corr = float(np.dot(zi, sup.template))
        last, rho = rho, corr / max(np.sqrt(zi_sq * sup.template_sq), 1e-12)
        if not np.isfinite(rho):
            return -1.0, m
        # the template linearised in the update, t + J dp, fitted to lambda * image
        pi = np.asarray(tpl.jacobian @ zi, np.float64)
        pt = sup.projected
        hpt = sup.hessian_inv @ pt
        lam_n = sup.template_sq - float(pt @ hpt)
        lam_d = corr - float(pi @ hpt)
        if lam_d <= 0.0:  # the correlation would be minimised: no overlap of the content
            return -1.0, m
        dp = sup.hessian_inv @ ((lam_n / lam_d) * pi - pt)
        step = np.array(
            [[1.0 + dp[0], dp[1], dp[2]], [dp[3], 1.0 + dp[4], dp[5]], [dp[6], dp[7], 1.0]]
        )
        try:  # x -> W(p) W(dp)^-1 x, the update in the template's centred coordinates
            m = m @ tpl.norm_inv @ np.linalg.inv(step) @ tpl.norm
        except np.linalg.LinAlgError:
            return -1.0, m
        if not np.all(np.isfinite(m)) or abs(m[2, 2]) < 1e-12:
            return -1.0, m
        m = m / m[2, 2]
    return float(rho), m
