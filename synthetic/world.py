"""The synthetic KITTI world: road scenes with procedural cars, rendered as KITTI frames.

One frame is made in four steps, all driven by one ``numpy.random.Generator`` so that a frame is a
pure function of (world seed, frame index):

1. ``sample_layout``: road, sidewalks, buildings, poles and car placements (footprints never
   intersect; parked cars along the curbs, driving cars in lanes, a few turned);
2. ``build_scene``: one triangle soup in the rectified camera frame with per-face materials and
   object ids;
3. rendering of image_2 / image_3 and a 64-beam LiDAR sweep by ray casting;
4. ``make_labels``: KITTI label lines measured from the render (2D box = bounds of the visible
   pixels, truncation = share of the projected 3D box outside the image, occlusion from the visible
   share of the car's unoccluded silhouette).

Frame convention (KITTI): rectified camera-0 frame, x right, y down, z forward; camera 2 at
x = -P2[0,3]/f, ground plane at y = +camera height.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh

from kitti.formats import LabelRecord
from kitti.geometry import Boxes3D, Calibration, alpha_from_ry, rotation_y
from synthetic import materials as M
from synthetic.cars import CarMesh, CarParams, build_car_mesh, sample_car_params
from synthetic.lidar import LidarSpec, scan
from synthetic.render import RayCaster, rays_meet, render_view
from synthetic.scene import Scene, crease_corner_normals
from synthetic.spec import WorldSpec
from synthetic.street_objects import build as build_street_object

CAR_CREASE_DEG = 35.0  # dihedral angle above which a car mesh edge is shaded as a sharp crease

# Paint colours of real car fleets, roughly by frequency (white, grey and black dominate).
PAINT_PALETTE = np.array([
    [0.85, 0.85, 0.84], [0.80, 0.80, 0.82], [0.55, 0.56, 0.58], [0.35, 0.36, 0.38], [0.06, 0.06, 0.07],
    [0.07, 0.07, 0.08], [0.55, 0.06, 0.05], [0.08, 0.15, 0.40], [0.15, 0.25, 0.55], [0.12, 0.30, 0.15],
    [0.62, 0.55, 0.42], [0.50, 0.30, 0.12], [0.75, 0.70, 0.20],
])


@dataclass(frozen=True)
class CarPlacement:
    params: CarParams
    x: float  # bottom centre, rect frame
    z: float
    ry: float
    color: tuple[float, float, float]
    role: str  # parked | driving | turned


# Van and truck paint: fleets are mostly white; clothing: muted, often dark.
FLEET_PALETTE = np.array([[0.88, 0.88, 0.86], [0.86, 0.86, 0.87], [0.7, 0.71, 0.72], [0.1, 0.2, 0.45],
                          [0.6, 0.08, 0.06], [0.85, 0.75, 0.2]])
CLOTH_PALETTE = np.array([[0.08, 0.08, 0.1], [0.15, 0.17, 0.3], [0.35, 0.33, 0.3], [0.5, 0.12, 0.1],
                          [0.2, 0.3, 0.22], [0.7, 0.68, 0.62], [0.55, 0.45, 0.3], [0.12, 0.25, 0.55]])


@dataclass(frozen=True)
class ObjectPlacement:
    """A non-car street object (synthetic.street_objects): its kind, mesh seed, size and pose."""

    kind: str  # Pedestrian | Cyclist | Van | Truck
    seed: int
    height: float
    width: float
    length: float
    x: float  # bottom centre, rect frame
    y: float
    z: float
    ry: float
    color: tuple[float, float, float]
    role: str  # sidewalk | roadside | crossing | lane | parked | driving


@dataclass(frozen=True)
class Layout:
    road_left: float
    road_right: float
    lane_lines: tuple[float, ...]
    sidewalk_width: float
    buildings: tuple[tuple[float, float, float, float, float, int], ...]  # x_face, z0, z1, height, depth, side
    poles: tuple[tuple[float, float, float], ...]  # x, z, height
    cars: tuple[CarPlacement, ...]
    sun: tuple[float, float, float]
    others: tuple[ObjectPlacement, ...] = ()


def _footprint(x: float, z: float, ry: float, length: float, width: float, margin: float) -> np.ndarray:
    """Bird's-eye corners (4, 2) in (x, z) of a box heading ry, grown by ``margin`` on every side."""
    box = Boxes3D([[x, 0.0, z, 1.0, width + 2 * margin, length + 2 * margin, ry]])
    return box.corners()[0, :4][:, [0, 2]]


def _rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _round2(v: float) -> float:
    return float(np.round(v, 2))


def sample_layout(spec: WorldSpec, rng: np.random.Generator) -> Layout:
    lane_w = 3.5
    # Lanes j = -n_left .. n_right - 1 with centres ego_offset + j * lane_w; j = 0 is the ego lane,
    # j < 0 oncoming traffic. A 2.5 m parking strip lies outside the outermost lane on each side.
    n_left = int(rng.integers(1, 3))
    n_right = int(rng.integers(1, 3))
    ego_offset = float(rng.uniform(-0.4, 0.4))
    road_left = ego_offset - n_left * lane_w - lane_w / 2 - 2.5
    road_right = ego_offset + (n_right - 1) * lane_w + lane_w / 2 + 2.5
    lane_lines = tuple(ego_offset + j * lane_w + lane_w / 2 for j in range(-n_left, n_right - 1))
    sidewalk = float(rng.uniform(2.0, 4.0))

    buildings = []
    for side in (-1, 1):
        edge = road_left - sidewalk if side < 0 else road_right + sidewalk
        z = -60.0
        while z < 170.0:
            length = float(rng.uniform(8.0, 30.0))
            gap = float(rng.uniform(0.0, 6.0)) if rng.random() < 0.4 else 0.0
            setback = float(rng.uniform(0.0, 2.5))
            height = float(rng.uniform(6.0, 24.0))
            x_face = edge + side * setback
            buildings.append((x_face, z, z + length, height, 12.0, side))
            z += length + gap
    poles = []
    for side in (-1, 1):
        x = (road_left - 0.5) if side < 0 else (road_right + 0.5)
        z = float(rng.uniform(-20.0, 5.0))
        while z < 120.0:
            poles.append((x, z, float(rng.uniform(4.0, 7.0))))
            z += float(rng.uniform(15.0, 35.0))

    n_cars = int(rng.integers(spec.min_cars, spec.max_cars + 1))
    half_fov = (spec.width / 2) / spec.focal
    cars: list[CarPlacement] = []
    footprints: list[np.ndarray] = []
    attempts = 0
    while len(cars) < n_cars and attempts < 60 * n_cars:
        attempts += 1
        params = sample_car_params(int(rng.integers(0, 2**31 - 1)))
        params = dataclasses.replace(params, length=_round2(params.length), width=_round2(params.width),
                                     height=_round2(params.height))
        z = float(spec.min_depth + (spec.max_depth - spec.min_depth) * rng.random() ** 1.2)
        role = rng.choice(["parked", "driving", "turned"], p=[0.45, 0.45, 0.10])
        if role == "parked":
            side = -1 if rng.random() < 0.5 else 1
            gap = float(rng.uniform(0.15, 0.6))
            x = road_left + params.width / 2 + gap if side < 0 else road_right - params.width / 2 - gap
            heading = -np.pi / 2 if (side > 0 or rng.random() < 0.5) else np.pi / 2
            ry = heading + float(rng.normal(0.0, 0.04))
        elif role == "driving":
            lane = int(rng.integers(-n_left, n_right))
            x = ego_offset + lane * lane_w + float(rng.normal(0.0, 0.3))
            ry = (-np.pi / 2 if lane >= 0 else np.pi / 2) + float(rng.normal(0.0, 0.05))
        else:
            x = float(rng.uniform(road_left + 2.0, road_right - 2.0))
            ry = float(rng.uniform(-np.pi, np.pi))
        ry = float(np.arctan2(np.sin(ry), np.cos(ry)))
        x, z, ry = _round2(x), _round2(z), _round2(ry)
        # Keep cars roughly inside the left camera's view (a little beyond, for truncation).
        if abs(x) > z * half_fov * 1.15 + 1.0:
            continue
        fp = _footprint(x, z, ry, params.length, params.width, 0.0)
        if fp[:, 1].min() < 1.0:  # stays in front of the cameras
            continue
        if fp[:, 0].min() < road_left + 0.1 or fp[:, 0].max() > road_right - 0.1:  # on the road, off the curb
            continue
        if abs(x) < 1.6 and z < 6.0:  # not on top of the ego car
            continue
        fp_margin = _footprint(x, z, ry, params.length, params.width, 0.25)
        if any(_rects_overlap(fp_margin, other) for other in footprints):
            continue
        color = PAINT_PALETTE[int(rng.integers(len(PAINT_PALETTE)))] * float(rng.uniform(0.9, 1.05))
        cars.append(CarPlacement(params, x, z, ry, tuple(np.clip(color, 0, 1).tolist()), str(role)))
        footprints.append(fp)

    elev = np.deg2rad(rng.uniform(25.0, 60.0))
    azim = rng.uniform(-np.pi, np.pi)
    sun = (float(np.cos(elev) * np.sin(azim)), float(-np.sin(elev)), float(np.cos(elev) * np.cos(azim)))
    # Drawn after the cars and the sun, so those stay what they were in a world without occluders.
    others = _place_others(spec, rng, road_left, road_right, sidewalk, footprints)
    return Layout(road_left, road_right, lane_lines, sidewalk, tuple(buildings), tuple(poles), tuple(cars), sun,
                  others)


def _place_others(spec: WorldSpec, rng: np.random.Generator, road_left: float, road_right: float,
                  sidewalk: float, footprints: list[np.ndarray]) -> tuple[ObjectPlacement, ...]:
    """Pedestrians on the sidewalks, in the parking strips and crossing; cyclists in the outer lanes;
    vans and trucks parked or driving: each kept off every footprint placed before it."""
    g = spec.camera_height
    half_fov = (spec.width / 2) / spec.focal
    counts = {"Pedestrian": int(rng.integers(0, spec.max_pedestrians + 1)),
              "Cyclist": int(rng.integers(0, spec.max_cyclists + 1)),
              "Van": int(rng.integers(0, spec.max_vans + 1)), "Truck": int(rng.integers(0, spec.max_trucks + 1))}
    placed: list[ObjectPlacement] = []
    for kind, n in counts.items():
        done = attempts = 0
        seed = obj = None
        while done < n and attempts < 40 * n:
            attempts += 1
            if obj is None:  # a new object after each one placed; a rejected one is tried elsewhere
                seed = int(rng.integers(0, 2**31 - 1))
                obj = build_street_object(kind, seed)
            z = float(spec.min_depth + (0.8 * spec.max_depth - spec.min_depth) * rng.random() ** 1.2)
            y, side = g, (-1 if rng.random() < 0.5 else 1)
            edge = road_left if side < 0 else road_right  # the curb; + side is outwards, - side onto the road
            along = -np.pi / 2 if side > 0 else np.pi / 2  # the car convention: right side drives away
            if kind == "Pedestrian":
                role = str(rng.choice(["sidewalk", "roadside", "crossing"], p=[0.45, 0.35, 0.2]))
                if role == "sidewalk":
                    x, y = edge + side * float(rng.uniform(0.4, min(sidewalk, 3.0) - 0.3)), g - 0.15
                elif role == "roadside":  # in the parking strip, between or beside parked cars
                    x = edge - side * float(rng.uniform(0.4, 2.3))
                else:
                    x = float(rng.uniform(road_left + 0.5, road_right - 0.5))
                ry = float(rng.uniform(-np.pi, np.pi))
            elif kind == "Cyclist":
                role = "lane"
                x = edge - side * float(rng.uniform(2.8, 3.6))  # the outer lane, just off the parking strip
                ry = along + float(rng.normal(0.0, 0.08))
            else:
                role = str(rng.choice(["parked", "driving"], p=[0.5, 0.5]))
                if role == "parked":
                    x = edge - side * (obj.width / 2 + float(rng.uniform(0.15, 0.5)))
                else:
                    x = float(rng.uniform(road_left + 2.5 + obj.width, road_right - 2.5 - obj.width))
                ry = along + float(rng.normal(0.0, 0.04))
            ry = float(np.arctan2(np.sin(ry), np.cos(ry)))
            x, z, ry = _round2(x), _round2(z), _round2(ry)
            if abs(x) > z * half_fov * 1.15 + 1.0 or (abs(x) < 1.6 and z < 6.0):
                continue
            fp = _footprint(x, z, ry, obj.length, obj.width, 0.0)
            if fp[:, 1].min() < 1.0:
                continue
            if kind in ("Van", "Truck", "Cyclist") and (fp[:, 0].min() < road_left + 0.1
                                                        or fp[:, 0].max() > road_right - 0.1):
                continue
            if any(_rects_overlap(_footprint(x, z, ry, obj.length, obj.width, 0.2), other) for other in footprints):
                continue
            palette = CLOTH_PALETTE if kind in ("Pedestrian", "Cyclist") else FLEET_PALETTE
            color = palette[int(rng.integers(len(palette)))] * float(rng.uniform(0.9, 1.05))
            placed.append(ObjectPlacement(kind, seed, _round2(obj.height), _round2(obj.width), _round2(obj.length),
                                          x, y, z, ry, tuple(np.clip(color, 0, 1).tolist()), role))
            footprints.append(fp)
            done += 1
            obj = None
    return tuple(placed)


def car_to_rect(vertices: np.ndarray, x: float, y: float, z: float, ry: float) -> np.ndarray:
    """Object frame (x along the length, y down, z across, bottom centre) -> rect camera frame."""
    return vertices @ rotation_y(ry).T + np.array([x, y, z])


def _quad(corners: np.ndarray, material: int) -> tuple:
    return corners, np.array([[0, 1, 2], [0, 2, 3]]), material, 0


def _box(lo: np.ndarray, hi: np.ndarray, material: int) -> tuple:
    b = trimesh.creation.box(bounds=np.stack([lo, hi]))
    return b.vertices, b.faces, material, 0


def build_scene(layout: Layout, spec: WorldSpec) -> tuple[Scene, list[CarMesh]]:
    g = spec.camera_height
    parts: list[tuple] = []
    z0, z1 = -80.0, 180.0
    # Road, then sidewalks (raised 15 cm) with their curbs; quads wound so normals point up (-y).
    parts.append(_quad(np.array([[layout.road_left, g, z0], [layout.road_left, g, z1],
                                 [layout.road_right, g, z1], [layout.road_right, g, z0]]), M.ASPHALT))
    for side in (-1, 1):
        inner = layout.road_left if side < 0 else layout.road_right
        outer = inner + side * (layout.sidewalk_width + 4.0)
        lo_x, hi_x = min(inner, outer), max(inner, outer)
        parts.append(_box(np.array([lo_x, g - 0.15, z0]), np.array([hi_x, g + 0.5, z1]), M.SIDEWALK))
    # Lane markings: dashed lines between lanes, 5 mm above the asphalt.
    y_paint = g - 0.005
    for x in layout.lane_lines:
        for zs in np.arange(z0, z1, 12.0):
            parts.append(_quad(np.array([[x - 0.07, y_paint, zs], [x - 0.07, y_paint, zs + 3.0],
                                         [x + 0.07, y_paint, zs + 3.0], [x + 0.07, y_paint, zs]]), M.LANE_PAINT))
    for x_face, bz0, bz1, height, depth, side in layout.buildings:
        x_back = x_face + side * depth
        parts.append(_box(np.array([min(x_face, x_back), g - 0.15 - height, bz0]),
                          np.array([max(x_face, x_back), g - 0.1, bz1]), M.FACADE))
    for x, z, height in layout.poles:
        cyl = trimesh.creation.cylinder(radius=0.1, height=height, sections=12)
        v = cyl.vertices[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # axis along -y (up)
        v = v + np.array([x, g - 0.15 - height / 2, z])
        parts.append((v, cyl.faces, M.POLE, 0))  # (x, y, z) -> (x, -z, y) is a proper rotation
    cars = []
    for k, car in enumerate(layout.cars, start=1):
        mesh = build_car_mesh(car.params)
        cars.append(mesh)
        v = car_to_rect(mesh.mesh.vertices, car.x, g, car.z, car.ry)
        # Body panels shade smoothly (as real paint does); creases, wheels and lamps stay sharp.
        normals = crease_corner_normals(v, mesh.mesh.faces, CAR_CREASE_DEG)
        parts.append((v, mesh.mesh.faces, mesh.face_material, k, normals))
    n_cars = len(layout.cars)
    for j, obj in enumerate(layout.others, start=n_cars + 1):
        mesh = build_street_object(obj.kind, obj.seed)
        parts.append((car_to_rect(mesh.vertices, obj.x, obj.y, obj.z, obj.ry), mesh.faces, mesh.face_material, j))
    # Object ids: cars 1..n_cars, then the other objects; each carries its own paint or clothing colour.
    colors = np.zeros((n_cars + len(layout.others) + 1, 3))
    for k, car in enumerate(layout.cars, start=1):
        colors[k] = car.color
    for j, obj in enumerate(layout.others, start=n_cars + 1):
        colors[j] = obj.color
    scene = Scene.from_parts(parts, colors, sun_direction=np.array(layout.sun), ground_y=g)
    return scene, cars


@dataclass
class Frame:
    """Everything written for one synthetic frame."""

    calib: Calibration
    image_2: np.ndarray
    image_3: np.ndarray
    depth_2: np.ndarray
    depth_3: np.ndarray
    disparity_2: np.ndarray
    disparity_3: np.ndarray
    instance_2: np.ndarray  # uint16, k = label line k (1-based)
    instance_3: np.ndarray
    velodyne: np.ndarray  # (N, 4) float32
    labels: list[LabelRecord]
    objects: list[dict] = field(default_factory=list)  # one row per labelled car


def _silhouette_pixels(triangles: np.ndarray, calib: Calibration,
                       rect: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the image_2 pixels the object alone covers (no occluders), by ray casting
    its own triangles (F, 3, 3) in its box's image rectangle."""
    u0, v0, u1, v1 = rect
    if u1 < u0 or v1 < v0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1, dtype=float), np.arange(v0, v1 + 1, dtype=float))
    K = calib.P2[:, :3]
    centre = calib.camera_center(2)
    dirs = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1) @ np.linalg.inv(K).T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    seen = rays_meet(triangles, np.broadcast_to(centre, dirs.shape), dirs)
    return vv.ravel()[seen].astype(np.int64), uu.ravel()[seen].astype(np.int64)


def make_labels(layout: Layout, scene: Scene, cars: list[CarMesh], object_id_2: np.ndarray,
                calib: Calibration, spec: WorldSpec) -> tuple[list[LabelRecord], np.ndarray, list[dict]]:
    """Label lines for the objects visible in image_2 (cars, then pedestrians, cyclists, vans and
    trucks), the scene object id -> label line map, and one row per line."""
    g = spec.camera_height
    W, H = spec.width, spec.height
    n_objects = len(layout.cars) + len(layout.others)
    counts = np.bincount(object_id_2.ravel(), minlength=n_objects + 1)
    # (scene id, class, bottom centre, ry, (h, w, l), colour, role, car params or None)
    placed = [(k, "Car", (car.x, g, car.z), car.ry, (car.params.height, car.params.width, car.params.length),
               car.color, car.role, car.params) for k, car in enumerate(layout.cars, start=1)]
    placed += [(k, o.kind, (o.x, o.y, o.z), o.ry, (o.height, o.width, o.length), o.color, o.role, None)
               for k, o in enumerate(layout.others, start=len(layout.cars) + 1)]
    entries = []
    for k, kind, (x, y, z), ry, (h, w, l), _, _, _ in placed:
        if counts[k] == 0:
            continue
        rows, cols = np.nonzero(object_id_2 == k)
        bbox = (float(cols.min()), float(rows.min()), float(cols.max()), float(rows.max()))
        box = Boxes3D([[x, y, z, h, w, l, ry]])
        bu0, bv0, bu1, bv1 = box.project(calib, camera=2).array[0]  # unclipped: truncation needs it
        area = max((bu1 - bu0) * (bv1 - bv0), 1e-9)
        inside = max(0.0, min(bu1, W - 1) - max(bu0, 0)) * max(0.0, min(bv1, H - 1) - max(bv0, 0))
        truncation = float(np.clip(1.0 - inside / area, 0.0, 1.0))
        rect = (int(max(np.floor(bu0), 0)), int(max(np.floor(bv0), 0)),
                int(min(np.ceil(bu1), W - 1)), int(min(np.ceil(bv1), H - 1)))
        triangles = scene.vertices[scene.faces[scene.face_object == k]]
        sil_rows, sil_cols = _silhouette_pixels(triangles, calib, rect)
        silhouette = max(len(sil_rows), int(counts[k]))
        visible = counts[k] / silhouette
        occluded = 0 if visible >= 0.95 else (1 if visible >= 0.5 else 2)
        dontcare = (bbox[3] - bbox[1] + 1) < spec.dontcare_height
        # Of its silhouette, the pixels a non-car object shows instead: what the occlusion rules of
        # render-pseudo-gt are measured on.
        in_front = object_id_2[sil_rows, sil_cols]
        by_others = int((in_front > len(layout.cars)).sum())
        entries.append((dontcare, z, k, bbox, truncation, occluded, int(counts[k]), silhouette, by_others))
    entries.sort(key=lambda e: (e[0], e[1]))  # objects by depth, DontCare lines last (as KITTI)
    line_of = np.zeros(n_objects + 1, np.uint16)
    labels: list[LabelRecord] = []
    objects: list[dict] = []
    car_fields = [f.name for f in dataclasses.fields(CarParams)]
    for line, (dontcare, _, k, bbox, truncation, occluded, visible_px, silhouette, by_others) in enumerate(entries,
                                                                                                           start=1):
        _, kind, (x, y, z), ry, (h, w, l), color, role, params = placed[k - 1]
        line_of[k] = line
        if dontcare:
            labels.append(LabelRecord("DontCare", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0),
                                      (-1000.0, -1000.0, -1000.0), -10.0, None))
        else:
            alpha = float(alpha_from_ry(ry, x, z))
            labels.append(LabelRecord(kind, round(truncation, 2), occluded, round(alpha, 2), bbox,
                                      (h, w, l), (x, y, z), ry, None))
        row = {"label_line": line, "label_type": labels[-1].type, "object_class": kind, "scene_index": k,
               "role": role, "x": x, "y": y, "z": z, "rotation_y": ry,
               "color_r": color[0], "color_g": color[1], "color_b": color[2],
               "visible_pixels_2": visible_px, "silhouette_pixels_2": silhouette,
               "hidden_by_others_2": by_others, "truncation": truncation, "occlusion": occluded}
        # The car family's parameters (None for the other objects, which are no car mesh).
        values = dataclasses.asdict(params) if params is not None else dict.fromkeys(car_fields)
        row.update({f"mesh_{key}": val for key, val in values.items()})
        objects.append(row)
    return labels, line_of, objects


def velo_to_rect_matrix(calib: Calibration) -> np.ndarray:
    """4x4 velodyne -> rect camera frame (R0_rect applied after Tr_velo_to_cam, as KITTI does)."""
    T = np.eye(4)
    T[:3, :3] = calib.R0_rect @ calib.Tr_velo_to_cam[:, :3]
    T[:3, 3] = calib.R0_rect @ calib.Tr_velo_to_cam[:, 3]
    return T


def frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index]))


def generate_frame(spec: WorldSpec, seed: int, index: int) -> Frame:
    rng = frame_rng(seed, index)
    calib = spec.calibration()
    layout = sample_layout(spec, rng)
    scene, cars = build_scene(layout, spec)
    caster = RayCaster(scene)
    exposure_r = float(1.0 + rng.normal(0.0, spec.exposure_jitter))
    texture_seed = int(rng.integers(0, 2**31 - 1))  # one per frame, shared by both views
    left = render_view(scene, caster, calib.P2, spec.width, spec.height, rng=rng, exposure=1.0,
                       noise_sigma=spec.noise_sigma, view_name="left", texture_seed=texture_seed)
    right = render_view(scene, caster, calib.P3, spec.width, spec.height, rng=rng, exposure=exposure_r,
                        noise_sigma=spec.noise_sigma, view_name="right", texture_seed=texture_seed)
    lidar = scan(scene, caster, velo_to_rect_matrix(calib), LidarSpec(dropout=spec.lidar_dropout), rng)
    labels, line_of, objects = make_labels(layout, scene, cars, left.object_id, calib, spec)
    fb = spec.focal * spec.baseline

    def disparity(depth: np.ndarray) -> np.ndarray:
        out = np.zeros(depth.shape, np.float32)
        hit = depth > 0
        out[hit] = (fb / depth[hit].astype(np.float64)).astype(np.float32)
        return out

    lidar_counts = np.bincount(lidar.object_id, minlength=len(layout.cars) + len(layout.others) + 1)
    for row in objects:
        row["lidar_points"] = int(lidar_counts[row["scene_index"]])
    return Frame(
        calib=calib, image_2=left.image, image_3=right.image, depth_2=left.depth, depth_3=right.depth,
        disparity_2=disparity(left.depth), disparity_3=disparity(right.depth),
        instance_2=line_of[left.object_id], instance_3=line_of[right.object_id],
        velodyne=lidar.points, labels=labels, objects=objects,
    )
