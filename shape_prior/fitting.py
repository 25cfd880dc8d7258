"""Fitting shape codes to many cars at once: the problem in the basis frame, one batched solve, and
the alternation that moves each shape within its box.

The frames: a car's object frame (x along its length, y down, z across, origin at its box's bottom
centre) and the basis frame the shape space lives in. With ``box_normalise`` each car's box is
scaled per axis onto the basis's reference box before the fit (``shape_scale``); without it the
factors are ones and the two frames are the same.

Everything here takes arrays (points, boxes, scales, shifts) and settings; the fit-shapes stage
turns label lines into those arrays and the results back into its table.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from kitti.geometry import hwl_to_xyz, xyz_to_hwl
from shape_prior.objective import FitWeights, ShapeFitProblem
from shape_prior.solver import least_squares_batched

BEYOND_REACH_VOXELS = 0.5
"""A fit whose shape is more than this far (voxels) inside at a voxel beyond the basis's reach is
diverged: L_dim does not see those voxels."""

SHIFT_SETTLED_VOXELS = 0.1
"""A shift step shorter than this (in voxels) settles a car without solving z again: its points
would be sampled a tenth of a voxel from where they were."""

TERM_KEYS = ("l_pc", "l_dim", "l_z", "l_free", "l_shift")


def shape_scale(dims_hwl: np.ndarray, reference_hwl: tuple[float, float, float]) -> np.ndarray:
    """(x, y, z) factors that take a box of ``dims_hwl`` (h, w, l) onto the reference box: the
    object frame (x along l, y along h, z along w) into the basis frame."""
    return hwl_to_xyz(reference_hwl) / hwl_to_xyz(dims_hwl)


def to_basis_frame(points: np.ndarray, dims_hwl, scale) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame points and a box (h, w, l) as a fit with per-axis ``scale`` (x, y, z) sees them."""
    s = np.asarray(scale, float)
    return np.asarray(points, float) * s, xyz_to_hwl(hwl_to_xyz(dims_hwl) * s)


@dataclass(frozen=True)
class FitSettings:
    """How the cars are fitted: the objective's weights and priors, and the solver's limits."""

    k: int
    weights: FitWeights
    reach_sigmas: float
    max_iterations: int
    # The prior of z given the box (None: the plain prior of the paper): (noise, margin) in metres (h, w, l).
    size_prior: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    # Standard deviations (x, y, z) of a shape's offset in its box; None: shapes stay centred.
    shift_sigma_xyz: tuple[float, float, float] | None = None
    shift_rounds: int = 0
    shift_settled: float = 0.0


def build_problem(basis, settings: FitSettings, points: list[np.ndarray], dims_hwl: np.ndarray, scales: np.ndarray,
                  free: list[np.ndarray] | None = None, shifts: np.ndarray | None = None) -> ShapeFitProblem:
    """The batched problem of B cars: their object-frame points, boxes (B, 3) as h, w, l, per-axis
    scales (B, 3), free-space samples, and shifts (B, 3) in their boxes (metres; zeros by default)."""
    frames = [to_basis_frame(p, d, s) for p, d, s in zip(points, dims_hwl, scales)]
    free = None if free is None else [to_basis_frame(q, d, s)[0] for q, d, s in zip(free, dims_hwl, scales)]
    prior = basis.size_prior(settings.k, *settings.size_prior) if settings.size_prior is not None else None
    shifts = np.zeros((len(points), 3)) if shifts is None else np.asarray(shifts, float).reshape(-1, 3)
    return ShapeFitProblem(basis, settings.k, [f[0] for f in frames], np.array([f[1] for f in frames]).reshape(-1, 3),
                           settings.weights, settings.reach_sigmas, prior, free, shifts, settings.shift_sigma_xyz)


@dataclass
class ShapeFits:
    """Every car's start (the prior's mean, the shape of those left without a fit) and, for the
    fitted ones (``fitted``: their indices), the solution and how it ended."""

    z0: np.ndarray  # (B, K)
    start_terms: dict[str, np.ndarray]  # TERM_KEYS and "total", (B,)
    fitted: np.ndarray  # (F,) indices into the B cars
    x: np.ndarray  # (F, K)
    terms: dict[str, np.ndarray]  # (F,)
    shifts: np.ndarray  # (F, 3)
    iterations: np.ndarray  # (F,)
    termination: np.ndarray  # (F,) solver termination codes (shape_prior.solver.TERMINATION)
    usable: np.ndarray  # (F,) bool
    messages: list[str]
    beyond: np.ndarray  # (F,) the shape's most negative value beyond the basis's reach, in voxels
    seconds: float  # solver seconds per fitted car

    def diverged(self, j: int, reach_sigmas: float) -> str | None:
        """Why fitted car j is diverged, or None."""
        if not self.usable[j] or not np.isfinite(self.terms["total"][j]):
            return self.messages[j]
        if self.beyond[j] < -BEYOND_REACH_VOXELS:
            return (f"the shape is {-self.beyond[j]:.2f} voxels inside at a voxel beyond the basis's reach "
                    f"({reach_sigmas} sigma): raise fit_shapes.reach_sigmas")
        return None


def fit_batch(problem: ShapeFitProblem, fit: np.ndarray, settings: FitSettings) -> ShapeFits:
    """Solve the cars ``fit`` (bool, B) selects in one batched LM call from the prior's mean, then
    the shift rounds when ``settings.shift_rounds``."""
    z0 = problem.start()
    start = problem.terms(z0)
    sel = np.flatnonzero(fit)
    if not len(sel):
        empty = np.zeros(0)
        return ShapeFits(z0, start, sel, z0[sel], {k: empty for k in (*TERM_KEYS, "total")}, np.zeros((0, 3)),
                         np.zeros(0, int), np.zeros(0, int), np.zeros(0, bool), [], empty, 0.0)
    t0 = time.perf_counter()
    res = least_squares_batched(lambda z, idx: problem.compressed(z, sel[idx]), z0[sel],
                                max_iterations=settings.max_iterations, chunk_size=512)
    z_all = z0.copy()
    z_all[sel] = res.x
    state = _State(res, problem.terms(res.x, sel), np.zeros((len(sel), 3)), problem.outside_reach_violation(z_all)[sel])
    if settings.shift_rounds:
        _shift_rounds(problem, state, sel, settings)
    seconds = (time.perf_counter() - t0) / len(sel)
    return ShapeFits(z0, start, sel, state.x, state.terms, state.shifts, state.iterations, state.termination,
                     state.usable, state.messages, state.beyond, seconds)


class _State:
    """The fitted cars' state: solution, terms, shifts, iterations spent and how the accepted solve
    ended, updated where a shift round improves on it."""

    def __init__(self, res, terms: dict[str, np.ndarray], shifts: np.ndarray, beyond: np.ndarray) -> None:
        self.x, self.terms, self.shifts, self.beyond = res.x.copy(), terms, shifts, beyond
        self.iterations, self.termination = res.iterations.copy(), res.termination.copy()
        self.usable = res.usable.copy()
        self.messages = [res.message(j) for j in range(len(res.x))]

    def take(self, which: np.ndarray, res, terms: dict[str, np.ndarray], shifts: np.ndarray,
             beyond: np.ndarray, better: np.ndarray) -> None:
        """A round solved the cars ``which``; those where ``better`` keep its results."""
        self.iterations[which] += res.iterations  # every round's LM steps count
        won = which[better]
        for j in np.flatnonzero(better):
            self.messages[which[j]] = res.message(j)
        self.x[won], self.shifts[won], self.beyond[won] = res.x[better], shifts[better], beyond[better]
        self.termination[won], self.usable[won] = res.termination[better], res.usable[better]
        for key, v in self.terms.items():
            v[won] = terms[key][better]


def _shift_rounds(problem: ShapeFitProblem, fit: _State, sel: np.ndarray, settings: FitSettings) -> None:
    """Move each fitted shape within its box: per round, the shift that fits its points at its
    current z (``ShapeFitProblem.shift_fit``), then z solved again at that shift; a car keeps the
    round's (shift, z) only if its whole L, L_dim and L_shift included, went down, so no round makes
    a fit worse. A car stops when its shift step is shorter than SHIFT_SETTLED_VOXELS or its round
    gained less than ``shift_settled`` of its objective. ``sel``: where the fitted cars are in
    ``problem``."""
    active, current, idx = np.arange(len(sel)), problem, sel  # current holds the active cars at idx
    step_min = SHIFT_SETTLED_VOXELS * problem.basis.grid.voxel_size
    for _ in range(settings.shift_rounds):
        shifts, step = current.shift_fit(fit.x[active], idx, start=fit.shifts[active])
        far = (step.usable & np.isfinite(shifts).all(axis=1)
               & (np.abs(shifts - fit.shifts[active]).max(axis=1) >= step_min))
        active, idx, shifts = active[far], idx[far], shifts[far]
        if not len(active):
            break
        trial = current.moved(idx, shifts)
        res = least_squares_batched(trial.compressed, fit.x[active], max_iterations=settings.max_iterations,
                                    chunk_size=512)
        terms, beyond = trial.terms(res.x), trial.outside_reach_violation(res.x)
        before = fit.terms["total"][active]
        # Lower, and not by a shape that pokes out where L_dim does not look (which would be diverged).
        better = res.usable & (terms["total"] < before) & (beyond >= -BEYOND_REACH_VOXELS)
        fit.take(active, res, terms, shifts, beyond, better)
        going = better & (terms["total"] < (1 - settings.shift_settled) * before)
        active, current, idx = active[going], trial, np.flatnonzero(going)
        if not len(active):
            break
