"""From fields back to surfaces, and how close two shapes are.

``field_mesh`` extracts the zero level set with marching cubes (scikit-image) in object-frame
metres. The quality measures compare a reconstructed field with a reference field and mesh:
volumetric IoU of the inside voxels, mean absolute SDF error near the surface, and a chamfer distance
computed point-to-surface (exact distances to the other mesh's triangles from points sampled on
each), so no sampling floor hides in it.
"""
from __future__ import annotations

import numpy as np
from skimage.measure import marching_cubes

from kitti.geometry import hwl_to_xyz
from shape_prior.grid import VoxelGrid
from shape_prior.tsdf import unsigned_distance


def field_mesh(field: np.ndarray, grid: VoxelGrid, level: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes mesh (vertices in metres, faces) of ``field`` at ``level``, normals pointing
    out (towards positive values). Empty arrays when the level set does not cross the grid."""
    f = np.asarray(field, dtype=np.float32).reshape(grid.shape)
    below = f < level
    if not below.any() or below.all():
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    # Only the cells around the inside matter: crop to its bounding box plus one voxel (the same
    # triangles, about half the work on a car-sized shape).
    idx = np.argwhere(below)
    lo = np.maximum(idx.min(axis=0) - 1, 0)
    hi = np.minimum(idx.max(axis=0) + 2, grid.shape)
    sub = f[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    verts, faces, _, _ = marching_cubes(sub, level=level, spacing=(grid.voxel_size,) * 3)
    verts = verts.astype(np.float64) + np.asarray(grid.lower) + (lo + 0.5) * grid.voxel_size
    # (With its default gradient_direction, scikit-image winds the faces with normals towards
    # higher values: outwards for a signed distance.)
    return verts, faces.astype(np.int64)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` points uniform by area on the mesh (deterministic for a seed)."""
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if len(tri) == 0 or area.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def chamfer_distance(mesh_a: tuple[np.ndarray, np.ndarray], mesh_b: tuple[np.ndarray, np.ndarray],
                     n_points: int = 20000, seed: int = 0) -> float:
    """Symmetric chamfer distance in metres: the mean of the two directed mean point-to-surface
    distances (points sampled on one mesh, exact distance to the other's triangles). inf when one
    mesh is empty."""
    (va, fa), (vb, fb) = mesh_a, mesh_b
    if len(fa) == 0 or len(fb) == 0:
        return float("inf")
    pa = sample_surface(va, fa, n_points, seed)
    pb = sample_surface(vb, fb, n_points, seed + 1)
    return 0.5 * (float(unsigned_distance(pa, vb, fb).mean()) + float(unsigned_distance(pb, va, fa).mean()))


def volumetric_iou(field_a: np.ndarray, field_b: np.ndarray) -> float:
    """IoU of the inside (negative) voxels of two fields on the same grid."""
    a, b = np.asarray(field_a) < 0, np.asarray(field_b) < 0
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def near_surface_mae(field: np.ndarray, reference: np.ndarray, band: float) -> float:
    """Mean |field - reference| over voxels where |reference| < band (metres)."""
    ref = np.asarray(reference, dtype=np.float64)
    near = np.abs(ref) < band
    if not near.any():
        return float("nan")
    return float(np.mean(np.abs(np.asarray(field, dtype=np.float64)[near] - ref[near])))


def box_field(grid: VoxelGrid, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The signed distance (metres, negative inside) of the axis-aligned box [lower, upper] at the
    grid's voxel centres, shaped ``grid.shape``. ``max(field, box_field)`` is a shape cut to the
    box (the intersection of the two insides), still a valid level set for ``field_mesh``."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo) or not np.all(np.isfinite(lo + hi)):
        raise ValueError(f"a box needs finite corners with lower < upper, got {lo.tolist()} and {hi.tolist()}")
    # Per axis, the signed distance to that axis's slab (> 0 outside it), broadcast over the grid:
    # separable, so no (N, 3) array of centres is built (a per-instance cost in render-pseudo-gt).
    q = [np.abs(grid.axis_centres(a) - (lo[a] + hi[a]) / 2) - (hi[a] - lo[a]) / 2 for a in range(3)]
    qx, qy, qz = q[0][:, None, None], q[1][None, :, None], q[2][None, None, :]
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0)


def fitted_mesh(basis, z: np.ndarray, dims_hwl, scale, shift, clip_margin: float | None) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """A fitted car's mesh in its object frame (vertices, faces), and the vertices of the shape
    before the box cut (the L_dim ablation measures those).

    The field of code ``z`` (a fit, or the prior's mean for a car left without one) is meshed by
    marching cubes; with ``clip_margin`` (metres) it is first cut to the car's box (h, w, l)
    enlarged by that margin, as the shape sees the box (scaled per axis by ``scale``, moved by
    ``-shift``); the vertices are then divided by ``scale`` and moved by ``shift`` (x, y, z, metres)
    back into the object frame."""
    s = np.asarray(scale, float)
    shift = np.asarray(shift, float)
    field = basis.field(np.asarray(z, float))
    v, f = field_mesh(field, basis.grid)
    uncut = v
    if clip_margin is not None:
        # The box in the basis frame: x along l, y down from the bottom (y = 0), z along w.
        l, h, w = hwl_to_xyz(dims_hwl) * s
        m = clip_margin * s
        upper = np.array([l / 2, 0.0, w / 2]) + m - shift * s
        lower = np.array([-l / 2, -h, -w / 2]) - m - shift * s
        box = box_field(basis.grid, lower, upper)
        if np.any(box > field):  # else the cut changes nothing: the same mesh
            v, f = field_mesh(np.maximum(field, box), basis.grid)
    return v / s + shift, f, uncut / s + shift
