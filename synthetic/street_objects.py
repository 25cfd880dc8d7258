"""What stands between the camera and cars on a real street: pedestrians, cyclists, vans and trucks.

Each is a small triangle soup in the car family's object frame (origin at the bottom centre of its
box, x along the length with the front at +x, y down, z across), labelled with the KITTI class it
would carry and a box that is the mesh's exact bounds (so a label's box encloses the object, as
KITTI's annotators draw it). The figures are simple on purpose: capsule limbs and a sphere head for
a person, a frame of rods between two wheels for a bicycle, boxes for a van's or a truck's body.
What matters for the pseudo-GT is that they hide cars at the right depth, in both views and in the
LiDAR, and that the exact GT knows which pixels they took.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh

from synthetic import materials as M


@dataclass(frozen=True)
class StreetObject:
    """One object's mesh in its object frame, its per-face materials, and its labelled size."""

    kind: str
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    face_material: np.ndarray  # (F,) int16
    height: float
    width: float
    length: float


def _placed(mesh: trimesh.Trimesh, material: int, shift=(0.0, 0.0, 0.0)) -> tuple:
    return mesh.vertices + np.asarray(shift, float), mesh.faces, material


def _rod(a: np.ndarray, b: np.ndarray, radius: float, material: int, sections: int = 8) -> tuple:
    """A closed cylinder from point a to point b."""
    mesh = trimesh.creation.cylinder(radius=radius, segment=np.array([a, b], float), sections=sections)
    return mesh.vertices, mesh.faces, material


def _capsule(a, b, radius: float, material: int) -> tuple:
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    mesh = trimesh.creation.capsule(height=max(length, 1e-3), radius=radius, count=[8, 6])
    # trimesh's capsule is centred on the origin, its sphere centres at z = -+height/2: rotate +z
    # onto d, then move the centre to the middle of a and b.
    axis = d / max(length, 1e-9)
    rot = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis)
    v = mesh.vertices @ rot[:3, :3].T + (a + b) / 2
    return v, mesh.faces, material


def _box(lo, hi, material: int) -> tuple:
    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return b.vertices, b.faces, material


def _wheel(x: float, y: float, z: float, radius: float, width: float, material: int = M.TYRE) -> tuple:
    """A wheel standing upright, its axle along z."""
    return _rod([x, y, z - width / 2], [x, y, z + width / 2], radius, material, sections=16)


def _assemble(kind: str, parts: list[tuple]) -> StreetObject:
    verts, faces, mats, offset = [], [], [], 0
    for v, f, m in parts:
        verts.append(np.asarray(v, float))
        faces.append(np.asarray(f, np.int64) + offset)
        mats.append(np.full(len(f), m, np.int16))
        offset += len(v)
    v = np.concatenate(verts)
    lo, hi = v.min(axis=0), v.max(axis=0)
    # Bottom centre of the bounds to the origin: the labelled box is the mesh's exact bounds.
    v = v - np.array([(lo[0] + hi[0]) / 2, hi[1], (lo[2] + hi[2]) / 2])
    size = hi - lo
    return StreetObject(kind, v, np.concatenate(faces), np.concatenate(mats),
                        height=float(size[1]), width=float(size[2]), length=float(size[0]))


def pedestrian(rng: np.random.Generator) -> StreetObject:
    """A walking person: legs mid-stride, arms swinging, a torso, a head (1.5-1.95 m)."""
    h = float(rng.uniform(1.5, 1.95))
    s = h / 1.75
    stride = float(rng.uniform(0.0, 0.28)) * s
    hip, shoulder = 0.50 * h, 0.82 * h
    parts = []
    for side, sign in ((-0.1 * s, 1.0), (0.1 * s, -1.0)):
        foot = np.array([sign * stride, -0.06 * s, side])
        parts.append(_capsule(foot, [0.0, -hip, side], 0.075 * s, M.CLOTH))
        hand = np.array([-sign * 0.7 * stride, -0.47 * h, side * 2.5])
        parts.append(_capsule([0.0, -shoulder + 0.04 * s, side * 2.3], hand, 0.045 * s, M.CLOTH))
    # The torso from the hips to the shoulders (the capsule's caps included), centred between them.
    torso = trimesh.creation.capsule(height=shoulder - hip - 0.3 * s, radius=0.15 * s, count=[10, 6])
    tv = torso.vertices[:, [0, 2, 1]] * np.array([0.75, -1.0, 1.3])  # along -y, deeper across than along
    parts.append((tv + np.array([0.0, -(hip + shoulder) / 2, 0.0]), torso.faces, M.CLOTH))
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.11 * s)
    parts.append(_placed(head, M.SKIN, (0.02 * s, -h + 0.11 * s, 0.0)))
    return _assemble("Pedestrian", parts)


def cyclist(rng: np.random.Generator) -> StreetObject:
    """A rider on a bicycle: two wheels, a frame of rods, the rider leaning over the bars."""
    r = float(rng.uniform(0.31, 0.35))
    base = float(rng.uniform(1.0, 1.1))
    rear, front = np.array([-base / 2, -r, 0.0]), np.array([base / 2, -r, 0.0])
    crank = np.array([-0.05, -r + 0.02, 0.0])
    seat = np.array([-0.22, -r - 0.55, 0.0])
    bars = np.array([base / 2 - 0.12, -r - 0.62, 0.0])
    parts = [_wheel(*rear, r, 0.04), _wheel(*front, r, 0.04)]
    for a, b in ((rear, crank), (crank, seat), (seat, rear), (seat, bars), (crank, bars), (bars, front)):
        parts.append(_rod(a, b, 0.018, M.POLE))
    lean = float(rng.uniform(0.35, 0.6))
    hips = seat + np.array([0.0, -0.06, 0.0])
    shoulders = hips + np.array([lean * 0.55, -0.55 * np.cos(lean * 0.6), 0.0])
    for z in (-0.1, 0.1):
        knee = np.array([0.12, hips[1] + 0.2, z * 1.3])
        parts.append(_capsule(hips + [0, 0, z], knee, 0.07, M.CLOTH))
        parts.append(_capsule(knee, crank + [0.0, -0.04, z * 1.5], 0.055, M.CLOTH))
        parts.append(_capsule(shoulders + [0, 0.04, z * 2.0], bars + [0, 0, z * 2.2], 0.04, M.CLOTH))
    parts.append(_capsule(hips, shoulders, 0.15, M.CLOTH))
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.11)
    parts.append(_placed(head, M.SKIN, shoulders + np.array([0.08, -0.2, 0.0])))
    return _assemble("Cyclist", parts)


def van(rng: np.random.Generator) -> StreetObject:
    """A delivery van: a tall body, a lower nose, a windshield and cab side windows, four wheels."""
    L, W, H = float(rng.uniform(4.8, 5.6)), float(rng.uniform(1.9, 2.05)), float(rng.uniform(1.95, 2.5))
    r, clear = 0.33, 0.22
    nose = 0.8
    x0, x1 = -L / 2, L / 2
    parts = [_box([x0, -H, -W / 2], [x1 - nose, -clear, W / 2], M.PAINT),  # cargo body and cab
             _box([x1 - nose, -0.55 * H, -W / 2 + 0.05], [x1, -clear, W / 2 - 0.05], M.PAINT)]  # nose
    # Windshield and cab side windows: glass slabs standing 1 cm proud of the body.
    parts.append(_box([x1 - nose - 0.01, -0.92 * H, -W / 2 + 0.12], [x1 - nose + 0.02, -0.6 * H, W / 2 - 0.12],
                      M.GLASS))
    for z in (-W / 2 - 0.01, W / 2 - 0.01):
        parts.append(_box([x1 - nose - 0.9, -0.9 * H, z], [x1 - nose - 0.1, -0.62 * H, z + 0.02], M.GLASS))
    for x in (x0 + 0.8, x1 - 1.05):
        for z in (-W / 2 + 0.15, W / 2 - 0.15):
            parts.append(_wheel(x, -r, z, r, 0.22))
    parts.append(_box([x1 - 0.02, -0.5 * H, -W / 2 + 0.12], [x1, -0.42 * H, -W / 2 + 0.35], M.LIGHT_FRONT))
    parts.append(_box([x1 - 0.02, -0.5 * H, W / 2 - 0.35], [x1, -0.42 * H, W / 2 - 0.12], M.LIGHT_FRONT))
    return _assemble("Van", parts)


def truck(rng: np.random.Generator) -> StreetObject:
    """A box truck: a cab with a windshield in front of a taller cargo box, six wheels."""
    L, W, H = float(rng.uniform(6.5, 10.0)), float(rng.uniform(2.4, 2.55)), float(rng.uniform(2.9, 3.6))
    r, clear = 0.5, 0.45
    cab = 2.1
    x0, x1 = -L / 2, L / 2
    parts = [_box([x0, -H, -W / 2], [x1 - cab - 0.15, -clear - 0.35, W / 2], M.PAINT),  # cargo box
             _box([x0, -clear - 0.35, -W / 2 + 0.1], [x1 - cab, -clear, W / 2 - 0.1], M.POLE),  # chassis
             _box([x1 - cab, -0.8 * H, -W / 2 + 0.05], [x1, -clear, W / 2 - 0.05], M.PAINT)]  # cab
    parts.append(_box([x1 - 0.01, -0.77 * H, -W / 2 + 0.2], [x1 + 0.02, -0.55 * H, W / 2 - 0.2], M.GLASS))
    for x in (x0 + 1.0, x0 + 2.1, x1 - 1.2):
        for z in (-W / 2 + 0.25, W / 2 - 0.25):
            parts.append(_wheel(x, -r, z, r, 0.35))
    return _assemble("Truck", parts)


BUILDERS = {"Pedestrian": pedestrian, "Cyclist": cyclist, "Van": van, "Truck": truck}
# The KITTI classes these objects are labelled with; each builder draws sizes within KITTI's usual
# range for its class (metres).
KINDS = tuple(BUILDERS)


@functools.lru_cache(maxsize=64)
def build(kind: str, seed: int) -> StreetObject:
    """The object of ``kind`` for a seed (deterministic; cached, as a frame's layout and its scene
    both ask for it: treat the arrays as read-only)."""
    try:
        fn = BUILDERS[kind]
    except KeyError:
        raise ValueError(f"unknown street object {kind!r}; known: {sorted(BUILDERS)}") from None
    return fn(np.random.default_rng(seed))
