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

    def __post_init__(self) -> None:
        n_faces = len(self.faces)
        if not (len(self.face_material) == len(self.face_object) == n_faces):
            raise ValueError("face_material and face_object must have one entry per face")
        self.sun_direction = np.asarray(self.sun_direction, float) / np.linalg.norm(self.sun_direction)
