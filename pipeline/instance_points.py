"""The points a shape is fitted to: an instance's LiDAR returns ("vob") or back-projected stereo
pixels ("pob", no LiDAR at all), kept when inside the instance's GT 3D box and moved into its
object frame (x along the heading, y down, z to the car's left, origin at the bottom centre).

Points close to the box bottom are dropped (``ground_clearance``): the box sits on the road, and road
returns inside its footprint would otherwise pull the shape's underside down to the ground.
"""
from __future__ import annotations

import numpy as np

from pipeline.geometry import Boxes3D, Calibration


def in_box_mask(rect_points: np.ndarray, box: Boxes3D, enlarge: float, ground_clearance: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(keep (N,) bool, the points in the box's object frame (N, 3)) for rect-frame points and one
    box: inside it with every half-extent enlarged by ``enlarge`` metres and the bottom raised by
    ``ground_clearance``. Non-finite points are never kept."""
    p = np.asarray(rect_points, np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        obj = box.rect_to_object(np.where(np.isfinite(p), p, 0.0), 0)
        h, w, l = box.dimensions[0]
        keep = (np.all(np.isfinite(p), axis=1) & (np.abs(obj[:, 0]) <= l / 2 + enlarge)
                & (np.abs(obj[:, 2]) <= w / 2 + enlarge) & (obj[:, 1] >= -h - enlarge)
                & (obj[:, 1] <= -ground_clearance))
    return keep, obj


def points_in_object_frame(rect_points: np.ndarray, box: Boxes3D, enlarge: float,
                           ground_clearance: float) -> np.ndarray:
    """The points ``in_box_mask`` keeps, in the box's object frame."""
    keep, obj = in_box_mask(rect_points, box, enlarge, ground_clearance)
    return obj[keep]


class FramePoints:
    """A frame's rect-frame points, sorted once along x so that each box only looks at the points
    near it (a vertical cylinder around the box; the result is the points in their original order,
    exactly those ``points_in_object_frame`` would keep from all of them)."""

    def __init__(self, rect_points: np.ndarray) -> None:
        p = np.asarray(rect_points, np.float64).reshape(-1, 3)
        self.points = p[np.all(np.isfinite(p), axis=1)]
        self._order = np.argsort(self.points[:, 0], kind="stable")
        self._xs = self.points[self._order, 0]

    def near(self, box: Boxes3D, enlarge: float) -> np.ndarray:
        h, w, l = box.dimensions[0]
        x, _, z = box.location[0]
        r = float(np.hypot(l / 2 + enlarge, w / 2 + enlarge))
        lo = int(np.searchsorted(self._xs, x - r, side="left"))
        hi = int(np.searchsorted(self._xs, x + r, side="right"))
        idx = self._order[lo:hi]
        idx = np.sort(idx[np.abs(self.points[idx, 2] - z) <= r])
        return self.points[idx]


def disparity_points(disparity: np.ndarray, calib: Calibration, bbox: tuple[float, float, float, float]) -> np.ndarray:
    """Rect-frame points of the valid (> 0, finite) disparity pixels inside a 2D box (x1, y1, x2,
    y2 in image_2 pixels, pixel centres at integer coordinates as KITTI's boxes)."""
    h, w = disparity.shape
    x1, y1, x2, y2 = bbox
    u0, v0 = max(0, int(np.floor(x1))), max(0, int(np.floor(y1)))
    u1, v1 = min(w - 1, int(np.ceil(x2))), min(h - 1, int(np.ceil(y2)))
    if u1 < u0 or v1 < v0:
        return np.zeros((0, 3))
    crop = np.asarray(disparity[v0:v1 + 1, u0:u1 + 1], np.float64)
    vv, uu = np.nonzero(np.isfinite(crop) & (crop > 0))
    d = crop[vv, uu]
    depth = calib.fu * calib.baseline / d
    return calib.img_to_rect(uu + u0, vv + v0, depth)


def subsample(points: np.ndarray, max_points: int, seed: list[int]) -> np.ndarray:
    """At most ``max_points`` of ``points``, drawn without replacement (deterministic for a seed),
    in their original order."""
    if len(points) <= max_points:
        return points
    pick = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(pick)]
