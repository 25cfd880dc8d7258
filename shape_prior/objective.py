"""The shape-fitting objective of Disp R-CNN §3.3, batched over instances.

For an instance with points ``p_i`` (object frame, inside its GT box) and box dimensions (h, w, l),
the shape code z (K coefficients of a ``ShapeBasis``) minimises

    L(z) = w_pc L_pc + w_dim L_dim + w_z L_z [+ w_free L_free]
    L_pc   = mean_i phi(p_i; z)^2                      the points lie on the surface
    L_dim  = sum_{v outside the box} min(phi(v; z), 0)^2   nothing of the shape outside its box
    L_z    = sum_k (z_k / sigma_k)^2                    the PCA prior
           | |R (z - m_b)|^2                             or a prior per box (``SizePrior``)
    L_free = sum_j min(phi(q_j; z), 0)^2                nothing of the shape where a ray saw through
    L_shift = sum_a (s_a / sigma_a)^2                      the shape's offset s in its box (optional)

The last term is ours, not the paper's: ``q_j`` are samples, inside the box, of the sensor's rays
that cross it and return beyond it (``kitti.instance_points.FrameRays.free_space``). Space a ray
crossed is empty, so the shape must not cover it; L_dim says the same of the space outside the box. Points say
where the surface is, free space where it is not, which is what fixes a shape's silhouette against
what shows past it (a neighbour, the road through a pickup's bed).

The shift s (ours too) lets the shape sit off the box's centre: phi is the shape's field at
``x - s``, the points and samples seen from a shape moved by s, and L_dim's box seen from it moved
by -s. Real labels are drawn larger than their cars and not always around their middle (a box
overhanging a car's rear by 25 cm); with s = 0 a shape centred in such a box cannot reach the
points at the end it overhangs. L_shift, the Gaussian prior of the offset, has weight 1. At a
fixed s the problem is the one above (the points are moved, not the shape), so the z-solve is
unchanged; ``shift_fit`` solves for s at a fixed z, and fit-shapes alternates the two.

where phi is the shape's signed distance **in voxel units** (metres / voxel size), the usual unit of
a TSDF. The unit matters: with phi in metres, a 2 cm misfit is 4e-4 against a prior term of order 1,
and the paper's weights (w_pc = 10/3, w_dim = w_z = 1) would return the mean shape for every car;
in voxel units the first components follow the points and the last stay near the prior, as intended.
L_dim is a sum over voxel centres: a hinge that is zero until the shape pokes out of the box.

As least squares: residuals ``sqrt(w_pc / n) phi(p_i)``, ``sqrt(w_dim) min(phi(v), 0)``,
``sqrt(w_z) z_k / sigma_k`` and ``sqrt(w_free) min(phi(q_j), 0)``, cost ``0.5 * sum r^2 = 0.5 L``.
The point residuals are affine in z (the points are fixed in the object frame), so their block is a
constant quadratic form; only the hinges change with z: the box's only on voxels where some shape
within ``reach_sigmas`` of the mean can be inside, the free space's on its samples (hundreds to
thousands per car, all checked at every z). ``ShapeFitProblem.compressed`` hands the solver an
exactly equivalent linearisation of 3K + 2 rows per instance, 3K + 3 with a shift prior (same
cost, same J^T J and J^T r at every z), which is what makes thousands of instances one vectorised
solve;
``ShapeFitProblem.full_residuals`` gives the uncompressed vectors that scipy and Ceres solve in the
tests and benchmarks.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from shape_prior.field import basis_at_points, basis_table, sample_field
from shape_prior.pca import ShapeBasis, SizePrior
from shape_prior.solver import least_squares_batched_normal

SCREEN_RADIUS = 0.3
"""The hinge's narrow screening ball, as a fraction of |sigma|: small enough that few voxels are
candidates, large enough that the LM's later steps stay inside it (0.3 measured fastest on the demo
library: 1.2 ms per instance against 4 ms at 1.0). Results do not depend on it."""


@dataclass(frozen=True)
class FitWeights:
    w_pc: float
    w_dim: float
    w_z: float
    w_free: float = 0.0

    def __post_init__(self) -> None:
        if min(self.w_pc, self.w_dim, self.w_z, self.w_free) < 0:
            raise ValueError(f"weights must be >= 0, got {self}")


def _chol_rows(gram: np.ndarray) -> np.ndarray:
    """Upper-triangular R with R^T R = gram for a batch of PSD (n, n) matrices (robust to rank
    deficiency: eigen-decomposition, then QR of the square root)."""
    vals, vecs = np.linalg.eigh(gram)
    root = np.sqrt(np.clip(vals, 0, None))[..., :, None] * np.swapaxes(vecs, -1, -2)  # root^T root = gram
    r = np.linalg.qr(root, mode="r")
    return r


class ShapeFitProblem:
    """B shape fits sharing one basis: the objective, its terms and solver-ready residuals.

    ``points[b]`` is instance b's (n_b, 3) points in its object frame (any n_b >= 0); ``dims`` is
    (B, 3) as KITTI's (h, w, l). ``reach_sigmas`` bounds the hinge's voxel set (see the module
    docstring); ``outside_reach_violation`` checks afterwards that no voxel beyond it went inside.
    ``prior`` replaces the PCA prior by the size-conditioned one: L_z = |root (z - mean(dims_b))|^2.
    ``free_points[b]`` is instance b's (m_b, 3) free-space samples (object frame), for L_free.
    ``shifts`` (B, 3) are the shapes' offsets in their boxes (object frame, x y z; zeros by
    default) and ``shift_sigma`` (3,) the prior's standard deviations in metres (0: that axis
    stays fixed; None: no shift prior, and ``shifts`` must be zero).
    """

    def __init__(self, basis: ShapeBasis, k: int, points: Sequence[np.ndarray], dims: np.ndarray,
                 weights: FitWeights, reach_sigmas: float = 6.0, prior: SizePrior | None = None,
                 free_points: Sequence[np.ndarray] | None = None, shifts: np.ndarray | None = None,
                 shift_sigma: Sequence[float] | None = None) -> None:
        if not 1 <= k <= basis.n_components:
            raise ValueError(f"k must be in [1, {basis.n_components}], got {k}")
        dims = np.asarray(dims, dtype=np.float64).reshape(-1, 3)
        if len(points) != len(dims):
            raise ValueError(f"{len(points)} point sets for {len(dims)} boxes")
        self.basis, self.k, self.weights, self.n = basis, k, weights, len(dims)
        self.reach_sigmas = float(reach_sigmas)
        self.dims = dims
        if prior is not None and prior.k != k:
            raise ValueError(f"the size prior has {prior.k} coefficients, the fit {k}")
        self.prior = prior
        self._set_shifts(shifts, shift_sigma)
        # None: the PCA prior, sum (z_k / sigma_k)^2 (kept on its own arithmetic path)
        self.prior_mean = prior.mean(dims) if prior is not None else None
        scale = 1.0 / basis.grid.voxel_size  # metres -> voxel units
        self.sigma = np.asarray(basis.sigma[:k], np.float64)
        comps = basis.components[:k].astype(np.float64) * scale
        mean = basis.mean.astype(np.float64) * scale
        # Voxels some shape within reach_sigmas of the mean can be inside: the hinge's support.
        lowest = mean - reach_sigmas * (self.sigma[:, None] * np.abs(comps)).sum(axis=0)
        self.reach = np.flatnonzero(lowest < 0)
        self._mean_r = mean[self.reach]
        self._comps_r = comps[:, self.reach]  # (K, R)
        self._mean_all, self._comps_all = mean, comps
        self._centres_r = basis.grid.points()[self.reach]
        self._set_points(points)
        self._set_free_points(free_points, scale)
        # Screening for the hinge (exact): phi_v(z) >= phi_v(c) - |c_v| |z - c| (Cauchy-Schwarz),
        # so a voxel with phi_v(c) > rho |c_v| stays outside the shape while z is within rho of c.
        # Each instance keeps the voxels that may become active near its last centre; a step
        # leaving that ball re-centres it on all reach voxels.
        self._cnorm_r = np.linalg.norm(self._comps_r, axis=0)
        self._rho = SCREEN_RADIUS * float(np.sqrt(np.sum(self.sigma**2)))
        self._wide = np.flatnonzero(self._mean_r < 3 * self._rho * self._cnorm_r)
        self._reset_screening()

    def _set_points(self, points: Sequence[np.ndarray]) -> None:
        self.n_points = np.array([len(p) for p in points], np.int64)
        self._point_start = np.concatenate([[0], np.cumsum(self.n_points)])
        self._points_flat = (np.concatenate([np.asarray(q, np.float64).reshape(-1, 3) for q in points])
                             if self.n_points.sum() else np.zeros((0, 3)))
        self._point_gram = self._point_quadratic_forms(points, 1.0 / self.basis.grid.voxel_size)
        self.__dict__.pop("_rows_cache", None)

    def _reset_screening(self) -> None:
        self._centre = np.full((self.n, self.k), np.nan)
        self._candidates: list[np.ndarray] = [np.zeros(0, np.int64)] * self.n

    def moved(self, idx: np.ndarray, shifts: np.ndarray) -> ShapeFitProblem:
        """The problem of instances ``idx`` with their shapes at ``shifts`` (len(idx), 3): what a
        new problem of their points, samples and boxes at those shifts would be, without redoing
        the basis's share of the work (the reach set and its screening)."""
        idx = np.asarray(idx, np.int64)
        new = copy.copy(self)
        new.n, new.dims = len(idx), self.dims[idx]
        new.prior_mean = None if self.prior_mean is None else self.prior_mean[idx]
        new._set_shifts(shifts, self.shift_sigma)
        new._set_points([self._points_flat[self._point_start[b]:self._point_start[b + 1]] for b in idx])
        new._set_free_points([self._free_flat[self._free_start[b]:self._free_start[b + 1]] for b in idx],
                             1.0 / self.basis.grid.voxel_size)
        new._reset_screening()
        return new

    def _set_shifts(self, shifts: np.ndarray | None, shift_sigma: Sequence[float] | None) -> None:
        self.shifts = np.zeros((self.n, 3)) if shifts is None else np.array(shifts, np.float64).reshape(-1, 3)
        if len(self.shifts) != self.n or not np.all(np.isfinite(self.shifts)):
            raise ValueError(f"shifts must be ({self.n}, 3) finite offsets, got shape {np.shape(shifts)}")
        if shift_sigma is None:
            if np.any(self.shifts != 0):
                raise ValueError("shifts other than zero need a shift_sigma (their prior)")
            self.shift_sigma = None
            return
        sigma = np.asarray(shift_sigma, np.float64)
        if sigma.shape != (3,) or not np.all(np.isfinite(sigma) & (sigma >= 0)):
            raise ValueError(f"shift_sigma must be three standard deviations >= 0 (x, y, z), got {shift_sigma}")
        fixed = sigma == 0
        if np.any(self.shifts[:, fixed] != 0):
            raise ValueError(f"shifts must be zero along the axes whose shift_sigma is 0, got {shift_sigma}")
        self.shift_sigma = sigma

    @property
    def shift_axes(self) -> np.ndarray:
        """The axes (0 x, 1 y, 2 z) along which a shape may move: those with shift_sigma > 0."""
        return np.zeros(0, np.int64) if self.shift_sigma is None else np.flatnonzero(self.shift_sigma > 0)

    def l_shift(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(b,) L_shift of the instances' shifts."""
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        s = self.shifts[idx]
        axes = self.shift_axes
        return np.sum((s[:, axes] / self.shift_sigma[axes]) ** 2, axis=1) if len(axes) else np.zeros(len(idx))

    def _outside(self, centres: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """(b, V) voxel centres (the shape's frame) outside each instance's box (at -shift)."""
        dims = self.dims if idx is None else self.dims[idx]
        shift = self.shifts if idx is None else self.shifts[idx]
        h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
        x, y, z = centres[None, :, 0], centres[None, :, 1], centres[None, :, 2]
        # The box as the moved shape sees it, [lower, upper] - shift (with no shift exactly the
        # old |x| <= l / 2 tests: negating and subtracting 0 round nothing).
        sx, sy, sz = shift[:, 0:1], shift[:, 1:2], shift[:, 2:3]
        inside = ((x >= -l / 2 - sx) & (x <= l / 2 - sx) & (z >= -w / 2 - sz) & (z <= w / 2 - sz)
                  & (y >= -h - sy) & (y <= -sy))
        return ~inside

    def _point_quadratic_forms(self, points: Sequence[np.ndarray], scale: float) -> np.ndarray:
        """Per instance the (K+1, K+1) matrix G with L_pc(z) = [z, 1] G [z, 1]^T: the mean outer
        product of [phi's Jacobian | phi at z = 0] over its points (zeros without points)."""
        k1 = self.k + 1
        gram = np.zeros((self.n, k1, k1))
        nonempty = [b for b in range(self.n) if len(points[b])]
        if not nonempty:
            return gram
        allp = np.concatenate([np.asarray(points[b], np.float64).reshape(-1, 3) - self.shifts[b] for b in nonempty])
        cols = basis_at_points(self.basis.mean, self.basis.components, self.basis.grid, allp[None], k=self.k)[0]
        # Column order [components..., mean]: the constant is G's last row and column.
        a = np.concatenate([cols[:, 1:], cols[:, :1]], axis=1) * scale
        starts = np.concatenate([[0], np.cumsum([len(points[b]) for b in nonempty])[:-1]])
        for i, b in enumerate(nonempty):  # one small matmul per instance: a^T a
            block = a[starts[i]:starts[i] + len(points[b])]
            gram[b] = block.T @ block
        return gram / np.maximum(self.n_points, 1)[:, None, None]

    def _set_free_points(self, free_points: Sequence[np.ndarray] | None, scale: float) -> None:
        """phi's affine form [phi at z = 0 | its Jacobian] at every free-space sample, flat, with
        each instance's slice ``_free_start[b]:_free_start[b + 1]``."""
        if free_points is None:
            free_points = [np.zeros((0, 3))] * self.n
        if len(free_points) != self.n:
            raise ValueError(f"{len(free_points)} free-space sets for {self.n} boxes")
        sets = [np.asarray(q, np.float64).reshape(-1, 3) for q in free_points]
        self.n_free = np.array([len(q) for q in sets], np.int64)
        self._free_start = np.concatenate([[0], np.cumsum(self.n_free)])
        allq = np.concatenate(sets) if self.n_free.sum() else np.zeros((0, 3))
        if not np.all(np.isfinite(allq)):
            raise ValueError("free-space samples must be finite")
        self._free_flat = allq
        shifted = allq - np.repeat(self.shifts, self.n_free, axis=0)
        self._free_cols = (basis_at_points(self.basis.mean, self.basis.components, self.basis.grid, shifted[None],
                                           k=self.k)[0] * scale if len(allq) else np.zeros((0, self.k + 1)))

    def _active_free(self, z: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The free-space samples inside the shape at z, flat: (owner position in idx, Jacobian
        rows (a, K), phi < 0)."""
        counts = self.n_free[idx]
        if not counts.sum() or self.weights.w_free == 0:
            return np.zeros(0, np.int64), np.zeros((0, self.k)), np.zeros(0)
        owner = np.repeat(np.arange(len(idx)), counts)
        within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)  # position in its slice
        rows = within + np.repeat(self._free_start[idx], counts)
        cols = self._free_cols[rows]
        phi = cols[:, 0] + np.einsum("ak,ak->a", cols[:, 1:], z[owner])
        act = phi < 0
        return owner[act], cols[act, 1:], phi[act]

    # -- the objective ------------------------------------------------------------------------
    def _active_hinge(self, z: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The active hinge rows at z, flat: (owner position in idx, reach-voxel index, phi < 0),
        owners ascending: exactly the reach voxels outside each box where phi < 0 (the tests hold
        it to the hinge summed over every voxel), found through two screening sets:
        the reach voxels with mean < 3 rho |c_v| (all an instance can touch while |z| < 3 rho),
        and per instance the narrow set valid within rho of its centre, rebuilt from the former
        (or from every reach voxel, when |z| >= 3 rho) when a step leaves that ball.
        """
        near = np.linalg.norm(z - self._centre[idx], axis=1) < self._rho  # NaN centre: False
        far = np.flatnonzero(~near)
        wide = np.linalg.norm(z[far], axis=1) < 3 * self._rho
        for group, pool in ((far[wide], self._wide), (far[~wide], np.arange(len(self.reach)))):
            for lo in range(0, len(group), 64):  # bounded memory: (64, pool)
                sel = group[lo:lo + 64]
                phi = self._mean_r[pool][None] + z[sel] @ self._comps_r[:, pool]
                keep = self._outside(self._centres_r[pool], idx[sel]) & (phi < self._rho * self._cnorm_r[pool])
                for j, i in enumerate(sel):
                    self._candidates[idx[i]] = pool[keep[j]]
                self._centre[idx[sel]] = z[sel]
        sizes = np.array([len(self._candidates[b]) for b in idx], np.int64)
        if sizes.sum() == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty, np.zeros(0)
        owner = np.repeat(np.arange(len(idx)), sizes)
        vox = np.concatenate([self._candidates[b] for b in idx])
        phi = self._mean_r[vox] + np.einsum("ak,ka->a", z[owner], self._comps_r[:, vox])
        act = phi < 0
        return owner[act], vox[act], phi[act]

    def terms(self, z: np.ndarray, idx: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The unweighted terms L_pc, L_dim, L_z, L_free, L_shift and the weighted total L, each (b,)."""
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        z = np.asarray(z, np.float64).reshape(len(idx), self.k)
        zz = np.concatenate([z, np.ones((len(idx), 1))], axis=1)
        l_pc = np.einsum("bi,bij,bj->b", zz, self._point_gram[idx], zz)
        owner, _, phi = self._active_hinge(z, idx)
        l_dim = np.bincount(owner, weights=phi**2, minlength=len(idx))
        l_z = np.sum(self._prior_residual(z, idx, 1.0) ** 2, axis=1)
        f_owner, _, f_phi = self._active_free(z, idx)
        l_free = np.bincount(f_owner, weights=f_phi**2, minlength=len(idx))
        l_shift = self.l_shift(idx)
        w = self.weights
        return {"l_pc": l_pc, "l_dim": l_dim, "l_z": l_z, "l_free": l_free, "l_shift": l_shift,
                "total": w.w_pc * l_pc + w.w_dim * l_dim + w.w_z * l_z + w.w_free * l_free + l_shift}

    def compressed(self, z: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (b, 3K+2) and Jacobian (b, 3K+2, K) equivalent to the full ones at z:
        0.5 |r|^2 = 0.5 L(z), and the same J^T J and J^T r. With a shift prior, one more row:
        sqrt(L_shift), constant in z."""
        k, w = self.k, self.weights
        b = len(idx)
        z = np.asarray(z, np.float64)
        # Points: R^T R = w_pc G (constant), so the rows are R [z; 1] and the Jacobian R[:, :K].
        rp = self._point_rows[idx]
        zz = np.concatenate([z, np.ones((b, 1))], axis=1)
        r_pc = np.einsum("bij,bj->bi", rp, zz)
        j_pc = rp[:, :, :k]
        # Hinges (box and free space): only active rows count; [J | r] compressed through one
        # Gram matrix per instance.
        owner, vox, phi = self._active_hinge(z, np.asarray(idx))
        f_owner, f_jac, f_phi = self._active_free(z, np.asarray(idx))
        gram = np.zeros((b, k + 1, k + 1))
        for own, aug in ((owner, np.concatenate([self._comps_r[:, vox].T, phi[:, None]], axis=1) * np.sqrt(w.w_dim)),
                         (f_owner, np.concatenate([f_jac, f_phi[:, None]], axis=1) * np.sqrt(w.w_free))):
            if len(own):  # owners ascending: one reduceat per term
                outer = aug[:, :, None] * aug[:, None, :]
                firsts = np.flatnonzero(np.r_[True, own[1:] != own[:-1]])
                gram[own[firsts]] += np.add.reduceat(outer, firsts, axis=0)
        rd = _chol_rows(gram)
        sw = np.sqrt(w.w_z)
        r = np.concatenate([r_pc, rd[:, :, k], self._prior_residual(z, idx, sw)], axis=1)
        jac = np.concatenate([j_pc, rd[:, :, :k], np.broadcast_to(self._prior_jacobian(sw), (b, k, k))], axis=1)
        if self.shift_sigma is not None:
            r = np.concatenate([r, np.sqrt(self.l_shift(idx))[:, None]], axis=1)
            jac = np.concatenate([jac, np.zeros((b, 1, k))], axis=1)
        return r, jac

    def start(self) -> np.ndarray:
        """(B, K) where every fit starts: the prior's mean (the mean shape, or the box's)."""
        return np.zeros((self.n, self.k)) if self.prior_mean is None else self.prior_mean.copy()

    def _prior_residual(self, z: np.ndarray, idx: np.ndarray, weight: float) -> np.ndarray:
        """(b, K) the prior's rows times ``weight``."""
        if self.prior is None:
            return weight * z / self.sigma
        return weight * (z - self.prior_mean[idx]) @ self.prior.root.T

    def _prior_jacobian(self, weight: float) -> np.ndarray:
        return np.diag(weight / self.sigma) if self.prior is None else weight * self.prior.root

    @property
    def _point_rows(self) -> np.ndarray:
        if not hasattr(self, "_rows_cache"):
            self._rows_cache = _chol_rows(self.weights.w_pc * self._point_gram)
        return self._rows_cache

    def full_residuals(self, b: int, points: np.ndarray):
        """For instance b, ``fun(z) -> (r, J)`` with every residual row (points, reach voxels
        outside the box, prior, free-space samples, and the shift prior's constant rows where
        there is one) uncompressed: what a one-problem solver (scipy, Ceres) is given.
        ``points`` as given to the problem (the box's frame)."""
        w, k = self.weights, self.k
        scale = 1.0 / self.basis.grid.voxel_size
        pts = np.asarray(points, np.float64).reshape(-1, 3) - self.shifts[b]
        cols = basis_at_points(self.basis.mean, self.basis.components, self.basis.grid, pts[None], k=k)[0] * scale
        wp = np.sqrt(w.w_pc / max(len(pts), 1))
        outside = self._outside(self._centres_r, np.array([b]))[0]
        mean_o, comps_o = self._mean_r[outside], self._comps_r[:, outside]
        sw, sz, sf = np.sqrt(w.w_dim), np.sqrt(w.w_z), np.sqrt(w.w_free)
        free = self._free_cols[self._free_start[b]:self._free_start[b + 1]] if w.w_free > 0 else np.zeros((0, k + 1))
        axes = self.shift_axes
        shift_rows = self.shifts[b, axes] / self.shift_sigma[axes] if len(axes) else np.zeros(0)

        def fun(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            phi_p = cols[:, 0] + cols[:, 1:] @ z
            phi_v = mean_o + z @ comps_o
            act = phi_v < 0
            phi_q = free[:, 0] + free[:, 1:] @ z
            act_q = phi_q < 0
            r = np.concatenate([wp * phi_p, sw * np.where(act, phi_v, 0.0),
                                self._prior_residual(z[None], np.array([b]), sz)[0], sf * np.where(act_q, phi_q, 0.0),
                                shift_rows])
            jac = np.concatenate([wp * cols[:, 1:], sw * np.where(act[:, None], comps_o.T, 0.0),
                                  self._prior_jacobian(sz), sf * np.where(act_q[:, None], free[:, 1:], 0.0),
                                  np.zeros((len(shift_rows), k))])
            return r, jac

        return fun

    def shift_fit(self, z: np.ndarray, idx: np.ndarray | None = None, start: np.ndarray | None = None,
                  max_iterations: int = 20, tolerance: float = 1e-6):
        """The shifts that minimise L at a fixed z, from ``start`` (the problem's own shifts by
        default), over ``shift_axes``: (b, 3) shifts and the batched solver's result. L_dim is
        left out of this step: it is piecewise constant in s (a voxel is in the box or not), so it
        has no gradient to follow; fit-shapes keeps a new shift only where the whole L, L_dim
        included, went down. ``tolerance`` is the solver's relative ftol and xtol: 1e-6 is far
        below a voxel, and z is solved again after the step."""
        axes = self.shift_axes
        if not len(axes):
            raise ValueError("shift_fit needs a shift_sigma with an axis > 0")
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        z = np.asarray(z, np.float64).reshape(len(idx), self.k)
        inv_sigma = 1.0 / self.shift_sigma[axes]

        def fun(x: np.ndarray, sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            ids = idx[sub]
            s = np.zeros((len(ids), 3))
            s[:, axes] = x
            r_prior = x * inv_sigma
            cost = np.sum(r_prior**2, axis=1)
            grad = r_prior * inv_sigma
            jtj = np.broadcast_to(np.diag(inv_sigma**2), (len(ids), len(axes), len(axes))).copy()
            for flat, first, counts, weight, hinge in (
                    (self._points_flat, self._point_start[ids], self.n_points[ids],
                     np.sqrt(self.weights.w_pc / np.maximum(self.n_points[ids], 1)), False),
                    (self._free_flat, self._free_start[ids], self.n_free[ids],
                     np.full(len(ids), np.sqrt(self.weights.w_free)), True)):
                c, g, h = self._shifted_field_normal(flat, first, counts, weight, hinge, z[sub], s, axes)
                cost, grad, jtj = cost + c, grad + g, jtj + h
            return 0.5 * cost, grad, jtj

        start = self.shifts[idx] if start is None else np.asarray(start, np.float64).reshape(len(idx), 3)
        res = least_squares_batched_normal(fun, start[:, axes], max_iterations=max_iterations, ftol=tolerance,
                                           xtol=tolerance)
        out = start.copy()
        out[:, axes] = res.x
        return out, res

    def _shifted_field_normal(self, flat: np.ndarray, first: np.ndarray, counts: np.ndarray, weight: np.ndarray,
                              hinge: bool, z: np.ndarray, shifts: np.ndarray, axes: np.ndarray):
        """Sum of squares (b,), J^T r (b, n) and J^T J (b, n, n) of the rows ``weight_b phi(q - s_b)``
        (``hinge``: only where phi < 0) over instance b's ``counts[b]`` rows of ``flat`` from
        ``first[b]``, as functions of s along ``axes``: d phi(q - s) / ds = -grad phi."""
        b, n = len(counts), len(axes)
        if not counts.sum() or not np.any(weight > 0):
            return np.zeros(b), np.zeros((b, n)), np.zeros((b, n, n))
        owner = np.repeat(np.arange(b), counts)
        within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)  # position in its slice
        q = flat[within + np.repeat(first, counts)] - shifts[owner]
        scale = 1.0 / self.basis.grid.voxel_size
        if not hasattr(self, "_table"):  # the basis's table, built once for every step
            self._table = basis_table(self.basis.mean, self.basis.components, self.basis.grid, self.k)
        phi, grad_phi = sample_field(self.basis.mean, self.basis.components, z[owner], self.basis.grid, q[:, None, :],
                                     table=self._table)
        r = weight[owner] * phi[:, 0] * scale
        jac = -(weight[owner] * scale)[:, None] * grad_phi[:, 0, axes]
        if hinge:
            act = r < 0
            r, jac = r * act, jac * act[:, None]
        cost = np.bincount(owner, weights=r**2, minlength=b)
        jtr = np.stack([np.bincount(owner, weights=jac[:, a] * r, minlength=b) for a in range(n)], axis=1)
        jtj = np.stack([np.stack([np.bincount(owner, weights=jac[:, a] * jac[:, c], minlength=b) for c in range(n)],
                                 axis=1) for a in range(n)], axis=1)
        return cost, jtr, jtj

    def outside_reach_violation(self, z: np.ndarray) -> np.ndarray:
        """(B,) the most negative phi (voxel units) at voxels outside each box and beyond the reach
        set: 0 when the reach set held every voxel that matters (the expected case)."""
        z = np.asarray(z, np.float64).reshape(self.n, self.k)
        out = np.zeros(self.n)
        # Within the reach box (|z_k| <= reach_sigmas sigma_k) no voxel beyond reach can be inside:
        # that is how the reach set was chosen. Only instances outside it need looking at.
        check = np.flatnonzero(np.any(np.abs(z) > self.reach_sigmas * self.sigma, axis=1))
        if not len(check):
            return out
        beyond = np.ones(self.basis.grid.size, bool)
        beyond[self.reach] = False
        idx = np.flatnonzero(beyond)
        mean, comps = self._mean_all[idx], self._comps_all[:, idx]
        centres = self.basis.grid.points()[idx]
        for lo in range(0, len(check), 64):  # bounded memory: (64, voxels)
            sel = check[lo:lo + 64]
            phi = mean[None] + z[sel] @ comps
            out[sel] = np.minimum(0.0, np.where(self._outside(centres, sel), phi, 0.0).min(axis=1))
        return out
