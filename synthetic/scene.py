"""The synthetic road scene: static background plus placed cars, as one triangle soup."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scene:
    """All geometry of one frame in the KITTI rectified camera frame (x right, y down, z forward).

    Triangles of every object are concatenated so that one ray-casting structure serves the whole
    frame. ``face_object`` is 0 for background and k >= 1 for the car with instance id k (the
    renderer reports it per pixel, which gives the instance masks). ``car_colors[k]`` is the paint
    colour (RGB 0..1) of car k; row 0 is unused.
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_material: np.ndarray  # (F,) int16, index into materials.MATERIALS
    face_object: np.ndarray  # (F,) int32
    car_colors: np.ndarray  # (n_cars + 1, 3) float64
    sun_direction: np.ndarray = field(default_factory=lambda: np.array([0.4, -0.8, 0.45]))  # towards the sun
    ground_y: float = 1.65
    # Shading normals at each face's three corners (F, 3, 3), or None for flat shading everywhere.
    # Smooth surfaces (car bodies) interpolate them; flat faces repeat their face normal.
    corner_normals: np.ndarray | None = None

    @classmethod
    def from_parts(
        cls,
        parts: "list[tuple[np.ndarray, np.ndarray, np.ndarray | int, int]]",
        car_colors: np.ndarray,
        **kwargs: object,
    ) -> "Scene":
        """Concatenate ``(vertices, faces, material (one id or one per face), object id)`` parts.

        A part may carry a fifth element, its corner normals (F, 3, 3); parts without them are
        shaded flat."""
        verts, faces, mats, objs, corners, offset = [], [], [], [], [], 0
        for part in parts:
            v, f, material, obj = part[:4]
            f = np.asarray(f, np.int64).reshape(-1, 3)
            v = np.asarray(v, np.float64).reshape(-1, 3)
            verts.append(v)
            faces.append(f + offset)
            mats.append(np.broadcast_to(np.asarray(material, np.int16), (len(f),)))
            objs.append(np.full(len(f), obj, np.int32))
            corners.append(part[4] if len(part) > 4 and part[4] is not None else None)
            offset += len(v)
        if not parts:
            verts, faces = [np.zeros((0, 3))], [np.zeros((0, 3), np.int64)]
            mats, objs = [np.zeros(0, np.int16)], [np.zeros(0, np.int32)]
        corner_normals = None
        if any(c is not None for c in corners):
            filled = []
            all_verts = np.concatenate(verts)  # faces index the concatenation
            for v, f, c in zip(verts, faces, corners):
                if c is None:  # flat: the face normal at all three corners
                    tri = all_verts[f]
                    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
                    c = np.repeat(n[:, None, :], 3, axis=1)
                filled.append(np.asarray(c, np.float64))
            corner_normals = np.concatenate(filled)
        return cls(np.concatenate(verts), np.concatenate(faces), np.concatenate(mats).astype(np.int16),
                   np.concatenate(objs), np.asarray(car_colors, np.float64), corner_normals=corner_normals,
                   **kwargs)

    def __post_init__(self) -> None:
        n_faces = len(self.faces)
        if not (len(self.face_material) == len(self.face_object) == n_faces):
            raise ValueError("face_material and face_object must have one entry per face")
        self.sun_direction = np.asarray(self.sun_direction, float) / np.linalg.norm(self.sun_direction)
        if self.corner_normals is not None and self.corner_normals.shape != (n_faces, 3, 3):
            raise ValueError(f"corner_normals must be (F, 3, 3) = ({n_faces}, 3, 3)")


def crease_corner_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 35.0) -> np.ndarray:
    """Smooth shading normals at each face corner (F, 3, 3), kept sharp across creases.

    The normal at corner (f, v) averages, weighted by area, the normals of the faces around vertex
    v that turn by less than ``crease_deg`` from face f; so a smooth panel shades smoothly while a
    sharp edge (a sill, a bumper corner) stays sharp.
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    tri = np.asarray(vertices, np.float64)[faces]
    area_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    unit = area_n / np.maximum(np.linalg.norm(area_n, axis=1, keepdims=True), 1e-300)
    if len(faces) == 0:
        return np.zeros((0, 3, 3))
    corner_v = faces.ravel()  # corner k = 3 f + c sits on vertex corner_v[k]
    corner_f = np.repeat(np.arange(len(faces)), 3)
    by_vertex = np.argsort(corner_v, kind="stable")
    faces_by_vertex = corner_f[by_vertex]  # faces around each vertex, grouped by vertex
    counts = np.bincount(corner_v)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # Every (corner, face around the corner's vertex) pair: sum over vertices of valence squared.
    n_pairs = counts[corner_v]
    pair_corner = np.repeat(np.arange(len(corner_v)), n_pairs)
    first = np.concatenate([[0], np.cumsum(n_pairs)[:-1]])
    j = np.arange(len(pair_corner)) - np.repeat(first, n_pairs)
    partner = faces_by_vertex[starts[corner_v[pair_corner]] + j]
    own = corner_f[pair_corner]
    smooth = np.einsum("ij,ij->i", unit[partner], unit[own]) >= np.cos(np.deg2rad(crease_deg))
    summed = np.stack([np.bincount(pair_corner, weights=smooth * area_n[partner, d], minlength=len(corner_v))
                       for d in range(3)], axis=1).reshape(-1, 3, 3)
    length = np.linalg.norm(summed, axis=2, keepdims=True)
    return np.where(length > 0, summed / np.maximum(length, 1e-300), unit[:, None, :])
