"""Tests of batched trilinear sampling of shape fields (shape_prior.field)."""
from __future__ import annotations

import numpy as np
import pytest

from shape_prior.field import (
    basis_at_points,
    reference_sample_field,
    sample_field,
    sample_volumes,
    trilinear_stencil,
)
from shape_prior.grid import VoxelGrid

# Dyadic voxel size and corner, so points built on voxel centres and cell faces are exact.
SMALL = VoxelGrid(shape=(5, 4, 6), voxel_size=0.25, lower=(-1.0, -0.5, -0.75))
DEFAULT = VoxelGrid.engelmann()


def _basis(grid: VoxelGrid, c: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal(grid.size), rng.standard_normal((c, grid.size))


def _centres_span(grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([grid.axis_centres(a)[0] for a in range(3)]),
            np.array([grid.axis_centres(a)[-1] for a in range(3)]))


def _mixed_points(grid: VoxelGrid, b: int, p: int, seed: int) -> np.ndarray:
    """Per instance: random inside, on voxel centres, on cell faces, on the span ends, and outside."""
    rng = np.random.default_rng(seed)
    lo, hi = _centres_span(grid)
    n = np.asarray(grid.shape)
    out = np.empty((b, p, 3))
    for i in range(b):
        kinds = rng.integers(0, 5, p)
        pts = lo + (hi - lo) * rng.random((p, 3))  # inside
        ijk = rng.integers(0, n, (p, 3))
        on_centre = np.asarray(grid.lower) + (ijk + 0.5) * grid.voxel_size
        pts[kinds == 1] = on_centre[kinds == 1]
        # On a cell face: one coordinate on a voxel-centre plane (interior or span end).
        axis = rng.integers(0, 3, p)
        face = pts.copy()
        face[np.arange(p), axis] = on_centre[np.arange(p), axis]
        pts[kinds == 2] = face[kinds == 2]
        ends = np.where(rng.random((p, 3)) < 0.5, lo, hi)
        pts[kinds == 3] = ends[kinds == 3]
        # Outside: push some axes beyond the span by up to two voxels plus far away.
        push = rng.uniform(-2, 2, (p, 3)) * grid.voxel_size
        push[rng.random((p, 3)) < 0.4] = 0.0
        far = np.where(rng.random((p, 3)) < 0.5, lo - 5.0, hi + 5.0)
        outside = np.where(push < 0, lo + push, np.where(push > 0, hi + push, pts))
        outside[::7] = far[::7]
        pts[kinds == 4] = outside[kinds == 4]
        out[i] = pts
    return out


@pytest.mark.parametrize("grid", [SMALL, DEFAULT], ids=["small", "default"])
def test_fast_matches_reference(grid: VoxelGrid) -> None:
    b, p, k = 7, 50, 4
    mean, comp = _basis(grid, 6, seed=1)  # more components than coefficients: first K used
    z = np.random.default_rng(2).standard_normal((b, k))
    pts = _mixed_points(grid, b, p, seed=3)
    assert (~grid.contains(pts)).sum() > 20 and grid.contains(pts).sum() > 100
    mask = np.random.default_rng(4).random((b, p)) < 0.85
    pts[~mask] = np.nan  # padding must not matter

    v, g = sample_field(mean, comp, z, grid, pts, mask)
    rv, rg = reference_sample_field(mean, comp, z, grid, pts, mask)
    assert v.shape == (b, p) and g.shape == (b, p, 3) and v.dtype == np.float64
    scale_v, scale_g = np.abs(rv).max(), np.abs(rg).max()
    np.testing.assert_allclose(v, rv, rtol=1e-9, atol=1e-9 * scale_v)
    np.testing.assert_allclose(g, rg, rtol=1e-9, atol=1e-9 * scale_g)
    assert np.all(v[~mask] == 0) and np.all(g[~mask] == 0)
    # Clamped points have a zero gradient component along at least one axis.
    coords = grid.to_voxel_coords(np.where(mask[..., None], pts, 0.0))
    clamped = (coords < 0) | (coords > np.asarray(grid.shape) - 1)
    assert np.all(g[mask & clamped.any(-1)][clamped[mask & clamped.any(-1)]] == 0)

    basis = basis_at_points(mean, comp, grid, pts, mask, k=k)
    np.testing.assert_allclose(np.einsum("bpk,bk->bp", basis, np.c_[np.ones(b), z]), rv,
                               rtol=1e-9, atol=1e-9 * scale_v)


def test_face_and_end_gradients_follow_cell_convention() -> None:
    """On an interior face the gradient is the upper cell's; at the span ends the end cells'."""
    grid = SMALL
    nx = grid.shape[0]
    vol = np.broadcast_to((np.arange(nx) ** 2.0)[:, None, None], grid.shape)
    x = grid.axis_centres(0)
    pts = np.stack([x, np.full(nx, 0.0), np.full(nx, 0.125)], axis=-1)
    v, g = sample_volumes(vol[None], grid, pts, gradient=True)
    i = np.arange(nx)
    np.testing.assert_array_equal(v[:, 0], i ** 2.0)
    expect = np.where(i < nx - 1, 2 * i + 1, 2 * (nx - 1) - 1) / grid.voxel_size
    np.testing.assert_allclose(g[:, 0, 0], expect, rtol=1e-12)
    np.testing.assert_array_equal(g[:, 0, 1:], 0.0)


@pytest.mark.parametrize("grid", [SMALL, DEFAULT], ids=["small", "default"])
def test_affine_field_is_exact(grid: VoxelGrid) -> None:
    rng = np.random.default_rng(5)
    a1, a2 = rng.standard_normal(3), rng.standard_normal(3)
    centres = grid.points()
    mean, comp = centres @ a1 + 0.7, (centres @ a2 - 0.3)[None]
    lo, hi = _centres_span(grid)
    pts = lo + (hi - lo) * rng.random((3, 40, 3))
    # The span ends, nudged inside: at exactly 0.1 m voxels the end coordinates round either way.
    pts[:, 0] = lo + 1e-12
    pts[:, 1] = hi - 1e-12
    assert grid.contains(pts).all()
    z = rng.standard_normal((3, 1))
    v, g = sample_field(mean, comp, z, grid, pts)
    a = a1 + z * a2  # (3, 3): each instance's field is affine with slope a[b]
    np.testing.assert_allclose(v, np.einsum("bpd,bd->bp", pts, a) + 0.7 - 0.3 * z, atol=1e-11)
    np.testing.assert_allclose(g, np.broadcast_to(a[:, None, :], g.shape), atol=1e-10)

    # Outside the span: the value is that at the clamped point; no gradient along clamped axes.
    out = np.array([[lo[0] - 1.0, 0.5 * (lo[1] + hi[1]), hi[2] + 0.35],
                    [hi[0] + 0.01, hi[1] + 2.0, 0.5 * (lo[2] + hi[2])]])
    v, g = sample_volumes(mean[None], grid, out, gradient=True)
    np.testing.assert_allclose(v[:, 0], np.clip(out, lo, hi) @ a1 + 0.7, atol=1e-11)
    np.testing.assert_allclose(g[:, 0], [[0, a1[1], 0], [0, 0, a1[2]]], atol=1e-10)
    st = trilinear_stencil(grid, out)
    assert not st.inside.any()


def test_gradient_matches_central_differences() -> None:
    grid = DEFAULT
    mean, comp = _basis(grid, 3, seed=6)
    rng = np.random.default_rng(7)
    b, p = 4, 30
    # Voxel coordinates with fractional parts in [0.2, 0.8]: a step of 1e-3 voxel stays in the cell.
    coords = rng.integers(0, np.asarray(grid.shape) - 1, (b, p, 3)) + rng.uniform(0.2, 0.8, (b, p, 3))
    pts = np.asarray(grid.lower) + (coords + 0.5) * grid.voxel_size
    z = rng.standard_normal((b, 3))
    _, g = sample_field(mean, comp, z, grid, pts)
    h = 1e-3 * grid.voxel_size
    fd = np.empty_like(g)
    for a in range(3):
        step = np.zeros(3)
        step[a] = h
        fd[..., a] = (sample_field(mean, comp, z, grid, pts + step, gradient=False)
                      - sample_field(mean, comp, z, grid, pts - step, gradient=False)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(g).max())


def test_jacobian_wrt_coefficients() -> None:
    grid = SMALL
    b, p, k = 5, 25, 3
    mean, comp = _basis(grid, 5, seed=8)
    rng = np.random.default_rng(9)
    pts = _mixed_points(grid, b, p, seed=10)
    mask = rng.random((b, p)) < 0.8
    z = rng.standard_normal((b, k))
    v, g = sample_field(mean, comp, z, grid, pts, mask)
    basis, dbasis = basis_at_points(mean, comp, grid, pts, mask, k=k, gradient=True)
    assert basis.shape == (b, p, k + 1) and dbasis.shape == (b, p, k + 1, 3)
    zaug = np.c_[np.ones(b), z]
    np.testing.assert_allclose(np.einsum("bpk,bk->bp", basis, zaug), v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.einsum("bpkd,bk->bpd", dbasis, zaug), g, rtol=1e-12, atol=1e-10)
    h = 1e-4
    for j in range(k):
        dz = np.zeros(k)
        dz[j] = h
        fd = (sample_field(mean, comp, z + dz, grid, pts, mask, gradient=False)
              - sample_field(mean, comp, z - dz, grid, pts, mask, gradient=False)) / (2 * h)
        np.testing.assert_allclose(fd, basis[..., j + 1], rtol=1e-7, atol=1e-8)
    assert np.all(basis[~mask] == 0)


def test_mask_isolates_points_and_small_shapes() -> None:
    grid = SMALL
    mean, comp = _basis(grid, 2, seed=11)
    rng = np.random.default_rng(12)
    pts = _mixed_points(grid, 3, 20, seed=13)
    z = rng.standard_normal((3, 2))
    mask = rng.random((3, 20)) < 0.5
    v, g = sample_field(mean, comp, z, grid, pts, mask)
    v_all, g_all = sample_field(mean, comp, z, grid, pts)
    np.testing.assert_array_equal(v[mask], v_all[mask])
    np.testing.assert_array_equal(g[mask], g_all[mask])
    assert np.all(v[~mask] == 0) and np.all(g[~mask] == 0)
    # Changing (or NaN-ing) the masked points changes nothing.
    other = pts.copy()
    other[~mask] = rng.standard_normal(((~mask).sum(), 3)) * 10
    v2, g2 = sample_field(mean, comp, z, grid, other, mask)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(g2, g)

    # B=1, P=1; volumes shaped (C, *grid.shape) as well as flat.
    v1, g1 = sample_field(mean.reshape(grid.shape), comp.reshape(2, *grid.shape), z[:1], grid, pts[:1, :1])
    assert v1.shape == (1, 1) and g1.shape == (1, 1, 3)
    np.testing.assert_allclose(v1[0, 0], v_all[0, 0], rtol=1e-14)
    sv = sample_volumes(comp.reshape(2, *grid.shape), grid, pts[0, 0])
    assert sv.shape == (2,)
    np.testing.assert_allclose(sv, basis_at_points(mean, comp, grid, pts[:1, :1])[0, 0, 1:], rtol=1e-14)


def test_stencil_properties_reuse_and_float32() -> None:
    grid = DEFAULT
    mean, comp = _basis(grid, 4, seed=14)
    pts = _mixed_points(grid, 6, 40, seed=15)
    st = trilinear_stencil(grid, pts)
    assert st.index.shape == (6, 40, 8) and st.weight.shape == (6, 40, 8)
    assert st.dweight.shape == (6, 40, 8, 3)
    np.testing.assert_allclose(st.weight.sum(-1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(st.dweight.sum(-2), 0.0, atol=1e-12)
    np.testing.assert_array_equal(st.inside, grid.contains(pts))
    assert st.index.min() >= 0 and st.index.max() < grid.size

    z = np.random.default_rng(16).standard_normal((6, 4))
    v, g = sample_field(mean, comp, z, grid, pts)
    vs, gs = sample_field(mean, comp, z, grid, pts, stencil=st)
    np.testing.assert_array_equal(vs, v)
    np.testing.assert_array_equal(gs, g)
    vols, grads = sample_volumes(comp, grid, None, stencil=st, gradient=True)
    assert vols.shape == (6, 40, 4) and grads.shape == (6, 40, 4, 3)

    v32, g32 = sample_field(mean.astype(np.float32), comp.astype(np.float32), z, grid, pts, dtype=np.float32)
    assert v32.dtype == np.float32 and g32.dtype == np.float32
    np.testing.assert_allclose(v32, v, rtol=1e-4, atol=1e-4 * np.abs(v).max())
    np.testing.assert_allclose(g32, g, rtol=1e-4, atol=1e-4 * np.abs(g).max())
    # float32 inputs still compute in float64 by default.
    assert sample_field(mean.astype(np.float32), comp, z, grid, pts)[0].dtype == np.float64


def test_wrong_shapes_raise() -> None:
    grid = SMALL
    mean, comp = _basis(grid, 3, seed=17)
    pts = np.zeros((2, 4, 3))
    z = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"points must have shape \(B, P, 3\)"):
        sample_field(mean, comp, z, grid, pts[0])
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\)"):
        trilinear_stencil(grid, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="mask must have shape"):
        sample_field(mean, comp, z, grid, pts, np.ones((2, 5), bool))
    with pytest.raises(ValueError, match="mask must be a bool array"):
        trilinear_stencil(grid, pts, np.ones((2, 4)))
    with pytest.raises(ValueError, match="coeffs must have shape"):
        sample_field(mean, comp, np.zeros((3, 3)), grid, pts)
    with pytest.raises(ValueError, match="4 coefficients but only 3 components"):
        sample_field(mean, comp, np.zeros((2, 4)), grid, pts)
    with pytest.raises(ValueError, match="mean must have shape"):
        sample_field(mean[:-1], comp, z, grid, pts)
    with pytest.raises(ValueError, match="components must have shape"):
        basis_at_points(mean, comp[:, :-1], grid, pts)
    with pytest.raises(ValueError, match="volumes must have shape"):
        sample_volumes(mean, grid, pts)
    with pytest.raises(ValueError, match="stencil was built for grid shape"):
        sample_volumes(comp, grid, None, stencil=trilinear_stencil(DEFAULT, pts))
    with pytest.raises(ValueError, match="stencil covers points of shape"):
        sample_field(mean, comp, z, grid, pts, stencil=trilinear_stencil(grid, pts[:, :2]))
    with pytest.raises(ValueError, match="mask differs"):
        basis_at_points(mean, comp, grid, pts, np.zeros((2, 4), bool), stencil=trilinear_stencil(grid, pts))
    with pytest.raises(ValueError, match="finite where the mask is set"):
        sample_field(mean, comp, z, grid, np.full((2, 4, 3), np.nan))
    with pytest.raises(ValueError, match="dtype must be float32 or float64"):
        trilinear_stencil(grid, pts, dtype=np.int32)
