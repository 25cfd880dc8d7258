"""Tests of mesh signed distance fields (shape_prior.tsdf)."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

from shape_prior.grid import VoxelGrid
from shape_prior.tsdf import (
    LATTICE_DIRECTIONS,
    TriangleBVH,
    inside_mask,
    mesh_sdf,
    parity_votes,
    unsigned_distance,
    unsigned_distance_bruteforce,
)
from synthetic.cars import make_car

GRID = VoxelGrid.engelmann()
# A smaller grid for the analytic shapes; its voxel centres sit at odd multiples of 0.05 m.
SMALL = VoxelGrid(shape=(40, 36, 44), voxel_size=0.1, lower=(-2.0, -1.8, -2.2))


@functools.lru_cache(maxsize=None)
def _car() -> tuple[np.ndarray, np.ndarray]:
    m = make_car(2**31 + 5).mesh
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


@functools.lru_cache(maxsize=None)
def _car_clean() -> tuple[np.ndarray, np.ndarray]:
    """(unsigned distance, inside mask) of the clean car on the default grid."""
    v, f = _car()
    ud = unsigned_distance(GRID.points(), v, f).reshape(GRID.shape)
    return ud, inside_mask(v, f, GRID, unsigned=ud)


def _soup(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random triangles of mixed sizes plus every kind of degenerate triangle."""
    centre = rng.uniform(-1, 1, (150, 1, 3))
    tris = [centre + rng.normal(0, 1, (150, 3, 3)) * rng.uniform(0.01, 0.6, (150, 1, 1))]
    a, b = rng.uniform(-1, 1, (2, 10, 3))
    tris += [
        np.stack([a, a, a], axis=1),  # a point
        np.stack([a, a, b], axis=1),  # a repeated vertex: a segment
        np.stack([a, b, a + 0.37 * (b - a)], axis=1),  # collinear (area ~1e-17 after rounding)
        np.stack([a, a + 0.5 * (b - a), b], axis=1),  # collinear, middle vertex between
        np.array([[[0, 0, 0], [0.5, 0.5, 0.5], [0.25, 0.25, 0.25]],  # exactly collinear
                  [[1, 0, 0], [1, 0, 0], [1, 0, 0.5]]], float),
        # Slivers: 1e-9 m high, too thin for barycentric closest points but not degenerate.
        np.stack([a, b, 0.5 * (a + b) + 1e-9 * np.cross(b - a, [0.0, 0.0, 1.0])], axis=1),
    ]
    tris = np.concatenate(tris)
    return tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3)


def _query_points(rng: np.random.Generator, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Points inside, near (just off the surface, on it) and far from the mesh."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    tris = v[f[rng.integers(0, len(f), 300)]]
    w = rng.dirichlet(np.ones(3), 300)
    on = np.einsum("ni,nij->nj", w, tris)
    return np.concatenate([
        rng.uniform(lo, hi, (300, 3)),  # in the bounding box
        on + rng.normal(0, 0.01, on.shape),  # near the surface
        on[:50],  # on it
        v[rng.integers(0, len(v), 50)],  # at vertices
        rng.uniform(lo - 3, hi + 3, (200, 3)),  # far
    ])


# --------------------------------------------------------------------------------------------------
# Unsigned distance
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("mesh", ["car", "soup"])
def test_fast_distance_equals_bruteforce(mesh):
    rng = np.random.default_rng(3)
    v, f = _car() if mesh == "car" else _soup(rng)
    p = _query_points(rng, v, f)
    ref = unsigned_distance_bruteforce(p, v, f)
    fast = unsigned_distance(p, v, f)
    assert np.all(np.isfinite(fast))
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)
    # The reported nearest face really is at that distance.
    d, face = TriangleBVH(v, f).nearest(p)
    one = np.array([unsigned_distance_bruteforce(p[i:i + 1], v, f[face[i]:face[i] + 1])[0] for i in range(0, len(p), 7)])
    np.testing.assert_allclose(d[::7], one, rtol=0, atol=1e-9)


def test_distance_independent_of_query_order_and_tiny_meshes():
    rng = np.random.default_rng(4)
    v, f = _soup(rng)
    bvh = TriangleBVH(v, f)
    p = SMALL.points()[::5]
    # Coherent (input order) and Z-order traversal seed differently but must agree bit for bit.
    assert np.array_equal(bvh.distance(p, coherent=True), bvh.distance(p))
    # One- and two-triangle meshes (a one-leaf tree).
    for n in (1, 2, 3):
        np.testing.assert_allclose(unsigned_distance(p, v, f[:n]), unsigned_distance_bruteforce(p, v, f[:n]),
                                   rtol=0, atol=1e-9)
    assert unsigned_distance(np.zeros((0, 3)), v, f).shape == (0,)


# --------------------------------------------------------------------------------------------------
# Analytic fields
# --------------------------------------------------------------------------------------------------

def test_box_sdf_is_exact():
    half = np.array([1.17, 0.63, 1.59])
    centre = np.array([0.013, -0.021, 0.007])
    box = trimesh.creation.box(extents=2 * half)
    v, f = np.asarray(box.vertices) + centre, np.asarray(box.faces)
    p = SMALL.points()
    q = np.abs(p - centre) - half
    analytic = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    np.testing.assert_allclose(unsigned_distance(p, v, f), np.abs(analytic), rtol=0, atol=1e-12)
    sdf = mesh_sdf(v, f, SMALL).reshape(-1)
    assert np.abs(sdf - analytic).max() < 1e-6  # float32 rounding only
    assert np.array_equal(sdf < 0, analytic < 0)  # no voxel centre lies on a face


def _check_curved(v, f, analytic, bound, grid=SMALL):
    """|sdf - analytic| <= bound everywhere; the sign is right wherever |analytic| > bound."""
    sdf = mesh_sdf(v, f, grid).reshape(-1).astype(np.float64)
    err = np.abs(sdf - analytic)
    assert err.max() <= bound + 1e-6, (err.max(), bound)
    clear = np.abs(analytic) > bound + 1e-6
    assert np.array_equal(sdf[clear] < 0, analytic[clear] < 0)
    assert clear.sum() > 0.95 * len(sdf)
    return sdf


def test_sphere_sdf_within_tessellation_error():
    r, c = 1.2, np.array([0.031, -0.017, 0.023])
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    v, f = np.asarray(s.vertices) + c, np.asarray(s.faces)
    # The vertices lie on the sphere and the mesh is convex, so mesh and sphere are within
    # r - (nearest face plane to the centre) of each other: a bound on the SDF difference.
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    plane = np.abs(np.einsum("ij,ij->i", n, v[f[:, 0]] - c)) / np.linalg.norm(n, axis=1)
    bound = r - plane.min()
    assert bound < 0.005
    p = SMALL.points()
    _check_curved(v, f, np.linalg.norm(p - c, axis=1) - r, bound)


def test_capsule_sdf_within_tessellation_error():
    r, c = 0.6, np.array([0.021, 0.013, -0.037])
    cap = trimesh.creation.capsule(height=2.0, radius=r, count=[32, 32])
    v, f = np.asarray(cap.vertices) + c, np.asarray(cap.faces)
    a, b = c - [0, 0, 1.0], c + [0, 0, 1.0]

    def field(p):
        t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - a - t[:, None] * (b - a), axis=1) - r

    assert np.abs(field(v)).max() < 1e-12  # trimesh's capsule: vertices on the surface
    # The mesh is convex and inscribed, so the SDF error is its deepest dip below the capsule:
    # sample every face on a barycentric lattice (5% margin for the sampling).
    n = 12
    w = np.array([(i, j, n - i - j) for i in range(n + 1) for j in range(n + 1 - i)]) / n
    dip = -field(np.einsum("sk,fkj->fsj", w, v[f]).reshape(-1, 3)).min()
    bound = 1.05 * dip
    assert 0 < bound < 0.005
    _check_curved(v, f, field(SMALL.points()), bound)


# --------------------------------------------------------------------------------------------------
# Sign robustness
# --------------------------------------------------------------------------------------------------

def test_clean_car_matches_independent_inside_test():
    v, f = _car()
    ud, inside = _car_clean()
    far = ud.reshape(-1) > 1e-4  # all but voxels on the surface itself
    contains = trimesh.Trimesh(v, f, process=False).contains(GRID.points()[far])
    assert contains.sum() > 5000
    assert np.array_equal(inside.reshape(-1)[far], contains)
    # The clean car needs no tie-breaking: every lattice line through a clear voxel agrees.
    votes = parity_votes(v, f, GRID)
    assert np.all((votes.agree_odd + votes.agree_even)[ud > 0.5 * GRID.voxel_size] >= 12)


def _flip(f, rng, fraction):
    f = f.copy()
    pick = rng.random(len(f)) < fraction
    f[pick] = f[pick][:, ::-1]
    return f


@pytest.mark.parametrize("variant", ["duplicated_reversed", "duplicated_same", "all_flipped", "half_flipped"])
def test_sign_ignores_duplicates_and_orientation(variant):
    v, f = _car()
    rng = np.random.default_rng(5)
    f2 = {
        "duplicated_reversed": lambda: np.concatenate([f, f[:, ::-1]]),
        "duplicated_same": lambda: np.concatenate([f, f])[rng.permutation(2 * len(f))],
        "all_flipped": lambda: f[:, ::-1],
        "half_flipped": lambda: _flip(f, rng, 0.5),
    }[variant]()
    assert np.array_equal(inside_mask(v, f2, GRID), _car_clean()[1])


def _punch(v, f, centre, fraction):
    """Remove the ``fraction`` of faces whose centroids are nearest the surface point nearest centre."""
    cent = v[f].mean(axis=1)
    _, face = TriangleBVH(v, f).nearest(np.asarray(centre, float)[None])
    dist = np.linalg.norm(cent - cent[face[0]], axis=1)
    return f[dist > np.sort(dist)[int(fraction * len(f))]]


@pytest.mark.parametrize("where", [(0.0, -1.46, 0.0), (0.0, -0.6, 0.88), (2.34, -0.6, 0.0)],
                         ids=["roof", "side", "front"])
@pytest.mark.parametrize("fraction", [0.01, 0.03])
def test_sign_survives_a_hole(where, fraction):
    v, f = _car()
    ud, clean = _car_clean()
    holed = _punch(v, f, where, fraction)
    assert len(f) - len(holed) >= int(fraction * len(f))
    assert not trimesh.Trimesh(v, holed, process=False).is_watertight
    wrong = inside_mask(v, holed, GRID) != clean
    # A few voxels right under the hole may flip; nothing away from the (clean) surface.
    assert wrong.sum() <= 80  # measured at most 73 of 144,000 (0.05%)
    assert np.all(ud[wrong] <= 1.5 * GRID.voxel_size)


def test_sign_survives_a_hole_in_a_sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.2)
    v, f = np.asarray(s.vertices) + [0.031, -0.017, 0.023], np.asarray(s.faces)
    clean = inside_mask(v, f, SMALL)
    ud = unsigned_distance(SMALL.points(), v, f).reshape(SMALL.shape)
    holed = _punch(v, f, (1.5, 0.4, 0.3), 0.03)
    wrong = inside_mask(v, holed, SMALL) != clean
    assert wrong.sum() <= 10
    assert np.all(ud[wrong] <= GRID.voxel_size)
    # The plain one-sided vote (the fallback) is worse but still confined to the hole.
    wrong1 = inside_mask(v, holed, SMALL, two_sided=False) != clean
    assert np.all(ud[wrong1] <= 2 * GRID.voxel_size)


def test_enclosed_cavity_is_inside():
    # A hollow shell: an outer box and an inner box, both closed and facing outwards. Parity alone
    # calls the cavity outside (two crossings); the enclosure fill makes it solid.
    c = np.array([0.013, -0.9, 0.007])
    outer = trimesh.creation.box(extents=(3.02, 2.22, 3.02))
    inner = trimesh.creation.box(extents=(1.63, 1.03, 1.63))
    v = np.concatenate([outer.vertices, inner.vertices]) + c
    f = np.concatenate([outer.faces, inner.faces + len(outer.vertices)])
    p = GRID.points()
    q = np.abs(p - c)
    in_outer = np.all(q < [1.51, 1.11, 1.51], axis=1)
    in_cavity = np.all(q < [0.815, 0.515, 0.815], axis=1)
    votes = parity_votes(v, f, GRID).agree_even.reshape(-1)
    assert np.all(votes[in_cavity] == len(LATTICE_DIRECTIONS))
    inside = inside_mask(v, f, GRID).reshape(-1)
    assert np.array_equal(inside, in_outer)
    sdf = mesh_sdf(v, f, GRID).reshape(-1)
    qc = q - [0.815, 0.515, 0.815]
    to_inner = -np.max(qc, axis=1)  # inside the cavity: distance to the nearest inner face
    np.testing.assert_allclose(sdf[in_cavity], -to_inner[in_cavity], atol=1e-6)


def test_torus_hole_stays_outside():
    # The enclosure fill must not close a through-hole: the torus's hole is reachable from outside.
    R, r = 1.2, 0.35
    t = trimesh.creation.torus(major_radius=R, minor_radius=r, major_sections=64, minor_sections=32)
    v = np.asarray(t.vertices)[:, [0, 2, 1]]  # axis along y
    f = np.asarray(t.faces)
    p = SMALL.points()
    analytic = np.hypot(np.hypot(p[:, 0], p[:, 2]) - R, p[:, 1]) - r
    sdf = mesh_sdf(v, f, SMALL).reshape(-1)
    clear = np.abs(analytic) > 0.02
    assert np.array_equal(sdf[clear] < 0, analytic[clear] < 0)


# --------------------------------------------------------------------------------------------------
# mesh_sdf contract
# --------------------------------------------------------------------------------------------------

def test_mesh_sdf_deterministic_and_truncation_clamps():
    v, f = _car()
    a = mesh_sdf(v, f, GRID)
    b = mesh_sdf(v, f, GRID)
    assert a.dtype == np.float32 and a.shape == GRID.shape
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert -1.0 < a.min() < -0.3 and a.max() > 2.5  # a plain SDF, not truncated
    ud, inside = _car_clean()
    np.testing.assert_array_equal(a, np.where(inside, -ud, ud).astype(np.float32))
    t = mesh_sdf(v, f, GRID, truncation=0.2)
    np.testing.assert_array_equal(t, np.clip(a, -0.2, 0.2))
    assert t.min() == np.float32(-0.2) and t.max() == np.float32(0.2)


def test_bad_inputs_raise():
    v, f = _car()
    bad = v.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        mesh_sdf(bad, f, SMALL)
    with pytest.raises(ValueError, match="no faces"):
        mesh_sdf(v, np.zeros((0, 3), np.int64), SMALL)
    with pytest.raises(ValueError, match="out of range"):
        mesh_sdf(v, np.concatenate([f, [[0, 1, len(v)]]]), SMALL)
    with pytest.raises(ValueError, match="out of range"):
        unsigned_distance(np.zeros((1, 3)), v, np.concatenate([f, [[0, -1, 2]]]))
    with pytest.raises(ValueError, match="integer"):
        inside_mask(v, f.astype(float), SMALL)
    with pytest.raises(ValueError, match="shape"):
        unsigned_distance(np.zeros((4, 2)), v, f)
    with pytest.raises(ValueError, match="finite"):
        unsigned_distance(np.full((1, 3), np.inf), v, f)
    with pytest.raises(ValueError, match="truncation"):
        mesh_sdf(v, f, SMALL, truncation=0.0)
