"""Batched trilinear sampling of PCA shape fields and of their gradients.

A shape basis is ``mean (N,)`` plus ``components (C, N)`` on a :class:`VoxelGrid` (N = grid.size,
fields flattened in C order from ``[ix, iy, iz]``). An instance with coefficients ``z (K,)`` has the
field ``mean + z @ components[:K]``. Because the field is linear in z, the batched shape solver samples
the basis once per point set (:func:`basis_at_points`, whose columns 1.. are the Jacobian w.r.t. z)
and afterwards only does matmuls.

Conventions (shared by the fast path and :func:`reference_sample_field`):

* Samples sit at voxel centres; a point's continuous voxel coordinate is
  ``grid.to_voxel_coords(point)`` (voxel (i, j, k)'s centre is (i, j, k)). Trilinear interpolation
  spans the voxel centres, i.e. coordinates in ``[0, n - 1]`` per axis.
* Out-of-span points are clamped to the span, per axis: the value is edge-extended (that of the
  nearest boundary sample along each clamped axis) and the gradient component along a clamped axis is
  zero. ``TrilinearStencil.inside`` says which points needed no clamping.
* The cell of a coordinate ``c`` along an axis is ``min(floor(c), n - 2)``: a point exactly on an
  interior cell face (a voxel-centre plane) takes its gradient from the cell above it, a point on the
  upper end of the span from the last cell. Values are continuous, so this only matters for gradients.
* Corners are ordered ``o = 4*dx + 2*dy + dz`` for offsets (dx, dy, dz) in {0, 1}^3.
* Gradients are d(value)/d(point) in field units per metre (the voxel size is divided out).
* Dtype: everything is computed in float64 unless ``dtype=np.float32`` is asked for, in which case the
  weights, the gathered table and the results are float32 (about 1.5x faster, ~1e-6 relative error).
  Voxel coordinates and the cell search are always float64, so both dtypes pick the same cells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from shape_prior.grid import VoxelGrid

# Corner offsets (8, 3) in the order o = 4*dx + 2*dy + dz.
_CORNERS = np.array([(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], dtype=np.intp)


def _float_dtype(dtype: np.dtype | type | None) -> np.dtype:
    dt = np.dtype(np.float64 if dtype is None else dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {dt}")
    return dt


@dataclass(frozen=True)
class TrilinearStencil:
    """Precomputed trilinear corners of a set of points of leading shape ``S`` (M points in all).

    Stored corner-major, because numpy's elementwise products and contractions are several times
    faster over long contiguous point axes than over an inner axis of length 8:
    ``corner_index (8, M)`` flat voxel indices into a C-order field, ``corner_weight (8, M)``
    interpolation weights (summing to 1 over corners), ``corner_dweight (3, 8, M)`` their
    derivatives w.r.t. the point in metres^-1 (zero along clamped axes), built on first use from the
    per-axis factors ``axis_weight``/``axis_dweight (3, 2, M)`` (lower, upper corner) so that
    value-only sampling (the shape solver's case) never pays for it. The properties ``index``,
    ``weight`` and ``dweight`` give them point-major, shaped ``(*S, 8)``, ``(*S, 8)``, ``(*S, 8, 3)``.
    ``inside (*S,)``: valid points within the span of voxel centres (no clamping), as
    ``grid.contains`` decides. ``valid (*S,)``: points that take part; the others have zero weights
    and derivatives (and some in-range index), so they sample as 0 with 0 gradient.
    """

    grid_shape: tuple[int, int, int]
    corner_index: np.ndarray
    corner_weight: np.ndarray
    axis_weight: np.ndarray
    axis_dweight: np.ndarray
    inside: np.ndarray
    valid: np.ndarray

    @cached_property
    def corner_dweight(self) -> np.ndarray:
        f, d = self.axis_weight, self.axis_dweight
        m = f.shape[-1]
        dweight = np.empty((3, 8, m), dtype=self.dtype)
        _outer(d[0], f[1], f[2], dweight[0])
        _outer(f[0], d[1], f[2], dweight[1])
        _outer(f[0], f[1], d[2], dweight[2])
        return dweight

    @property
    def shape(self) -> tuple[int, ...]:
        """The points' leading shape ``S``."""
        return self.inside.shape

    @property
    def dtype(self) -> np.dtype:
        return self.corner_weight.dtype

    @property
    def index(self) -> np.ndarray:
        return self.corner_index.T.reshape(*self.shape, 8)

    @property
    def weight(self) -> np.ndarray:
        return self.corner_weight.T.reshape(*self.shape, 8)

    @property
    def dweight(self) -> np.ndarray:
        return self.corner_dweight.transpose(2, 1, 0).reshape(*self.shape, 8, 3)


def _outer(a: np.ndarray, b: np.ndarray, e: np.ndarray, out: np.ndarray) -> None:
    """(2, M) x (2, M) x (2, M) -> out (8, M), corner o = 4*dx + 2*dy + dz, written in place."""
    ab = a[:, None] * b[None, :]
    np.multiply(ab[:, :, None], e[None, None], out=out.reshape(2, 2, 2, out.shape[-1]))


def trilinear_stencil(grid: VoxelGrid, points: np.ndarray, mask: np.ndarray | None = None,
                      dtype: np.dtype | type | None = None) -> TrilinearStencil:
    """Corner indices, weights and weight derivatives for ``points (..., 3)`` (object frame, metres).

    ``mask (...)`` (bool, optional) marks the points that take part; the others may hold anything
    (even NaN padding) and sample as 0. Unmasked non-finite points raise ValueError. Out-of-span points
    are clamped (see the module docstring).
    """
    dt = _float_dtype(dtype)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
    lead = pts.shape[:-1]
    if mask is None:
        valid = np.ones(lead, dtype=bool)
    else:
        valid = np.asarray(mask)
        if valid.dtype != np.bool_ or valid.shape != lead:
            raise ValueError(f"mask must be a bool array of shape {lead}, got {valid.dtype} {valid.shape}")
    flat = pts.reshape(-1, 3)
    vflat = valid.reshape(-1)
    finite = np.isfinite(flat).all(axis=1)
    if not np.all(finite | ~vflat):
        raise ValueError("points must be finite where the mask is set")
    if not finite.all():
        # Padding may be NaN; park it anywhere finite, its weights are zeroed below.
        flat = np.where(finite[:, None], flat, 0.0)

    n = np.asarray(grid.shape)[:, None]
    # Axis-major (3, M) from here on; grid.to_voxel_coords keeps the arithmetic of grid.contains.
    coords = np.ascontiguousarray(grid.to_voxel_coords(flat).T)
    free = (coords >= 0) & (coords <= n - 1)  # axes along which the point is not clamped
    c = np.clip(coords, 0, n - 1)
    cell = np.minimum(c.astype(np.intp), n - 2)  # c >= 0, so truncation is floor
    t = c - cell  # (3, M) in [0, 1]

    on = vflat.astype(np.float64)
    # Per-axis factors for the lower/upper corner, (3, 2, M): weights (1 - t, t) and their
    # derivatives (-1, +1) / voxel (0 on clamped axes); all 0 for masked-out points.
    f = np.stack([(1.0 - t) * on, t * on], axis=1)
    d = (free * (on / grid.voxel_size))[:, None, :] * np.array([-1.0, 1.0])[None, :, None]

    weight = np.empty((8, flat.shape[0]), dtype=dt)
    _outer(f[0], f[1], f[2], weight)

    ny, nz = grid.shape[1], grid.shape[2]
    base = (cell[0] * ny + cell[1]) * nz + cell[2]
    offsets = (_CORNERS[:, 0] * ny + _CORNERS[:, 1]) * nz + _CORNERS[:, 2]
    return TrilinearStencil(
        grid_shape=grid.shape,
        corner_index=offsets[:, None] + base[None, :],
        corner_weight=weight,
        axis_weight=f.astype(dt, copy=False),
        axis_dweight=d.astype(dt, copy=False),
        inside=(free.all(axis=0) & vflat).reshape(lead),
        valid=valid.copy(),
    )


def _check_stencil(stencil: TrilinearStencil, grid: VoxelGrid, lead: tuple[int, ...] | None,
                   mask: np.ndarray | None = None) -> None:
    if stencil.grid_shape != grid.shape:
        raise ValueError(f"stencil was built for grid shape {stencil.grid_shape}, not {grid.shape}")
    if lead is not None and stencil.shape != lead:
        raise ValueError(f"stencil covers points of shape {stencil.shape}, expected {lead}")
    if mask is not None and not np.array_equal(mask, stencil.valid):
        raise ValueError("mask differs from the one the stencil was built with")


def volumes_table(volumes: np.ndarray, grid: VoxelGrid, dtype: np.dtype | type | None = None) -> np.ndarray:
    """``volumes (C, *grid.shape)`` or ``(C, N)`` as a C-contiguous ``(N, C)`` table.

    The voxel axis comes first so that gathering one corner reads C contiguous numbers.
    """
    v = np.asarray(volumes)
    if v.ndim == 4 and v.shape[1:] == grid.shape:
        v = v.reshape(v.shape[0], -1)
    if v.ndim != 2 or v.shape[1] != grid.size:
        raise ValueError(f"volumes must have shape (C, {grid.size}) or (C, *{grid.shape}), got {v.shape}")
    return np.ascontiguousarray(v.T, dtype=_float_dtype(dtype))


def sample_table(table: np.ndarray, stencil: TrilinearStencil, gradient: bool = False
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Sample an ``(N, C)`` table (see :func:`volumes_table`) with a stencil.

    Returns values ``(*S, C)`` and, if ``gradient``, spatial gradients ``(*S, C, 3)``.
    """
    if table.ndim != 2 or table.shape[0] != math.prod(stencil.grid_shape):
        raise ValueError(f"table must have shape ({math.prod(stencil.grid_shape)}, C), got {table.shape}")
    lead, ch = stencil.shape, table.shape[1]
    g = np.take(table, stencil.corner_index, axis=0)  # (8, M, C), each corner's C numbers contiguous
    w = stencil.corner_weight.astype(table.dtype, copy=False)
    values = np.einsum("om,omc->mc", w, g, optimize=True).reshape(*lead, ch)
    if not gradient:
        return values
    dw = stencil.corner_dweight.astype(table.dtype, copy=False)
    grads = np.einsum("aom,omc->mca", dw, g, optimize=True).reshape(*lead, ch, 3)
    return values, grads


def sample_volumes(volumes: np.ndarray, grid: VoxelGrid, points: np.ndarray | None,
                   stencil: TrilinearStencil | None = None, gradient: bool = False,
                   dtype: np.dtype | type | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Trilinearly sample ``volumes (C, *grid.shape)`` or ``(C, N)`` at ``points (..., 3)``.

    Returns values ``(..., C)`` and, if ``gradient``, d value / d point ``(..., C, 3)``. A prebuilt
    ``stencil`` may be given instead of (or together with) ``points``. Computes in ``dtype``
    (float64 by default, or the stencil's dtype if one is given).
    """
    if stencil is None:
        if points is None:
            raise ValueError("give points or a stencil")
        stencil = trilinear_stencil(grid, points, dtype=dtype)
    else:
        lead = None if points is None else np.shape(points)[:-1]
        _check_stencil(stencil, grid, lead)
        dtype = stencil.dtype if dtype is None else dtype
    return sample_table(volumes_table(volumes, grid, dtype), stencil, gradient)


def _basis_table(mean: np.ndarray, components: np.ndarray, grid: VoxelGrid, k: int,
                 dtype: np.dtype) -> np.ndarray:
    """``(N, K+1)`` table: column 0 the mean, columns 1.. the first K components."""
    mu = np.asarray(mean)
    if mu.shape not in ((grid.size,), grid.shape):
        raise ValueError(f"mean must have shape ({grid.size},) or {grid.shape}, got {mu.shape}")
    comp = np.asarray(components)
    if comp.ndim == 4 and comp.shape[1:] == grid.shape:
        comp = comp.reshape(comp.shape[0], -1)
    if comp.ndim != 2 or comp.shape[1] != grid.size:
        raise ValueError(f"components must have shape (C, {grid.size}) or (C, *{grid.shape}), "
                         f"got {comp.shape}")
    if k > comp.shape[0]:
        raise ValueError(f"{k} coefficients but only {comp.shape[0]} components")
    table = np.empty((grid.size, k + 1), dtype=dtype)
    table[:, 0] = mu.reshape(-1)
    table[:, 1:] = comp[:k].T
    return table


def basis_table(mean: np.ndarray, components: np.ndarray, grid: VoxelGrid, k: int,
                dtype: np.dtype | type | None = None) -> np.ndarray:
    """The ``(N, K+1)`` table ``sample_field`` samples (column 0 the mean, then the first K
    components): build it once for many calls with the same basis and K (``table=``)."""
    return _basis_table(mean, components, grid, int(k), _float_dtype(dtype))


def _check_batch(points: np.ndarray, mask: np.ndarray | None) -> tuple[int, int]:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, P, 3), got {points.shape}")
    if mask is not None and np.shape(mask) != points.shape[:2]:
        raise ValueError(f"mask must have shape {points.shape[:2]}, got {np.shape(mask)}")
    return points.shape[0], points.shape[1]


def basis_at_points(mean: np.ndarray, components: np.ndarray, grid: VoxelGrid, points: np.ndarray,
                    mask: np.ndarray | None = None, k: int | None = None,
                    stencil: TrilinearStencil | None = None, gradient: bool = False,
                    dtype: np.dtype | type | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The basis sampled at ``points (B, P, 3)``: ``(B, P, K+1)``, column 0 the mean, 1.. components.

    With coefficients z the field values are ``basis @ [1, z]`` and ``basis[..., 1:]`` is their
    Jacobian w.r.t. z (independent of z). ``k`` defaults to all components. Masked-out rows are 0.
    With ``gradient`` also returns the spatial gradients ``(B, P, K+1, 3)``.
    """
    pts = np.asarray(points)
    _check_batch(pts, mask)
    if stencil is None:
        stencil = trilinear_stencil(grid, pts, mask, dtype=dtype)
    else:
        _check_stencil(stencil, grid, pts.shape[:2], mask)
        dtype = stencil.dtype if dtype is None else dtype
    k = np.shape(components)[0] if k is None else int(k)
    return sample_table(_basis_table(mean, components, grid, k, _float_dtype(dtype)), stencil, gradient)


def sample_field(mean: np.ndarray, components: np.ndarray, coeffs: np.ndarray, grid: VoxelGrid,
                 points: np.ndarray, mask: np.ndarray | None = None, gradient: bool = True,
                 stencil: TrilinearStencil | None = None, dtype: np.dtype | type | None = None,
                 table: np.ndarray | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Each instance's field ``mean + coeffs[b] @ components[:K]`` at its points.

    ``coeffs (B, K)`` (only the first K components are used), ``points (B, P, 3)``, ``mask (B, P)``
    (masked-out points give 0 value and 0 gradient). Returns ``values (B, P)`` and, if ``gradient``,
    ``grad (B, P, 3)`` = d field / d point (field units per metre). A ``stencil`` built from the same
    points and mask (e.g. by an earlier call's caller) skips rebuilding it and fixes the dtype;
    otherwise the computation is in ``dtype`` (float64 by default). ``table``: ``basis_table`` of
    the same basis, K and dtype, built once by a caller that samples many times.
    """
    pts = np.asarray(points)
    b, p = _check_batch(pts, mask)
    z = np.asarray(coeffs)
    if z.ndim != 2 or z.shape[0] != b:
        raise ValueError(f"coeffs must have shape ({b}, K) to match points {pts.shape}, got {z.shape}")
    if stencil is None:
        stencil = trilinear_stencil(grid, pts, mask, dtype=dtype)
    else:
        _check_stencil(stencil, grid, (b, p), mask)
    dt = stencil.dtype
    k = z.shape[1]
    if table is None:
        table = _basis_table(mean, components, grid, k, dt)
    elif table.shape != (grid.size, k + 1) or table.dtype != dt:
        raise ValueError(f"table must be ({grid.size}, {k + 1}) {dt}, got {table.shape} {table.dtype}")
    zaug = np.empty((b, k + 1, 1), dtype=dt)
    zaug[:, 0, 0] = 1.0
    zaug[:, 1:, 0] = z
    # Contract the gathered corners with [1, z] first: the field at each corner, (8, B*P).
    g = np.take(table, stencil.corner_index.reshape(8, b, p), axis=0)  # (8, B, P, K+1)
    fc = np.matmul(g, zaug).reshape(8, b * p)
    values = np.einsum("om,om->m", stencil.corner_weight, fc).reshape(b, p)
    if not gradient:
        return values
    grad = np.einsum("aom,om->ma", stencil.corner_dweight, fc).reshape(b, p, 3)
    return values, grad


def reference_sample_field(mean: np.ndarray, components: np.ndarray, coeffs: np.ndarray,
                           grid: VoxelGrid, points: np.ndarray, mask: np.ndarray | None = None,
                           gradient: bool = True) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """:func:`sample_field` computed the slow, obvious way (for tests), in float64.

    Per instance: build the full volume ``mean + z @ components[:K]``; values from
    ``scipy.interpolate.RegularGridInterpolator(method="linear")`` on the voxel-centre axes at the
    points clamped to the span; gradients from the explicit trilinear-derivative formula evaluated
    point by point in pure Python, with the module's cell convention (``min(floor(c), n - 2)``,
    zero component along a clamped axis).
    """
    from scipy.interpolate import RegularGridInterpolator

    pts = np.asarray(points, dtype=np.float64)
    b, p = _check_batch(pts, mask)
    z = np.asarray(coeffs, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] != b:
        raise ValueError(f"coeffs must have shape ({b}, K), got {z.shape}")
    k = z.shape[1]
    mu = np.asarray(mean, dtype=np.float64).reshape(-1)
    comp = np.asarray(components, dtype=np.float64).reshape(np.shape(components)[0], -1)[:k]
    m = np.ones((b, p), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    axes = [grid.axis_centres(a) for a in range(3)]
    lo = np.array([ax[0] for ax in axes])
    hi = np.array([ax[-1] for ax in axes])
    n = grid.shape

    values = np.zeros((b, p))
    grads = np.zeros((b, p, 3))
    for i in range(b):
        vol = (mu + z[i] @ comp).reshape(grid.shape)
        sel = np.flatnonzero(m[i])
        if sel.size == 0:
            continue
        interp = RegularGridInterpolator(axes, vol, method="linear")
        values[i, sel] = interp(np.clip(pts[i, sel], lo, hi))
        if not gradient:
            continue
        coords = grid.to_voxel_coords(pts[i, sel])
        for row, c in zip(sel, coords):
            cell, frac, free = [], [], []
            for a in range(3):
                ca = float(c[a])
                free.append(0.0 <= ca <= n[a] - 1)
                ca = min(max(ca, 0.0), n[a] - 1.0)
                ia = min(math.floor(ca), n[a] - 2)
                cell.append(ia)
                frac.append(ca - ia)
            tx, ty, tz = frac
            i0, j0, k0 = cell
            # d/dt of the trilinear form sum v_{abc} wx_a wy_b wz_c, with w_0 = 1 - t, w_1 = t.
            gx = gy = gz = 0.0
            for ox in (0, 1):
                for oy in (0, 1):
                    for oz in (0, 1):
                        v = float(vol[i0 + ox, j0 + oy, k0 + oz])
                        wx = tx if ox else 1.0 - tx
                        wy = ty if oy else 1.0 - ty
                        wz = tz if oz else 1.0 - tz
                        sx, sy, sz = (1.0 if ox else -1.0), (1.0 if oy else -1.0), (1.0 if oz else -1.0)
                        gx += v * sx * wy * wz
                        gy += v * wx * sy * wz
                        gz += v * wx * wy * sz
            g = [gx, gy, gz]
            for a in range(3):
                grads[i, row, a] = g[a] / grid.voxel_size if free[a] else 0.0
    if not gradient:
        return values
    return values, grads
