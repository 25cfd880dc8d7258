"""Smooth shading normals: crease-aware corner normals and their interpolation at hit points."""
from __future__ import annotations

import numpy as np
import trimesh

from synthetic import materials as M
from synthetic.render import RayCaster, shading_normals
from synthetic.scene import Scene, crease_corner_normals


def test_corner_normals_are_radial_on_a_sphere_and_sharp_on_a_box() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3)
    radial = sphere.vertices[sphere.faces] / np.linalg.norm(sphere.vertices[sphere.faces], axis=2, keepdims=True)
    assert np.abs(crease_corner_normals(sphere.vertices, sphere.faces) - radial).max() < 0.02
    box = trimesh.creation.box()
    corners = crease_corner_normals(box.vertices, box.faces)
    np.testing.assert_allclose(corners, np.repeat(box.face_normals[:, None], 3, axis=1), atol=1e-12)


def test_interpolated_normals_at_hits_match_the_sphere_analytically() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    v = sphere.vertices + np.array([0.0, 0.0, 10.0])
    normals = crease_corner_normals(v, sphere.faces)
    scene = Scene.from_parts([(v, sphere.faces, M.PAINT, 1, normals)], np.array([[0, 0, 0], [1, 0, 0.0]]))
    caster = RayCaster(scene)
    rng = np.random.default_rng(0)
    dirs = np.column_stack([rng.uniform(-0.15, 0.15, (500, 2)), np.ones(500)])
    hits = caster.cast(np.zeros(3), dirs)
    hit = hits.mask
    ns = shading_normals(scene, caster, hits.take(hit))
    exact = hits.point[hit] - [0.0, 0.0, 10.0]
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)  # the true normal through the hit point
    flat_err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", hits.normal[hit], exact), -1, 1)))
    smooth_err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ns, exact), -1, 1)))
    assert hit.sum() > 300
    assert smooth_err.max() < 0.6 < flat_err.max()  # interpolation beats the facets
    assert (np.einsum("ij,ij->i", ns, hits.normal[hit]) > 0).all()  # on the side facing the ray


def test_scenes_without_corner_normals_shade_flat() -> None:
    box = trimesh.creation.box(extents=(2, 2, 2))
    scene = Scene.from_parts([(box.vertices + [0, 0, 5.0], box.faces, M.PAINT, 1)], np.zeros((2, 3)))
    assert scene.corner_normals is None
    caster = RayCaster(scene)
    hits = caster.cast(np.zeros(3), np.array([[0.05, 0.02, 1.0]]))
    np.testing.assert_array_equal(shading_normals(scene, caster, hits), hits.normal)
