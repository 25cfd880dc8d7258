"""Tests of the procedural car family (synthetic.cars)."""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh

from synthetic.cars import (
    CAR_CLASSES,
    HEIGHT_RANGE,
    LENGTH_RANGE,
    WIDTH_RANGE,
    CarMesh,
    CarParams,
    build_car_mesh,
    make_car,
    sample_car_params,
)
from synthetic.materials import GLASS, LIGHT_FRONT, LIGHT_REAR, PAINT, TYRE

# 5 seeds of every class plus 30 seeds with the class drawn by the seed.
CASES = [(s, c) for c in CAR_CLASSES for s in range(5)] + [(s, None) for s in range(100, 130)]


@functools.lru_cache(maxsize=None)
def _car(seed: int, car_class: str | None) -> CarMesh:
    return make_car(seed, car_class)


def _all_cars() -> list[CarMesh]:
    return [_car(s, c) for s, c in CASES]


def _wheel_faces(car: CarMesh) -> np.ndarray:
    return car.mesh.faces[car.face_material == TYRE]


def _body_faces(car: CarMesh) -> np.ndarray:
    return car.mesh.faces[car.face_material != TYRE]


def _winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (van Oosterom-Strackee solid angles): 1 inside, 0 outside."""
    tri = vertices[faces]
    out = np.empty(len(points))
    for i in range(0, len(points), 100):
        rel = tri[None] - points[i:i + 100, None, None, :]
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("pfk,pfk->pf", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("pfk,pfk->pf", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out[i:i + 100] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


# --- mesh validity ----------------------------------------------------------------------------------


def test_meshes_are_closed_outward_and_clean():
    for car in _all_cars():
        m = car.mesh
        assert m.is_watertight and m.is_winding_consistent
        assert m.volume > 0  # outward normals
        assert m.body_count == 5  # body + four wheels, each closed
        assert np.isfinite(m.vertices).all()
        assert m.area_faces.min() > 1e-6
        assert m.nondegenerate_faces().all()
        for faces in (_body_faces(car), _wheel_faces(car)):
            part = trimesh.Trimesh(m.vertices, faces, process=False)
            part.remove_unreferenced_vertices()
            assert part.is_watertight and part.is_winding_consistent and part.volume > 0


def test_bounds_are_exactly_the_labelled_box():
    for car in _all_cars():
        p = car.params
        h, w, l = car.dimensions
        assert (h, w, l) == (p.height, p.width, p.length)
        lo, hi = car.mesh.bounds
        np.testing.assert_allclose(lo, [-l / 2, -h, -w / 2], atol=1e-6)
        np.testing.assert_allclose(hi, [l / 2, 0.0, w / 2], atol=1e-6)
        assert LENGTH_RANGE[0] <= l <= LENGTH_RANGE[1]
        assert WIDTH_RANGE[0] <= w <= WIDTH_RANGE[1]
        assert HEIGHT_RANGE[0] <= h <= HEIGHT_RANGE[1]


def test_wheels_touch_the_ground_and_body_sits_at_clearance():
    for car in _all_cars():
        p, v = car.params, car.mesh.vertices
        wheel_faces = _wheel_faces(car)
        assert len(wheel_faces) % 4 == 0
        for wheel in np.split(wheel_faces, 4):  # wheels are built one after the other
            wv = v[np.unique(wheel)]
            assert abs(wv[:, 1].max()) < 1e-6  # y down: the lowest point is the largest y
            assert np.abs(wv[:, 2]).max() <= p.width / 2 + 1e-9
        body_v = v[np.unique(_body_faces(car))]
        assert abs(-body_v[:, 1].max() - p.ground_clearance) < 1e-6  # lowest body point (y down)


def test_face_materials():
    for car in _all_cars():
        mat, p = car.face_material, car.params
        assert mat.dtype == np.int16 and mat.shape == (len(car.mesh.faces),)
        present = set(np.unique(mat).tolist())
        assert {PAINT, GLASS, TYRE} <= present
        assert {LIGHT_FRONT, LIGHT_REAR} <= present
        assert present <= {PAINT, GLASS, TYRE, LIGHT_FRONT, LIGHT_REAR}
        glass_u = -car.mesh.vertices[np.unique(car.mesh.faces[mat == GLASS]), 1]
        assert glass_u.min() >= p.beltline * p.height - 1e-6
        # Headlights at the front half, tail lights at the rear half.
        cen_x = car.mesh.triangles_center[:, 0]
        assert (cen_x[mat == LIGHT_FRONT] > p.length / 4).all()
        assert (cen_x[mat == LIGHT_REAR] < -p.length / 4).all()


def test_face_count_and_fixed_topology_per_class():
    for c in CAR_CLASSES:
        counts = {(len(_car(s, c).mesh.vertices), len(_car(s, c).mesh.faces)) for s in range(5)}
        assert len(counts) == 1
        (n_v, n_f), = counts
        assert 2000 <= n_f <= 6000


def test_volume_is_plausible():
    for car in _all_cars():
        h, w, l = car.dimensions
        assert 0.3 < car.mesh.volume / (h * w * l) < 0.9


def test_no_self_intersection_and_wheels_outside_body():
    # A closed, consistently wound surface that does not cross itself has winding number 0 or 1
    # everywhere; a fold would give 2 or -1 somewhere. Wheels stand in the wells, clear of the body.
    rng = np.random.default_rng(0)
    for c in CAR_CLASSES:
        car = _car(0, c)
        v, body = car.mesh.vertices, _body_faces(car)
        lo, hi = car.mesh.bounds
        pts = lo + (hi - lo) * rng.random((100, 3))
        wn = _winding_number(v, body, pts)
        assert np.all(np.abs(wn - np.round(wn)) < 1e-6)
        assert set(np.round(wn).astype(int).tolist()) <= {0, 1}
        wheel_v = v[np.unique(_wheel_faces(car))][::3]
        assert np.abs(_winding_number(v, body, wheel_v)).max() < 1e-6


# --- ray casting ------------------------------------------------------------------------------------


def _first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, direction: np.ndarray):
    dirs = np.broadcast_to(direction, origins.shape)
    tri, ray, loc = mesh.ray.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    hit = np.full(len(origins), -1)
    hit[ray] = tri
    where = np.full((len(origins), 3), np.nan)
    where[ray] = loc
    return hit, where


@pytest.mark.parametrize("car_class", CAR_CLASSES)
def test_ray_cast_side_view(car_class):
    car = _car(1, car_class)
    p, m = car.params, car.mesh
    l, h, w, r = p.length, p.height, p.width, p.wheel_radius
    x_front = l / 2 - p.front_overhang * l
    origins = np.array([
        [0.0, -h / 2, 10.0],  # mid body: hits the side
        [0.0, -(h + 0.05), 10.0],  # over the roof
        [l / 2 + 0.05, -h / 2, 10.0],  # ahead of the nose
        [-l / 2 - 0.05, -h / 2, 10.0],  # behind the tail
        [0.0, -p.ground_clearance / 2, 10.0],  # under the body between the wheels
        [x_front, -r, 10.0],  # the front wheel's hub, seen through the arch
    ])
    hit, where = _first_hits(m, origins, np.array([0.0, 0.0, -1.0]))
    assert hit[0] >= 0 and w / 2 - 0.12 < where[0, 2] <= w / 2 + 1e-9
    assert car.face_material[hit[0]] == PAINT
    assert (hit[1:5] == -1).all()
    assert hit[5] >= 0 and car.face_material[hit[5]] == TYRE
    np.testing.assert_allclose(where[5, 2], w / 2 - p.track_inset, atol=1e-6)
    # Silhouette: a grid of side rays covers most of the l x h box and nothing outside it.
    xs, ys = np.meshgrid(np.linspace(-l / 2 - 0.2, l / 2 + 0.2, 60), np.linspace(-h - 0.2, 0.2, 30))
    grid = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 10.0)])
    hit, _ = _first_hits(m, grid, np.array([0.0, 0.0, -1.0]))
    inside = (np.abs(grid[:, 0]) < l / 2) & (grid[:, 1] > -h) & (grid[:, 1] < 0)
    assert (hit[~inside] == -1).all()
    assert 0.6 < (hit[inside] >= 0).mean() < 0.95


@pytest.mark.parametrize("car_class", CAR_CLASSES)
def test_ray_cast_top_view(car_class):
    car = _car(2, car_class)
    p, m = car.params, car.mesh
    l, h, w = p.length, p.height, p.width
    down = np.array([0.0, 1.0, 0.0])
    origins = np.array([
        [0.0, -10.0, 0.0],  # the middle of the car: the roof (for a pickup, the cab roof)
        [l / 2 - 0.3, -10.0, 0.0],  # the hood, well below the roof
        [0.0, -10.0, w / 2 + 0.03],  # beside the car
    ])
    hit, where = _first_hits(m, origins, down)
    assert hit[0] >= 0 and -h - 1e-6 <= where[0, 1] < -h + 0.12
    assert car.face_material[hit[0]] == PAINT
    assert hit[1] >= 0 and -p.hood_height * p.height - 0.05 < where[1, 1] < -p.nose_height * p.height + 0.05
    assert hit[2] == -1
    xs, zs = np.meshgrid(np.linspace(-l / 2 - 0.2, l / 2 + 0.2, 50), np.linspace(-w / 2 - 0.2, w / 2 + 0.2, 24))
    grid = np.column_stack([xs.ravel(), np.full(xs.size, -10.0), zs.ravel()])
    hit, _ = _first_hits(m, grid, down)
    inside = (np.abs(grid[:, 0]) < l / 2) & (np.abs(grid[:, 2]) < w / 2)
    assert (hit[~inside] == -1).all()
    assert (hit[inside] >= 0).mean() > 0.9  # only the rounded corners are missing
    # Glass is seen from above (windshield / rear window / roof-side glass).
    assert (car.face_material[hit[hit >= 0]] == GLASS).any()


def test_pickup_bed_is_open():
    car = _car(0, "pickup")
    p, L = car.params, car.params.length
    # Straight down into the middle of the bed lands on the floor, below the rail.
    x_bed = -L / 2 + p.tail_radius + 0.06 + 0.5 * p.bed_length * L
    hit, where = _first_hits(car.mesh, np.array([[x_bed, -10.0, 0.0]]), np.array([0.0, 1.0, 0.0]))
    assert hit[0] >= 0
    np.testing.assert_allclose(-where[0, 1], p.bed_floor * p.height, atol=1e-6)


# --- parameters -------------------------------------------------------------------------------------


def test_determinism_and_variety():
    a, b = make_car(7), make_car(7)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.face_material, b.face_material)
    assert a.params == b.params
    c = make_car(8, a.params.car_class)
    assert c.params != a.params
    assert c.mesh.vertices.shape != a.mesh.vertices.shape or np.abs(c.mesh.vertices - a.mesh.vertices).max() > 0.05
    # Giving the class the seed would draw anyway changes nothing.
    assert sample_car_params(7, a.params.car_class) == a.params


def test_all_classes_reachable_with_kitti_like_mix():
    classes = [sample_car_params(s).car_class for s in range(300)]
    counts = {c: classes.count(c) for c in CAR_CLASSES}
    assert all(n > 0 for n in counts.values())
    assert counts["sedan"] + counts["hatchback"] > 150
    assert min(counts["sedan"], counts["hatchback"]) > max(counts["van"], counts["pickup"])


def test_class_dimensions_differ():
    def mean(cls: str, field: str) -> float:
        return float(np.mean([getattr(sample_car_params(s, cls), field) for s in range(20)]))

    lengths = {c: mean(c, "length") for c in CAR_CLASSES}
    assert max(lengths, key=lengths.get) == "pickup"
    assert min(lengths, key=lengths.get) == "hatchback"
    assert mean("van", "height") > mean("suv", "height") > mean("sedan", "height")
    assert mean("suv", "ground_clearance") > mean("sedan", "ground_clearance")
    for c in CAR_CLASSES:
        for s in range(20):
            p = sample_car_params(s, c)
            assert p.car_class == c
            assert LENGTH_RANGE[0] <= p.length <= LENGTH_RANGE[1]
            assert WIDTH_RANGE[0] <= p.width <= WIDTH_RANGE[1]
            assert HEIGHT_RANGE[0] <= p.height <= HEIGHT_RANGE[1]


def test_smooth_variation():
    for c in CAR_CLASSES:
        p = sample_car_params(3, c)
        q = dataclasses.replace(p, length=p.length + 1e-3, height=p.height - 1e-3,
                                hood_length=p.hood_length + 1e-4, roof_end=p.roof_end - 1e-4,
                                windshield_angle=p.windshield_angle + 0.02, wheel_radius=p.wheel_radius + 1e-4,
                                tumblehome=p.tumblehome + 1e-3)
        a, b = build_car_mesh(p).mesh, build_car_mesh(q).mesh
        assert a.vertices.shape == b.vertices.shape
        np.testing.assert_array_equal(a.faces, b.faces)
        assert np.abs(a.vertices - b.vertices).max() < 0.03
        # Halving the step roughly halves the change (continuous, no jumps).
        half = dataclasses.replace(p, **{f: (getattr(p, f) + getattr(q, f)) / 2 for f in
                                         ("length", "height", "hood_length", "roof_end", "windshield_angle",
                                          "wheel_radius", "tumblehome")})
        dh = np.abs(build_car_mesh(half).mesh.vertices - a.vertices).max()
        assert dh < 0.75 * np.abs(a.vertices - b.vertices).max() + 1e-9


def test_params_are_a_flat_parquet_row(tmp_path):
    rows = [dataclasses.asdict(sample_car_params(s)) for s in range(6)]
    for row in rows:
        assert all(isinstance(v, (int, float, str)) and not isinstance(v, bool) for v in row.values())
    path = tmp_path / "cars.parquet"
    pq.write_table(pa.Table.from_pylist(rows), path)
    back = pq.read_table(path).to_pylist()
    assert [CarParams(**row) for row in back] == [sample_car_params(s) for s in range(6)]


def test_validation_names_the_field():
    p = sample_car_params(0, "sedan")
    with pytest.raises(ValueError, match="car_class"):
        dataclasses.replace(p, car_class="limousine")
    with pytest.raises(ValueError, match="length"):
        dataclasses.replace(p, length=6.0)
    with pytest.raises(ValueError, match="wheel_radius"):
        dataclasses.replace(p, wheel_radius=0.1)
    with pytest.raises(ValueError, match="hood_height"):
        dataclasses.replace(p, hood_height=p.beltline + 0.05)
    with pytest.raises(ValueError, match="bed_length"):
        dataclasses.replace(p, bed_length=0.3)
    with pytest.raises(ValueError, match="seed"):
        dataclasses.replace(p, seed=1.5)
    with pytest.raises(ValueError, match="roof_end"):
        dataclasses.replace(p, roof_end=p.hood_length + 0.05)
    pickup = sample_car_params(0, "pickup")
    with pytest.raises(ValueError, match="bed_length"):
        dataclasses.replace(pickup, bed_length=0.0)
    with pytest.raises(ValueError):
        sample_car_params(0, "tank")


def test_rounded_dimensions_stay_valid():
    # The synthetic world rounds the dimensions to centimetres before building.
    for s in range(60):
        p = sample_car_params(s)
        q = dataclasses.replace(p, length=round(p.length, 2), width=round(p.width, 2), height=round(p.height, 2))
        assert q.length == round(p.length, 2)
