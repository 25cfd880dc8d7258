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

    @classmethod
    def from_parts(
        cls,
        parts: "list[tuple[np.ndarray, np.ndarray, np.ndarray | int, int]]",
        car_colors: np.ndarray,
        **kwargs: object,
    ) -> "Scene":
        """Concatenate ``(vertices, faces, material (one id or one per face), object id)`` parts."""
        verts, faces, mats, objs, offset = [], [], [], [], 0
        for v, f, material, obj in parts:
            f = np.asarray(f, np.int64)
            verts.append(np.asarray(v, np.float64).reshape(-1, 3))
            faces.append(f.reshape(-1, 3) + offset)
            mats.append(np.broadcast_to(np.asarray(material, np.int16), (len(f),)))
            objs.append(np.full(len(f), obj, np.int32))
            offset += len(verts[-1])
        if not parts:
            verts, faces = [np.zeros((0, 3))], [np.zeros((0, 3), np.int64)]
            mats, objs = [np.zeros(0, np.int16)], [np.zeros(0, np.int32)]
        return cls(np.concatenate(verts), np.concatenate(faces), np.concatenate(mats).astype(np.int16),
                   np.concatenate(objs), np.asarray(car_colors, np.float64), **kwargs)

    def __post_init__(self) -> None:
        n_faces = len(self.faces)
        if not (len(self.face_material) == len(self.face_object) == n_faces):
            raise ValueError("face_material and face_object must have one entry per face")
        self.sun_direction = np.asarray(self.sun_direction, float) / np.linalg.norm(self.sun_direction)
