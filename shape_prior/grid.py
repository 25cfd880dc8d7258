"""The voxel grid every shape field lives on (DESIGN.md §4).

Object frame: x along the car's length (front at +x), y down, z across, origin at the bottom centre of
the 3D box, so a car of height h occupies y in [-h, 0]. The grid is metric: shapes are never rescaled
to their box. Samples sit at voxel centres; a field is an array of shape ``grid.shape`` indexed
``[ix, iy, iz]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of cubic voxels: ``shape`` voxels of ``voxel_size`` metres from ``lower``."""

    shape: tuple[int, int, int]
    voxel_size: float
    lower: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or min(self.shape) < 2:
            raise ValueError(f"grid shape must be three sizes >= 2, got {self.shape}")
        if not (self.voxel_size > 0 and np.isfinite(self.voxel_size)):
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if len(self.lower) != 3 or not np.all(np.isfinite(self.lower)):
            raise ValueError(f"lower corner must be three finite numbers, got {self.lower}")
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "lower", tuple(float(v) for v in self.lower))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))

    @classmethod
    def engelmann(cls) -> "VoxelGrid":
        """The paper's grid: 60x40x60 voxels of 0.1 m, x in [-3, 3], y in [-3, 1], z in [-3, 3]."""
        return cls(shape=(60, 40, 60), voxel_size=0.1, lower=(-3.0, -3.0, -3.0))

    @classmethod
    def from_bounds(cls, lower: tuple[float, float, float], upper: tuple[float, float, float],
                    voxel_size: float) -> "VoxelGrid":
        """The grid covering the box [lower, upper] with voxels of ``voxel_size`` (sizes must divide)."""
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        n = (hi - lo) / voxel_size
        if np.any(np.abs(n - np.round(n)) > 1e-6):
            raise ValueError(f"extent {tuple(hi - lo)} is not a whole number of {voxel_size} m voxels")
        return cls(shape=tuple(int(round(v)) for v in n), voxel_size=voxel_size, lower=tuple(lo))

    @property
    def upper(self) -> tuple[float, float, float]:
        return tuple(lo + n * self.voxel_size for lo, n in zip(self.lower, self.shape))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def axis_centres(self, axis: int) -> np.ndarray:
        return self.lower[axis] + (np.arange(self.shape[axis]) + 0.5) * self.voxel_size

    def centres(self) -> np.ndarray:
        """Voxel centres, shape ``(*shape, 3)`` (float64)."""
        axes = [self.axis_centres(a) for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def points(self) -> np.ndarray:
        """Voxel centres as (N, 3) in C order, matching ``field.reshape(-1)``."""
        return self.centres().reshape(-1, 3)

    def to_voxel_coords(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel coordinates: voxel (i, j, k)'s centre maps to (i, j, k)."""
        return (np.asarray(points, float) - np.asarray(self.lower)) / self.voxel_size - 0.5

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Points within the span of the voxel centres (where trilinear sampling needs no clamping)."""
        c = self.to_voxel_coords(points)
        return np.all((c >= 0) & (c <= np.asarray(self.shape) - 1), axis=-1)

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "voxel_size": self.voxel_size, "lower": list(self.lower)}

    @classmethod
    def from_dict(cls, d: dict) -> "VoxelGrid":
        return cls(shape=tuple(d["shape"]), voxel_size=float(d["voxel_size"]), lower=tuple(d["lower"]))
