"""Tests of the simulated HDL-64E LiDAR on analytic scenes (ground plane, a box)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from synthetic import materials as M
from synthetic.lidar import LidarSpec, scan
from synthetic.render import RayCaster
from synthetic.scene import Scene

GROUND_Y = 1.65
MOUNT = 1.73  # sensor height above the ground


def velo_to_rect() -> np.ndarray:
    """KITTI-like extrinsics: velodyne x forward, y left, z up; sensor 1.73 m above the ground."""
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    T[:3, 3] = [0.02, GROUND_Y - MOUNT, -0.27]
    return T


def make_scene(parts: list[tuple[np.ndarray, np.ndarray, int, int]]) -> Scene:
    return Scene.from_parts(parts, np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.5]]))


def ground(material: int = M.ASPHALT, half: float = 200.0) -> tuple[np.ndarray, np.ndarray, int, int]:
    v = [[-half, GROUND_Y, -half], [half, GROUND_Y, -half], [half, GROUND_Y, half], [-half, GROUND_Y, half]]
    return np.array(v), np.array([[0, 1, 2], [0, 2, 3]]), material, 0


def to_rect(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def run(scene: Scene, spec: LidarSpec = LidarSpec(), seed: int = 0):
    return scan(scene, RayCaster(scene), velo_to_rect(), spec, np.random.default_rng(seed))


def ground_beams(spec: LidarSpec) -> np.ndarray:
    """Beams whose ground hit lies within range (the quad is larger than the range)."""
    el = spec.elevations()
    return (el < 0) & (MOUNT / np.sin(np.maximum(-el, 1e-12)) <= spec.max_range)


def test_ground_points_lie_on_plane_and_counts_match() -> None:
    spec = LidarSpec()
    assert spec.n_azimuth == 4000 and len(spec.directions()) == 256_000
    T = velo_to_rect()
    out = run(make_scene([ground()]), spec)
    assert out.points.dtype == np.float32 and out.points.shape[1] == 4
    assert (out.object_id == 0).all() and (out.material == M.ASPHALT).all()
    y = to_rect(out.points, T)[:, 1]
    err = np.abs(y - GROUND_Y)
    sigma = spec.range_noise_sigma
    assert (err < 4 * sigma).mean() > 0.999 and err.max() < 6 * sigma  # float32 storage adds < 1e-5 m

    # Velodyne-frame geometry: each point sits on its beam's cone and at an azimuth step.
    xyz = out.points[:, :3].astype(np.float64)
    el = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    np.testing.assert_allclose(el, spec.elevations()[out.beam], atol=1e-5)
    az = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), 2 * np.pi) / np.deg2rad(spec.azimuth_step_deg)
    np.testing.assert_allclose(az, np.round(az), atol=2e-3)

    beams = ground_beams(spec)
    assert set(np.unique(out.beam)) == set(np.flatnonzero(beams))
    expected = beams.sum() * spec.n_azimuth * (1 - spec.dropout)
    std = np.sqrt(beams.sum() * spec.n_azimuth * spec.dropout * (1 - spec.dropout))
    assert abs(len(out.points) - expected) < 5 * std
    per_beam = np.bincount(out.beam, minlength=spec.n_beams)[beams]
    assert per_beam.min() > 0.9 * spec.n_azimuth and per_beam.max() <= spec.n_azimuth
    # Nothing beyond the maximum range.
    assert np.linalg.norm(xyz, axis=1).max() <= spec.max_range + 6 * sigma


def test_box_points_lie_on_its_faces() -> None:
    pose = trimesh.transformations.rotation_matrix(0.5, [0.0, 1.0, 0.0])
    pose[:3, 3] = [2.0, GROUND_Y - 0.75 - 0.01, 10.0]
    box = trimesh.creation.box(extents=[1.8, 1.5, 4.2], transform=pose)
    scene = make_scene([ground(), (box.vertices, box.faces, M.PAINT, 1)])
    spec = LidarSpec()
    out = run(scene, spec)
    on_box = out.object_id == 1
    assert on_box.sum() > 1000
    p = to_rect(out.points[on_box], velo_to_rect())
    # Unsigned distance to the box surface, in the box's own frame.
    inv = np.linalg.inv(pose)
    local = p @ inv[:3, :3].T + inv[:3, 3]
    half = np.array([0.9, 0.75, 2.1])
    q = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    dist = np.abs(outside + inside)
    sigma = spec.range_noise_sigma
    assert (dist < 4 * sigma).mean() > 0.999 and dist.max() < 6 * sigma
    # The box shadows the ground behind it: no ground return comes from inside its footprint.
    g = to_rect(out.points[out.object_id == 0], velo_to_rect())
    g_local = g @ inv[:3, :3].T + inv[:3, 3]
    assert not ((np.abs(g_local[:, 0]) < 0.8) & (np.abs(g_local[:, 2]) < 2.0)).any()
    assert (out.material[on_box] == M.PAINT).all()


def test_dropouts_follow_the_configured_rates() -> None:
    base = run(make_scene([ground()]), LidarSpec(dropout=0.0))
    dropped = run(make_scene([ground()]), LidarSpec(dropout=0.2))
    assert len(dropped.points) / len(base.points) == pytest.approx(0.8, abs=0.01)
    # Glass (reflectance 0.05, half the dark threshold) adds 0.5 * 0.5 = 0.25 on top of the base rate.
    glass = run(make_scene([ground(M.GLASS)]), LidarSpec(dropout=0.05))
    assert len(glass.points) / len(base.points) == pytest.approx(1 - 0.05 - 0.25, abs=0.01)


def test_reflectance_comes_from_the_material() -> None:
    out = run(make_scene([ground(M.LANE_PAINT)]))
    refl = out.points[:, 3]
    assert refl.min() >= 0.0 and refl.max() <= 1.0
    assert refl.mean() == pytest.approx(M.MATERIALS[M.LANE_PAINT].lidar_reflectance, abs=0.005)
    assert 0.02 < refl.std() < 0.04


def test_scan_is_deterministic_and_misses_return_nothing() -> None:
    scene = make_scene([ground()])
    a, b, c = run(scene, seed=5), run(scene, seed=5), run(scene, seed=6)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.beam, b.beam)
    assert len(a.points) != len(c.points) or (a.points != c.points).any()
    empty = run(make_scene([]))
    assert empty.points.shape == (0, 4) and empty.object_id.shape == (0,)


def test_spec_validation() -> None:
    with pytest.raises(ValueError):
        LidarSpec(azimuth_step_deg=0.07)
    with pytest.raises(ValueError):
        LidarSpec(dropout=1.5)
    spec = LidarSpec(n_beams=4, azimuth_step_deg=90.0)
    np.testing.assert_allclose(np.linalg.norm(spec.directions(), axis=1), 1.0)
    np.testing.assert_allclose(np.rad2deg(spec.elevations()[[0, -1]]), [-24.8, 2.0])
