"""Calibration and box geometry in KITTI's rectified camera frame.

Library code: no file formats here (see ``kitti.formats``), only numpy. Every array that a
structure holds is float64 and read-only, so a structure can be shared without defensive copies.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "Calibration",
    "Boxes3D",
    "Boxes2D",
    "alpha_from_ry",
    "ry_from_alpha",
    "wrap_angle",
    "rotation_y",
]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _matrix(name: str, value: object, shape: tuple[int, int], optional: bool = False) -> np.ndarray | None:
    if value is None:
        if optional:
            return None
        raise ValueError(f"Calibration.{name} is required")
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Calibration.{name} must be numeric: {exc}") from None
    if a.shape != shape:
        if a.size == shape[0] * shape[1] and a.ndim == 1:
            a = a.reshape(shape)  # KITTI files store matrices as flat rows
        else:
            raise ValueError(f"Calibration.{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Calibration.{name} contains NaN or inf")
    return _frozen(a)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Calibration of one KITTI frame: both colour cameras, the rectification and the LiDAR pose.

    Sign convention (the only one used in this project):

    * 3D points live in the *rectified camera-0 frame* as KITTI labels use it: x right, y down,
      z forward, metres. ``velo_to_rect`` brings LiDAR points there (Tr_velo_to_cam, then R0_rect).
    * ``image_2`` is the left, reference view and projects with ``P2``; ``image_3`` is the right
      view and projects with ``P3``. Each ``P = K [I | t]`` with one shared ``K``.
    * Disparity is positive and referenced to the left image:
      ``d = u_left - u_right = fu * baseline / Z``, ``baseline = (P2[0,3] - P3[0,3]) / fu > 0``.
      (The relation is exact when ``P2[2,3] == P3[2,3] == 0``; KITTI's ``P[2,3]`` of ~3 mm shifts
      it by under 0.2 % at 2 m.) Instance disparity is this minus the RoI offset ``x1_left - x1_right``.
    * A disparity of 0 or less (or NaN) means "no measurement" and maps to depth 0, and back.

    ``depth`` everywhere means the rectified-frame ``Z`` of a point (what labels and LiDAR give).
    """

    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None  # kept only so that files round-trip

    def __post_init__(self) -> None:
        for name in ("P0", "P1", "P2", "P3"):
            object.__setattr__(self, name, _matrix(name, getattr(self, name), (3, 4), name in ("P0", "P1")))
        object.__setattr__(self, "R0_rect", _matrix("R0_rect", self.R0_rect, (3, 3)))
        object.__setattr__(self, "Tr_velo_to_cam", _matrix("Tr_velo_to_cam", self.Tr_velo_to_cam, (3, 4)))
        object.__setattr__(
            self, "Tr_imu_to_velo", _matrix("Tr_imu_to_velo", self.Tr_imu_to_velo, (3, 4), optional=True)
        )
        for name in ("P0", "P1", "P2", "P3"):
            P = getattr(self, name)
            if P is None:
                continue
            # Rectified projections are K[I|t]: the formulas below (and the inverse in img_to_rect) rely on it.
            if P[2, 0] != 0 or P[2, 1] != 0 or P[1, 0] != 0 or abs(P[2, 2] - 1.0) > 1e-9:
                raise ValueError(f"Calibration.{name} is not a rectified K[I|t] projection: {P.tolist()}")
            if P[0, 0] <= 0 or P[1, 1] <= 0:
                raise ValueError(f"Calibration.{name} must have positive focal lengths, got {P[0, 0]}, {P[1, 1]}")
        if not np.allclose(self.P2[:, :3], self.P3[:, :3], rtol=1e-6, atol=1e-9):
            raise ValueError("Calibration.P3 must have the same intrinsics K as P2 (a rectified stereo pair)")
        if not self.baseline > 0:
            raise ValueError(
                f"Calibration.P3 gives baseline (P2[0,3] - P3[0,3]) / fu <= 0; image_3 must be right of image_2: "
                f"got {self.baseline}"
            )
        if abs(np.linalg.det(self.R0_rect)) < 1e-6 or abs(np.linalg.det(self.Tr_velo_to_cam[:, :3])) < 1e-6:
            raise ValueError("Calibration.R0_rect and the rotation of Tr_velo_to_cam must be invertible")

    # ---- construction -------------------------------------------------------------------------

    @classmethod
    def from_stereo(
        cls,
        fu: float,
        cu: float,
        cv: float,
        baseline: float,
        fv: float | None = None,
        Tr_velo_to_cam: np.ndarray | None = None,
    ) -> "Calibration":
        """An ideal rectified pair: camera 2 at the rect origin, camera 3 ``baseline`` metres to its right.

        ``Tr_velo_to_cam`` defaults to KITTI's axis permutation (velo x forward, y left, z up) without
        any offset. Used by the synthetic world, where ``P[2,3] = 0`` makes ``d = fu B / Z`` exact.
        """
        fv = fu if fv is None else fv
        K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        P2 = np.hstack([K, np.zeros((3, 1))])
        P3 = P2.copy()
        P3[0, 3] = -fu * baseline
        if Tr_velo_to_cam is None:
            Tr_velo_to_cam = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
        return cls(P2=P2, P3=P3, R0_rect=np.eye(3), Tr_velo_to_cam=Tr_velo_to_cam, P0=P2.copy(), P1=None)

    # ---- intrinsics ---------------------------------------------------------------------------

    @property
    def fu(self) -> float:
        return float(self.P2[0, 0])

    @property
    def fv(self) -> float:
        return float(self.P2[1, 1])

    @property
    def cu(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cv(self) -> float:
        return float(self.P2[1, 2])

    @property
    def baseline(self) -> float:
        """Distance from camera 2 to camera 3 along x in metres (positive; KITTI: about 0.5327)."""
        return float((self.P2[0, 3] - self.P3[0, 3]) / self.P2[0, 0])

    def projection(self, camera: int = 2) -> np.ndarray:
        """The 3x4 matrix ``P<camera>`` (read-only)."""
        if camera not in (0, 1, 2, 3):
            raise ValueError(f"camera must be 0, 1, 2 or 3, got {camera!r}")
        P = getattr(self, f"P{camera}")
        if P is None:
            raise ValueError(f"this calibration has no P{camera}")
        return P

    def camera_matrix(self, camera: int = 2) -> np.ndarray:
        """The 3x3 intrinsics ``K`` of ``P<camera> = K [I | t]``."""
        return self.projection(camera)[:, :3].copy()

    def camera_offset(self, camera: int = 2) -> np.ndarray:
        """``t`` of ``P = K [I | t]``: the rect frame seen from that camera is shifted by ``t``."""
        P = self.projection(camera)
        return np.linalg.solve(P[:, :3], P[:, 3])

    def camera_center(self, camera: int = 2) -> np.ndarray:
        """Optical centre of a camera in the rect frame (``-t``; camera 3 is at x of about +0.47 m in KITTI)."""
        return -self.camera_offset(camera)

    # ---- frames -------------------------------------------------------------------------------

    def velo_to_rect(self, pts_velo: np.ndarray) -> np.ndarray:
        """(N,3) LiDAR points -> (N,3) rectified camera frame."""
        p = _points(pts_velo, "pts_velo")
        cam0 = p @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        return cam0 @ self.R0_rect.T

    def rect_to_velo(self, pts_rect: np.ndarray) -> np.ndarray:
        """Exact inverse of ``velo_to_rect`` (matrix inverses, not transposes: KITTI's rotations
        are stored with 7 digits and are orthonormal only to about 1e-7)."""
        p = _points(pts_rect, "pts_rect")
        cam0 = np.linalg.solve(self.R0_rect, p.T).T
        R, t = self.Tr_velo_to_cam[:, :3], self.Tr_velo_to_cam[:, 3]
        return np.linalg.solve(R, (cam0 - t).T).T

    def rect_to_img(self, pts_rect: np.ndarray, camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """Project (N,3) rect points with ``P<camera>`` (including its ``P[:,3]`` column).

        Returns ``(uv (N,2), depth (N,))`` with ``depth`` the rect-frame Z. Points at or behind the
        camera give meaningless (possibly inf) pixels: mask with ``depth > 0`` first.
        """
        p = _points(pts_rect, "pts_rect")
        P = self.projection(camera)
        uvw = p @ P[:, :3].T + P[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, p[:, 2].copy()

    def img_to_rect(
        self, u: np.ndarray, v: np.ndarray, depth: np.ndarray, camera: int = 2
    ) -> np.ndarray:
        """Back-project pixels with rect-frame depth Z; the exact inverse of ``rect_to_img``.

        From ``P = [[fu, s, cu, p0], [0, fv, cv, p1], [0, 0, 1, p2]]`` and ``w = Z + p2``:
        ``v w = fv Y + cv Z + p1`` and ``u w = fu X + s Y + cu Z + p0``, solved for Y then X.
        """
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        if not (u.shape == v.shape == z.shape):
            raise ValueError(f"u, v and depth must have the same length, got {u.shape}, {v.shape}, {z.shape}")
        P = self.projection(camera)
        w = z + P[2, 3]
        y = (v * w - P[1, 2] * z - P[1, 3]) / P[1, 1]
        x = (u * w - P[0, 1] * y - P[0, 2] * z - P[0, 3]) / P[0, 0]
        return np.stack([x, y, z], axis=1)

    def disparity_to_depth(self, disp: np.ndarray | float) -> np.ndarray:
        """``Z = fu * B / d`` elementwise, any shape; ``d <= 0`` or NaN -> 0 (invalid)."""
        d = np.asarray(disp, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(d > 0, self.fu * self.baseline / d, 0.0)
        return out

    def depth_to_disparity(self, depth: np.ndarray | float) -> np.ndarray:
        """``d = fu * B / Z`` elementwise, any shape; ``Z <= 0`` or NaN -> 0 (invalid)."""
        z = np.asarray(depth, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(z > 0, self.fu * self.baseline / z, 0.0)
        return out


def _points(pts: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p


# ---- angles -------------------------------------------------------------------------------------


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def alpha_from_ry(ry: np.ndarray | float, x: np.ndarray | float, z: np.ndarray | float) -> np.ndarray:
    """KITTI observation angle: ``alpha = ry - arctan2(x, z)`` wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(ry, dtype=np.float64) - np.arctan2(x, z))


def ry_from_alpha(alpha: np.ndarray | float, x: np.ndarray | float, z: np.ndarray | float) -> np.ndarray:
    """Inverse of ``alpha_from_ry``: ``ry = alpha + arctan2(x, z)`` wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(alpha, dtype=np.float64) + np.arctan2(x, z))


def rotation_y(ry: float) -> np.ndarray:
    """``R_y(ry) = [[cos, 0, sin], [0, 1, 0], [-sin, 0, cos]]``: object frame -> camera frame."""
    c, s = np.cos(ry), np.sin(ry)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# ---- boxes --------------------------------------------------------------------------------------

# Corner signs (x, y, z) in the object frame, in units of (l/2, h, w/2); y is 0 at the bottom.
_CORNER_SIGNS = np.array(
    [[1, 0, 1], [1, 0, -1], [-1, 0, -1], [-1, 0, 1], [1, -1, 1], [1, -1, -1], [-1, -1, -1], [-1, -1, 1]],
    dtype=np.float64,
)
# The 12 edges as corner-index pairs: bottom ring, top ring, verticals.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


class Boxes3D:
    """N 3D boxes as one read-only (N,7) float64 array ``(x, y, z, h, w, l, ry)``.

    KITTI camera frame (rect, x right, y down, z forward); ``(x, y, z)`` is the *bottom* centre.
    Object frame: x along the length (heading; at ry=0 the heading is camera +x), y down, z across
    (+z is the car's left), origin at the bottom centre. ``p_cam = R_y(ry) @ p_obj + loc``, so
    ``x_obj = cos(ry) dx - sin(ry) dz``, ``z_obj = sin(ry) dx + cos(ry) dz`` with ``d = p - loc``.

    Corner order of ``corners()`` (object frame; "front" = +x_obj, "left" = +z_obj)::

              7 -------- 4          top face    (y_obj = -h): 4 front-left,  5 front-right,
             /|         /|                                    6 rear-right,  7 rear-left
            6 -------- 5 .
            | |        | |      --> heading (+x_obj)
            . 3 -------- 0
            |/         |/       bottom face (y_obj = 0):  0 front-left,  1 front-right,
            2 -------- 1                                    2 rear-right,  3 rear-left

    i.e. corner k is ``(+-l/2, 0 or -h, +-w/2)`` with signs 0:(+,0,+) 1:(+,0,-) 2:(-,0,-)
    3:(-,0,+), and k+4 is k raised by h.
    """

    def __init__(self, array: np.ndarray | Sequence[Sequence[float]]) -> None:
        a = np.array(array, dtype=np.float64)
        if a.size == 0:
            a = a.reshape(0, 7)
        if a.ndim != 2 or a.shape[1] != 7:
            raise ValueError(f"Boxes3D needs an (N, 7) array (x, y, z, h, w, l, ry), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("Boxes3D values must be finite")
        bad = np.flatnonzero(np.any(a[:, 3:6] <= 0, axis=1))
        if bad.size:
            raise ValueError(f"Boxes3D dimensions h, w, l must be > 0; box {int(bad[0])} has {a[bad[0], 3:6].tolist()}")
        self._a = _frozen(a)

    # The columns of an instance table that hold a box (the stages' instance rows).
    ROW_KEYS = ("loc_x", "loc_y", "loc_z", "h", "w", "l", "ry")

    @classmethod
    def from_rows(cls, rows: Sequence[Mapping[str, float]]) -> "Boxes3D":
        """The boxes of instance-table rows (``loc_x, loc_y, loc_z, h, w, l, ry``), in row order."""
        return cls(np.array([[r[k] for k in cls.ROW_KEYS] for r in rows], np.float64).reshape(-1, 7))

    @classmethod
    def from_labels(cls, records: Iterable[object]) -> "Boxes3D":
        """Boxes of label records (anything with ``location``, ``dimensions``, ``rotation_y``).

        DontCare records (dims -1) fail validation: filter them out first, so that box i stays
        record i of the list you pass.
        """
        rows = [[*r.location, *r.dimensions, r.rotation_y] for r in records]  # type: ignore[attr-defined]
        return cls(np.array(rows, dtype=np.float64).reshape(-1, 7))

    @property
    def array(self) -> np.ndarray:
        return self._a

    tensor = array  # detectron2's name, for readers used to it

    @property
    def location(self) -> np.ndarray:
        return self._a[:, 0:3]

    @property
    def dimensions(self) -> np.ndarray:
        """(N,3) as (h, w, l)."""
        return self._a[:, 3:6]

    @property
    def ry(self) -> np.ndarray:
        return self._a[:, 6]

    def __len__(self) -> int:
        return self._a.shape[0]

    def __getitem__(self, item: object) -> "Boxes3D":
        if isinstance(item, (int, np.integer)):
            return Boxes3D(self._a[item][None])
        return Boxes3D(self._a[item])

    def __repr__(self) -> str:
        return f"Boxes3D({self._a.tolist()})"

    def corners(self) -> np.ndarray:
        """(N,8,3) corners in the rect frame, in the order drawn in the class docstring."""
        h, w, l = self._a[:, 3], self._a[:, 4], self._a[:, 5]
        scale = np.stack([l / 2, h, w / 2], axis=1)  # (N,3)
        obj = _CORNER_SIGNS[None, :, :] * scale[:, None, :]  # (N,8,3)
        c, s = np.cos(self.ry)[:, None], np.sin(self.ry)[:, None]
        x = c * obj[..., 0] + s * obj[..., 2]
        z = -s * obj[..., 0] + c * obj[..., 2]
        return np.stack([x, obj[..., 1], z], axis=2) + self.location[:, None, :]

    def rect_to_object(self, points: np.ndarray, i: int) -> np.ndarray:
        """(M,3) rect points -> box i's object frame."""
        p = _points(points, "points")
        d = p - self.location[i]
        c, s = np.cos(self.ry[i]), np.sin(self.ry[i])
        return np.stack([c * d[:, 0] - s * d[:, 2], d[:, 1], s * d[:, 0] + c * d[:, 2]], axis=1)

    def object_to_rect(self, points: np.ndarray, i: int) -> np.ndarray:
        """(M,3) points in box i's object frame -> rect frame (inverse of ``rect_to_object``)."""
        p = _points(points, "points")
        c, s = np.cos(self.ry[i]), np.sin(self.ry[i])
        x = c * p[:, 0] + s * p[:, 2]
        z = -s * p[:, 0] + c * p[:, 2]
        return np.stack([x, p[:, 1], z], axis=1) + self.location[i]

    def points_in_boxes(self, points: np.ndarray, enlarge: float = 0.0) -> np.ndarray:
        """(M,N) bool: point m lies in box n.

        Rule (boundaries included): ``|x_obj| <= l/2 + e``, ``|z_obj| <= w/2 + e`` and
        ``-h - e <= y_obj <= e`` with ``e = enlarge`` metres added to every half-extent.
        """
        p = _points(points, "points")
        out = np.zeros((p.shape[0], len(self)), dtype=bool)
        for n in range(len(self)):  # per box keeps memory at O(M), boxes per frame are few
            out[:, n] = in_object_box(self.rect_to_object(p, n), self._a[n, 3:6], enlarge)
        return out

    def project(
        self,
        calib: Calibration,
        camera: int = 2,
        image_size: tuple[int, int] | None = None,
        near: float = 0.1,
    ) -> "Boxes2D":
        """2D boxes enclosing the projected boxes in ``image_<camera>``.

        The 12 edges are clipped against the plane ``Z = near`` (rect frame) before projecting, so
        boxes that straddle the camera plane get the right extent. A box entirely behind that plane
        gives a row of NaN (``Boxes2D.valid`` is False there). ``image_size=(width, height)`` also
        clips to the image with ``Boxes2D.clip``.
        """
        P = calib.projection(camera)
        out = np.full((len(self), 4), np.nan)
        if len(self):
            c = self.corners()
            a, b = c[:, BOX_EDGES[:, 0]], c[:, BOX_EDGES[:, 1]]  # (N,12,3)
            za, zb = a[..., 2], b[..., 2]
            a_in, b_in = za >= near, zb >= near
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (near - za) / (zb - za)  # where the edge crosses the near plane
                cross = a + t[..., None] * (b - a)  # used only where exactly one end is in front
            a2 = np.where(a_in[..., None], a, cross)
            b2 = np.where(b_in[..., None], b, cross)
            keep = np.concatenate([a_in | b_in, a_in | b_in], axis=1)  # (N,24)
            pts = np.concatenate([a2, b2], axis=1)
            pts = np.where(keep[..., None], pts, 1.0)  # placeholders, masked below
            uvw = pts @ P[:, :3].T + P[:, 3]
            uv = uvw[..., :2] / uvw[..., 2:3]
            lo = np.where(keep[..., None], uv, np.inf).min(axis=1)
            hi = np.where(keep[..., None], uv, -np.inf).max(axis=1)
            seen = keep.any(axis=1)
            out[seen] = np.concatenate([lo, hi], axis=1)[seen]
        boxes = Boxes2D(out)
        if image_size is not None:
            boxes = boxes.clip(*image_size)
        return boxes


class Boxes2D:
    """N image boxes as one read-only (N,4) float64 array ``(x1, y1, x2, y2)`` in pixels.

    A row of four NaN marks "no box" (e.g. a 3D box behind the camera); it has area 0, IoU 0 and
    ``valid`` False. Other rows must be finite with ``x2 >= x1`` and ``y2 >= y1``.
    """

    def __init__(self, array: np.ndarray | Sequence[Sequence[float]]) -> None:
        a = np.array(array, dtype=np.float64)
        if a.size == 0:
            a = a.reshape(0, 4)
        if a.ndim != 2 or a.shape[1] != 4:
            raise ValueError(f"Boxes2D needs an (N, 4) array (x1, y1, x2, y2), got shape {a.shape}")
        nan_rows = np.all(np.isnan(a), axis=1)
        rest = a[~nan_rows]
        if not np.all(np.isfinite(rest)):
            raise ValueError("Boxes2D values must be finite (or a whole row of NaN for 'no box')")
        bad = np.flatnonzero((rest[:, 2] < rest[:, 0]) | (rest[:, 3] < rest[:, 1]))
        if bad.size:
            raise ValueError(f"Boxes2D needs x2 >= x1 and y2 >= y1, got {rest[bad[0]].tolist()}")
        self._a = _frozen(a)

    @classmethod
    def from_labels(cls, records: Iterable[object]) -> "Boxes2D":
        """Boxes of label records (anything with a ``bbox`` 4-tuple)."""
        return cls(np.array([r.bbox for r in records], dtype=np.float64).reshape(-1, 4))  # type: ignore[attr-defined]

    @property
    def array(self) -> np.ndarray:
        return self._a

    tensor = array

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: False for the NaN "no box" rows."""
        return ~np.isnan(self._a[:, 0])

    @property
    def width(self) -> np.ndarray:
        return np.nan_to_num(self._a[:, 2] - self._a[:, 0])

    @property
    def height(self) -> np.ndarray:
        return np.nan_to_num(self._a[:, 3] - self._a[:, 1])

    def area(self) -> np.ndarray:
        """(N,) ``(x2 - x1) * (y2 - y1)`` (continuous, as KITTI's evaluation); 0 for "no box"."""
        return self.width * self.height

    def __len__(self) -> int:
        return self._a.shape[0]

    def __getitem__(self, item: object) -> "Boxes2D":
        if isinstance(item, (int, np.integer)):
            return Boxes2D(self._a[item][None])
        return Boxes2D(self._a[item])

    def __repr__(self) -> str:
        return f"Boxes2D({self._a.tolist()})"

    def clip(self, width: int, height: int) -> "Boxes2D":
        """Clamp to pixel centres ``[0, width-1] x [0, height-1]`` (KITTI labels end at 1241 for 1242)."""
        a = self._a.copy()
        a[:, [0, 2]] = np.clip(a[:, [0, 2]], 0.0, width - 1.0)
        a[:, [1, 3]] = np.clip(a[:, [1, 3]], 0.0, height - 1.0)
        return Boxes2D(a)  # NaN rows stay NaN through np.clip

    def iou(self, other: "Boxes2D") -> np.ndarray:
        """(N,M) intersection over union; 0 where either box is empty or "no box"."""
        a = np.nan_to_num(self._a)[:, None, :]
        b = np.nan_to_num(other._a)[None, :, :]
        iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
        ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
        inter = iw * ih
        union = self.area()[:, None] + other.area()[None, :] - inter
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(union > 0, inter / union, 0.0)
        return out

    def contains(self, other: "Boxes2D", tol: float = 0.0) -> np.ndarray:
        """(N,M) bool: box i of self contains box j of other, each side allowed ``tol`` pixels out."""
        a = self._a[:, None, :]
        b = other._a[None, :, :]
        with np.errstate(invalid="ignore"):  # NaN compares False: "no box" contains / is contained by nothing
            return (
                (b[..., 0] >= a[..., 0] - tol)
                & (b[..., 1] >= a[..., 1] - tol)
                & (b[..., 2] <= a[..., 2] + tol)
                & (b[..., 3] <= a[..., 3] + tol)
            )

    def contains_points(self, uv: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(M,N) bool: pixel m inside box n (within ``tol`` pixels)."""
        p = np.asarray(uv, dtype=np.float64).reshape(-1, 2)[:, None, :]
        a = self._a[None, :, :]
        with np.errstate(invalid="ignore"):
            return (
                (p[..., 0] >= a[..., 0] - tol)
                & (p[..., 0] <= a[..., 2] + tol)
                & (p[..., 1] >= a[..., 1] - tol)
                & (p[..., 1] <= a[..., 3] + tol)
            )


def lidar_disparity(points_rect: np.ndarray, calib, height: int, width: int, min_depth: float) -> np.ndarray:
    """Sparse image_2 disparity from rect-frame LiDAR points: f*B/Z at the pixel each point projects
    to (rounded), the nearest return where several share a pixel, 0 elsewhere."""
    p = points_rect[points_rect[:, 2] > min_depth]
    uv, z = calib.rect_to_img(p, 2)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, z = u[ok], v[ok], z[ok]
    order = np.argsort(-z, kind="stable")  # far first: the nearest is written last and wins
    disp = np.zeros((height, width))
    disp[v[order], u[order]] = calib.fu * calib.baseline / z[order]
    return disp


def hwl_to_xyz(dims_hwl) -> np.ndarray:
    """A box's KITTI dimensions (h, w, l) as its extents along the object frame's axes: x along the
    length, y (down) along the height, z across (the width)."""
    h, w, l = np.asarray(dims_hwl, float)
    return np.array([l, h, w])


def xyz_to_hwl(extents_xyz) -> np.ndarray:
    """The inverse of ``hwl_to_xyz``: object-frame extents (x, y, z) as KITTI's (h, w, l)."""
    x, y, z = np.asarray(extents_xyz, float)
    return np.array([y, z, x])


def in_object_box(points_obj: np.ndarray, dims_hwl, enlarge: float = 0.0, floor: float | None = None) -> np.ndarray:
    """(N,) bool: object-frame points (origin at the box's bottom centre, y down) inside a box of
    (h, w, l), boundaries included, every half-extent and the top enlarged by ``enlarge`` metres.
    ``floor``: the largest y kept (the bottom face; default ``enlarge``, below it)."""
    p = np.asarray(points_obj, float).reshape(-1, 3)
    h, w, l = (float(v) for v in dims_hwl)
    floor = enlarge if floor is None else floor
    return ((np.abs(p[:, 0]) <= l / 2 + enlarge) & (np.abs(p[:, 2]) <= w / 2 + enlarge)
            & (p[:, 1] >= -h - enlarge) & (p[:, 1] <= floor))
