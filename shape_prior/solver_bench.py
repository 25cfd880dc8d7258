"""Throughput of the batched LM solver against Ceres and scipy, on problems shaped like shape fitting.

The family mirrors the shape-code objective: for instance b with code z (n,),

    r = [ sqrt(w1 / P_b) (A_b z + c_b)   on P_b <= P points (rows past P_b padded with zeros),
          sqrt(w2) min(G_b z + h_b, 0)   on Q hinge rows (most inactive at the solution),
          z / sigma ]

which is convex, piecewise quadratic and has a unique minimum (the prior rows make it strongly
convex). ``benchmark_solvers`` times one batched call over all instances and one Ceres / scipy
solve per instance on a subset, with the same residuals and Jacobians.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from shape_prior.solver import (
    least_squares_batched,
    least_squares_batched_normal,
    solve_ceres,
    solve_scipy,
)


@dataclass(frozen=True)
class ConvexFamily:
    """A batch of the convex problems above, weights folded into the stored rows."""

    a: np.ndarray  # (B, P, n) sqrt(w1 / P_b) A_b, zero rows past P_b
    c: np.ndarray  # (B, P) sqrt(w1 / P_b) c_b, zero past P_b
    g: np.ndarray  # (B, Q, n) sqrt(w2) G_b
    h: np.ndarray  # (B, Q) sqrt(w2) h_b
    inv_sigma: np.ndarray  # (n,)
    points: np.ndarray  # (B,) P_b, the unpadded point counts

    @property
    def n_instances(self) -> int:
        return self.a.shape[0]

    @property
    def n_params(self) -> int:
        return self.a.shape[2]

    @property
    def n_residuals(self) -> int:
        return self.a.shape[1] + self.g.shape[1] + self.n_params

    def x0(self) -> np.ndarray:
        return np.zeros((self.n_instances, self.n_params))

    def fun(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched residuals (b, m) and Jacobians (b, m, n) of instances idx at x (b, n)."""
        p, q, n = self.a.shape[1], self.g.shape[1], self.n_params
        r = np.empty((len(idx), self.n_residuals))
        jac = np.empty((len(idx), self.n_residuals, n))
        whole = len(idx) == self.n_instances and np.array_equal(idx, np.arange(len(idx)))
        a, g = (self.a, self.g) if whole else (self.a[idx], self.g[idx])  # no gather copy if whole
        r[:, :p] = np.matmul(a, x[:, :, None])[:, :, 0] + self.c[idx]
        jac[:, :p] = a
        u = np.matmul(g, x[:, :, None])[:, :, 0] + self.h[idx]
        active = u < 0
        np.minimum(u, 0.0, out=r[:, p : p + q])
        np.multiply(g, active[:, :, None], out=jac[:, p : p + q])
        r[:, p + q :] = x * self.inv_sigma
        jac[:, p + q :] = 0.0
        jac[:, p + q + np.arange(n), np.arange(n)] = self.inv_sigma
        return r, jac

    @functools.cached_property
    def _point_normal(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The point rows' constant part: A^T A (B, n, n), A^T c (B, n), c^T c (B,)."""
        at = self.a.transpose(0, 2, 1)
        return np.matmul(at, self.a), np.matmul(at, self.c[:, :, None])[:, :, 0], np.einsum("bp,bp->b", self.c, self.c)

    def normal(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same objective as ``fun`` as normal equations (cost, J^T r, J^T J), for
        ``least_squares_batched_normal``: the affine point rows are folded once, and only the
        active hinge rows enter J^T J."""
        ata, atc, ctc = (v[idx] for v in self._point_normal)
        ax = np.matmul(ata, x[:, :, None])[:, :, 0]
        cost = 0.5 * (np.einsum("bi,bi->b", x, ax) + 2.0 * np.einsum("bi,bi->b", atc, x) + ctc)
        grad = ax + atc
        jtj = ata.copy()
        g = self.g[idx]
        rh = np.minimum(np.matmul(g, x[:, :, None])[:, :, 0] + self.h[idx], 0.0)
        cost += 0.5 * np.einsum("bq,bq->b", rh, rh)
        grad += np.matmul(g.transpose(0, 2, 1), rh[:, :, None])[:, :, 0]
        rows, cols = np.nonzero(rh < 0)  # the few active hinges
        ga = g[rows, cols]
        np.add.at(jtj, rows, ga[:, :, None] * ga[:, None, :])
        zs = x * self.inv_sigma
        cost += 0.5 * np.einsum("bi,bi->b", zs, zs)
        grad += zs * self.inv_sigma
        jtj[:, np.arange(self.n_params), np.arange(self.n_params)] += self.inv_sigma**2
        return cost, grad, jtj

    def single(self, i: int):
        """The same residuals for instance i alone: x (n,) -> (r (m,), J (m, n))."""
        a, c, g, h, inv_sigma = self.a[i], self.c[i], self.g[i], self.h[i], self.inv_sigma

        def fun_single(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u = g @ x + h
            active = u < 0
            r = np.concatenate([a @ x + c, np.where(active, u, 0.0), x * inv_sigma])
            jac = np.concatenate([a, g * active[:, None], np.diag(inv_sigma)])
            return r, jac

        return fun_single


def make_convex_family(
    n_instances: int,
    *,
    n: int = 5,
    points: int = 512,
    hinges: int = 2000,
    seed: int = 0,
    ragged: bool = True,
    w1: float = 1.0,
    w2: float = 1.0,
    violated_fraction: float = 0.02,
) -> ConvexFamily:
    """Random instances; with ``ragged`` each has between points/4 and points real points."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(max(1, points // 4), points + 1, size=n_instances) if ragged else np.full(n_instances, points)
    real = np.arange(points)[None, :] < counts[:, None]
    weight = np.sqrt(w1 / counts)[:, None] * real
    a = rng.normal(size=(n_instances, points, n)) * weight[:, :, None]
    c = rng.normal(size=(n_instances, points)) * weight
    g = np.sqrt(w2) * rng.normal(size=(n_instances, hinges, n))
    # Most hinges satisfied with a margin at z = 0; a few violated, so some are active at the end.
    h = rng.uniform(0.5, 3.0, size=(n_instances, hinges))
    violated = rng.random((n_instances, hinges)) < violated_fraction
    h = np.sqrt(w2) * np.where(violated, -rng.uniform(0.0, 0.5, size=h.shape), h)
    sigma = 2.0 * 0.75 ** np.arange(n)
    return ConvexFamily(a=a, c=c, g=g, h=h, inv_sigma=1.0 / sigma, points=counts)


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def benchmark_solvers(
    n_instances: int = 1024,
    seed: int = 0,
    *,
    n: int = 5,
    points: int = 512,
    hinges: int = 2000,
    n_reference: int = 64,
    with_ceres: bool = True,
    repeats: int = 3,
) -> dict:
    """Instances per second of the batched solver (all instances, one call) vs Ceres and scipy
    (one solve per instance, on the first ``n_reference``), and how far their final costs differ.
    Ceres is skipped (None) if pyceres is missing or ``with_ceres`` is False. Batched timings are
    the best of ``repeats`` runs; the reference loops run once."""
    family = make_convex_family(n_instances, n=n, points=points, hinges=hinges, seed=seed)
    out: dict = dict(n_instances=n_instances, n=n, points=points, hinges=hinges, n_reference=n_reference)

    seconds = np.inf
    for _ in range(repeats):  # best of: the machine is shared
        t = time.perf_counter()
        res = least_squares_batched(family.fun, family.x0())
        seconds = min(seconds, time.perf_counter() - t)
    out.update(
        batched_seconds=seconds,
        batched_instances_per_s=n_instances / seconds,
        batched_mean_iterations=float(res.iterations.mean()),
        batched_usable=int(res.usable.sum()),
        batched_summary=res.summary(),
    )

    family._point_normal  # the one-off fold of the point rows is set-up, not solving
    seconds = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        normal = least_squares_batched_normal(family.normal, family.x0())
        seconds = min(seconds, time.perf_counter() - t)
    out.update(
        normal_seconds=seconds,
        normal_instances_per_s=n_instances / seconds,
        normal_max_rel_cost_diff=_relative(normal.final_cost, res.final_cost),
    )

    k = min(n_reference, n_instances)
    # The batched solver on the reference subset alone (batch indices 0..k-1 are the family's),
    # for its throughput at a small batch.
    seconds = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        least_squares_batched(family.fun, family.x0()[:k])
        seconds = min(seconds, time.perf_counter() - t)
    out.update(batched_small_batch_instances_per_s=k / seconds)

    x0 = np.zeros(n)
    out.update(_timed_reference("scipy", solve_scipy, family, x0, k, res.final_cost))

    out.update(ceres_seconds=None, ceres_instances_per_s=None, ceres_max_rel_cost_diff=None)
    if with_ceres:
        try:
            import pyceres  # noqa: F401
        except ImportError:
            return out
        out.update(_timed_reference("ceres", solve_ceres, family, x0, k, res.final_cost))
    return out


def _timed_reference(name: str, solve, family, x0: np.ndarray, k: int, final_cost: np.ndarray) -> dict:
    """A reference solver on the first ``k`` instances, one at a time: its seconds, rate and the
    largest relative difference of its final costs from ours."""
    solve(family.single(0), x0)  # warm-up: imports and first-call costs stay out of the timing
    t = time.perf_counter()
    cost = np.array([solve(family.single(i), x0)[1] for i in range(k)])
    seconds = time.perf_counter() - t
    return {f"{name}_seconds": seconds, f"{name}_instances_per_s": k / seconds,
            f"{name}_max_rel_cost_diff": _relative(final_cost[:k], cost)}
