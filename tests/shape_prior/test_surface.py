"""Marching cubes back to metres, and the shape-quality measures against closed forms."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from shape_prior.grid import VoxelGrid
from shape_prior.surface import chamfer_distance, field_mesh, near_surface_mae, sample_surface, volumetric_iou

GRID = VoxelGrid.engelmann()


def sphere_field(r: float, centre=(0.3, -1.0, 0.2)) -> np.ndarray:
    return np.linalg.norm(GRID.centres() - np.asarray(centre), axis=-1) - r


def test_marching_cubes_lands_on_the_zero_set_in_metres() -> None:
    v, f = field_mesh(sphere_field(0.9), GRID)
    radii = np.linalg.norm(v - [0.3, -1.0, 0.2], axis=1)
    assert len(f) > 100 and np.abs(radii - 0.9).max() < 0.01  # linear interpolation of a smooth SDF
    # Normals point out (towards positive values).
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.mean(np.einsum("ij,ij->i", n, tri.mean(axis=1) - [0.3, -1.0, 0.2]) > 0) > 0.99
    assert len(field_mesh(np.ones(GRID.shape), GRID)[1]) == 0


def test_chamfer_of_concentric_spheres_is_the_radius_gap() -> None:
    a = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    b = trimesh.creation.icosphere(subdivisions=4, radius=1.1)
    ma, mb = (np.asarray(a.vertices), np.asarray(a.faces)), (np.asarray(b.vertices), np.asarray(b.faces))
    assert chamfer_distance(ma, ma, 5000) < 1e-9
    assert abs(chamfer_distance(ma, mb, 5000) - 0.1) < 2e-3
    assert chamfer_distance(ma, (np.zeros((0, 3)), np.zeros((0, 3), int)), 100) == float("inf")


def test_surface_samples_are_uniform_by_area() -> None:
    m = trimesh.creation.box(extents=(4.0, 1.0, 1.0))  # the 4x1 faces hold 16 of the 18 m^2
    pts = sample_surface(np.asarray(m.vertices), np.asarray(m.faces), 20000, seed=3)
    on_ends = np.isclose(np.abs(pts[:, 0]), 2.0)
    assert abs(on_ends.mean() - 2 / 18) < 0.01
    assert np.array_equal(pts, sample_surface(np.asarray(m.vertices), np.asarray(m.faces), 20000, seed=3))


def test_iou_and_near_surface_error() -> None:
    a, b = sphere_field(1.0), sphere_field(1.0) + 0.05
    assert volumetric_iou(a, a) == 1.0
    inside_a, inside_b = np.count_nonzero(a < 0), np.count_nonzero(b < 0)
    assert np.isclose(volumetric_iou(a, b), inside_b / inside_a)
    assert np.isclose(near_surface_mae(b, a, 0.3), 0.05)
    assert volumetric_iou(np.ones(3), np.ones(3)) == 1.0


def test_box_field_is_the_signed_distance_to_the_box_and_cuts_a_shape() -> None:
    from shape_prior.surface import box_field

    grid = VoxelGrid((30, 20, 24), 0.1, (-1.5, -1.2, -1.2))
    lo, hi = np.array([-0.83, -0.61, -0.47]), np.array([0.77, 0.04, 0.52])
    d = box_field(grid, lo, hi)
    p = grid.centres()
    # Outside: the distance to the nearest point of the box; inside: minus that to the nearest face.
    outside = np.linalg.norm(p - np.clip(p, lo, hi), axis=-1)
    inside = np.minimum(p - lo, hi - p).min(axis=-1)
    np.testing.assert_allclose(d, np.where(outside > 0, outside, -inside), atol=1e-12)
    # A ball poking out of the box on every side, cut to it: the mesh stays within the box, and
    # where the ball was already inside (its centre region) the field is untouched.
    ball = np.linalg.norm(p, axis=-1) - 0.9
    v, f = field_mesh(np.maximum(ball, d), grid)
    assert len(f) and np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)  # float32 marching cubes
    assert np.ptp(v[:, 0]) > 1.5  # it still spans the box (cut, not shrunk)
    with pytest.raises(ValueError, match="lower < upper"):
        box_field(grid, hi, lo)


def test_mask_boxes_are_the_pixel_extents() -> None:
    import numpy as np

    from shape_prior.render import mask_boxes

    inst = np.zeros((20, 30), np.uint16)
    inst[2:5, 3:9] = 1
    inst[10, 20] = 4
    assert mask_boxes(inst) == {1: (3.0, 2.0, 8.0, 4.0), 4: (20.0, 10.0, 20.0, 10.0)}
