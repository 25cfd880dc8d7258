"""Material table of the synthetic world.

Every triangle of a synthetic scene carries one material id, an index into ``MATERIALS``. The ids of
the car materials equal the ones the procedural car family writes (``synthetic.cars``) so that a car
mesh can be dropped into a scene without remapping.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """Shading parameters of one surface kind.

    ``texture`` names a procedural texture evaluated in world coordinates (so that both cameras see
    the same pattern at the same 3D point, which is what makes stereo matching possible), or ``None``
    for a uniform colour. ``reflectivity`` is the weight of the one-bounce mirror reflection; it is
    evaluated per camera, so reflections move between the two views. ``lidar_reflectance`` is the
    value the simulated LiDAR reports (0..1).
    """

    name: str
    base_color: tuple[float, float, float]
    diffuse: float
    specular: float
    shininess: float
    reflectivity: float
    texture: str | None
    lidar_reflectance: float


# Car materials first: ids 0..4 are shared with synthetic.cars.
PAINT, GLASS, TYRE, LIGHT_FRONT, LIGHT_REAR = 0, 1, 2, 3, 4
ASPHALT, LANE_PAINT, SIDEWALK, CURB, FACADE, POLE = 5, 6, 7, 8, 9, 10
# People (synthetic.street_objects): clothing takes each object's own colour, as paint does.
CLOTH, SKIN = 11, 12

MATERIALS: tuple[Material, ...] = (
    # base_color of PAINT is replaced per car (each car has its own colour).
    Material("paint", (0.6, 0.1, 0.1), 0.75, 0.5, 60.0, 0.06, "car_paint", 0.3),
    Material("glass", (0.12, 0.125, 0.135), 0.6, 1.0, 200.0, 0.08, "car_glass", 0.05),
    Material("tyre", (0.04, 0.04, 0.04), 0.9, 0.05, 8.0, 0.0, "tyre", 0.1),
    Material("light_front", (0.9, 0.9, 0.85), 0.7, 0.8, 60.0, 0.2, None, 0.6),
    Material("light_rear", (0.7, 0.05, 0.05), 0.7, 0.8, 60.0, 0.2, None, 0.6),
    Material("asphalt", (0.28, 0.28, 0.29), 0.95, 0.05, 10.0, 0.0, "asphalt", 0.15),
    Material("lane_paint", (0.85, 0.85, 0.82), 0.95, 0.1, 10.0, 0.0, "asphalt", 0.5),
    Material("sidewalk", (0.55, 0.53, 0.5), 0.95, 0.05, 10.0, 0.0, "paving", 0.3),
    Material("curb", (0.62, 0.62, 0.6), 0.95, 0.05, 10.0, 0.0, "paving", 0.35),
    Material("facade", (0.6, 0.5, 0.42), 0.95, 0.05, 10.0, 0.0, "facade", 0.4),
    Material("pole", (0.45, 0.45, 0.47), 0.8, 0.3, 30.0, 0.0, "asphalt", 0.5),
    # base_color of CLOTH is replaced per object.
    Material("cloth", (0.3, 0.3, 0.35), 0.95, 0.05, 10.0, 0.0, "cloth", 0.25),
    Material("skin", (0.62, 0.47, 0.38), 0.9, 0.2, 20.0, 0.0, None, 0.35),
)

#: Materials whose colour is the object's own (``Scene.car_colors``), not the table's.
OBJECT_COLOURED = (PAINT, CLOTH)

CAR_MATERIAL_IDS = (PAINT, GLASS, TYRE, LIGHT_FRONT, LIGHT_REAR)
