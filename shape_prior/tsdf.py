"""Signed distance fields of triangle meshes sampled on a ``VoxelGrid``.

Two independent halves:

* **Distance** (``unsigned_distance``, ``TriangleBVH``): the exact Euclidean distance from each point
  to the nearest triangle. A bounding-volume hierarchy over the triangles is built in numpy (top-down
  median splits along the longest centroid extent, an implicit complete binary tree with balanced
  leaves of at most ``leaf_size`` triangles, boxes reduced bottom-up) and traversed per query in a
  numba kernel, nearer child first, pruning every box whose lower-bound distance cannot beat the best
  triangle so far. Queries are processed in spatially coherent blocks, and each query's bound starts
  at its predecessor's nearest triangle, which prunes most of the tree at once.
  ``unsigned_distance_bruteforce`` is the all-pairs numpy reference the tests hold it to.
* **Sign** (``inside_mask``): robust to holes, duplicated faces and inconsistent orientation, so it
  never looks at normals. (a) A parity vote: along each of 13 lattice directions, one ray per lattice
  line collects every crossing (Embree, repeated first-hit casts, run from outside the mesh's box at
  one end to outside it at the other). A voxel's parity is the number of crossings before it. Only a
  line with an even total votes (its parities from both ends agree); one with an odd total has
  leaked through a hole or a crack and abstains. Inside = majority of the voting lines; ties fall
  back to the plain vote (a strict majority of the 13 one-ended parities). (b) Enclosure: free voxels
  (clear of the surface) that a 6-connected flood fill from the grid's boundary cannot reach are
  inside too, so closed cavities (a modelled cabin, nested shells, overlapping parts) are solid;
  so are the pockets of the near-surface band that this cuts off from open space (a cavity's lining).

``mesh_sdf`` combines them: +distance outside, -distance inside, optionally truncated.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import embreex.mesh_construction as _mc
import embreex.rtcore_scene as _rtcs
import numba
import numpy as np
from scipy import ndimage

from shape_prior.grid import VoxelGrid

__all__ = [
    "LATTICE_DIRECTIONS",
    "ParityVotes",
    "TriangleBVH",
    "inside_mask",
    "mesh_sdf",
    "parity_votes",
    "unsigned_distance",
    "unsigned_distance_bruteforce",
]

LATTICE_DIRECTIONS: tuple[tuple[int, int, int], ...] = (
    (1, 0, 0), (0, 1, 0), (0, 0, 1),
    (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1),
    (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1),
)
"""Ray directions of the parity vote, in voxel index steps: they pass exactly through voxel centres."""

FREE_THRESHOLD = 0.6
"""A voxel is free space for the enclosure fill when its distance exceeds this many voxel sizes. Above
half a voxel, so a surface can never slip between two face-adjacent free voxels (their centres are
one voxel apart, and a surface between them is within half a voxel of one of them)."""

RAY_ADVANCE = 1e-5
"""Metres a repeated cast restarts beyond the previous crossing. Surfaces closer than this along a ray
count as one crossing, which is how duplicated (coincident) faces are counted once. Embree works in
float32 (about 1e-6 m resolution at 10 m), so this must stay well above that."""

_DEGENERATE_REL = 1e-12
"""A triangle whose doubled area is below this times its longest squared edge is treated as its three
edges: the plane is undefined and the face-region formulas would divide by ~zero."""

_STACK = 64  # traversal stack; the tree depth is log2(leaves) + 1, so 64 is never reached


# --------------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------------

def _validate_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces, or ValueError naming the problem."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        if f.size == 0:
            raise ValueError("mesh has no faces (empty faces array)")
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise ValueError("mesh has no faces (empty faces array)")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(v), axis=1))[0])
        raise ValueError(f"vertices must be finite: vertex {bad} is {v[bad].tolist()} (NaN/inf)")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(
            f"face indices out of range: they span [{f.min()}, {f.max()}] but there are {len(v)} vertices"
        )
    return v, f


def _validate_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points must be finite (found NaN/inf)")
    return np.ascontiguousarray(p)


def _degenerate(tris: np.ndarray) -> np.ndarray:
    """Boolean (F,): zero-area (or numerically near-zero) triangles."""
    e = np.stack([tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 1], tris[:, 0] - tris[:, 2]], axis=1)
    longest2 = np.max(np.einsum("fij,fij->fi", e, e), axis=1)
    n = np.cross(e[:, 0], -e[:, 2])
    return np.sqrt(np.einsum("ij,ij->i", n, n)) <= _DEGENERATE_REL * longest2


# --------------------------------------------------------------------------------------------------
# Brute-force reference
# --------------------------------------------------------------------------------------------------

def unsigned_distance_bruteforce(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 16
) -> np.ndarray:
    """Exact point-to-triangle distance by all pairs (numpy, ``chunk`` points at a time); a reference.

    A different formulation from the fast kernel on purpose: the distance is the smaller of the three
    edge-segment distances and, when the point projects inside the triangle, the plane distance.
    """
    v, f = _validate_mesh(vertices, faces)
    p = _validate_points(points)
    tris = v[f]
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    planar = ~_degenerate(tris)
    edges = [(a, b - a), (b, c - b), (c, a - c)]
    out = np.empty(len(p))
    for s in range(0, len(p), max(1, int(chunk))):
        q = p[s:s + chunk, None, :]  # (P, 1, 3) against (F, 3)
        best = np.full((len(q), len(f)), np.inf)
        inside = np.ones((len(q), len(f)), dtype=bool)
        for o, e in edges:
            ee = np.einsum("ij,ij->i", e, e)
            t = np.einsum("pfj,fj->pf", q - o, e) / np.where(ee > 0, ee, 1.0)
            t = np.clip(t, 0.0, 1.0)
            r = q - o - t[..., None] * e
            best = np.minimum(best, np.einsum("pfj,pfj->pf", r, r))
            # Same side of every edge as the normal: the projection falls inside the triangle.
            inside &= np.einsum("pfj,fj->pf", np.cross(e, q - o), n) >= 0
        h = np.einsum("pfj,fj->pf", q - a, n)
        plane2 = h * h / np.where(nn > 0, nn, 1.0)
        best = np.where(inside & planar, np.minimum(best, plane2), best)
        out[s:s + chunk] = np.sqrt(best.min(axis=1))
    return out


# --------------------------------------------------------------------------------------------------
# BVH
# --------------------------------------------------------------------------------------------------

def _morton_order(points: np.ndarray) -> np.ndarray:
    """Permutation putting points in Z-order (10 bits per axis), so neighbours in the order are close."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


class TriangleBVH:
    """A triangle mesh prepared for exact nearest-distance queries (build once, query many).

    ``distance(points)`` returns float64 distances; ``nearest(points)`` also the nearest face index.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, leaf_size: int = 6) -> None:
        v, f = _validate_mesh(vertices, faces)
        tris = v[f]  # (F, 3, 3)
        n_faces = len(f)
        n_leaves = 1 << max(0, math.ceil(math.log2(math.ceil(n_faces / max(1, leaf_size)))))
        depth = n_leaves.bit_length() - 1
        # Top-down: at every level sort each node's range along its longest centroid extent; the
        # implicit tree's fixed boundaries floor(i * F / 2^level) then make every split a median split.
        cent = tris.mean(axis=1)
        perm = np.arange(n_faces)
        for level in range(depth):
            n_seg = 1 << level
            bounds = np.arange(n_seg + 1) * n_faces // n_seg
            seg = np.repeat(np.arange(n_seg), np.diff(bounds))
            c = cent[perm]
            extent = np.maximum.reduceat(c, bounds[:-1]) - np.minimum.reduceat(c, bounds[:-1])
            axis = np.argmax(extent, axis=1)
            perm = perm[np.lexsort((c[np.arange(n_faces), axis[seg]], seg))]
        starts = np.arange(n_leaves + 1) * n_faces // n_leaves  # every leaf non-empty: F >= leaves
        st = tris[perm]
        lo = np.empty((2 * n_leaves, 3))
        hi = np.empty((2 * n_leaves, 3))
        lo[n_leaves:] = np.minimum.reduceat(st.min(axis=1), starts[:-1])
        hi[n_leaves:] = np.maximum.reduceat(st.max(axis=1), starts[:-1])
        for level in range(depth - 1, -1, -1):
            s, e = 1 << level, 2 << level
            lo[s:e] = np.minimum(lo[2 * s:2 * e:2], lo[2 * s + 1:2 * e:2])
            hi[s:e] = np.maximum(hi[2 * s:2 * e:2], hi[2 * s + 1:2 * e:2])
        lo[0], hi[0] = np.inf, -np.inf  # unused slot of the 1-based heap
        a = st[:, 0]
        ab, ac = st[:, 1] - a, st[:, 2] - a
        normal = np.cross(ab, ac)
        length = np.linalg.norm(normal, axis=1)
        degenerate = _degenerate(st)
        unit = normal / np.where(degenerate, 1.0, length)[:, None]
        unit[degenerate] = 0.0
        # One contiguous row per triangle: a, ab, ac, unit normal (zero marks a degenerate triangle).
        self._tri = np.ascontiguousarray(np.concatenate([a, ab, ac, unit], axis=1))
        self._lo, self._hi = lo, hi
        self._starts = starts.astype(np.int64)
        self._perm = perm.astype(np.int64)
        self.n_faces = n_faces
        self.n_leaves = n_leaves

    def nearest(self, points: np.ndarray, coherent: bool = False,
                block: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,) float64, nearest face index (N,) int64) for each point.

        ``coherent``: the points are already in a spatially coherent order (consecutive points are
        close, as in ``VoxelGrid.points()``), so the Z-order sort is skipped. Results are identical
        either way; only the speed differs.
        """
        p = _validate_points(points)
        d = np.empty(len(p))
        face = np.empty(len(p), dtype=np.int64)
        if len(p) == 0:
            return d, face
        order = np.arange(len(p)) if coherent else _morton_order(p).astype(np.int64)
        _query(p, order, self._lo, self._hi, self._tri, self._starts, self.n_leaves, int(block), d, face)
        return d, self._perm[face]

    def distance(self, points: np.ndarray, coherent: bool = False) -> np.ndarray:
        """Exact distance (N,) float64 from each point to the nearest triangle."""
        return self.nearest(points, coherent=coherent)[0]


@numba.njit(cache=True, inline="always")
def _tri_dist2(px: float, py: float, pz: float, tri: np.ndarray, i: int) -> float:
    """Squared distance from p to triangle i (Voronoi-region tests of Ericson, RTCD 5.1.5)."""
    ax, ay, az = tri[i, 0], tri[i, 1], tri[i, 2]
    bx, by, bz = tri[i, 3], tri[i, 4], tri[i, 5]  # ab
    cx, cy, cz = tri[i, 6], tri[i, 7], tri[i, 8]  # ac
    nx, ny, nz = tri[i, 9], tri[i, 10], tri[i, 11]
    qx, qy, qz = px - ax, py - ay, pz - az  # ap
    if nx == 0.0 and ny == 0.0 and nz == 0.0:
        return _degenerate_dist2(qx, qy, qz, bx, by, bz, cx, cy, cz)
    d1 = bx * qx + by * qy + bz * qz
    d2 = cx * qx + cy * qy + cz * qz
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        return qx * qx + qy * qy + qz * qz
    bb = bx * bx + by * by + bz * bz
    bc = bx * cx + by * cy + bz * cz
    cc = cx * cx + cy * cy + cz * cz
    d3 = d1 - bb  # ab . bp
    d4 = d2 - bc  # ac . bp
    if d3 >= 0.0 and d4 <= d3:  # vertex b
        rx, ry, rz = qx - bx, qy - by, qz - bz
        return rx * rx + ry * ry + rz * rz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
        t = d1 / (d1 - d3)
        rx, ry, rz = qx - t * bx, qy - t * by, qz - t * bz
        return rx * rx + ry * ry + rz * rz
    d5 = d1 - bc  # ab . cp
    d6 = d2 - cc  # ac . cp
    if d6 >= 0.0 and d5 <= d6:  # vertex c
        rx, ry, rz = qx - cx, qy - cy, qz - cz
        return rx * rx + ry * ry + rz * rz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ac
        t = d2 / (d2 - d6)
        rx, ry, rz = qx - t * cx, qy - t * cy, qz - t * cz
        return rx * rx + ry * ry + rz * rz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:  # edge bc
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        rx = qx - bx - t * (cx - bx)
        ry = qy - by - t * (cy - by)
        rz = qz - bz - t * (cz - bz)
        return rx * rx + ry * ry + rz * rz
    # Face region: the plane distance, which unlike the barycentric closest point stays accurate
    # on slivers.
    h = qx * nx + qy * ny + qz * nz
    return h * h


@numba.njit(cache=True, inline="always")
def _seg_dist2(qx: float, qy: float, qz: float, ex: float, ey: float, ez: float) -> float:
    """Squared distance from q (relative to the segment's start) to the segment [0, e]."""
    ee = ex * ex + ey * ey + ez * ez
    t = 0.0
    if ee > 0.0:
        t = min(max((qx * ex + qy * ey + qz * ez) / ee, 0.0), 1.0)
    rx, ry, rz = qx - t * ex, qy - t * ey, qz - t * ez
    return rx * rx + ry * ry + rz * rz


@numba.njit(cache=True)
def _degenerate_dist2(qx: float, qy: float, qz: float, bx: float, by: float, bz: float,
                      cx: float, cy: float, cz: float) -> float:
    """A zero-area triangle (a, a+ab, a+ac) is its three edges; q is relative to a."""
    d = _seg_dist2(qx, qy, qz, bx, by, bz)
    d = min(d, _seg_dist2(qx, qy, qz, cx, cy, cz))
    return min(d, _seg_dist2(qx - bx, qy - by, qz - bz, cx - bx, cy - by, cz - bz))


@numba.njit(cache=True, inline="always")
def _box_dist2(px: float, py: float, pz: float, lo: np.ndarray, hi: np.ndarray, node: int) -> float:
    dx = max(lo[node, 0] - px, 0.0, px - hi[node, 0])
    dy = max(lo[node, 1] - py, 0.0, py - hi[node, 1])
    dz = max(lo[node, 2] - pz, 0.0, pz - hi[node, 2])
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, parallel=True)
def _query(points, order, lo, hi, tri, starts, n_leaves, block, out_d, out_face):
    n = order.shape[0]
    n_blocks = (n + block - 1) // block
    for b in numba.prange(n_blocks):
        stack = np.empty(_STACK, dtype=np.int64)
        stack_d = np.empty(_STACK, dtype=np.float64)
        prev = -1
        for j in range(b * block, min(n, (b + 1) * block)):
            q = order[j]
            px, py, pz = points[q, 0], points[q, 1], points[q, 2]
            best, best_i = np.inf, -1
            if prev >= 0:
                # The predecessor (a close point in Z-order) usually shares the nearest triangle:
                # its exact distance is a tight upper bound before any traversal.
                best, best_i = _tri_dist2(px, py, pz, tri, prev), prev
            stack[0], stack_d[0] = 1, _box_dist2(px, py, pz, lo, hi, 1)
            top = 1
            while top > 0:
                top -= 1
                node, nd = stack[top], stack_d[top]
                if nd >= best:
                    continue
                if node >= n_leaves:
                    leaf = node - n_leaves
                    for i in range(starts[leaf], starts[leaf + 1]):
                        d = _tri_dist2(px, py, pz, tri, i)
                        if d < best:
                            best, best_i = d, i
                    continue
                left, right = 2 * node, 2 * node + 1
                dl = _box_dist2(px, py, pz, lo, hi, left)
                dr = _box_dist2(px, py, pz, lo, hi, right)
                # Push the farther child first so the nearer one is searched first and tightens best.
                if dl <= dr:
                    if dr < best:
                        stack[top], stack_d[top] = right, dr
                        top += 1
                    if dl < best:
                        stack[top], stack_d[top] = left, dl
                        top += 1
                else:
                    if dl < best:
                        stack[top], stack_d[top] = left, dl
                        top += 1
                    if dr < best:
                        stack[top], stack_d[top] = right, dr
                        top += 1
            out_d[q] = math.sqrt(best)
            out_face[q] = best_i
            prev = best_i


def unsigned_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (N,) float64 from each point to the nearest triangle of the mesh."""
    return TriangleBVH(vertices, faces).distance(points)


# --------------------------------------------------------------------------------------------------
# Sign: lattice-line parity vote plus enclosure
# --------------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=32)
def _lattice_lines(shape: tuple[int, int, int], direction: tuple[int, int, int]):
    """The grid's voxels grouped into lines along an integer direction (entries in {-1, 0, 1}).

    Returns (start (L, 3) int index of each line's first voxel, length (L,), order (N,)) where
    ``order`` lists the flat voxel indices line after line, each line from its start forwards.
    """
    n = np.asarray(shape)
    d = np.asarray(direction)
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    # Steps back to the grid's edge, and steps forward to it, over the axes the direction moves on.
    back = np.where(d > 0, idx, n - 1 - idx)[:, d != 0].min(axis=1)
    fwd = np.where(d > 0, n - 1 - idx, idx)[:, d != 0].min(axis=1)
    is_start = back == 0
    start = idx[is_start]
    length = fwd[is_start] + 1
    flat_start = np.ravel_multi_index(start.T, shape)
    step = int(d @ np.array([shape[1] * shape[2], shape[2], 1]))  # flat index step along the line
    k = np.arange(int(length.sum())) - np.repeat(np.cumsum(length) - length, length)
    order = np.repeat(flat_start, length) + k * step
    for a in (start, length, order):
        a.setflags(write=False)
    return start, length, order


class _Stabber:
    """All crossings of a mesh along many rays, by repeated first-hit casts with Embree."""

    def __init__(self, tris: np.ndarray) -> None:
        self._scene = _rtcs.EmbreeScene()
        # Keep the geometry referenced as long as the scene.
        self._mesh = _mc.TriangleMesh(self._scene, np.ascontiguousarray(tris, dtype=np.float32))
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        length = np.linalg.norm(n, axis=1)
        self._normal = n / np.where(length > 0, length, 1.0)[:, None]
        self._v0 = np.ascontiguousarray(tris[:, 0])

    def crossings(self, origins: np.ndarray, u: np.ndarray, t_end: np.ndarray,
                  max_rounds: int) -> tuple[np.ndarray, np.ndarray]:
        """(ray index, t) of every distinct crossing with t < t_end, along unit direction ``u``."""
        n = len(origins)
        t_cur = np.zeros(n)
        last = np.full(n, -np.inf)
        active = np.arange(n)
        dirs32 = np.ascontiguousarray(np.broadcast_to(u.astype(np.float32), (n, 3)))
        rays, ts = [], []
        for _ in range(max_rounds):
            if len(active) == 0:
                break
            org = origins[active] + t_cur[active, None] * u
            res = self._scene.run(
                np.ascontiguousarray(org, dtype=np.float32),
                dirs32[:len(active)],
                dists=np.ascontiguousarray(t_end[active] - t_cur[active], dtype=np.float32),
                output=1,
            )
            prim = res["primID"]
            hit = prim >= 0
            active, prim = active[hit], prim[hit].astype(np.int64)
            raw = t_cur[active] + res["tfar"][hit].astype(np.float64)
            # Exact t from the hit triangle's plane in float64, against the float64 origin: Embree's
            # float32 t cannot separate coincident duplicates from genuinely distinct surfaces.
            nrm = np.take(self._normal, prim, axis=0)
            den = nrm @ u
            num = np.einsum("ij,ij->i", nrm, np.take(self._v0, prim, axis=0) - origins[active])
            ok = np.abs(den) > 1e-9
            t_hit = np.where(ok, num / np.where(ok, den, 1.0), raw)
            new = t_hit > last[active] + RAY_ADVANCE
            rays.append(active[new])
            ts.append(t_hit[new])
            last[active[new]] = t_hit[new]
            # Always advance, even for a re-hit behind the float32 origin, so the loop terminates.
            t_cur[active] = np.maximum(np.maximum(t_hit, raw), t_cur[active]) + RAY_ADVANCE
            active = active[t_cur[active] < t_end[active]]
        else:
            if len(active):
                raise RuntimeError(f"ray stabbing did not finish in {max_rounds} rounds")
        if not rays:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        return np.concatenate(rays), np.concatenate(ts)


class ParityVotes(NamedTuple):
    """Per-voxel vote counts over the 13 lattice directions (int16 arrays of grid.shape).

    ``forward_odd``: directions whose ray, cast from the line's start end, crosses the surface an odd
    number of times before the voxel. ``agree_odd`` / ``agree_even``: directions whose line crosses
    the surface an even number of times in all (so the counts from either end agree) and that count
    is odd / even before the voxel. A line with an odd total has leaked through a hole, slipped
    through a crack or grazed a silhouette; it abstains from the agreeing counts.
    """

    forward_odd: np.ndarray
    agree_odd: np.ndarray
    agree_even: np.ndarray


def parity_votes(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid) -> ParityVotes:
    """Ray-stabbing parity along the 13 lattice directions, one ray per lattice line."""
    v, f = _validate_mesh(vertices, faces)
    stabber = _Stabber(v[f])
    h = grid.voxel_size
    lower = np.asarray(grid.lower) + 0.5 * h  # centre of voxel (0, 0, 0)
    # Start every ray this far behind its line's first voxel and run it as far past the last:
    # beyond the union of the grid and the mesh's bounding box, so both ends lie outside the mesh.
    box_lo = np.minimum(v.min(axis=0), grid.lower)
    box_hi = np.maximum(v.max(axis=0), grid.upper)
    back = float(np.linalg.norm(box_hi - box_lo)) + 1.0
    forward_odd = np.zeros(grid.size, dtype=np.int16)
    agree_odd = np.zeros(grid.size, dtype=np.int16)
    agree_even = np.zeros(grid.size, dtype=np.int16)
    for direction in LATTICE_DIRECTIONS:
        start, length, order = _lattice_lines(grid.shape, direction)
        d = np.asarray(direction, dtype=np.float64)
        u = d / np.linalg.norm(d)
        step = float(np.linalg.norm(d)) * h  # distance between consecutive voxels on a line
        origins = lower + start * h - back * u
        t_end = 2.0 * back + (length - 1) * step
        ray, t = stabber.crossings(origins, u, t_end, max_rounds=4 * len(f) + 16)
        # A crossing at t lies before every voxel of its line from the first one past it (t_k > t).
        k = np.maximum(np.floor((t - back) / step).astype(np.int64) + 1, 0)
        total = np.bincount(ray, minlength=len(length))
        keep = k < length[ray]
        offset = np.cumsum(length) - length  # position of each line's first voxel in ``order``
        flips = np.bincount(offset[ray[keep]] + k[keep], minlength=len(order))
        count = np.cumsum(flips)
        # Crossings before each voxel: the running count along ``order`` minus that of earlier lines.
        before = count - np.repeat(count[offset] - flips[offset], length)
        odd = (before & 1).astype(bool)
        even_total = np.repeat(total % 2 == 0, length)
        forward_odd[order] += odd
        agree_odd[order] += odd & even_total
        agree_even[order] += ~odd & even_total
    return ParityVotes(*(a.reshape(grid.shape) for a in (forward_odd, agree_odd, agree_even)))


def inside_mask(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid,
                unsigned: np.ndarray | None = None, two_sided: bool = True) -> np.ndarray:
    """Boolean array of grid.shape: voxels inside the mesh, robust to holes, duplicates and flips.

    Inside = (parity vote) OR (enclosed free space) OR (wall-band pockets cut off from open space by
    the first two, such as the lining of a cavity). The vote with ``two_sided=False`` is the plain
    one: a strict majority of the 13 directions has odd parity from the ray's start. ``two_sided``
    (default) lets only lines with an even total vote, so a line leaking through a hole abstains
    instead of voting wrong; the plain vote breaks ties (including when every line abstains).

    ``unsigned`` (the unsigned distance at the voxel centres, grid.shape or flat) is computed when
    not given; it decides which voxels are free space for the enclosure fill.
    """
    v, f = _validate_mesh(vertices, faces)
    if unsigned is None:
        unsigned = TriangleBVH(v, f).distance(grid.points(), coherent=True)
    unsigned = np.asarray(unsigned, dtype=np.float64).reshape(grid.shape)
    votes = parity_votes(v, f, grid)
    vote = votes.forward_odd > len(LATTICE_DIRECTIONS) // 2
    if two_sided:
        vote = np.where(votes.agree_odd == votes.agree_even, vote, votes.agree_odd > votes.agree_even)
    free = unsigned > FREE_THRESHOLD * grid.voxel_size
    enclosed = free & ~_touches_rim(free)
    # Wall voxels lining a cavity keep the vote's "outside" (their parity is even), which would leave
    # a skin of positive distance around every cavity. So whatever is still outside must also connect
    # to open space (a free voxel, or the grid's rim, beyond which the exterior continues); isolated
    # pockets of the wall band are inside too.
    outside = ~(vote | enclosed)
    return ~_touches_rim(outside, outside & free)


def _touches_rim(mask: np.ndarray, seeds: np.ndarray | None = None) -> np.ndarray:
    """Voxels of ``mask`` 6-connected within it to the grid's rim (or to a voxel of ``seeds``)."""
    labels, _ = ndimage.label(mask)  # default structure: 6-connected
    good = np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()])
    if seeds is not None:
        good = np.concatenate([good, labels[seeds]])
    good = np.unique(good)
    return np.isin(labels, good[good > 0])


def mesh_sdf(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid,
             truncation: float | None = None) -> np.ndarray:
    """Signed distance field of the mesh on the grid, float32 of grid.shape (negative inside).

    With ``truncation`` the values are clamped to [-truncation, truncation].
    """
    v, f = _validate_mesh(vertices, faces)
    if truncation is not None and not (truncation > 0 and np.isfinite(truncation)):
        raise ValueError(f"truncation must be a positive number or None, got {truncation}")
    dist = TriangleBVH(v, f).distance(grid.points(), coherent=True).reshape(grid.shape)
    inside = inside_mask(v, f, grid, unsigned=dist)
    sdf = np.where(inside, -dist, dist)
    if truncation is not None:
        sdf = np.clip(sdf, -truncation, truncation)
    return sdf.astype(np.float32)
