"""Coarse sampling maps and the mesh remap."""

from __future__ import annotations

import numpy as np

from service.emd.geometry import mesh_vertices
from service.emd.render import MapGrid, coarse_missing, remap


def test_identity_map_reproduces_the_image() -> None:
    img = np.random.default_rng(0).integers(0, 256, (90, 130, 3), dtype=np.uint8)
    grid = MapGrid(130, 90, 8)
    dense = grid.upsample(grid.identity())
    ys, xs = np.mgrid[0:90, 0:130]
    np.testing.assert_allclose(dense[..., 0], xs, atol=1e-3)
    np.testing.assert_allclose(dense[..., 1], ys, atol=1e-3)
    np.testing.assert_array_equal(remap(img, dense), img)


def test_affine_mesh_is_upsampled_exactly() -> None:
    """An affine map is linear, so the bilinear mesh and the linear upsampling are exact."""
    w, h = 200, 120
    a = np.array([[1.02, 0.03, 4.0], [-0.02, 0.99, -3.0]])
    verts = mesh_vertices(w, h, 8, 8)
    samples = verts @ a[:, :2].T + a[:, 2]
    grid = MapGrid(w, h, 8)
    dense = grid.upsample(grid.from_mesh(samples, verts))
    ys, xs = np.mgrid[0:h, 0:w]
    want = np.stack([xs, ys], axis=2) @ a[:, :2].T + a[:, 2]
    np.testing.assert_allclose(dense, want, atol=2e-3)


def test_missing_share_of_a_shifted_view() -> None:
    grid = MapGrid(160, 80, 8)
    shifted = grid.identity() + np.array([40.0, 0.0])  # reads 40 px to the right
    assert abs(coarse_missing(shifted, 160, 80) - 0.25) < 0.05
    assert coarse_missing(grid.identity(), 160, 80) == 0.0
