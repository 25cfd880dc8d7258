"""The points a shape is fitted to: an instance's LiDAR returns ("vob") or back-projected stereo
pixels ("pob", no LiDAR at all), kept when inside the instance's GT 3D box and moved into its
object frame (x along the heading, y down, z to the car's left, origin at the bottom centre).

Points close to the box bottom are dropped (``ground_clearance``): the box sits on the road, and road
returns inside its footprint would otherwise pull the shape's underside down to the ground.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from kitti.geometry import Boxes3D, Calibration, in_object_box


def in_box_mask(rect_points: np.ndarray, box: Boxes3D, enlarge: float, ground_clearance: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(keep (N,) bool, the points in the box's object frame (N, 3)) for rect-frame points and one
    box: inside it with every half-extent enlarged by ``enlarge`` metres and the bottom raised by
    ``ground_clearance``. Non-finite points are never kept."""
    p = np.asarray(rect_points, np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        obj = box.rect_to_object(np.where(np.isfinite(p), p, 0.0), 0)
        keep = np.all(np.isfinite(p), axis=1) & in_object_box(obj, box.dimensions[0], enlarge, -ground_clearance)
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
        self._order = np.argsort(self.points[:, 0])  # any order among ties: near() sorts its picks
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


class FrameRays:
    """A frame's sensor rays, from ``origin`` (the LiDAR, or camera 2 for stereo points) to each
    finite return, for sampling the space they crossed. Indexed by azimuth around the origin, so a
    box only looks at the rays within its angular extent (the result equals testing every ray).

    Space a ray crossed before its return is empty. ``free_space`` samples it inside one box, for
    the rays that leave the box before their return (past the car: a neighbour, the road, through
    a pickup's bed): what the shape fit's L_free keeps the shape out of (``shape_prior.objective``).
    A ray that ends inside the box ends on the car, or on its inside through a window (real LiDAR
    sees through glass), and is left out: its stretch in front of the car changed nothing measured
    on the synthetic set, and on real frames it carved cabins away."""

    def __init__(self, origin: np.ndarray, returns: np.ndarray) -> None:
        p = np.asarray(returns, np.float64).reshape(-1, 3)
        self.origin = np.asarray(origin, np.float64).reshape(3)
        if not np.all(np.isfinite(self.origin)):
            raise ValueError(f"the rays' origin must be finite, got {self.origin.tolist()}")
        self.returns = p if np.isfinite(p).all() else p[np.isfinite(p).all(axis=1)]
        dx, dz = self.returns[:, 0] - self.origin[0], self.returns[:, 2] - self.origin[2]
        azimuth = np.arctan2(dx, dz)
        self._order = np.argsort(azimuth)  # any order: each box sorts its picks
        self._azimuth = azimuth[self._order]
        self._range = np.sqrt(dx * dx + dz * dz)

    def _candidates(self, box: Boxes3D) -> np.ndarray:
        """Indices (ascending) of the rays whose horizontal extent can reach the box's footprint."""
        h, w, l = box.dimensions[0]
        x, _, z = box.location[0]
        r = float(np.hypot(l / 2, w / 2))
        cx, cz = x - self.origin[0], z - self.origin[2]
        dist = float(np.hypot(cx, cz))
        if dist <= r:  # the origin is within the footprint's circle: any ray may cross it
            return np.arange(len(self.returns))
        centre, half = float(np.arctan2(cx, cz)), float(np.arcsin(r / dist))
        lo, hi = centre - half, centre + half
        windows = [(lo, hi)]
        if lo < -np.pi:
            windows = [(-np.pi, hi), (lo + 2 * np.pi, np.pi)]
        elif hi > np.pi:
            windows = [(lo, np.pi), (-np.pi, hi - 2 * np.pi)]
        spans = [(np.searchsorted(self._azimuth, a, "left"), np.searchsorted(self._azimuth, b, "right")) for a, b in windows]
        idx = np.concatenate([self._order[i:j] for i, j in spans])
        return np.sort(idx[self._range[idx] >= dist - r])

    def free_space(self, box: Boxes3D, margin: float, step: float, ground_clearance: float,
                   max_samples: int, seed: list[int]) -> np.ndarray:
        """(M, 3) object-frame samples of the rays' free stretch inside the box (from
        ``ground_clearance`` above its bottom up; the hinge of L_dim covers outside it): each ray
        that leaves the box at least ``margin`` metres before its return, from where it enters the
        box to where it leaves, sampled every ``step`` metres at most (the midpoints of equal
        pieces, at least one per ray), then at most ``max_samples`` of them (a seeded subset, in
        order)."""
        if not (margin >= 0 and step > 0 and max_samples >= 0):
            raise ValueError("free space needs margin >= 0, step > 0, max_samples >= 0; "
                             f"got {margin}, {step}, {max_samples}")
        h, w, l = box.dimensions[0]
        idx = self._candidates(box)
        if not len(idx) or max_samples == 0:
            return np.zeros((0, 3))
        o = box.rect_to_object(self.origin[None], 0)[0]
        d = box.rect_to_object(self.returns[idx], 0) - o
        lower = np.array([-l / 2, -h, -w / 2])
        upper = np.array([l / 2, -ground_clearance, w / 2])
        with np.errstate(divide="ignore", invalid="ignore"):  # slabs: a ray parallel to one gives +-inf or NaN
            t1, t2 = (lower - o) / d, (upper - o) / d
        inside_slab = (o >= lower) & (o <= upper)
        t_in = np.where(d == 0, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
        t_out = np.where(d == 0, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
        length = np.linalg.norm(d, axis=1)
        with np.errstate(divide="ignore"):
            start = np.maximum(t_in.max(axis=1), 0.0)
            end = t_out.min(axis=1)
            keep = (end > start) & (length > 0) & (end <= 1.0 - margin / length)
        if not keep.any():
            return np.zeros((0, 3))
        start, end, d, length = start[keep], end[keep], d[keep], length[keep]
        n = np.ceil((end - start) * length / step - 1e-9).astype(np.int64) + 1  # 2 m / 0.1 m is 20 pieces + 1
        ray = np.repeat(np.arange(len(n)), n)
        piece = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        t = start[ray] + (piece + 0.5) / n[ray] * (end - start)[ray]
        samples = o + t[:, None] * d[ray]
        if len(samples) > max_samples:
            pick = np.random.default_rng(seed).choice(len(samples), size=max_samples, replace=False)
            samples = samples[np.sort(pick)]
        return samples


LIDAR_CHECK_STATUSES = ("ok", "no_points", "not_rendered")


def lidar_depth_check(calib: Calibration, lidar_rect: np.ndarray, disparity: np.ndarray, instance: np.ndarray,
                      cars: Sequence[Mapping], enlarge: float, ground_clearance: float) -> list[dict]:
    """A rendered disparity map against LiDAR, per car: each LiDAR point (rect frame, in front of
    the camera) projects to its nearest pixel of camera 2; the map's depth there, ``fu * b / d``,
    is compared with the point's depth. Two point sets per car: those in its rendered mask
    (``instance == line``) and inside its box enlarged by ``enlarge`` m with the bottom raised by
    ``ground_clearance`` (the car's own surface), and every point in the mask (the LiDAR sits
    0.27 m behind camera 2 and sees some road and wall the car hides from the camera).

    ``cars``: rows with ``line`` and the box (``loc_x, loc_y, loc_z, h, w, l, ry``). Per car: its
    status (``not_rendered``: no mask pixel; ``no_points``: no LiDAR point in mask and box), point
    counts, and the median absolute and median signed (rendered - LiDAR) depth errors in metres."""
    pts = np.asarray(lidar_rect, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > 0.5)]
    uv, depth = calib.rect_to_img(pts, 2)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    height, width = instance.shape
    seen = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    pts, u, v, depth = pts[seen], u[seen], v[seen], depth[seen]
    owner = instance[v, u]
    d = disparity[v, u].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        rendered = np.where(d > 0, calib.fu * calib.baseline / d, np.nan)
    out = []
    for row in cars:
        line = int(row["line"])
        hit = (owner == line) & np.isfinite(rendered)
        result = {"line": line, "mask_pixels": int((instance == line).sum()), "lidar_in_mask": int(hit.sum()),
                  "lidar_in_mask_and_box": 0, "median_abs_depth_error_m": None, "median_depth_error_m": None,
                  "median_abs_depth_error_all_in_mask_m": None}
        if hit.any():
            in_box = np.zeros(len(pts), bool)
            in_box[hit] = in_box_mask(pts[hit], Boxes3D.from_rows([row]), enlarge, ground_clearance)[0]
            err = rendered - depth
            result["median_abs_depth_error_all_in_mask_m"] = float(np.median(np.abs(err[hit])))
            own = hit & in_box
            result["lidar_in_mask_and_box"] = int(own.sum())
            if own.any():
                result["median_abs_depth_error_m"] = float(np.median(np.abs(err[own])))
                result["median_depth_error_m"] = float(np.median(err[own]))
        result["status"] = ("not_rendered" if result["mask_pixels"] == 0
                            else "ok" if result["lidar_in_mask_and_box"] else "no_points")
        out.append(result)
    return out
