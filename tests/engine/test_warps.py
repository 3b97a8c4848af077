"""Group properties of the warp value types (hypothesis on random elements).

Tolerances: compositions are exact in exact arithmetic; the corner representation
re-solves its homography per operation in float64 (closed form), so errors stay below
~1e-6 px on a 640x360 frame for the moderate warps generated here (|corner displacement|
<= 40 px).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.engine.warps import CornerHomography, RigidWarp, image_corners, quad_is_degenerate

W, H = 640, 360
TOL_PX = 1e-6

finite = st.floats(-40.0, 40.0, allow_nan=False, allow_infinity=False)
rigids = st.builds(
    RigidWarp,
    tx=st.floats(-200.0, 200.0),
    ty=st.floats(-200.0, 200.0),
    alpha=st.floats(-3.1, 3.1),
    s=st.floats(0.5, 2.0),
)
homs = st.lists(finite, min_size=8, max_size=8).map(
    lambda v: CornerHomography(W, H, np.array(v).reshape(4, 2))
)


def _norm(m: np.ndarray) -> np.ndarray:
    return np.asarray(m / m[2, 2])


def _rigid_close(a: RigidWarp, b: RigidWarp, tol: float = 1e-9) -> bool:
    return bool(np.allclose(a.to_matrix(), b.to_matrix(), atol=tol * 1e3, rtol=0))


def _hom_close(a: CornerHomography, b: CornerHomography, tol: float = TOL_PX) -> bool:
    return float(np.abs(a.disp - b.disp).max()) < tol


@given(rigids)
def test_rigid_identity_and_inverse(a: RigidWarp) -> None:
    ident = RigidWarp()
    assert _rigid_close(a.compose(ident), a)
    assert _rigid_close(ident.compose(a), a)
    assert _rigid_close(a.compose(a.inverse()), ident)
    assert _rigid_close(a.inverse().compose(a), ident)


@given(rigids, rigids, rigids)
def test_rigid_associative_and_matches_matrices(a: RigidWarp, b: RigidWarp, c: RigidWarp) -> None:
    assert _rigid_close(a.compose(b).compose(c), a.compose(b.compose(c)))
    np.testing.assert_allclose(a.compose(b).to_matrix(), a.to_matrix() @ b.to_matrix(), atol=1e-9)


@given(rigids)
def test_rigid_round_trips(a: RigidWarp) -> None:
    assert _rigid_close(RigidWarp.from_matrix(a.to_matrix()), a)
    assert _rigid_close(RigidWarp.from_vector(a.to_vector()), a)


@given(rigids, rigids)
def test_rigid_interpolation_end_points(a: RigidWarp, b: RigidWarp) -> None:
    assert _rigid_close(a.interpolate(b, 0.0), a)
    assert _rigid_close(a.interpolate(b, 1.0), b)
    mid = RigidWarp().interpolate(a, 0.5)  # linear in (tx, ty, alpha, log s)
    np.testing.assert_allclose(mid.to_vector(), 0.5 * a.to_vector(), atol=1e-9)


def test_rigid_rejects_zero_scale_and_nan() -> None:
    with pytest.raises(ValueError):
        RigidWarp(s=0.0)
    with pytest.raises(ValueError):
        RigidWarp(tx=float("nan"))


@given(homs)
def test_hom_identity_and_inverse(a: CornerHomography) -> None:
    ident = a.identity()
    assert _hom_close(a.compose(ident), a)
    assert _hom_close(ident.compose(a), a)
    assert _hom_close(a.compose(a.inverse()), ident)
    assert _hom_close(a.inverse().compose(a), ident)


@settings(deadline=None)
@given(homs, homs, homs)
def test_hom_associative_and_matches_matrices(
    a: CornerHomography, b: CornerHomography, c: CornerHomography
) -> None:
    assert _hom_close(a.compose(b).compose(c), a.compose(b.compose(c)))
    np.testing.assert_allclose(
        a.compose(b).to_matrix(), _norm(a.to_matrix() @ b.to_matrix()), atol=1e-9
    )


@given(homs)
def test_hom_round_trips(a: CornerHomography) -> None:
    assert _hom_close(CornerHomography.from_matrix(a.to_matrix(), W, H), a)
    assert _hom_close(a.with_vector(a.to_vector()), a)
    # the matrix maps the corners onto the stored quad
    hom = np.c_[image_corners(W, H), np.ones(4)] @ a.to_matrix().T
    np.testing.assert_allclose(hom[:, :2] / hom[:, 2:], a.quad, atol=TOL_PX)


strong = st.lists(st.floats(-300.0, 300.0, allow_nan=False), min_size=8, max_size=8)


@given(strong)
def test_hom_matrix_is_opencvs_perspective_transform(v: list[float]) -> None:
    """Strong perspective at 1080p: the closed-form matrix is the one
    ``cv2.getPerspectiveTransform`` solves (to its float32 input's precision) and maps the
    image corners onto the quad exactly."""
    w, h = 1920, 1080
    disp = np.array(v).reshape(4, 2)
    corners = image_corners(w, h)
    if quad_is_degenerate(corners + disp, float((w - 1) * (h - 1))):
        return
    m = CornerHomography(w, h, disp).to_matrix()
    ref = cv2.getPerspectiveTransform(
        corners.astype(np.float32), (corners + disp).astype(np.float32)
    )
    pts = np.array([[x, y] for x in np.linspace(0, w - 1, 7) for y in np.linspace(0, h - 1, 5)])

    def mapped(mat: np.ndarray) -> np.ndarray:
        hom = np.c_[pts, np.ones(len(pts))] @ mat.T
        return np.asarray(hom[:, :2] / hom[:, 2:])

    np.testing.assert_allclose(mapped(m), mapped(ref), atol=2e-3)
    hom = np.c_[corners, np.ones(4)] @ m.T
    np.testing.assert_allclose(hom[:, :2] / hom[:, 2:], corners + disp, atol=1e-9)


@given(homs, homs, st.floats(0.0, 1.0))
def test_hom_interpolation(a: CornerHomography, b: CornerHomography, t: float) -> None:
    assert a.interpolate(b, 0.0) == a
    assert _hom_close(a.interpolate(b, 1.0), b)
    mid = a.interpolate(b, t)
    np.testing.assert_allclose(mid.disp, (1 - t) * a.disp + t * b.disp, atol=1e-12)


def test_hom_degenerate_quads_are_detected() -> None:
    c = image_corners(W, H)
    bow_tie = c[[0, 2, 1, 3]]  # TL, BR, TR, BL: self-intersecting
    collinear = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [0.0, 100.0]])
    tiny = c * 1e-3
    for quad in (bow_tie, collinear, tiny):
        assert quad_is_degenerate(quad, float((W - 1) * (H - 1)))
        with pytest.raises(ValueError):
            CornerHomography(W, H, quad - c)
    concave = c.copy()
    concave[2] = [W * 0.3, H * 0.3]  # BR pulled inside: a dart
    assert quad_is_degenerate(concave, float((W - 1) * (H - 1)))
    assert not quad_is_degenerate(c, float((W - 1) * (H - 1)))


def test_hom_from_matrix_rejects_horizon_and_bad_input() -> None:
    behind = np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.01, 0, 1.0]])  # x=639 maps to w<0
    with pytest.raises(ValueError):
        CornerHomography.from_matrix(behind, W, H)
    with pytest.raises(ValueError):
        CornerHomography.from_matrix(np.full((3, 3), np.nan), W, H)
    with pytest.raises(ValueError):
        CornerHomography.from_matrix(np.zeros((3, 3)), W, H)


def test_values_are_immutable_and_hashable() -> None:
    a = CornerHomography(W, H, np.ones((4, 2)))
    with pytest.raises(ValueError):
        a.disp[0, 0] = 3.0
    assert hash(a) == hash(CornerHomography(W, H, np.ones((4, 2))))
    assert a != a.identity()
