"""A batched Levenberg-Marquardt solver: many small independent least-squares problems in one loop.

Each of B instances minimises ``cost_b(x) = 0.5 * ||r_b(x)||^2`` over its own n parameters. The
loop is Ceres's trust-region minimiser with the Levenberg-Marquardt strategy (Ceres's
``trust_region_minimizer`` and ``levenberg_marquardt_strategy``), run as array operations over the
instances still active, so that converged instances cost nothing and throughput is bound by
arithmetic rather than by the interpreter. Every instance keeps its own trust-region radius,
counters and stopping state; the results of one instance do not depend on which others share its
batch.

Per iteration and instance, with H = J^T J, g = J^T r and the trust-region radius mu:

* the step solves ``(H + D / mu) dx = -g`` with ``D = diag(H)`` clamped to
  ``[min_diagonal, max_diagonal]`` in Jacobi-scaled coordinates (as Ceres does: columns scaled by
  ``1 / (1 + ||J_j||)`` fixed at x0; unscaled, this is the same step, only the clamp differs);
* the step is invalid if it is not finite or the model decrease ``-(g.dx + dx.H.dx / 2)`` is not
  positive (Ceres: five in a row end in FAILURE);
* otherwise rho = (actual decrease) / (model decrease); a step with rho > min_relative_decrease is
  accepted and ``mu /= max(1/3, 1 - (2 rho - 1)^3)`` (capped), else ``mu /= v; v *= 2``.

Stopping, per instance, in Ceres's order: max iterations (NO_CONVERGENCE), gradient tolerance
``max|g| <= gtol`` (at x0 and after accepted steps), trust-region radius below its minimum,
parameter tolerance ``|dx| <= xtol (|x| + xtol)`` and function tolerance
``|cost - cost_new| <= ftol cost``; the last two stop without taking the step, as in Ceres.

``solve_scipy`` and ``solve_ceres`` run one problem through scipy's MINPACK LM and through Ceres
(pyceres) with the same residuals: the references the tests and the benchmark hold this solver to.
"""
from __future__ import annotations

import functools
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np
from scipy.optimize import least_squares

BatchedFun = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
SingleFun = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
NormalFun = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]

CONVERGENCE, NO_CONVERGENCE, FAILURE = 0, 1, 2
TERMINATION = {CONVERGENCE: "CONVERGENCE", NO_CONVERGENCE: "NO_CONVERGENCE", FAILURE: "FAILURE"}

FUNCTION_TOLERANCE, GRADIENT_TOLERANCE, PARAMETER_TOLERANCE = 0, 1, 2
MIN_TRUST_REGION_RADIUS, MAX_ITERATIONS, NON_FINITE, INVALID_STEPS = 3, 4, 5, 6
REASON = {
    FUNCTION_TOLERANCE: "function_tolerance",
    GRADIENT_TOLERANCE: "gradient_tolerance",
    PARAMETER_TOLERANCE: "parameter_tolerance",
    MIN_TRUST_REGION_RADIUS: "min_trust_region_radius",
    MAX_ITERATIONS: "max_iterations",
    NON_FINITE: "non_finite",
    INVALID_STEPS: "invalid_steps",
}
# The termination each reason implies.
_REASON_TERMINATION = {
    FUNCTION_TOLERANCE: CONVERGENCE,
    GRADIENT_TOLERANCE: CONVERGENCE,
    PARAMETER_TOLERANCE: CONVERGENCE,
    MIN_TRUST_REGION_RADIUS: CONVERGENCE,
    MAX_ITERATIONS: NO_CONVERGENCE,
    NON_FINITE: FAILURE,
    INVALID_STEPS: FAILURE,
}


@dataclass(frozen=True)
class BatchedResult:
    """The outcome of ``least_squares_batched``; every array is indexed by instance."""

    x: np.ndarray  # (B, n) the last accepted parameters
    initial_cost: np.ndarray  # (B,) 0.5 * sum(r^2) at x0 (nan where not finite)
    final_cost: np.ndarray  # (B,) at x
    iterations: np.ndarray  # (B,) trust-region steps computed (valid or not)
    successful_steps: np.ndarray  # (B,) accepted steps (Ceres also counts iteration 0 here)
    unsuccessful_steps: np.ndarray  # (B,) rejected or invalid steps
    termination: np.ndarray  # (B,) codes of TERMINATION
    reason: np.ndarray  # (B,) codes of REASON
    reason_value: np.ndarray  # (B,) the quantity the stopping test compared (for messages)
    gradient_max_norm: np.ndarray  # (B,) max|J^T r| at x
    options: dict  # the options the solve ran with

    def __len__(self) -> int:
        return len(self.x)

    @property
    def usable(self) -> np.ndarray:
        """As Ceres's IsSolutionUsable: CONVERGENCE or NO_CONVERGENCE, with a finite cost."""
        return (self.termination != FAILURE) & np.isfinite(self.final_cost)

    def message(self, i: int) -> str:
        """A Ceres-like sentence saying why instance i stopped."""
        reason, value, o = int(self.reason[i]), float(self.reason_value[i]), self.options
        if reason == FUNCTION_TOLERANCE:
            return f"Function tolerance reached. |cost_change|/cost: {value:e} <= {o['ftol']:e}"
        if reason == GRADIENT_TOLERANCE:
            return f"Gradient tolerance reached. Gradient max norm: {value:e} <= {o['gtol']:e}"
        if reason == PARAMETER_TOLERANCE:
            return f"Parameter tolerance reached. Relative step_norm: {value:e} <= {o['xtol']:e}."
        if reason == MIN_TRUST_REGION_RADIUS:
            return (
                "Minimum trust region radius reached. Trust region radius: "
                f"{value:e} <= {o['min_trust_region_radius']:e}"
            )
        if reason == MAX_ITERATIONS:
            return f"Maximum number of iterations reached. Number of iterations: {int(value)}."
        if reason == NON_FINITE:
            return "Residual and Jacobian evaluation failed: non-finite values at the initial point."
        if reason == INVALID_STEPS:
            return (
                "Number of consecutive invalid steps more than max_consecutive_invalid_steps: "
                f"{o['max_consecutive_invalid_steps']}"
            )
        raise ValueError(f"unknown reason code {reason}")

    def summary(self) -> str:
        """A brief report over the batch: terminations, reasons, iterations, total cost."""
        b = len(self)
        lines = [f"Batched Levenberg-Marquardt: {b} problems, {self.x.shape[1]} parameters each"]
        if b == 0:
            return lines[0]
        terms = ", ".join(f"{name} {int(np.sum(self.termination == c))}" for c, name in TERMINATION.items())
        lines.append(f"  termination: {terms}; usable {int(self.usable.sum())}/{b}")
        reasons = ", ".join(
            f"{name} {n}" for c, name in REASON.items() if (n := int(np.sum(self.reason == c)))
        )
        lines.append(f"  reasons: {reasons}")
        lines.append(
            f"  iterations: mean {self.iterations.mean():.2f}, max {int(self.iterations.max())}; "
            f"successful steps {int(self.successful_steps.sum())}, "
            f"unsuccessful {int(self.unsuccessful_steps.sum())}"
        )
        ok = np.isfinite(self.initial_cost)
        lines.append(
            f"  total cost (finite instances): initial {self.initial_cost[ok].sum():.6e}, "
            f"final {self.final_cost[ok].sum():.6e}"
        )
        return "\n".join(lines)


def _check_options(
    max_iterations: object,
    ftol: object,
    xtol: object,
    gtol: object,
    initial_trust_region_radius: object,
    min_diagonal: object,
    max_diagonal: object,
    max_trust_region_radius: object,
    min_trust_region_radius: object,
    min_relative_decrease: object,
    max_consecutive_invalid_steps: object,
    chunk_size: object,
) -> None:
    def integer(name: str, value: object, low: int) -> None:
        if isinstance(value, bool) or not isinstance(value, Integral) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")

    def real(name: str, value: object, *, positive: bool) -> float:
        if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        if value < 0 or (positive and value == 0):
            raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'}, got {value!r}")
        return float(value)

    integer("max_iterations", max_iterations, 0)
    integer("max_consecutive_invalid_steps", max_consecutive_invalid_steps, 1)
    integer("chunk_size", chunk_size, 1)
    for name, value in (("ftol", ftol), ("xtol", xtol), ("gtol", gtol)):
        real(name, value, positive=False)
    radius = real("initial_trust_region_radius", initial_trust_region_radius, positive=True)
    lo = real("min_diagonal", min_diagonal, positive=True)
    hi = real("max_diagonal", max_diagonal, positive=True)
    if lo > hi:
        raise ValueError(f"min_diagonal ({lo!r}) must be <= max_diagonal ({hi!r})")
    if real("max_trust_region_radius", max_trust_region_radius, positive=True) < radius:
        raise ValueError("max_trust_region_radius must be >= initial_trust_region_radius")
    if real("min_trust_region_radius", min_trust_region_radius, positive=False) >= radius:
        raise ValueError("min_trust_region_radius must be < initial_trust_region_radius")
    if not 0 <= real("min_relative_decrease", min_relative_decrease, positive=False) < 1:
        raise ValueError(f"min_relative_decrease must be in [0, 1), got {min_relative_decrease!r}")


class _Evaluator:
    """Calls the user's function in chunks, checks what comes back (shapes, a fixed m) and keeps
    only the per-instance normal equations, never a whole batch's Jacobian."""

    def __init__(self, fun: BatchedFun, n: int, chunk_size: int) -> None:
        self.fun, self.n, self.chunk_size, self.m = fun, n, chunk_size, None

    def _call(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = self.fun(x, idx.copy())  # a copy: the caller may not alter our active set
        if not isinstance(out, tuple) or len(out) != 2:
            raise ValueError("fun(x, idx) must return a tuple (residuals, jacobian)")
        r = np.asarray(out[0], dtype=np.float64)
        jac = np.asarray(out[1], dtype=np.float64)
        b = len(idx)
        if r.ndim != 2 or r.shape[0] != b:
            raise ValueError(f"residuals must have shape ({b}, m), got {r.shape}")
        if self.m is None:
            if r.shape[1] < 1:
                raise ValueError("fun must return at least one residual per instance")
            self.m = r.shape[1]
        elif r.shape[1] != self.m:
            raise ValueError(f"the number of residuals changed between calls: {self.m} -> {r.shape[1]}")
        if jac.shape != (b, self.m, self.n):
            raise ValueError(
                f"jacobian must have shape (b, m, n) = ({b}, {self.m}, {self.n}), got {jac.shape}"
            )
        return r, jac

    def __call__(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        """finite (k,), cost (k,), gradient J^T r (k, n) and J^T J (k, n, n) at x (k, n).

        Non-finite instances get zeros (and finite False) so that later arithmetic stays quiet.
        """
        k = len(idx)
        cost, grad, gtg = np.empty(k), np.empty((k, self.n)), np.empty((k, self.n, self.n))
        # Chunks keep the (chunk, m, n) Jacobian in cache-sized, reusable memory: allocating
        # one for thousands of instances per call costs more in page faults than the arithmetic.
        with np.errstate(all="ignore"):
            for lo in range(0, k, self.chunk_size):
                part = slice(lo, lo + self.chunk_size)
                r, jac = self._call(x[part], idx[part])
                jt = jac.transpose(0, 2, 1)
                # matmul runs one BLAS product per instance: fast, and the same numbers whatever
                # the batch around it.
                cost[part] = 0.5 * np.einsum("bm,bm->b", r, r)
                grad[part] = np.matmul(jt, r[:, :, None])[:, :, 0]
                gtg[part] = np.matmul(jt, jac)
        # A non-finite residual makes the cost non-finite and a non-finite Jacobian entry makes
        # its column's squared norm (a diagonal of J^T J) non-finite: no separate pass over J.
        finite = np.isfinite(cost) & np.isfinite(np.einsum("bii->bi", gtg)).all(axis=1) & np.isfinite(grad).all(axis=1)
        if not finite.all():
            cost[~finite], grad[~finite], gtg[~finite] = 0.0, 0.0, 0.0
        return finite, cost, grad, gtg


class _NormalEvaluator:
    """Calls a function that returns the normal equations directly, and checks their shapes."""

    def __init__(self, fun: NormalFun, n: int, chunk_size: int) -> None:
        self.fun, self.n, self.chunk_size = fun, n, chunk_size

    def __call__(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        k = len(idx)
        cost, grad, gtg = np.empty(k), np.empty((k, self.n)), np.empty((k, self.n, self.n))
        with np.errstate(all="ignore"):
            for lo in range(0, k, self.chunk_size):
                part = slice(lo, lo + self.chunk_size)
                out = self.fun(x[part], idx[part].copy())
                if not isinstance(out, tuple) or len(out) != 3:
                    raise ValueError("fun(x, idx) must return a tuple (cost, gradient, jtj)")
                c, g, h = (np.asarray(v, dtype=np.float64) for v in out)
                b = len(idx[part])
                for name, v, shape in (("cost", c, (b,)), ("gradient", g, (b, self.n)), ("jtj", h, (b, self.n, self.n))):
                    if v.shape != shape:
                        raise ValueError(f"{name} must have shape {shape}, got {v.shape}")
                cost[part], grad[part], gtg[part] = c, g, h
        finite = np.isfinite(cost) & np.isfinite(grad).all(axis=1) & np.isfinite(gtg).all(axis=(1, 2))
        if not finite.all():
            cost[~finite], grad[~finite], gtg[~finite] = 0.0, 0.0, 0.0
        return finite, cost, grad, gtg


def _solve(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the batched systems a x = rhs; a singular system gives a nan step (an invalid step)."""
    try:
        return np.linalg.solve(a, rhs[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        # LAPACK gave up on some instance: solve the others alone so their numbers do not change.
        det = np.linalg.det(a)
        singular = ~np.isfinite(det) | (det == 0)
        a = a.copy()
        a[singular] = np.eye(a.shape[1])
        out = np.linalg.solve(a, rhs[:, :, None])[:, :, 0]
        out[singular] = np.nan
        return out


def least_squares_batched(
    fun: BatchedFun,
    x0: np.ndarray,
    *,
    max_iterations: int = 100,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    initial_trust_region_radius: float = 1e4,
    min_diagonal: float = 1e-6,
    max_diagonal: float = 1e32,
    max_trust_region_radius: float = 1e16,
    min_trust_region_radius: float = 1e-32,
    min_relative_decrease: float = 1e-3,
    max_consecutive_invalid_steps: int = 5,
    jacobi_scaling: bool = True,
    chunk_size: int = 32,
) -> BatchedResult:
    """Minimise ``0.5 * ||r_b(x_b)||^2`` for every instance b of a batch, independently.

    ``fun(x, idx)`` receives the parameters ``x (k, n)`` of the instances ``idx (k,)`` (indices
    into the batch; only instances still iterating are evaluated) and returns
    ``(residuals (k, m), jacobian (k, m, n))`` with m the same on every call (pad with zero
    residuals and zero Jacobian rows). A wrong shape raises ValueError. An instance whose
    residuals or Jacobian are not finite at x0 ends with FAILURE; a non-finite candidate later on
    counts as a step with infinite cost (rejected). The options and their defaults are Ceres's
    (``function_tolerance`` = ftol, ``parameter_tolerance`` = xtol, ``gradient_tolerance`` = gtol,
    ``min_lm_diagonal`` = min_diagonal, ...), with tighter tolerances. ``chunk_size`` caps how
    many instances one call of fun gets (a speed knob only: results do not depend on it).
    """
    options = dict(
        max_iterations=max_iterations, ftol=ftol, xtol=xtol, gtol=gtol,
        initial_trust_region_radius=initial_trust_region_radius, min_diagonal=min_diagonal,
        max_diagonal=max_diagonal, max_trust_region_radius=max_trust_region_radius,
        min_trust_region_radius=min_trust_region_radius, min_relative_decrease=min_relative_decrease,
        max_consecutive_invalid_steps=max_consecutive_invalid_steps, jacobi_scaling=jacobi_scaling,
        chunk_size=chunk_size,
    )
    return _run(_Evaluator, fun, x0, options)


def least_squares_batched_normal(fun: NormalFun, x0: np.ndarray, **options: object) -> BatchedResult:
    """``least_squares_batched`` for callers that form the normal equations themselves.

    ``fun(x, idx)`` returns ``(cost (k,), gradient (k, n), jtj (k, n, n))``: ``0.5 ||r||^2``,
    ``J^T r`` and ``J^T J`` at x. Worth it when parts of J^T J are constant (affine residuals)
    or J is sparse, so that nothing of size m x n is built per evaluation. Same options.
    """
    unknown = set(options) - set(_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown options: {sorted(unknown)}")
    return _run(_NormalEvaluator, fun, x0, {**_DEFAULTS, **options})


def _run(kind: type, fun: Callable, x0: np.ndarray, options: dict) -> BatchedResult:
    if not callable(fun):
        raise ValueError("fun must be callable")
    _check_options(**{k: v for k, v in options.items() if k != "jacobi_scaling"})
    if not isinstance(options["jacobi_scaling"], bool):
        raise ValueError(f"jacobi_scaling must be a bool, got {options['jacobi_scaling']!r}")
    x = np.array(x0, dtype=np.float64)  # a copy we update in place
    if x.ndim != 2 or x.shape[1] < 1:
        raise ValueError(f"x0 must have shape (B, n) with n >= 1, got {x.shape}")
    return _minimize(kind(fun, x.shape[1], options["chunk_size"]), x, options)


def _minimize(evaluate: _Evaluator | _NormalEvaluator, x: np.ndarray, options: dict) -> BatchedResult:
    nb, n = x.shape
    o = options
    max_iterations, ftol, xtol, gtol = o["max_iterations"], o["ftol"], o["xtol"], o["gtol"]
    min_diagonal, max_diagonal = o["min_diagonal"], o["max_diagonal"]
    max_trust_region_radius, min_trust_region_radius = o["max_trust_region_radius"], o["min_trust_region_radius"]
    min_relative_decrease = o["min_relative_decrease"]
    max_consecutive_invalid_steps = o["max_consecutive_invalid_steps"]

    cost = np.full(nb, np.nan)
    grad = np.zeros((nb, n))
    gtg = np.zeros((nb, n, n))  # J^T J at x
    gmax = np.full(nb, np.nan)
    radius = np.full(nb, float(o["initial_trust_region_radius"]))
    decrease = np.full(nb, 2.0)  # v: how much the radius shrinks on the next rejection
    iterations = np.zeros(nb, dtype=np.int64)
    successes = np.zeros(nb, dtype=np.int64)
    failures = np.zeros(nb, dtype=np.int64)
    invalid_run = np.zeros(nb, dtype=np.int64)
    last_accepted = np.ones(nb, dtype=bool)  # iteration 0 counts as accepted for the gradient test
    reason = np.full(nb, -1, dtype=np.int64)
    reason_value = np.full(nb, np.nan)

    def stop(where: np.ndarray, code: int, value: np.ndarray | float) -> None:
        reason[where] = code
        reason_value[where] = value

    scale = np.ones((nb, n))
    if nb:
        ok, c, g, h = evaluate(x, np.arange(nb))
        ok &= np.isfinite(x).all(axis=1)
        stop(~ok, NON_FINITE, np.nan)
        cost[ok], grad[:], gtg[:] = c[ok], g, h
        gmax[ok] = np.abs(g[ok]).max(axis=1)
        if o["jacobi_scaling"]:
            # Ceres fixes the scaling at x0: 1 / (1 + column norm).
            scale = 1.0 / (1.0 + np.sqrt(np.einsum("bii->bi", h)))
    initial_cost = cost.copy()

    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            act = np.flatnonzero(reason < 0)
            # Ceres's end-of-iteration checks, in its order.
            hit = iterations[act] >= max_iterations
            stop(act[hit], MAX_ITERATIONS, iterations[act[hit]])
            act = act[~hit]
            hit = last_accepted[act] & (gmax[act] <= gtol)
            stop(act[hit], GRADIENT_TOLERANCE, gmax[act[hit]])
            act = act[~hit]
            hit = radius[act] <= min_trust_region_radius
            stop(act[hit], MIN_TRUST_REGION_RADIUS, radius[act[hit]])
            act = act[~hit]
            if act.size == 0:
                break
            iterations[act] += 1

            # The LM step in Jacobi-scaled coordinates y = dx / s, where the diagonal is clamped.
            s = scale[act]
            h = gtg[act] * s[:, :, None] * s[:, None, :]
            diag = np.clip(np.einsum("bii->bi", h), min_diagonal, max_diagonal)
            a = h.copy()
            a[:, np.arange(n), np.arange(n)] += diag / radius[act][:, None]
            g = grad[act]
            dx = _solve(a, -s * g) * s
            model_decrease = -(np.einsum("bi,bi->b", g, dx) + 0.5 * np.einsum("bi,bij,bj->b", dx, gtg[act], dx))
            valid = np.isfinite(dx).all(axis=1) & (model_decrease > 0)

            # Invalid steps: shrink the radius and try again, up to a limit.
            bad = act[~valid]
            invalid_run[bad] += 1
            failures[bad] += 1
            last_accepted[bad] = False
            quit_ = bad[invalid_run[bad] >= max_consecutive_invalid_steps]
            stop(quit_, INVALID_STEPS, np.nan)
            radius[bad] /= decrease[bad]
            decrease[bad] *= 2.0

            act, dx, model_decrease = act[valid], dx[valid], model_decrease[valid]
            invalid_run[act] = 0
            xa = x[act]
            rel_step = np.linalg.norm(dx, axis=1) / (np.linalg.norm(xa, axis=1) + xtol)
            hit = rel_step <= xtol
            stop(act[hit], PARAMETER_TOLERANCE, rel_step[hit])
            act, dx, model_decrease, xa = act[~hit], dx[~hit], model_decrease[~hit], xa[~hit]
            if act.size == 0:
                continue

            candidate = xa + dx
            finite, new_cost, new_grad, new_gtg = evaluate(candidate, act)
            new_cost[~finite] = np.inf
            old_cost = cost[act]
            change = old_cost - new_cost
            hit = np.abs(change) <= ftol * old_cost
            stop(act[hit], FUNCTION_TOLERANCE, np.abs(change[hit]) / old_cost[hit])
            keep = ~hit
            act, change, model_decrease = act[keep], change[keep], model_decrease[keep]
            rho = change / model_decrease
            good = rho > min_relative_decrease

            acc, sel = act[good], np.flatnonzero(keep)[good]
            x[acc] = candidate[sel]
            cost[acc] = new_cost[sel]
            grad[acc] = new_grad[sel]
            gtg[acc] = new_gtg[sel]
            gmax[acc] = np.abs(new_grad[sel]).max(axis=1)
            q = rho[good]
            radius[acc] = np.minimum(
                radius[acc] / np.maximum(1.0 / 3.0, 1.0 - (2.0 * q - 1.0) ** 3), max_trust_region_radius
            )
            decrease[acc] = 2.0
            successes[acc] += 1
            last_accepted[acc] = True

            rej = act[~good]
            radius[rej] /= decrease[rej]
            decrease[rej] *= 2.0
            failures[rej] += 1
            last_accepted[rej] = False

    termination = np.array([_REASON_TERMINATION[int(c)] for c in reason], dtype=np.int64)
    return BatchedResult(
        x=x,
        initial_cost=initial_cost,
        final_cost=cost,
        iterations=iterations,
        successful_steps=successes,
        unsuccessful_steps=failures,
        termination=termination,
        reason=reason,
        reason_value=reason_value,
        gradient_max_norm=gmax,
        options=options,
    )


# The keyword options and their defaults, for least_squares_batched_normal.
_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(least_squares_batched).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY
}


def solve_scipy(
    fun_single: SingleFun,
    x0_single: np.ndarray,
    *,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    **kw: object,
) -> tuple[np.ndarray, float]:
    """One problem through ``scipy.optimize.least_squares(method="lm")``; returns (x, final cost).

    ``fun_single(x (n,)) -> (r (m,), J (m, n))``; other keywords go to least_squares. scipy's
    tolerances are MINPACK's, not Ceres's: the minimum agrees, the iteration counts do not.
    """
    last: dict[str, np.ndarray] = {}

    def evaluate(x: np.ndarray) -> None:
        # scipy asks for r and J separately at the same x: evaluate once.
        if "x" not in last or not np.array_equal(last["x"], x):
            r, jac = fun_single(np.array(x))
            last.update(x=np.array(x), r=np.asarray(r, dtype=np.float64), j=np.asarray(jac, dtype=np.float64))

    def residuals(x: np.ndarray) -> np.ndarray:
        evaluate(x)
        return last["r"]

    def jacobian(x: np.ndarray) -> np.ndarray:
        evaluate(x)
        return last["j"]

    res = least_squares(
        residuals, np.asarray(x0_single, dtype=np.float64), jac=jacobian, method="lm",
        ftol=ftol, xtol=xtol, gtol=gtol, **kw,
    )
    return res.x, float(res.cost)


@functools.cache
def _ceres_cost_class() -> type:
    try:
        import pyceres  # optional (the test extra): imported only where Ceres is asked for
    except ImportError as e:
        raise ImportError("solve_ceres needs pyceres (pip install pyceres)") from e

    class _PythonCost(pyceres.CostFunction):
        """One residual block of m residuals over one parameter block of size n."""

        def __init__(self, fun_single: SingleFun, m: int, n: int) -> None:
            super().__init__()
            self.fun_single, self.m, self.n = fun_single, m, n
            self.set_num_residuals(m)
            self.set_parameter_block_sizes([n])

        def Evaluate(self, parameters, residuals, jacobians) -> bool:  # noqa: N802 (Ceres's name)
            r, jac = self.fun_single(np.array(parameters[0]))  # a copy: Ceres reuses the buffer
            r = np.asarray(r, dtype=np.float64)
            jac = np.asarray(jac, dtype=np.float64)
            if r.shape != (self.m,) or jac.shape != (self.m, self.n):
                raise ValueError(f"fun_single returned shapes {r.shape}, {jac.shape}")
            residuals[:] = r  # in place: these arrays wrap Ceres's memory
            if jacobians is not None and jacobians[0] is not None:
                jacobians[0][:] = jac.ravel()  # row-major m x n
            return bool(np.isfinite(r).all() and np.isfinite(jac).all())

    return _PythonCost


def solve_ceres(
    fun_single: SingleFun,
    x0_single: np.ndarray,
    *,
    max_iterations: int = 100,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    initial_trust_region_radius: float = 1e4,
    min_diagonal: float = 1e-6,
    max_diagonal: float = 1e32,
    return_summary: bool = False,
) -> tuple[np.ndarray, float] | tuple[np.ndarray, float, object]:
    """One problem through Ceres (pyceres, DENSE_QR, Levenberg-Marquardt); returns (x, final cost).

    Same options as ``least_squares_batched``; with ``return_summary`` the pyceres SolverSummary
    comes third. Raises ImportError if pyceres is not installed.
    """
    cost_class = _ceres_cost_class()
    import pyceres  # optional (the test extra): imported only where Ceres is asked for

    x = np.array(x0_single, dtype=np.float64).ravel()  # Ceres writes the solution into it
    r0, _ = fun_single(x.copy())
    cost = cost_class(fun_single, int(np.size(r0)), x.size)
    problem = pyceres.Problem()
    problem.add_residual_block(cost, None, [x])
    opts = pyceres.SolverOptions()
    opts.linear_solver_type = pyceres.LinearSolverType.DENSE_QR
    opts.minimizer_type = pyceres.MinimizerType.TRUST_REGION
    opts.trust_region_strategy_type = pyceres.TrustRegionStrategyType.LEVENBERG_MARQUARDT
    opts.max_num_iterations = max_iterations
    opts.function_tolerance = ftol
    opts.parameter_tolerance = xtol
    opts.gradient_tolerance = gtol
    opts.initial_trust_region_radius = initial_trust_region_radius
    opts.min_lm_diagonal = min_diagonal
    opts.max_lm_diagonal = max_diagonal
    opts.num_threads = 1
    opts.minimizer_progress_to_stdout = False
    opts.logging_type = pyceres.LoggingType.SILENT
    summary = pyceres.SolverSummary()
    pyceres.solve(opts, problem, summary)
    if return_summary:
        return x, float(summary.final_cost), summary
    return x, float(summary.final_cost)
