"""The PCA shape space against an independent eigen-decomposition, and its file round trip."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shape_prior.grid import VoxelGrid
from shape_prior.pca import ShapeBasis, fit_pca

GRID = VoxelGrid((6, 5, 4), 0.5, (-1.5, -2.0, -1.0))


def fields(m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Low-rank plus noise, like shape fields: a few modes dominate.
    modes = rng.normal(size=(3, GRID.size))
    return rng.normal(size=(m, 3)) * [3.0, 1.5, 0.5] @ modes + 0.01 * rng.normal(size=(m, GRID.size)) + 2.0


def test_matches_the_covariance_eigen_decomposition() -> None:
    x = fields(12)
    basis = fit_pca(x, GRID, [f"m{i}" for i in range(12)])
    assert basis.n_components == 11
    centred = x - x.mean(axis=0)
    evals, evecs = np.linalg.eigh(centred @ centred.T / (len(x) - 1))  # the Gram matrix: same spectrum
    evals = evals[::-1][:11]
    assert np.allclose(basis.sigma**2, evals, rtol=1e-8)
    assert np.allclose(basis.explained_variance_ratio, evals / np.trace(np.cov(x.T)), rtol=1e-6)
    comps = basis.components.astype(np.float64)
    assert np.allclose(comps @ comps.T, np.eye(11), atol=1e-5)
    # Components are eigenvectors of the covariance.
    cov_c = (centred.T @ (centred @ comps[:3].T)) / (len(x) - 1)
    assert np.allclose(cov_c, comps[:3].T * evals[:3], rtol=1e-4, atol=1e-4 * evals[0])


def test_all_components_reconstruct_training_shapes_and_sigma_is_the_coefficient_spread() -> None:
    x = fields(9)
    basis = fit_pca(x, GRID, [str(i) for i in range(9)])
    z = basis.project(x, basis.n_components)
    assert np.allclose(basis.field(z).reshape(9, -1), x, atol=1e-4)
    assert np.allclose(z.std(axis=0, ddof=1), basis.sigma, rtol=1e-4)
    assert np.allclose(z.mean(axis=0), 0, atol=1e-4)
    assert basis.field(np.zeros(2)).shape == GRID.shape
    with pytest.raises(ValueError):
        basis.field(np.zeros(20))


def test_deterministic_signs_and_round_trip(tmp_path: Path) -> None:
    x = fields(8)
    a = fit_pca(x, GRID, list("abcdefgh"), truncation=0.5)
    b = fit_pca(x[::-1], GRID, list("hgfedcba"), truncation=0.5)  # same data, other order
    assert np.allclose(a.components, b.components, atol=1e-5)
    big = np.argmax(np.abs(a.components), axis=1)
    assert np.all(a.components[np.arange(len(big)), big] > 0)
    a.save(tmp_path / "basis.npz")
    c = ShapeBasis.load(tmp_path / "basis.npz")
    assert c.grid == GRID and c.model_ids == a.model_ids and c.truncation == 0.5
    assert np.array_equal(c.components, a.components) and np.array_equal(c.sigma, a.sigma)
    a.save(tmp_path / "again.npz")
    assert (tmp_path / "basis.npz").read_bytes() == (tmp_path / "again.npz").read_bytes()  # byte-stable
    assert c.reference_dims is None and not c.canonical
    d = fit_pca(x, GRID, list("abcdefgh"), reference_dims=(1.5, 1.6, 3.9), canonical=True)
    d.save(tmp_path / "canonical.npz")
    e = ShapeBasis.load(tmp_path / "canonical.npz")
    assert e.reference_dims == (1.5, 1.6, 3.9) and e.canonical


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        fit_pca(fields(1), GRID, ["a"])
    with pytest.raises(ValueError, match="voxels"):
        fit_pca(np.zeros((3, 10)), GRID, ["a", "b", "c"])
    with pytest.raises(ValueError, match="model ids"):
        fit_pca(fields(3), GRID, ["a"])


def _sized_fields(m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fields whose first modes move with a box (h, w, l) drawn per shape, plus free modes."""
    rng = np.random.default_rng(seed)
    dims = np.c_[rng.normal(1.5, 0.1, m), rng.normal(1.7, 0.1, m), rng.normal(4.2, 0.4, m)]
    modes = rng.normal(size=(4, GRID.size))
    amp = np.c_[(dims - dims.mean(axis=0)) @ [[3.0, 0.2], [0.5, 2.0], [4.0, -1.0]], rng.normal(size=(m, 2))]
    return amp @ modes + 0.01 * rng.normal(size=(m, GRID.size)) + 2.0, dims


def test_size_prior_is_the_conditional_gaussian_of_the_coefficients() -> None:
    """z | d of the joint Gaussian over the training shapes, recomputed from np.cov with the
    textbook formulas (mean S_zd S_dd^-1 (d - mu_d), covariance S_zz - S_zd S_dd^-1 S_dz)."""
    x, dims = _sized_fields(40)
    basis = fit_pca(x, GRID, [f"m{i}" for i in range(40)], model_dims=dims)
    np.testing.assert_allclose(basis.model_coeffs, basis.project(x, basis.n_components), atol=1e-4)
    k = 4
    prior = basis.size_prior(k)
    joint = np.cov(np.c_[basis.model_coeffs[:, :k], dims].T)
    s_zz, s_zd, s_dd = joint[:k, :k], joint[:k, k:], joint[k:, k:]
    d = np.array([[1.6, 1.8, 4.9], [1.4, 1.6, 3.6]])
    expect_mean = (d - dims.mean(axis=0)) @ np.linalg.solve(s_dd, s_zd.T)
    np.testing.assert_allclose(prior.mean(d), expect_mean, rtol=1e-8, atol=1e-8)
    cond = s_zz - s_zd @ np.linalg.solve(s_dd, s_zd.T)
    cov = np.linalg.inv(prior.root.T @ prior.root)
    np.testing.assert_allclose(cov, cond + prior.FLOOR * np.diag(np.diag(s_zz)), rtol=1e-6, atol=1e-9)
    assert np.allclose(prior.root, np.triu(prior.root))
    # The box explains most of the size-driven first components, little of the free ones.
    explained = 1 - np.diag(cond) / np.diag(s_zz)
    assert explained[0] > 0.9 and explained.min() < 0.2
    # A label = the car's box + margin + noise: conditioned on it, S_dd gains the noise's variance
    # and the boxes' mean moves by the margin, so the prior is weaker and centred on smaller cars.
    noise, margin = np.array([0.05, 0.1, 0.2]), np.array([0.02, 0.05, 0.1])
    labelled = basis.size_prior(k, tuple(noise), tuple(margin))
    s_obs = s_dd + np.diag(noise**2)
    np.testing.assert_allclose(labelled.mean(d), (d - dims.mean(axis=0) - margin) @ np.linalg.solve(s_obs, s_zd.T),
                               rtol=1e-8, atol=1e-8)
    cond_noisy = s_zz - s_zd @ np.linalg.solve(s_obs, s_zd.T)
    np.testing.assert_allclose(np.linalg.inv(labelled.root.T @ labelled.root),
                               cond_noisy + prior.FLOOR * np.diag(np.diag(s_zz)), rtol=1e-6, atol=1e-9)
    assert np.all(np.diag(cond_noisy) >= np.diag(cond) - 1e-12)
    with pytest.raises(ValueError, match="box_noise"):
        basis.size_prior(k, (0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="box_margin"):
        basis.size_prior(k, (0.1, 0.1, 0.1), (0.0, np.nan, 0.0))


def test_size_prior_of_equal_boxes_is_the_pca_prior_and_needs_the_boxes(tmp_path: Path) -> None:
    x, _ = _sized_fields(12)
    same = np.tile([1.5, 1.6, 3.9], (12, 1))  # a canonical basis: every model scaled to one box
    basis = fit_pca(x, GRID, [f"m{i}" for i in range(12)], model_dims=same)
    prior = basis.size_prior(3)
    np.testing.assert_allclose(prior.mean([[1.4, 1.9, 5.0]]), 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.inv(prior.root.T @ prior.root),
                               np.diag(basis.sigma[:3] ** 2) * (1 + prior.FLOOR), rtol=1e-6, atol=1e-9)
    basis.save(tmp_path / "b.npz")
    loaded = ShapeBasis.load(tmp_path / "b.npz")
    assert np.array_equal(loaded.model_dims, same) and np.array_equal(loaded.model_coeffs, basis.model_coeffs)
    with pytest.raises(ValueError, match="does not record its models' boxes"):
        fit_pca(x, GRID, [f"m{i}" for i in range(12)]).size_prior(3)
    with pytest.raises(ValueError, match="k must be"):
        basis.size_prior(0)
    with pytest.raises(ValueError, match="model_dims"):
        fit_pca(x, GRID, [f"m{i}" for i in range(12)], model_dims=same[:5])
    bad = same.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="model_dims"):
        fit_pca(x, GRID, [f"m{i}" for i in range(12)], model_dims=bad)
