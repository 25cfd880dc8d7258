"""The PCA shape space over signed-distance volumes (Engelmann et al. 2016, as Disp R-CNN uses it).

A shape is ``mean + sum_k z_k * components[k]`` with orthonormal components; ``sigma[k]`` is the
standard deviation of the training shapes along component k, which the fitting objective's prior
term ``L_z = sum_k (z_k / sigma_k)^2`` uses. All components are kept; how many a fit uses (K) is the
caller's choice.

``reference_dims`` (h, w, l) is the box the basis's shapes are sized for: the library's mean car,
to which every model was scaled before its field when the basis is canonical (size then comes from
each instance's box at fit time, not from the components), or the mean of the models' native boxes
otherwise. None for a basis built without a library (tests).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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

    def save(self, path: Path) -> None:
        from pipeline.arrays import save_npz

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
                       canonical=bool(z["canonical"]) if "canonical" in z else False)


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, mtime_ns: int) -> ShapeBasis:
    return ShapeBasis.load(Path(path))


def fit_pca(fields: np.ndarray, grid: VoxelGrid, model_ids: list[str] | tuple[str, ...],
            truncation: float | None = None, reference_dims: tuple[float, float, float] | None = None,
            canonical: bool = False) -> ShapeBasis:
    """PCA of M volumes (M, N) or (M, *grid.shape): all M - 1 non-trivial components.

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
    )
