"""The PCA shape space over signed-distance volumes (Engelmann et al. 2016, as Disp R-CNN uses it).

A shape is ``mean + sum_k z_k * components[k]`` with orthonormal components; ``sigma[k]`` is the
standard deviation of the training shapes along component k, which the fitting objective's prior
term ``L_z = sum_k (z_k / sigma_k)^2`` uses. All components are kept; how many a fit uses (K) is the
caller's choice.

``reference_dims`` (h, w, l) is the box the basis's shapes are sized for: the library's mean car,
to which every model was scaled before its field when the basis is canonical (size then comes from
each instance's box at fit time, not from the components), or the mean of the models' native boxes
otherwise. None for a basis built without a library (tests).

``model_dims`` (M, 3) and ``model_coeffs`` (M, C) are the training shapes' boxes (h, w, l, as the
basis saw them) and coefficients; ``size_prior(k)`` turns them into the prior of z given a box
(``SizePrior``), which a metric basis needs: its first components are mostly size.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fileio.arrays import save_npz
from shape_prior.grid import VoxelGrid

FORMAT = "disprcnn-shape-basis/1"


@dataclass(frozen=True)
class ShapeBasis:
    grid: VoxelGrid
    mean: np.ndarray  # (N,) float32, N = grid.size, C order
    components: np.ndarray  # (C, N) float32, orthonormal rows
    sigma: np.ndarray  # (C,) float64: standard deviation of the training shapes' coefficients
    explained_variance_ratio: np.ndarray  # (C,)
    model_ids: tuple[str, ...]  # the shapes it was built from
    truncation: float | None  # the SDF clamp the fields were built with (None: plain SDF)
    reference_dims: tuple[float, float, float] | None = None  # (h, w, l) metres, see the module doc
    canonical: bool = False  # every model was scaled to reference_dims before its field
    model_dims: np.ndarray | None = None  # (M, 3) float64: each training shape's (h, w, l), metres
    model_coeffs: np.ndarray | None = None  # (M, C) float64: each training shape's coefficients

    @property
    def n_components(self) -> int:
        return len(self.sigma)

    def field(self, coeffs: np.ndarray) -> np.ndarray:
        """Volumes (..., *grid.shape) for coefficients (..., K), K <= n_components."""
        z = np.asarray(coeffs, dtype=np.float64)
        k = z.shape[-1]
        if k > self.n_components:
            raise ValueError(f"{k} coefficients given but the basis has {self.n_components} components")
        flat = self._mean64 + z @ self._components64[:k]
        return flat.reshape(*z.shape[:-1], *self.grid.shape)

    @functools.cached_property
    def _mean64(self) -> np.ndarray:
        return self.mean.astype(np.float64)

    @functools.cached_property
    def _components64(self) -> np.ndarray:
        return self.components.astype(np.float64)

    def project(self, fields: np.ndarray, k: int) -> np.ndarray:
        """Least-squares coefficients (M, k) of volumes (M, N) or (M, *grid.shape)."""
        f = np.asarray(fields, dtype=np.float64).reshape(len(fields), -1)
        return (f - self._mean64) @ self._components64[:k].T

    def size_prior(self, k: int, box_noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   box_margin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> "SizePrior":
        """The Gaussian prior of the first k coefficients given a labelled box (see ``SizePrior``)."""
        if self.model_dims is None or self.model_coeffs is None:
            raise ValueError("this shape basis does not record its models' boxes and coefficients "
                             "(built by an older shape-basis, or without a library): no size prior")
        if not 1 <= k <= self.n_components:
            raise ValueError(f"k must be in [1, {self.n_components}], got {k}")
        return SizePrior.fit(self.model_coeffs[:, :k], self.model_dims, box_noise, box_margin)

    def save(self, path: Path) -> None:
        extra = {}
        if self.model_dims is not None and self.model_coeffs is not None:
            extra = {"model_dims": np.asarray(self.model_dims, np.float64),
                     "model_coeffs": np.asarray(self.model_coeffs, np.float64)}
        save_npz(
            path,
            format=np.array(FORMAT),
            grid_shape=np.asarray(self.grid.shape, np.int64),
            grid_voxel_size=np.float64(self.grid.voxel_size),
            grid_lower=np.asarray(self.grid.lower, np.float64),
            mean=self.mean.astype(np.float32),
            components=self.components.astype(np.float32),
            sigma=self.sigma.astype(np.float64),
            explained_variance_ratio=self.explained_variance_ratio.astype(np.float64),
            model_ids=np.asarray(self.model_ids, dtype=str),
            truncation=np.float64(np.nan if self.truncation is None else self.truncation),
            reference_dims=np.asarray(self.reference_dims if self.reference_dims is not None else [np.nan] * 3,
                                      np.float64),
            canonical=np.bool_(self.canonical),
            **extra,
        )

    @classmethod
    def load_cached(cls, path: Path) -> "ShapeBasis":
        """``load``, memoised per process on the file's path and modification time: per-item stages
        call it once per chunk, and a published basis never changes."""
        p = Path(path).resolve()
        return _load_cached(str(p), p.stat().st_mtime_ns)

    @classmethod
    def load(cls, path: Path) -> "ShapeBasis":
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != FORMAT:
                raise ValueError(f"{path}: not a shape basis written by this project (format {FORMAT})")
            grid = VoxelGrid(tuple(z["grid_shape"].tolist()), float(z["grid_voxel_size"]), tuple(z["grid_lower"].tolist()))
            trunc = float(z["truncation"])
            ref = z["reference_dims"] if "reference_dims" in z else np.full(3, np.nan)
            return cls(grid=grid, mean=z["mean"], components=z["components"], sigma=z["sigma"],
                       explained_variance_ratio=z["explained_variance_ratio"],
                       model_ids=tuple(z["model_ids"].tolist()), truncation=None if np.isnan(trunc) else trunc,
                       reference_dims=None if np.any(np.isnan(ref)) else tuple(float(v) for v in ref),
                       canonical=bool(z["canonical"]) if "canonical" in z else False,
                       model_dims=z["model_dims"] if "model_dims" in z else None,
                       model_coeffs=z["model_coeffs"] if "model_coeffs" in z else None)


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, mtime_ns: int) -> ShapeBasis:
    return ShapeBasis.load(Path(path))


def fit_pca(fields: np.ndarray, grid: VoxelGrid, model_ids: list[str] | tuple[str, ...],
            truncation: float | None = None, reference_dims: tuple[float, float, float] | None = None,
            canonical: bool = False, model_dims: np.ndarray | None = None) -> ShapeBasis:
    """PCA of M volumes (M, N) or (M, *grid.shape): all M - 1 non-trivial components.
    ``model_dims`` (M, 3), the shapes' (h, w, l), are kept with their coefficients for ``size_prior``.

    Component signs are fixed (the entry of largest magnitude is positive) so the same data always
    give the same basis, whatever the SVD routine returns.
    """
    x = np.asarray(fields, dtype=np.float64).reshape(len(fields), -1)
    m = len(x)
    if x.shape[1] != grid.size:
        raise ValueError(f"fields have {x.shape[1]} voxels but the grid has {grid.size}")
    if m < 2:
        raise ValueError(f"a PCA needs at least 2 shapes, got {m}")
    if len(model_ids) != m:
        raise ValueError(f"{len(model_ids)} model ids for {m} fields")
    if model_dims is not None:
        model_dims = np.asarray(model_dims, np.float64)
        if model_dims.shape != (m, 3) or not np.all(np.isfinite(model_dims)):
            raise ValueError(f"model_dims must be {m} finite (h, w, l) rows, got shape {model_dims.shape}")
    mean = x.mean(axis=0)
    centred = x - mean
    # M is small (hundreds) and N large: the SVD of the M x N matrix is cheap.
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    keep = min(m - 1, len(s))
    s, vt = s[:keep], vt[:keep]
    flip = np.sign(vt[np.arange(keep), np.argmax(np.abs(vt), axis=1)])
    vt = vt * flip[:, None]
    var = s**2 / (m - 1)
    total = float(np.sum(centred**2) / (m - 1))
    return ShapeBasis(
        grid=grid,
        mean=mean.astype(np.float32),
        components=vt.astype(np.float32),
        sigma=np.sqrt(var),
        explained_variance_ratio=var / total if total > 0 else np.zeros_like(var),
        model_ids=tuple(model_ids),
        truncation=truncation,
        reference_dims=None if reference_dims is None else tuple(float(v) for v in reference_dims),
        canonical=canonical,
        model_dims=model_dims,
        model_coeffs=None if model_dims is None else (centred @ vt.T),
    )


@dataclass(frozen=True)
class SizePrior:
    """The Gaussian prior of a shape's coefficients z (K) given its box d = (h, w, l).

    Over the training shapes, (z, d) jointly Gaussian gives z | d ~ N(coeffs_mean + regression^T
    (d - dims_mean), C) with C = S_zz - S_zd S_dd^-1 S_dz (sample covariances): the PCA prior L_z = sum (z_k /
    sigma_k)^2 with its mean moved to the shape the box predicts and its spread cut to what the box
    does not explain. ``root`` is upper-triangular with root^T root = C^-1, so the prior's residuals
    are root (z - mean(d)). A labelled box that is the car's own box up to noise (real labels:
    annotators' margins and errors) makes the prior weaker (``fit``'s ``box_noise``); the synthetic
    world's labels are exact. A small floor (``FLOOR`` times each marginal variance) keeps C
    invertible when K approaches the number of shapes. Boxes that do not vary (a canonical basis)
    give a zero regression and C = diag(sigma^2) (times 1 + FLOOR): the plain PCA prior.
    """

    dims_mean: np.ndarray  # (3,): the labelled boxes' mean
    coeffs_mean: np.ndarray  # (K,): zero for a PCA's own training shapes
    regression: np.ndarray  # (3, K)
    root: np.ndarray  # (K, K)

    FLOOR = 1e-3

    @classmethod
    def fit(cls, coeffs: np.ndarray, dims: np.ndarray, box_noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
            box_margin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> "SizePrior":
        """The prior from training shapes' coefficients (M, K) and boxes (M, 3). A labelled box is
        the car's own plus ``box_margin`` (h, w, l, metres: how much larger annotators draw it, on
        average) plus noise of standard deviation ``box_noise``: the prior is conditioned on the
        label, so the boxes' mean moves by the margin and S_dd becomes S_dd + diag(box_noise^2)."""
        z = np.asarray(coeffs, np.float64)
        d = np.asarray(dims, np.float64)
        if z.ndim != 2 or d.shape != (len(z), 3) or len(z) < 2:
            raise ValueError(f"need (M, K) coefficients and (M, 3) boxes, M >= 2; got {z.shape} and {d.shape}")
        noise, margin = np.asarray(box_noise, np.float64), np.asarray(box_margin, np.float64)
        if noise.shape != (3,) or not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError(f"box_noise must be three standard deviations >= 0 (h, w, l), got {box_noise}")
        if margin.shape != (3,) or not np.all(np.isfinite(margin)):
            raise ValueError(f"box_margin must be three finite lengths (h, w, l), got {box_margin}")
        dims_mean, coeffs_mean = d.mean(axis=0), z.mean(axis=0)
        dc, zc = d - dims_mean, z - coeffs_mean
        n = len(z) - 1
        s_zz, s_dz = zc.T @ zc / n, dc.T @ zc / n
        s_obs = dc.T @ dc / n + np.diag(noise**2)  # the labelled box's covariance
        # A box axis that neither varies nor is noisy (to a nanometre) explains nothing: left out.
        use = np.diag(s_obs) > 1e-18
        regression = np.zeros((3, z.shape[1]))
        if use.any():
            regression[use] = np.linalg.solve(s_obs[np.ix_(use, use)], s_dz[use])
        cov = s_zz - s_dz.T @ regression  # S_zz - S_zd S_obs^-1 S_dz
        cov = 0.5 * (cov + cov.T) + cls.FLOOR * np.diag(np.diag(s_zz) + 1e-12)
        lower = np.linalg.cholesky(np.linalg.inv(cov))
        return cls(dims_mean=dims_mean + margin, coeffs_mean=coeffs_mean, regression=regression, root=lower.T)

    @property
    def k(self) -> int:
        return self.regression.shape[1]

    @property
    def covariance(self) -> np.ndarray:
        """(K, K) C, the prior's covariance given a box."""
        return np.linalg.inv(self.root.T @ self.root)

    def mean(self, dims: np.ndarray) -> np.ndarray:
        """(B, K) the prior means of boxes (B, 3) as (h, w, l)."""
        return self.coeffs_mean + (np.asarray(dims, np.float64).reshape(-1, 3) - self.dims_mean) @ self.regression
