"""The shape-fitting objective (shape_prior.objective) against independent computations.

A small synthetic basis (PCA of exact signed-distance fields of car-sized boxes on a coarse grid)
keeps this fast; the checks are the same ones the paper's 60x40x60 basis has to pass:

* ``compressed`` is exactly the full residual vector in disguise (cost, J^T J, J^T r);
* ``terms`` is the objective as written in the paper, recomputed by brute force over every voxel;
* solving the compressed problem in batch reaches scipy's minimum on the full residuals.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from shape_prior.grid import VoxelGrid
from shape_prior.objective import FitWeights, ShapeFitProblem
from shape_prior.pca import ShapeBasis, SizePrior, fit_pca
from shape_prior.solver import least_squares_batched, solve_scipy
from shape_prior.surface import field_mesh, sample_surface

K = 5
PAPER = FitWeights(10.0 / 3.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def basis() -> ShapeBasis:
    """PCA of 10 box SDFs (l 3.4-4.6 m, w 1.5-1.9 m, h 1.3-1.7 m, bottom at y = 0) on 40x20x24
    voxels of 0.15 m: the object-frame conventions of the real basis, at a fraction of its size."""
    import trimesh

    from shape_prior.tsdf import mesh_sdf

    grid = VoxelGrid.from_bounds((-3.0, -2.4, -1.8), (3.0, 0.6, 1.8), 0.15)
    rng = np.random.default_rng(3)
    fields = []
    for _ in range(10):
        l, w, h = rng.uniform(3.4, 4.6), rng.uniform(1.5, 1.9), rng.uniform(1.3, 1.7)
        box = trimesh.creation.box((l, h, w))  # extents along x, y, z of the object frame
        box.apply_translation((0.0, -h / 2, 0.0))
        fields.append(mesh_sdf(box.vertices, box.faces, grid))
    return fit_pca(np.array(fields), grid, [f"box{i}" for i in range(10)])


def surface_points(basis: ShapeBasis, z: np.ndarray, n: int, seed: int) -> np.ndarray:
    v, f = field_mesh(basis.field(z), basis.grid)
    assert len(f), "the test shape has no surface"
    return sample_surface(v, f, n, seed)


def brute_terms(basis: ShapeBasis, z: np.ndarray, points: np.ndarray, dims: np.ndarray) -> dict[str, float]:
    """The paper's L_pc, L_dim and L_z for one instance, from the field volume itself: scipy's
    trilinear interpolation at the points, and the hinge over every voxel of the grid."""
    grid = basis.grid
    phi = basis.field(z) / grid.voxel_size  # voxel units
    axes = tuple(grid.axis_centres(a) for a in range(3))
    if len(points):
        at = RegularGridInterpolator(axes, phi, method="linear", bounds_error=True)(points)
        l_pc = float(np.mean(at**2))
    else:
        l_pc = 0.0
    h, w, l = dims
    c = grid.points()
    inside = (np.abs(c[:, 0]) <= l / 2) & (np.abs(c[:, 2]) <= w / 2) & (c[:, 1] >= -h) & (c[:, 1] <= 0)
    flat = phi.reshape(-1)
    l_dim = float(np.sum(np.minimum(flat[~inside], 0.0) ** 2))
    l_z = float(np.sum((np.asarray(z) / basis.sigma[: len(z)]) ** 2))
    return {"l_pc": l_pc, "l_dim": l_dim, "l_z": l_z, "active": int(np.sum(flat[~inside] < 0))}


@pytest.fixture(scope="module")
def problem_set(basis: ShapeBasis):
    """Four instances: a roomy box, a box much smaller than every shape (many hinge voxels
    active), a box without points, a thin box; and z samples within the basis's reach."""
    rng = np.random.default_rng(11)
    sigma = basis.sigma[:K]
    z_shapes = [rng.normal(size=K) * sigma * 0.8 for _ in range(4)]
    points = [surface_points(basis, z, 300, seed=i) for i, z in enumerate(z_shapes)]
    points[2] = np.zeros((0, 3))
    dims = np.array([[2.0, 2.2, 5.0], [1.0, 1.2, 2.6], [1.5, 1.7, 4.0], [1.4, 0.8, 4.2]])
    problem = ShapeFitProblem(basis, K, points, dims, PAPER, reach_sigmas=6.0)
    zs = [np.zeros(K)] + [np.clip(rng.normal(size=K), -2.5, 2.5) * sigma for _ in range(5)]
    return problem, points, dims, zs


def _close(a: np.ndarray, b: np.ndarray, rtol: float = 1e-9) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, float(np.abs(b).max(initial=0.0))))


def assert_compressed_is_full(problem: ShapeFitProblem, b: int, points: np.ndarray, z: np.ndarray) -> tuple:
    """Instance b's compressed rows at z against its full residuals: the same cost, J^T J and
    J^T r. Returns both (r, J) pairs."""
    r_c, j_c = (a[0] for a in problem.compressed(z[None], np.array([b])))
    r_f, j_f = problem.full_residuals(b, points)(z)
    _close(0.5 * r_c @ r_c, 0.5 * r_f @ r_f)
    _close(j_c.T @ j_c, j_f.T @ j_f)
    _close(j_c.T @ r_c, j_f.T @ r_f)
    return (r_c, j_c), (r_f, j_f)


def test_compressed_residuals_are_exactly_the_full_ones(problem_set) -> None:
    problem, points, dims, zs = problem_set
    active_seen = 0
    for z in zs:
        for b in range(problem.n):
            (r_c, j_c), (r_f, _) = assert_compressed_is_full(problem, b, points[b], z)
            assert r_c.shape == (3 * K + 2,) and j_c.shape == (3 * K + 2, K)
            assert len(r_f) > len(r_c) or len(points[b]) == 0
            total = problem.terms(z[None], np.array([b]))["total"][0]
            _close(total, r_f @ r_f)
            active_seen = max(active_seen, brute_terms(problem.basis, z, points[b], dims[b])["active"])
    # The small box (instance 1) really exercised the hinge: many voxels outside it are inside the shape.
    assert active_seen > 100


def test_compressed_batch_equals_one_at_a_time(problem_set) -> None:
    problem, _, _, zs = problem_set
    z = np.stack(zs[1:1 + problem.n])
    idx = np.arange(problem.n)[::-1].copy()
    r, j = problem.compressed(z, idx)
    for row, b in enumerate(idx):
        r1, j1 = problem.compressed(z[row][None], np.array([b]))
        _close(r[row] @ r[row], r1[0] @ r1[0])
        _close(j[row].T @ j[row], j1[0].T @ j1[0])


def test_terms_match_a_brute_force_evaluation(problem_set) -> None:
    problem, points, dims, zs = problem_set
    for z in zs:
        terms = problem.terms(np.tile(z, (problem.n, 1)))
        for b in range(problem.n):
            ref = brute_terms(problem.basis, z, points[b], dims[b])
            for name in ("l_pc", "l_dim", "l_z"):
                _close(terms[name][b], ref[name], rtol=1e-8)
            w = problem.weights
            _close(terms["total"][b], w.w_pc * ref["l_pc"] + w.w_dim * ref["l_dim"] + w.w_z * ref["l_z"], rtol=1e-8)
    # No points: no point term, whatever z is.
    assert np.all(problem.terms(np.stack(zs[:problem.n]))["l_pc"][2] == 0.0)


def test_hinge_is_zero_for_a_shape_inside_its_box(basis: ShapeBasis) -> None:
    z = np.zeros(K)
    v, _ = field_mesh(basis.field(z), basis.grid)
    dims = np.array([[-v[:, 1].min() + 0.2, 2 * np.abs(v[:, 2]).max() + 0.2, 2 * np.abs(v[:, 0]).max() + 0.2]])
    problem = ShapeFitProblem(basis, K, [v[:50]], dims, PAPER)
    terms = problem.terms(z[None])
    assert terms["l_dim"][0] == 0.0 and terms["l_z"][0] == 0.0
    assert terms["l_pc"][0] < 1e-2  # marching-cubes vertices sit on the zero level set (up to interpolation)


@pytest.fixture(scope="module")
def fits(basis: ShapeBasis):
    """Six instances with points on the surface of a known shape z_true: four in a box that holds
    the shape, two in boxes that cut into it (the hinge is active at the optimum)."""
    rng = np.random.default_rng(5)
    sigma = basis.sigma[:K]
    z_true = np.array([rng.normal(size=K) * sigma * 0.7 for _ in range(6)])
    points, dims = [], []
    for i, z in enumerate(z_true):
        points.append(surface_points(basis, z, 400, seed=100 + i))
        v, _ = field_mesh(basis.field(z), basis.grid)
        h, w, l = -v[:, 1].min(), 2 * np.abs(v[:, 2]).max(), 2 * np.abs(v[:, 0]).max()
        shrink = 0.75 if i >= 4 else 1.0
        dims.append([h * shrink + 0.05, w + 0.05, l * shrink + 0.05])
    weights = FitWeights(10.0 / 3.0, 1.0, 1e-6)  # a weak prior: the points decide
    problem = ShapeFitProblem(basis, K, points, np.array(dims), weights)
    sel = np.arange(len(points))
    res = least_squares_batched(lambda z, idx: problem.compressed(z, sel[idx]), np.zeros((len(sel), K)),
                                max_iterations=200)
    return problem, points, z_true, res


def test_batched_compressed_solve_reaches_scipys_minimum_on_full_residuals(fits) -> None:
    problem, points, _, res = fits
    assert np.all(res.usable)
    batched = problem.terms(res.x)["total"]
    np.testing.assert_allclose(0.5 * batched, res.final_cost, rtol=1e-9)
    for b in range(problem.n):
        x_s, cost_s = solve_scipy(problem.full_residuals(b, points[b]), np.zeros(K))
        r_f, _ = problem.full_residuals(b, points[b])(res.x[b])
        cost_b = 0.5 * float(r_f @ r_f)
        assert cost_b <= cost_s * (1 + 1e-6) + 1e-12, (b, cost_b, cost_s)
        # The objective is convex (quadratic + convex hinge + quadratic): one minimum, same place.
        np.testing.assert_allclose(res.x[b], x_s, atol=1e-3 * float(np.linalg.norm(x_s)) + 1e-6)


def test_weak_prior_recovers_the_true_shape(fits) -> None:
    problem, points, z_true, res = fits
    sigma, basis = problem.sigma, problem.basis
    for b in range(4):  # the instances whose box holds the whole shape
        # The main components are pinned down by the surface; the last ones (sigma < 1 voxel of
        # change over the whole grid) barely move it, so they are judged through the surface.
        err = np.abs(res.x[b] - z_true[b]) / sigma
        assert err[:3].max() < 0.1, (b, res.x[b], z_true[b])
        assert np.abs(res.x[b] - z_true[b]).max() < 0.05 * sigma[0]
        axes = tuple(basis.grid.axis_centres(a) for a in range(3))
        at = RegularGridInterpolator(axes, basis.field(res.x[b]) / basis.grid.voxel_size)(points[b])
        assert np.sqrt(np.mean(at**2)) < 0.05  # the points lie on the fitted surface (voxel units)
        assert problem.terms(res.x[b:b + 1], np.array([b]))["l_dim"][0] < 1e-6
    for b in (4, 5):  # boxes that cut into the shape: the fit gives way, the hinge pays
        assert np.abs(res.x[b] - z_true[b]).max() > 0.05 * sigma[0]


def test_no_voxel_beyond_the_reach_set_is_inside_after_normal_fits(fits) -> None:
    problem, _, _, res = fits
    assert np.all(problem.outside_reach_violation(res.x) == 0.0)
    # Beyond the basis's reach the check does fire: a shape scaled far out of its range.
    far = np.tile(40 * problem.sigma, (problem.n, 1))
    assert min(problem.outside_reach_violation(far).min(), problem.outside_reach_violation(-far).min()) < 0


def test_bad_arguments_raise(basis: ShapeBasis) -> None:
    with pytest.raises(ValueError, match="k must be in"):
        ShapeFitProblem(basis, basis.n_components + 1, [np.zeros((0, 3))], np.ones((1, 3)), PAPER)
    with pytest.raises(ValueError, match="point sets for"):
        ShapeFitProblem(basis, K, [np.zeros((0, 3))] * 2, np.ones((1, 3)), PAPER)
    with pytest.raises(ValueError, match="weights must be >= 0"):
        FitWeights(-1.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def size_prior_set(basis: ShapeBasis, problem_set):
    """The problem set's instances under a size-conditioned prior (a random full-covariance one:
    the objective must not rely on its being diagonal)."""
    _, points, dims, zs = problem_set
    rng = np.random.default_rng(21)
    a = rng.normal(size=(K, K))
    root = np.linalg.qr(a)[1] / basis.sigma[:K].mean()
    prior = SizePrior(dims_mean=dims.mean(axis=0), coeffs_mean=0.1 * basis.sigma[:K],
                      regression=rng.normal(size=(3, K)) * basis.sigma[:K], root=root)
    problem = ShapeFitProblem(basis, K, points, dims, PAPER, reach_sigmas=6.0, prior=prior)
    return problem, points, dims, zs, prior


def test_size_prior_objective_compressed_terms_and_start(size_prior_set) -> None:
    problem, points, dims, zs, prior = size_prior_set
    np.testing.assert_allclose(problem.start(), prior.mean(dims), rtol=0, atol=0)
    for z in zs:
        terms = problem.terms(np.tile(z, (problem.n, 1)))
        for b in range(problem.n):
            # L_z by hand: the squared Mahalanobis distance to the box's mean under C = (R^T R)^-1.
            dz = z - (prior.coeffs_mean + (dims[b] - prior.dims_mean) @ prior.regression)
            _close(terms["l_z"][b], dz @ (prior.root.T @ prior.root) @ dz, rtol=1e-9)
            ref = brute_terms(problem.basis, z, points[b], dims[b])
            _close(terms["l_pc"][b], ref["l_pc"], rtol=1e-8)
            _, (r_f, _) = assert_compressed_is_full(problem, b, points[b], z)
            _close(terms["total"][b], r_f @ r_f)


def solve_against_scipy(problem: ShapeFitProblem, points: list[np.ndarray]):
    """The batched solve from the problem's start; asserts it reaches scipy's minimum on the full
    residuals (from the same start) or lower, for every instance."""
    z0 = problem.start()
    idx = np.arange(problem.n)
    res = least_squares_batched(lambda z, i: problem.compressed(z, idx[i]), z0, max_iterations=200)
    assert np.all(res.usable)
    for b in range(problem.n):
        _, cost_s = solve_scipy(problem.full_residuals(b, points[b]), z0[b])
        r_f, _ = problem.full_residuals(b, points[b])(res.x[b])
        assert 0.5 * float(r_f @ r_f) <= cost_s * (1 + 1e-6) + 1e-12
    return res


def test_size_prior_batched_solve_reaches_scipys_minimum(size_prior_set) -> None:
    problem, points, _, _, _ = size_prior_set
    solve_against_scipy(problem, points)


def test_size_prior_must_match_k(basis: ShapeBasis, size_prior_set) -> None:
    _, points, dims, _, prior = size_prior_set
    with pytest.raises(ValueError, match="size prior has 5 coefficients, the fit 4"):
        ShapeFitProblem(basis, K - 1, points, dims, PAPER, prior=prior)


@pytest.fixture(scope="module")
def free_space_set(basis: ShapeBasis, problem_set):
    """The problem set's instances with free-space samples: instance 0 has samples spread over its
    whole box (many inside a shape near the mean), 1 a few, 2 (no points) some, 3 none."""
    _, points, dims, zs = problem_set
    rng = np.random.default_rng(31)

    def in_box(d: np.ndarray, n: int) -> np.ndarray:
        h, w, l = d
        return rng.uniform([-l / 2, -h, -w / 2], [l / 2, 0.0, w / 2], size=(n, 3))

    free = [in_box(dims[0], 400), in_box(dims[1], 7), in_box(dims[2], 60), np.zeros((0, 3))]
    weights = FitWeights(10.0 / 3.0, 1.0, 1.0, 0.5)
    problem = ShapeFitProblem(basis, K, points, dims, weights, reach_sigmas=6.0, free_points=free)
    return problem, points, dims, zs, free


def test_free_space_term_compressed_and_brute_force(free_space_set) -> None:
    """L_free is the hinge min(phi, 0)^2 summed over the samples, phi from scipy's trilinear
    interpolation of the field; the compressed rows still equal the full ones with it."""
    problem, points, dims, zs, free = free_space_set
    grid = problem.basis.grid
    axes = tuple(grid.axis_centres(a) for a in range(3))
    active_seen = 0
    for z in zs:
        terms = problem.terms(np.tile(z, (problem.n, 1)))
        phi = RegularGridInterpolator(axes, problem.basis.field(z) / grid.voxel_size, method="linear")
        for b in range(problem.n):
            at = phi(free[b]) if len(free[b]) else np.zeros(0)
            _close(terms["l_free"][b], np.sum(np.minimum(at, 0.0) ** 2), rtol=1e-8)
            active_seen = max(active_seen, int(np.sum(at < 0)))
            ref = brute_terms(problem.basis, z, points[b], dims[b])
            w = problem.weights
            _close(terms["total"][b], w.w_pc * ref["l_pc"] + w.w_dim * ref["l_dim"] + w.w_z * ref["l_z"]
                   + w.w_free * terms["l_free"][b], rtol=1e-8)
            _, (r_f, _) = assert_compressed_is_full(problem, b, points[b], z)
            assert len(r_f) == len(problem.full_residuals(b, points[b])(np.zeros(K))[0])
            _close(terms["total"][b], r_f @ r_f)
    assert active_seen > 50  # the hinge really was exercised
    # Off (w_free = 0): the samples change nothing.
    off = ShapeFitProblem(problem.basis, K, points, dims, FitWeights(10.0 / 3.0, 1.0, 1.0), free_points=free)
    plain = ShapeFitProblem(problem.basis, K, points, dims, FitWeights(10.0 / 3.0, 1.0, 1.0))
    z = np.stack(zs[1:1 + problem.n])
    np.testing.assert_array_equal(off.terms(z)["total"], plain.terms(z)["total"])


def test_free_space_batched_solve_reaches_scipys_minimum_and_empties_the_samples(free_space_set) -> None:
    problem, points, _, _, _ = free_space_set
    res = solve_against_scipy(problem, points)
    # The free space pushed the shape away: less of it inside the shape than at the start.
    before, after = problem.terms(problem.start())["l_free"], problem.terms(res.x)["l_free"]
    assert after[0] < 0.5 * before[0]


def test_bad_free_space_arguments_raise(basis: ShapeBasis) -> None:
    with pytest.raises(ValueError, match="free-space sets for"):
        ShapeFitProblem(basis, K, [np.zeros((0, 3))], np.ones((1, 3)), PAPER, free_points=[np.zeros((0, 3))] * 2)
    with pytest.raises(ValueError, match="free-space samples must be finite"):
        ShapeFitProblem(basis, K, [np.zeros((0, 3))], np.ones((1, 3)), PAPER, free_points=[np.full((2, 3), np.nan)])
    with pytest.raises(ValueError, match="weights must be >= 0"):
        FitWeights(1.0, 1.0, 1.0, -0.1)


# -- shapes moved within their boxes ---------------------------------------------------------------
SHIFT_SIGMA = np.array([0.3, 0.0, 0.1])  # along x and z; y (height) fixed


def brute_shifted(problem: ShapeFitProblem, b: int, z: np.ndarray, points: np.ndarray, free: np.ndarray,
                  shift: np.ndarray) -> dict[str, float]:
    """The objective with instance b's shape moved by ``shift`` in its box, by brute force: scipy's
    interpolation of the field at the points and samples moved by -shift, the hinge over every
    voxel whose centre, moved by +shift, lies outside the box, the shift prior by hand."""
    basis, grid, w = problem.basis, problem.basis.grid, problem.weights
    phi = basis.field(z) / grid.voxel_size
    interp = RegularGridInterpolator(tuple(grid.axis_centres(a) for a in range(3)), phi, method="linear")
    l_pc = float(np.mean(interp(points - shift) ** 2)) if len(points) else 0.0
    l_free = float(np.sum(np.minimum(interp(free - shift), 0.0) ** 2)) if len(free) else 0.0
    h, wd, l = problem.dims[b]
    c = grid.points() + shift
    inside = (np.abs(c[:, 0]) <= l / 2) & (np.abs(c[:, 2]) <= wd / 2) & (c[:, 1] >= -h) & (c[:, 1] <= 0)
    l_dim = float(np.sum(np.minimum(phi.reshape(-1)[~inside], 0.0) ** 2))
    l_z = float(np.sum((z / basis.sigma[:len(z)]) ** 2))
    on = SHIFT_SIGMA > 0
    l_shift = float(np.sum((shift[on] / SHIFT_SIGMA[on]) ** 2))
    return {"l_pc": l_pc, "l_dim": l_dim, "l_z": l_z, "l_free": l_free, "l_shift": l_shift,
            "total": w.w_pc * l_pc + w.w_dim * l_dim + w.w_z * l_z + w.w_free * l_free + l_shift}


@pytest.fixture(scope="module")
def shift_set(free_space_set):
    """The free-space set with every shape moved in its box (instance 1's box is smaller than its
    shapes: many hinge voxels, which the shift moves in and out of the box)."""
    problem, points, dims, zs, free = free_space_set
    shifts = np.array([[0.12, 0.0, -0.05], [-0.2, 0.0, 0.03], [0.05, 0.0, 0.0], [0.0, 0.0, 0.08]])
    moved = ShapeFitProblem(problem.basis, K, points, dims, problem.weights, free_points=free, shifts=shifts,
                            shift_sigma=SHIFT_SIGMA)
    return moved, points, zs, free, shifts


def test_shifted_terms_match_a_brute_force_evaluation_and_compressed_is_full(shift_set) -> None:
    problem, points, zs, free, shifts = shift_set
    for z in zs:
        terms = problem.terms(np.tile(z, (problem.n, 1)))
        for b in range(problem.n):
            ref = brute_shifted(problem, b, z, points[b], free[b], shifts[b])
            for key, value in ref.items():
                _close(terms[key][b], value, rtol=1e-8)
            (r_c, _), (r_f, _) = assert_compressed_is_full(problem, b, points[b], z)
            assert r_c.shape == (3 * K + 3,)  # one more row: sqrt(L_shift)
            _close(terms["total"][b], r_f @ r_f)
    # The shift matters: the same z scores differently than centred.
    centred = ShapeFitProblem(problem.basis, K, points, problem.dims, problem.weights, free_points=free)
    z = np.stack(zs[1:1 + problem.n])
    assert np.all(np.abs(problem.terms(z)["total"] - centred.terms(z)["total"]) > 1e-6)


def test_shifted_batched_solve_reaches_scipys_minimum(shift_set) -> None:
    problem, points, _, _, _ = shift_set
    solve_against_scipy(problem, points)


def test_shift_fit_recovers_a_known_offset_and_matches_scipy(basis: ShapeBasis) -> None:
    """Points on a known shape moved by a known offset in a roomy box: shift_fit at that shape
    finds the offset (y stays fixed), and its cost (points, free-space hinge, prior; L_dim is not
    part of the step) is scipy's minimum of the same residuals or lower."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(5)
    zs = [rng.normal(size=K) * basis.sigma[:K] * 0.5 for _ in range(3)]
    truth = np.array([[0.17, 0.0, -0.06], [-0.11, 0.0, 0.04], [0.0, 0.0, 0.0]])
    points = [surface_points(basis, z, 400, seed=20 + i) + s for i, (z, s) in enumerate(zip(zs, truth))]
    grid = basis.grid
    free = []
    for z, s in zip(zs, truth):  # samples of the box outside the true shape: free space
        q = rng.uniform([-2.6, -1.9, -1.0], [2.6, 0.0, 1.0], size=(600, 3))
        interp = RegularGridInterpolator(tuple(grid.axis_centres(a) for a in range(3)), basis.field(z), method="linear")
        free.append(q[interp(q - s) > 0.05])
    weights = FitWeights(10.0 / 3.0, 1.0, 1.0, 0.2)
    sigma = np.array([1.0, 0.0, 1.0])  # a weak prior: the points decide
    problem = ShapeFitProblem(basis, K, points, np.array([[2.0, 2.2, 5.6]] * 3), weights, free_points=free,
                              shift_sigma=sigma)
    z = np.stack(zs)
    shifts, res = problem.shift_fit(z, tolerance=1e-10)
    assert np.all(res.usable) and np.all(shifts[:, 1] == 0)
    np.testing.assert_allclose(shifts, truth, atol=0.01)
    for b in range(problem.n):
        interp = RegularGridInterpolator(tuple(grid.axis_centres(a) for a in range(3)),
                                         basis.field(z[b]) / grid.voxel_size, method="linear")

        def residuals(x: np.ndarray) -> np.ndarray:
            s = np.array([x[0], 0.0, x[1]])
            return np.concatenate([np.sqrt(weights.w_pc / len(points[b])) * interp(points[b] - s),
                                   np.sqrt(weights.w_free) * np.minimum(interp(free[b] - s), 0.0), x / sigma[[0, 2]]])

        ref = least_squares(residuals, np.zeros(2), method="lm", xtol=1e-12, ftol=1e-12)
        ours = 0.5 * np.sum(residuals(shifts[b, [0, 2]]) ** 2)
        _close(ours, res.final_cost[b], rtol=1e-9)
        assert ours <= ref.cost * (1 + 1e-6) + 1e-12


def test_bad_shift_arguments_raise(basis: ShapeBasis) -> None:
    one = ([np.zeros((0, 3))], np.ones((1, 3)), PAPER)
    with pytest.raises(ValueError, match="need a shift_sigma"):
        ShapeFitProblem(basis, K, *one, shifts=[[0.1, 0.0, 0.0]])
    with pytest.raises(ValueError, match="shift_sigma must be three standard deviations"):
        ShapeFitProblem(basis, K, *one, shift_sigma=[0.1, -0.1, 0.1])
    with pytest.raises(ValueError, match="shift_sigma must be three standard deviations"):
        ShapeFitProblem(basis, K, *one, shift_sigma=[0.1, 0.1])
    with pytest.raises(ValueError, match="zero along the axes whose shift_sigma is 0"):
        ShapeFitProblem(basis, K, *one, shifts=[[0.0, 0.1, 0.0]], shift_sigma=SHIFT_SIGMA)
    with pytest.raises(ValueError, match=r"shifts must be \(1, 3\) finite"):
        ShapeFitProblem(basis, K, *one, shifts=[[np.nan, 0.0, 0.0]], shift_sigma=SHIFT_SIGMA)
    with pytest.raises(ValueError, match="shift_fit needs a shift_sigma"):
        ShapeFitProblem(basis, K, *one).shift_fit(np.zeros((1, K)))


def test_moved_equals_a_new_problem_at_those_shifts(basis: ShapeBasis, size_prior_set, free_space_set) -> None:
    """``moved`` (a subset at new shifts, the basis's work kept) is the problem built afresh from
    the same points, samples, boxes and prior at those shifts, also when chained."""
    _, points, dims, zs, prior = size_prior_set
    free = free_space_set[4]
    weights = FitWeights(10.0 / 3.0, 1.0, 1.0, 0.5)

    def fresh(idx: list[int], shifts: np.ndarray) -> ShapeFitProblem:
        return ShapeFitProblem(basis, K, [points[b] for b in idx], dims[idx], weights, prior=prior,
                               free_points=[free[b] for b in idx], shifts=shifts, shift_sigma=SHIFT_SIGMA)

    base = fresh([0, 1, 2, 3], np.zeros((4, 3)))
    first = base.moved(np.array([3, 0, 1]), np.array([[0.1, 0.0, 0.02], [-0.05, 0.0, 0.0], [0.2, 0.0, -0.04]]))
    second = first.moved(np.array([2, 0]), np.array([[0.15, 0.0, -0.01], [0.0, 0.0, 0.05]]))
    for got, idx, shifts in ((first, [3, 0, 1], first.shifts), (second, [1, 3], second.shifts)):
        want = fresh(idx, shifts)
        z = np.stack(zs[1:1 + len(idx)])
        for key, value in want.terms(z).items():
            np.testing.assert_array_equal(got.terms(z)[key], value)
        r_got, j_got = got.compressed(z, np.arange(len(idx)))
        r_want, j_want = want.compressed(z, np.arange(len(idx)))
        _close(np.einsum("bi,bi->b", r_got, r_got), np.einsum("bi,bi->b", r_want, r_want))
        _close(np.einsum("bik,bil->bkl", j_got, j_got), np.einsum("bik,bil->bkl", j_want, j_want))
    np.testing.assert_array_equal(second.prior_mean, prior.mean(dims[[1, 3]]))
