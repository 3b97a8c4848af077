"""Spatial structure consistency (Eq. 1-2) and the mesh's vertex samples."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from service.emd.geometry import mesh_vertices, similarity
from service.emd.mesh import (
    NEIGHBOURS,
    accumulate_offsets,
    consistency_energy,
    mesh_samples,
    spatial_consistency,
)


def _exact(offsets: np.ndarray, sal: np.ndarray, lam: float) -> np.ndarray:
    """The minimiser of Eq. 1 for one frame by a dense linear solve (normal equations)."""
    rows, cols, _ = offsets.shape
    n = rows * cols
    a = np.eye(n)
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            for dr, dc in NEIGHBOURS:
                rr, cc = r + dr, c + dc
                if 0 <= rr < rows and 0 <= cc < cols:
                    j = rr * cols + cc
                    w = lam * (sal[r, c] + sal[rr, cc])
                    a[i, i] += w
                    a[i, j] -= w
    return np.linalg.solve(a, offsets.reshape(n, 2)).reshape(rows, cols, 2)


def test_jacobi_converges_to_the_exact_minimiser() -> None:
    rng = np.random.default_rng(0)
    off = rng.normal(0, 3, (2, 5, 6, 2))
    sal = rng.random((2, 5, 6))
    lam = 0.7
    d = spatial_consistency(off, sal, lam, iters=300)
    for t in range(2):
        np.testing.assert_allclose(d[t], _exact(off[t], sal[t], lam), atol=1e-8)


def test_every_iteration_lowers_the_energy() -> None:
    rng = np.random.default_rng(1)
    off = rng.normal(0, 3, (1, 8, 8, 2))
    sal = rng.random((1, 8, 8))
    energies = [consistency_energy(spatial_consistency(off, sal, 1.0, k), off, sal, 1.0)
                for k in (0, 1, 3, 10, 30)]  # fmt: skip
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(energies))
    assert energies[-1] < 0.5 * energies[0]


def test_no_consistency_leaves_the_paths_alone() -> None:
    off = np.random.default_rng(2).normal(0, 1, (3, 4, 4, 2))
    np.testing.assert_array_equal(spatial_consistency(off, np.ones((3, 4, 4)), 0.0, 20), off)


def test_offsets_accumulate_in_reference_coordinates() -> None:
    lin = np.stack([np.eye(2), 2.0 * np.eye(2), np.eye(2)])
    res = np.zeros((3, 1, 1, 2))
    res[1, 0, 0] = (1.0, 0.0)
    res[2, 0, 0] = (0.0, 1.0)
    e = accumulate_offsets(lin, res)
    np.testing.assert_allclose(e[:, 0, 0], [[0, 0], [1, 0], [1, 2]])  # L_1 = 2 I scales r_2


def test_equal_offsets_give_the_global_warp() -> None:
    """When every cell's smoothed offset equals its offset, the vertices sample B_t."""
    verts = mesh_vertices(320, 180, 4, 4)
    path = np.stack([similarity(1.01, 0.02, np.zeros(2), np.array([3.0, -2.0]))])
    base = np.stack([similarity(0.99, -0.01, np.zeros(2), np.array([5.0, 1.0]))])
    off = np.random.default_rng(3).normal(0, 1, (1, 4, 4, 2))
    got = mesh_samples(base, path, off, off, verts)
    want = verts @ base[0, :2, :2].T + base[0, :2, 2]
    np.testing.assert_allclose(got[0], want, atol=1e-9)
    # a uniform change of every cell's offset by d moves every vertex by L^-1 d
    d = np.array([2.0, -1.0])
    got2 = mesh_samples(base, path, off, off + d, verts)
    shift = np.linalg.solve(path[0, :2, :2], d)
    np.testing.assert_allclose(got2[0] - got[0], np.broadcast_to(shift, got[0].shape), atol=1e-9)


@pytest.mark.parametrize("rows,cols", [(8, 8), (3, 5)])
def test_vertices_tile_the_image(rows: int, cols: int) -> None:
    v = mesh_vertices(640, 360, rows, cols)
    assert v.shape == (rows + 1, cols + 1, 2)
    np.testing.assert_allclose(v[0, 0], (-0.5, -0.5))
    np.testing.assert_allclose(v[-1, -1], (639.5, 359.5))
