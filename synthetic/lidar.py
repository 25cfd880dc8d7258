"""Simulated 64-beam spinning LiDAR (KITTI's Velodyne HDL-64E), ray cast against a Scene.

Velodyne frame: x forward, y left, z up, origin at the sensor (KITTI mounts it 1.73 m above the
ground). ``T_velo_to_rect`` (4x4) maps velodyne points to the rect camera frame, so the sensor sits at
``T[:3, 3]`` in the rect frame and a velodyne direction ``d`` becomes ``T[:3, :3] @ d`` there.

One instantaneous revolution (no motion during the sweep): ``n_beams`` beams at evenly spaced
elevations, each fired at every azimuth step. A return gets Gaussian range noise along its ray,
may drop out (a base rate plus extra on dark, low-reflectance surfaces such as glass), and reports
the material's reflectance plus noise. Rays that hit nothing within ``max_range`` return nothing.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from synthetic.materials import MATERIALS
from synthetic.render import BaseRayCaster
from synthetic.scene import Scene

_LIDAR_REFLECTANCE = np.array([m.lidar_reflectance for m in MATERIALS])


@dataclass(frozen=True)
class LidarSpec:
    """Sensor model; defaults follow KITTI's HDL-64E (26.8 degree vertical field, 0.09 degree steps)."""

    n_beams: int = 64
    elevation_min_deg: float = -24.8
    elevation_max_deg: float = 2.0
    azimuth_step_deg: float = 0.09
    max_range: float = 120.0
    range_noise_sigma: float = 0.02
    dropout: float = 0.05
    dark_dropout: float = 0.5  # extra dropout at zero reflectance ...
    dark_threshold: float = 0.1  # ... fading linearly to none at this reflectance
    reflectance_noise_sigma: float = 0.03

    def __post_init__(self) -> None:
        if self.n_beams < 1 or self.azimuth_step_deg <= 0 or self.max_range <= 0:
            raise ValueError("n_beams, azimuth_step_deg and max_range must be positive")
        if not 0.0 <= self.dropout <= 1.0 or not 0.0 <= self.dark_dropout <= 1.0:
            raise ValueError("dropout probabilities must lie in [0, 1]")
        n = 360.0 / self.azimuth_step_deg
        if abs(n - round(n)) > 1e-6:
            raise ValueError("azimuth_step_deg must divide 360")

    @property
    def n_azimuth(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, ascending: beam b is ``elevations()[b]``."""
        return np.deg2rad(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.n_beams))

    def azimuths(self) -> np.ndarray:
        """Azimuths in radians, from +x (forward) towards +y (left), starting at 0."""
        return np.deg2rad(self.azimuth_step_deg) * np.arange(self.n_azimuth)

    def directions(self) -> np.ndarray:
        """Unit ray directions (n_beams * n_azimuth, 3) in the velodyne frame, beam-major (read-only:
        computed once per sensor model, as every frame fires the same rays)."""
        return _directions(self)


@functools.lru_cache(maxsize=8)
def _directions(spec: LidarSpec) -> np.ndarray:
    el = spec.elevations()[:, None]
    az = spec.azimuths()[None, :]
    up = np.broadcast_to(np.sin(el), (el.size, az.size))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), up], axis=-1).reshape(-1, 3)
    d.flags.writeable = False
    return d


@dataclass
class LidarScan:
    """Returned points of one revolution, beam-major, in the velodyne frame.

    ``points`` is (N, 4) float32: x, y, z, reflectance in [0, 1]. ``object_id`` (0 background,
    k = car k), ``material`` and ``beam`` say what each point hit and which beam fired it; they are
    for tests and checks, not part of the KITTI format.
    """

    points: np.ndarray  # (N, 4) float32
    object_id: np.ndarray  # (N,) int32
    material: np.ndarray  # (N,) int16
    beam: np.ndarray  # (N,) int16


def scan(
    scene: Scene,
    caster: BaseRayCaster,
    T_velo_to_rect: np.ndarray,
    spec: LidarSpec,
    rng: np.random.Generator,
) -> LidarScan:
    """Simulate one revolution; deterministic given the generator state."""
    T = np.asarray(T_velo_to_rect, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_velo_to_rect must be 4x4, got {T.shape}")
    d_velo = spec.directions()
    d_rect = d_velo @ T[:3, :3].T
    # Rect distance per unit velodyne range (1 for a rigid transform; kept general).
    stretch = np.linalg.norm(d_rect, axis=1)
    idx, hits = caster.cast_compact(T[:3, 3], d_rect, spec.max_range * stretch)
    rng_true = hits.t / stretch[idx]
    mat = scene.face_material[hits.face].astype(np.int64)
    refl_mat = _LIDAR_REFLECTANCE[mat]

    # Fixed draw order (range noise, reflectance noise, dropout) keeps scans reproducible.
    noisy = rng_true + spec.range_noise_sigma * rng.standard_normal(idx.size)
    refl = np.clip(refl_mat + spec.reflectance_noise_sigma * rng.standard_normal(idx.size), 0.0, 1.0)
    dark = np.clip(1.0 - refl_mat / spec.dark_threshold, 0.0, 1.0) if spec.dark_threshold > 0 else 0.0
    p_drop = np.clip(spec.dropout + spec.dark_dropout * dark, 0.0, 1.0)
    keep = rng.random(idx.size) >= p_drop

    idx, noisy, refl = idx[keep], noisy[keep], refl[keep]
    xyz = np.take(d_velo, idx, axis=0) * noisy[:, None]
    points = np.concatenate([xyz, refl[:, None]], axis=1).astype(np.float32)
    return LidarScan(
        points=points,
        object_id=scene.face_object[hits.face[keep]].astype(np.int32),
        material=mat[keep].astype(np.int16),
        beam=(idx // spec.n_azimuth).astype(np.int16),
    )
