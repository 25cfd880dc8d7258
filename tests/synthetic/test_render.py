"""Tests of the synthetic renderer and its procedural textures on tiny analytic scenes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import Delaunay

from synthetic import materials as M
from synthetic import textures
from synthetic.render import (
    RayCaster,
    ReferenceRayCaster,
    ViewRender,
    camera_center,
    camera_rays,
    rays_meet,
    render_view,
)
from synthetic.scene import Scene

FU = 721.5377
BASELINE = 0.5327
W, H = 320, 120
CU, CV = 160.3, 60.7  # off-centre on purpose: catches a transposed or half-pixel-shifted convention


def kitti_p(right: bool, cu: float = CU, cv: float = CV) -> np.ndarray:
    """KITTI-like P2 (left) or P3 (right), shrunk to the small test image."""
    tx = 44.85728 - (FU * BASELINE if right else 0.0)
    return np.array([[FU, 0.0, cu, tx], [0.0, FU, cv, 0.0], [0.0, 0.0, 1.0, 0.0]])


def make_scene(parts: list[tuple[np.ndarray, np.ndarray, int, int]], n_cars: int = 1) -> Scene:
    """Concatenate (vertices, faces, material, object id) parts into one Scene."""
    return Scene.from_parts(parts, np.vstack([np.zeros(3), np.tile([0.1, 0.2, 0.6], (n_cars, 1))]))


def quad_z(z: float, half: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Fronto-parallel square at depth z."""
    v = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return np.array(v), np.array([[0, 1, 2], [0, 2, 3]])


def ground(y: float = 1.65, half: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    v = [[-half, y, -half], [half, y, -half], [half, y, half], [-half, y, half]]
    return np.array(v), np.array([[0, 1, 2], [0, 2, 3]])


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = np.c_[X, np.ones(len(X))] @ P.T
    return x[:, :2] / x[:, 2:3]


def render(scene: Scene, P: np.ndarray, seed: int = 0, **kw) -> ViewRender:
    kw.setdefault("view_name", "test")
    return render_view(scene, RayCaster(scene), P, W, H, rng=np.random.default_rng(seed), **kw)


# ---------------------------------------------------------------------------------------- geometry


def test_camera_center_solves_projection() -> None:
    for right in (False, True):
        P = kitti_p(right)
        C = camera_center(P)
        np.testing.assert_allclose(P @ np.r_[C, 1.0], 0.0, atol=1e-12)
        np.testing.assert_allclose(C, [-P[0, 3] / FU, 0.0, 0.0], atol=1e-12)
    assert camera_center(kitti_p(True))[0] - camera_center(kitti_p(False))[0] == pytest.approx(BASELINE)
    # P and -2P are the same camera: same centre, rays still point forward.
    o1, d1 = camera_rays(kitti_p(False), 8, 4)
    o2, d2 = camera_rays(-2.0 * kitti_p(False), 8, 4)
    np.testing.assert_allclose(o1, o2, atol=1e-12)
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    assert (d1[:, 2] > 0).all()


def test_fronto_plane_depth_and_reprojection() -> None:
    scene = make_scene([(*quad_z(10.0), M.FACADE, 0)])
    P = kitti_p(False)
    view = render(scene, P)
    np.testing.assert_allclose(view.depth, 10.0, rtol=0, atol=1e-5)
    assert (view.material == M.FACADE).all() and (view.object_id == 0).all()

    origin, dirs = camera_rays(P, W, H)
    hits = RayCaster(scene).cast(origin, dirs)
    assert hits.mask.all()
    uv = project(P, hits.point)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(uv, np.c_[u.ravel(), v.ravel()], atol=1e-3)
    np.testing.assert_allclose(hits.point[:, 2], 10.0, atol=1e-9)  # float64 plane re-intersection


def test_ground_plane_depth_matches_analytic() -> None:
    scene = make_scene([(*ground(), M.ASPHALT, 0)])
    P = kitti_p(True)
    view = render(scene, P)
    v = np.arange(H, dtype=float)
    below = v > CV + 0.5
    # Rows below the horizon whose ground hit is within the 200 m quad.
    z = np.where(below, 1.65 * FU / np.maximum(v - CV, 1e-9), 0.0)
    rows = below & (z < 150.0)
    expected = np.repeat(z[:, None], W, axis=1)
    np.testing.assert_allclose(view.depth[rows], expected[rows], rtol=1e-6)
    above = v < CV
    assert (view.depth[above] == 0).all() and (view.material[above] == -1).all()
    assert (view.material[rows] == M.ASPHALT).all()


def test_reprojection_on_slanted_and_curved_surfaces() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.5)
    sphere.apply_translation([0.5, 0.0, 8.0])
    tilted = trimesh.creation.box(extents=[30.0, 30.0, 0.1])
    tilted.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1.0, 1.0, 0.0]))
    tilted.apply_translation([0.0, 0.0, 30.0])
    scene = make_scene([(sphere.vertices, sphere.faces, M.PAINT, 1), (tilted.vertices, tilted.faces, M.FACADE, 0)])
    for right in (False, True):
        P = kitti_p(right)
        origin, dirs = camera_rays(P, W, H)
        hits = RayCaster(scene).cast(origin, dirs)
        m = hits.mask
        assert m.mean() > 0.5
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        np.testing.assert_allclose(project(P, hits.point[m]), np.c_[u.ravel(), v.ravel()][m], atol=1e-3)
        # Distance along the unit direction equals the ray parameter.
        np.testing.assert_allclose(np.linalg.norm(hits.point[m] - origin, axis=1), hits.t[m], rtol=1e-9)
        # Normals face the camera.
        assert (np.einsum("ij,ij->i", hits.normal[m], dirs[m]) < 0).all()


def sphere_and_box(seed: int) -> tuple[Scene, np.ndarray, np.ndarray]:
    """A sphere and a box beside it, and 3,000 rays from about z = -5 towards them, unnormalised."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    box = trimesh.creation.box(extents=[1.0, 2.0, 0.5])
    box.apply_translation([1.2, 0.3, 0.5])
    scene = make_scene([(sphere.vertices, sphere.faces, M.PAINT, 1), (box.vertices, box.faces, M.GLASS, 1)])
    rng = np.random.default_rng(seed)
    origins = rng.normal(0.0, 1.0, (3000, 3)) * 0.3 + [0.0, 0.0, -5.0]
    return scene, origins, rng.normal(0.0, 0.15, (3000, 3)) + [0.0, 0.0, 1.0]


def test_reference_caster_matches_embree() -> None:
    scene, origins, dirs = sphere_and_box(3)
    fast = RayCaster(scene).cast(origins, dirs * 3.0)  # unnormalised on purpose
    ref = ReferenceRayCaster(scene).cast(origins, dirs)
    assert 0.2 < fast.mask.mean() < 0.95
    agree = fast.mask == ref.mask
    assert agree.mean() > 0.998  # rays grazing an edge may go either way in float32
    both = fast.mask & ref.mask
    np.testing.assert_allclose(fast.t[both], ref.t[both], atol=1e-6)
    assert (fast.face[both] == ref.face[both]).mean() > 0.998
    # Occlusion queries agree with closest-hit queries, including a maximum distance.
    np.testing.assert_array_equal(RayCaster(scene).occluded(origins, dirs), fast.mask)
    short = RayCaster(scene).occluded(origins, dirs, t_max=4.2)
    clear = np.abs(fast.t - 4.2) > 1e-4  # float32 traversal vs float64 t at the cut-off
    np.testing.assert_array_equal(short[clear], (fast.t <= 4.2)[clear])
    assert (RayCaster(scene).cast(origins, dirs, t_max=4.2).mask[clear] == short[clear]).all()


def test_rays_meet_is_the_casters_hit_mask() -> None:
    """The silhouette query (no Scene, no hit points) answers exactly as a full cast does."""
    scene, origins, dirs = sphere_and_box(4)
    dirs = dirs * 2.5  # unnormalised on purpose
    triangles = scene.vertices[scene.faces]
    met = rays_meet(triangles, origins, dirs)
    assert 0.2 < met.mean() < 0.95
    np.testing.assert_array_equal(met, RayCaster(scene).cast(origins, dirs).mask)
    assert (met == ReferenceRayCaster(scene).cast(origins, dirs).mask).mean() > 0.998
    # One shared origin, no triangles, no rays.
    np.testing.assert_array_equal(rays_meet(triangles, origins[0], dirs), RayCaster(scene).cast(origins[0], dirs).mask)
    assert not rays_meet(np.zeros((0, 3, 3)), origins, dirs).any()
    assert rays_meet(triangles, origins[:0], dirs[:0]).shape == (0,)


def test_empty_scene_is_all_sky() -> None:
    scene = make_scene([])
    view = render(scene, kitti_p(False), noise_sigma=0.0)
    assert (view.depth == 0).all() and (view.material == -1).all() and (view.object_id == 0).all()
    # Vertical gradient: the top row (looking up) differs from the bottom row.
    assert np.abs(view.image[0].astype(int) - view.image[-1].astype(int)).sum() > 0


# ------------------------------------------------------------------------------------ label maps


def test_box_car_masks_match_silhouette() -> None:
    box = trimesh.creation.box(extents=[1.8, 1.5, 4.2])
    box.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0.0, 1.0, 0.0]))
    box.apply_translation([0.8, 1.65 - 0.75 - 0.001, 15.0])
    scene = make_scene([(*ground(), M.ASPHALT, 0), (box.vertices, box.faces, M.PAINT, 1)])
    P = kitti_p(False)
    view = render(scene, P)
    uv = project(P, box.vertices)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    inside = Delaunay(uv).find_simplex(np.c_[u.ravel(), v.ravel()]).reshape(H, W) >= 0
    core = ndimage.binary_erosion(inside, iterations=1)
    outside = ~ndimage.binary_dilation(inside, iterations=1)
    assert core.sum() > 500
    assert (view.object_id[core] == 1).all() and (view.material[core] == M.PAINT).all()
    assert (view.object_id[outside] == 0).all()
    assert not np.isin(view.material[outside], [M.PAINT]).any()
    # Depth inside the silhouette lies within the box's depth range.
    assert view.depth[core].min() >= box.vertices[:, 2].min() - 1e-6
    assert view.depth[core].max() <= box.vertices[:, 2].max() + 1e-6


# ------------------------------------------------------------------------------------ appearance


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("material", [M.ASPHALT, M.FACADE, M.SIDEWALK])
def test_stereo_views_of_textured_plane_shift_by_disparity(material: int) -> None:
    disp = 24
    Z = FU * BASELINE / disp
    scene = make_scene([(*quad_z(Z), material, 0)])
    scene.sun_direction = np.array([0.3, -0.6, -0.7]) / np.linalg.norm([0.3, -0.6, -0.7])  # lit, with specular
    left = render(scene, kitti_p(False), seed=1).image.astype(float).mean(axis=2)
    right = render(scene, kitti_p(True), seed=2).image.astype(float).mean(axis=2)
    local = left - ndimage.uniform_filter(left, 7)
    assert local.std() > 2.5  # contrast at the scale of a matching window, not just large blotches
    # The right image at column x shows the point the left image shows at column x + disp.
    margin = 8
    scores = {}
    for s in range(disp - 6, disp + 7):
        scores[s] = _ncc(left[:, margin + s : W - margin], right[:, margin : W - margin - s])
    assert max(scores, key=scores.get) == disp
    assert scores[disp] > 0.95
    diff = left[:, margin + disp : W - margin] - right[:, margin : W - margin - disp]
    assert np.abs(diff).mean() < 3.0  # only sensor noise and a faint specular difference remain


def test_specular_highlight_moves_between_views() -> None:
    # Big and near: the highlight moves by about f * R * B / (2 Z^2) ~ 4 px between the views.
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.5)
    sphere.apply_translation([0.2, 0.0, 8.0])
    scene = make_scene([(sphere.vertices, sphere.faces, M.PAINT, 1)])
    scene.car_colors[1] = [0.05, 0.08, 0.25]
    scene.sun_direction = np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0])  # behind the cameras
    centroids, depths = [], []
    for right in (False, True):
        view = render(scene, kitti_p(right), noise_sigma=0.0, exposure=0.5)
        lum = view.image.astype(float).sum(axis=2) * (view.object_id == 1)
        peak = lum >= 0.97 * lum.max()
        vv, uu = np.nonzero(peak)
        assert 5 < vv.mean() < H - 5 and 5 < uu.mean() < W - 5  # the highlight is inside the image
        centroids.append(np.array([uu.mean(), vv.mean()]))
        depths.append(view.depth[peak].mean())
    # A mark fixed on the surface would appear shifted by its disparity; the highlight does not.
    disparity = FU * BASELINE / depths[0]
    fixed_mark = centroids[0] - [disparity, 0.0]
    assert np.linalg.norm(centroids[1] - fixed_mark) > 2.0


def test_render_is_deterministic_and_typed() -> None:
    box = trimesh.creation.box(extents=[1.8, 1.5, 4.2])
    box.apply_translation([0.0, 0.8, 12.0])
    scene = make_scene([(*ground(), M.ASPHALT, 0), (box.vertices, box.faces, M.PAINT, 1)])
    a = render(scene, kitti_p(False), seed=7)
    b = render(scene, kitti_p(False), seed=7)
    c = render(scene, kitti_p(False), seed=8)
    assert a.image.shape == (H, W, 3) and a.image.dtype == np.uint8
    assert a.depth.shape == (H, W) and a.depth.dtype == np.float32
    assert a.object_id.dtype == np.int32 and a.material.dtype == np.int16
    np.testing.assert_array_equal(a.image, b.image)
    assert (a.image != c.image).any()
    np.testing.assert_array_equal(a.depth, c.depth)
    quiet = render(scene, kitti_p(False), noise_sigma=0.0)
    dim = render(scene, kitti_p(False), noise_sigma=0.0, exposure=0.5)
    np.testing.assert_allclose(dim.image.astype(float), np.round(0.5 * quiet.image.astype(float)), atol=1.0)


def test_glass_reflects_more_at_grazing_angles() -> None:
    # A dark glass plane seen at normal vs grazing incidence: the sky reflection brightens it.
    face_on = make_scene([(*quad_z(10.0), M.GLASS, 1)])
    v = np.array([[-50, 0.5, 0.0], [50, 0.5, 0.0], [50, 0.5, 100.0], [-50, 0.5, 100.0]])
    grazing = make_scene([(v, np.array([[0, 1, 2], [0, 2, 3]]), M.GLASS, 1)])  # a floor 0.5 m below
    a = render(face_on, kitti_p(False), noise_sigma=0.0).image.astype(float)
    b = render(grazing, kitti_p(False), noise_sigma=0.0)
    rows = np.arange(H) > CV + 8  # hits nearer than 45 m, inside the 100 m plane
    assert (b.material[rows] == M.GLASS).all()
    assert b.image[rows].astype(float).mean() > a.mean() + 20


# -------------------------------------------------------------------------------------- textures


@pytest.mark.parametrize("name", sorted(textures.TEXTURES))
def test_textures_are_pure_functions_of_world_points(name: str) -> None:
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, 2000), rng.uniform(-8, 1.6, 2000), rng.uniform(2, 60, 2000)]
    normals = np.tile([1.0, 0.0, 0.0], (2000, 1))
    full = textures.evaluate(name, pts, normals, seed=3)
    part = textures.evaluate(name, pts[::-7], normals[::-7], seed=3)
    np.testing.assert_array_equal(full[::-7], part)  # no dependence on batch or order
    assert full.shape == (2000, 3) and np.isfinite(full).all() and (full > 0).all()
    assert 0.2 < full.mean() < 2.0 and full.std() > 0.05
    other = textures.evaluate(name, pts, normals, seed=4)
    assert (other != full).any()


def test_hash_finaliser_is_murmur3_fmix32() -> None:
    """Against murmur3's fmix32 in Python integers; the in-place variant leaves no trace on a copy."""
    def fmix32(h: int) -> int:
        h ^= h >> 16
        h = (h * 0x85EBCA6B) & 0xFFFFFFFF
        h ^= h >> 13
        h = (h * 0xC2B2AE35) & 0xFFFFFFFF
        return h ^ (h >> 16)

    words = np.random.default_rng(0).integers(0, 2**32, 2000, dtype=np.uint64).astype(np.uint32)
    words[:3] = (0, 1, 0xFFFFFFFF)
    before = words.copy()
    expected = np.array([fmix32(int(w)) for w in words], dtype=np.uint32)
    np.testing.assert_array_equal(textures._mix(words), expected)
    np.testing.assert_array_equal(words, before)  # _mix does not touch its input
    mixed = textures._mix_inplace(words)
    assert mixed is words
    np.testing.assert_array_equal(words, expected)


def test_fractal_noise_fades_unresolved_octaves() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(0, 30, (5000, 2))
    sharp = textures.fractal_noise(q, (0.03, 0.5), (1.0, 1.0), seed=2)
    far = textures.fractal_noise(q, (0.03, 0.5), (1.0, 1.0), seed=2, footprint=np.full(5000, 0.1))
    coarse_only = textures.fractal_noise(q, (0.03, 0.5), (0.0, 1.0), seed=2)
    np.testing.assert_allclose(far, 0.5 * coarse_only, atol=1e-6)  # fine octave removed entirely
    assert np.abs(sharp - far).max() > 0.05
    assert -1.0 <= sharp.min() and sharp.max() <= 1.0
    v = textures.value_noise(q, seed=5)
    assert 0.0 <= v.min() and v.max() < 1.0 and 0.4 < v.mean() < 0.6
