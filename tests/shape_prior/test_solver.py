"""The batched LM solver against known problems, scipy's MINPACK LM and Ceres (pyceres)."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from shape_prior import solver
from shape_prior.solver import (
    CONVERGENCE,
    FAILURE,
    NO_CONVERGENCE,
    REASON,
    TERMINATION,
    least_squares_batched,
    least_squares_batched_normal,
    solve_ceres,
    solve_scipy,
)
from shape_prior.solver_bench import make_convex_family


def rosenbrock(x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.stack([10.0 * (x[:, 1] - x[:, 0] ** 2), 1.0 - x[:, 0]], axis=1)
    jac = np.zeros((len(x), 2, 2))
    jac[:, 0, 0] = -20.0 * x[:, 0]
    jac[:, 0, 1] = 10.0
    jac[:, 1, 0] = -1.0
    return r, jac


def single(fun, i: int):
    """Instance i of a batched function as a single-problem function."""
    return lambda z: tuple(v[0] for v in fun(np.asarray(z)[None], np.array([i])))


ROSENBROCK_STARTS = np.array([[-1.2, 1.0], [2.0, 2.0], [0.0, 0.0], [-3.0, -4.0], [10.0, -10.0], [0.5, -2.0]])


class ExpFits:
    """y = a exp(b t) + noise for a batch of (a, b)."""

    def __init__(self, n_instances: int = 50, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.t = np.linspace(0.0, 1.0, 40)
        self.truth = np.stack([rng.uniform(0.5, 3.0, n_instances), rng.uniform(-2.0, 2.0, n_instances)], axis=1)
        clean = self.truth[:, :1] * np.exp(self.truth[:, 1:] * self.t)
        self.y = clean + 0.05 * rng.normal(size=clean.shape)
        self.x0 = np.tile([1.0, 0.0], (n_instances, 1))

    def __call__(self, x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = np.exp(x[:, 1:] * self.t)
        return x[:, :1] * e - self.y[idx], np.stack([e, x[:, :1] * self.t * e], axis=-1)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b) / np.abs(b)


def test_rosenbrock_from_several_starts_reaches_the_minimum() -> None:
    res = least_squares_batched(rosenbrock, ROSENBROCK_STARTS, gtol=1e-12)
    assert (res.termination == CONVERGENCE).all() and res.usable.all()
    assert np.allclose(res.x, 1.0, atol=1e-10, rtol=0)
    assert (res.final_cost < 1e-20).all()
    assert np.allclose(res.initial_cost, 0.5 * (rosenbrock(ROSENBROCK_STARTS, None)[0] ** 2).sum(axis=1))
    assert (res.iterations == res.successful_steps + res.unsuccessful_steps).all()


def test_rosenbrock_follows_ceres_step_for_step() -> None:
    pytest.importorskip("pyceres")
    res = least_squares_batched(rosenbrock, ROSENBROCK_STARTS)
    for i, x0 in enumerate(ROSENBROCK_STARTS):
        x, cost, summary = solve_ceres(single(rosenbrock, i), x0, return_summary=True)
        # Ceres counts iteration 0 as a successful step.
        assert summary.num_successful_steps == res.successful_steps[i] + 1
        assert summary.num_unsuccessful_steps == res.unsuccessful_steps[i]
        assert res.message(i).split(" Gradient max norm")[0] in summary.message
        assert np.allclose(res.x[i], x, rtol=0, atol=1e-12)
        assert cost == pytest.approx(res.final_cost[i], rel=1e-6, abs=1e-30)


def test_exponential_fits_match_scipy() -> None:
    fits = ExpFits()
    res = least_squares_batched(fits, fits.x0)
    assert (res.termination == CONVERGENCE).all()
    scipy_cost = np.array([solve_scipy(single(fits, i), x0)[1] for i, x0 in enumerate(fits.x0)])
    assert relative(res.final_cost, scipy_cost).max() < 1e-9
    assert np.abs(res.x - fits.truth).max() < 0.3  # and the fits are near the truth


def test_exponential_fits_match_ceres() -> None:
    pytest.importorskip("pyceres")
    fits = ExpFits()
    res = least_squares_batched(fits, fits.x0)
    ceres = [solve_ceres(single(fits, i), x0) for i, x0 in enumerate(fits.x0)]
    assert relative(res.final_cost, np.array([c for _, c in ceres])).max() < 1e-12
    assert np.abs(res.x - np.array([x for x, _ in ceres])).max() < 1e-9


@pytest.fixture(scope="module")
def convex():
    # Ragged point counts: shorter instances carry zero padding rows.
    family = make_convex_family(24, points=64, hinges=200, seed=3)
    assert len(set(family.points.tolist())) > 1
    return family, least_squares_batched(family.fun, family.x0())


def test_convex_family_matches_scipy(convex) -> None:
    family, res = convex
    assert (res.termination == CONVERGENCE).all()
    x0 = np.zeros(family.n_params)
    scipy = [solve_scipy(family.single(i), x0) for i in range(family.n_instances)]
    assert relative(res.final_cost, np.array([c for _, c in scipy])).max() < 1e-9
    # Some hinges are active at the solution, so the hinge rows are exercised.
    r, _ = family.fun(res.x, np.arange(family.n_instances))
    assert (r[:, 64:264] < 0).any(axis=1).all()


def test_convex_family_matches_ceres(convex) -> None:
    pytest.importorskip("pyceres")
    family, res = convex
    x0 = np.zeros(family.n_params)
    ceres = [solve_ceres(family.single(i), x0) for i in range(family.n_instances)]
    assert relative(res.final_cost, np.array([c for _, c in ceres])).max() < 1e-12
    assert np.abs(res.x - np.array([x for x, _ in ceres])).max() < 1e-10


def test_normal_equation_form_reaches_the_same_minimum(convex) -> None:
    family, res = convex
    normal = least_squares_batched_normal(family.normal, family.x0())
    assert (normal.termination == CONVERGENCE).all()
    assert relative(normal.final_cost, res.final_cost).max() < 1e-12
    assert np.abs(normal.x - res.x).max() < 1e-8
    # The form's own numbers agree with the residuals' at a common point.
    x = np.random.default_rng(1).normal(size=(family.n_instances, family.n_params))
    r, jac = family.fun(x, np.arange(family.n_instances))
    cost, grad, jtj = family.normal(x, np.arange(family.n_instances))
    np.testing.assert_allclose(cost, 0.5 * (r**2).sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(grad, np.einsum("bmi,bm->bi", jac, r), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jtj, np.einsum("bmi,bmj->bij", jac, jac), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="jtj must have shape"):
        least_squares_batched_normal(lambda x, idx: family.normal(x, idx)[:2] + (np.zeros(3),), family.x0())
    with pytest.raises(ValueError, match="unknown options"):
        least_squares_batched_normal(family.normal, family.x0(), tolerance=1.0)


def test_converged_instances_stop_being_evaluated() -> None:
    calls: list[np.ndarray] = []

    def recording(x: np.ndarray, idx: np.ndarray):
        calls.append(idx.copy())
        return rosenbrock(x, idx)

    # Instance 0 starts at the minimum (gradient zero), 1 is close to it, 2 needs many steps.
    starts = np.array([[1.0, 1.0], [1.001, 1.002], [-1.2, 1.0], [2.0, 2.0]])
    res = least_squares_batched(recording, starts)
    assert res.reason[0] == solver.GRADIENT_TOLERANCE and res.iterations[0] == 0
    assert 0 < res.iterations[1] < res.iterations[3] < res.iterations[2]
    np.testing.assert_array_equal(calls[0], np.arange(4))
    later = np.concatenate(calls[1:])
    # One candidate evaluation per step (all end on the gradient test), none after stopping.
    np.testing.assert_array_equal(np.bincount(later, minlength=4), res.iterations)
    assert len(calls) - 1 == res.iterations.max()
    np.testing.assert_array_equal(calls[-1], [2])
    assert all(len(b) <= len(a) for a, b in zip(calls[1:], calls[2:]))


def test_max_iterations_gives_no_convergence_that_is_usable() -> None:
    res = least_squares_batched(rosenbrock, ROSENBROCK_STARTS[:2], max_iterations=3)
    assert (res.termination == NO_CONVERGENCE).all() and res.usable.all()
    assert (res.iterations == 3).all()
    # From (-1.2, 1) the first steps are all rejected (the initial radius is large); from (2, 2) not.
    assert res.final_cost[0] == res.initial_cost[0] and res.unsuccessful_steps[0] == 3
    assert res.final_cost[1] < 1e-6 * res.initial_cost[1]
    assert res.message(0) == "Maximum number of iterations reached. Number of iterations: 3."
    # With zero iterations nothing moves.
    res = least_squares_batched(rosenbrock, ROSENBROCK_STARTS[:2], max_iterations=0)
    np.testing.assert_array_equal(res.x, ROSENBROCK_STARTS[:2])
    assert (res.termination == NO_CONVERGENCE).all()


def log_fit(x: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """r = log(x) - log(2): non-finite for x <= 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.log(x) - np.log(2.0)
        jac = np.eye(x.shape[1]) / x[:, :, None]
    return r, jac


def test_non_finite_at_x0_fails_that_instance_only() -> None:
    x0 = np.array([[1.0, 3.0], [-1.0, 1.0], [0.5, 5.0]])
    res = least_squares_batched(log_fit, x0)
    np.testing.assert_array_equal(res.termination, [CONVERGENCE, FAILURE, CONVERGENCE])
    assert REASON[int(res.reason[1])] == "non_finite"
    assert "non-finite" in res.message(1)
    assert not res.usable[1] and res.usable[[0, 2]].all()
    np.testing.assert_array_equal(res.x[1], x0[1])
    assert np.allclose(res.x[[0, 2]], 2.0)
    alone = least_squares_batched(log_fit, x0[[0, 2]])
    # Instance 2 alone is instance 1 of that batch: log_fit ignores idx.
    np.testing.assert_array_equal(alone.x, res.x[[0, 2]])
    assert "FAILURE 1" in res.summary()


def test_a_non_finite_candidate_is_a_rejected_step() -> None:
    # The first Gauss-Newton step from x = 100 lands at x < 0, where log_fit is nan.
    res = least_squares_batched(log_fit, np.array([[100.0, 2.0]]))
    assert res.termination[0] == CONVERGENCE and res.unsuccessful_steps[0] >= 1
    assert np.allclose(res.x, 2.0)


def test_wrong_shapes_raise() -> None:
    def wrong_jacobian(x, idx):
        r, jac = rosenbrock(x, idx)
        return r, jac[:, :, :1]

    with pytest.raises(ValueError, match="jacobian must have shape"):
        least_squares_batched(wrong_jacobian, ROSENBROCK_STARTS)

    with pytest.raises(ValueError, match="residuals must have shape"):
        least_squares_batched(lambda x, idx: (np.zeros(len(x)), np.zeros((len(x), 1, 2))), ROSENBROCK_STARTS)

    def growing(x, idx, calls=[]):
        calls.append(1)
        m = 2 + (len(calls) > 1)
        return np.ones((len(x), m)), np.ones((len(x), m, 2))

    with pytest.raises(ValueError, match="number of residuals changed"):
        least_squares_batched(growing, ROSENBROCK_STARTS)

    with pytest.raises(ValueError, match="x0 must have shape"):
        least_squares_batched(rosenbrock, np.zeros(2))


@pytest.mark.parametrize(
    "option, value",
    [
        ("max_iterations", -1),
        ("max_iterations", 2.5),
        ("ftol", -1e-3),
        ("xtol", np.nan),
        ("gtol", "small"),
        ("initial_trust_region_radius", 0.0),
        ("min_diagonal", 0.0),
        ("max_diagonal", 1e-9),  # below min_diagonal
        ("max_consecutive_invalid_steps", 0),
        ("min_relative_decrease", 1.0),
    ],
)
def test_bad_options_raise_before_iterating(option: str, value: object) -> None:
    def never(x, idx):
        raise AssertionError("fun must not be called with bad options")

    with pytest.raises(ValueError, match=option):
        least_squares_batched(never, ROSENBROCK_STARTS, **{option: value})


def test_results_do_not_depend_on_batch_composition(convex) -> None:
    family, res = convex
    order = np.random.default_rng(0).permutation(family.n_instances)
    shuffled = least_squares_batched(lambda x, idx: family.fun(x, order[idx]), family.x0())
    np.testing.assert_array_equal(shuffled.x, res.x[order])
    np.testing.assert_array_equal(shuffled.final_cost, res.final_cost[order])
    np.testing.assert_array_equal(shuffled.iterations, res.iterations[order])
    for i in (0, 7, 23):
        alone = least_squares_batched(lambda x, idx, i=i: family.fun(x, idx + i), family.x0()[:1])
        np.testing.assert_array_equal(alone.x[0], res.x[i])
        assert alone.final_cost[0] == res.final_cost[i]


def test_empty_batch_and_the_report() -> None:
    res = least_squares_batched(rosenbrock, np.zeros((0, 2)))
    assert res.x.shape == (0, 2) and len(res) == 0 and res.usable.shape == (0,)
    assert "0 problems" in res.summary()
    res = least_squares_batched(rosenbrock, ROSENBROCK_STARTS)
    text = res.summary()
    assert "CONVERGENCE 6" in text and "usable 6/6" in text and "gradient_tolerance 6" in text
    assert set(TERMINATION.values()) == {"CONVERGENCE", "NO_CONVERGENCE", "FAILURE"}
    assert res.message(0).startswith("Gradient tolerance reached. Gradient max norm: ")
    np.testing.assert_allclose(res.gradient_max_norm, np.abs(
        np.einsum("bmi,bm->bi", rosenbrock(res.x, None)[1], rosenbrock(res.x, None)[0])).max(axis=1))


def test_solve_ceres_without_pyceres_raises_import_error(monkeypatch: pytest.MonkeyPatch) -> None:
    solver._ceres_cost_class.cache_clear()
    monkeypatch.setitem(sys.modules, "pyceres", None)  # makes `import pyceres` fail
    try:
        with pytest.raises(ImportError, match="solve_ceres needs pyceres"):
            solve_ceres(single(rosenbrock, 0), ROSENBROCK_STARTS[0])
    finally:
        solver._ceres_cost_class.cache_clear()
