"""Box overlaps exactly as the official KITTI object devkit computes them (``evaluate_object.cpp``).

* ``iou_2d``: the devkit's ``boxoverlap`` on image boxes (continuous coordinates, no +1 pixel),
  with its ``criterion`` (-1 IoU, 0 over the area of ``a``, 1 over the area of ``b``).
* ``bev_overlap`` / ``iou_bev``: the devkit's ``groundBoxOverlap``, i.e. the overlap of the
  footprints in the ground plane (x, z). The devkit intersects the polygons with boost::geometry;
  here the two rectangles are convex, so Sutherland-Hodgman clipping plus the shoelace formula is
  exact (to rounding) and much cheaper.
* ``iou_3d``: the devkit's ``box3DOverlap``: footprint intersection times the overlap of the
  height intervals ``[y - h, y]`` (y points down, ``y`` is the bottom), over the union volume.

A footprint is the rectangle of the bottom corners 0..3 of ``Boxes3D.corners()`` (the devkit's
``toPolygon`` uses the same rotation): ``x = x0 + cos(ry) ox + sin(ry) oz``,
``z = z0 - sin(ry) ox + cos(ry) oz`` for ``ox = +-l/2``, ``oz = +-w/2``.

Boxes with zero area (or zero volume) have IoU 0 with everything; nothing is validated beyond
the array shapes, so that plain arrays from any source can be scored.
"""
from __future__ import annotations

import numba
import numpy as np

from kitti.geometry import Boxes2D, Boxes3D

__all__ = ["iou_2d", "bev_overlap", "iou_bev", "iou_3d", "greedy_assign"]


def _as_array(boxes: object, width: int, name: str) -> np.ndarray:
    if isinstance(boxes, (Boxes2D, Boxes3D)):
        a = boxes.array
    else:
        a = np.asarray(boxes, dtype=np.float64)
    if a.size == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, 0.0)


# ---- image boxes ------------------------------------------------------------------------------


def iou_2d(a: Boxes2D | np.ndarray, b: Boxes2D | np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N,M) devkit ``boxoverlap`` of image boxes ``(x1, y1, x2, y2)``.

    ``criterion`` -1: inter / union; 0: inter / area(a); 1: inter / area(b). A "no box" NaN row
    (see ``Boxes2D``) or an empty box scores 0.
    """
    if criterion not in (-1, 0, 1):
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion!r}")
    A = np.nan_to_num(_as_array(a, 4, "a"))[:, None, :]
    B = np.nan_to_num(_as_array(b, 4, "b"))[None, :, :]
    iw = np.maximum(np.minimum(A[..., 2], B[..., 2]) - np.maximum(A[..., 0], B[..., 0]), 0.0)
    ih = np.maximum(np.minimum(A[..., 3], B[..., 3]) - np.maximum(A[..., 1], B[..., 1]), 0.0)
    inter = iw * ih
    area_a = (A[..., 2] - A[..., 0]) * (A[..., 3] - A[..., 1])
    area_b = (B[..., 2] - B[..., 0]) * (B[..., 3] - B[..., 1])
    if criterion == -1:
        den = area_a + area_b - inter
    elif criterion == 0:
        den = np.broadcast_to(area_a, inter.shape)
    else:
        den = np.broadcast_to(area_b, inter.shape)
    # The devkit returns 0 as soon as the boxes do not overlap; the guard also keeps 0/0 out.
    return np.where(inter > 0, _safe_div(inter, den), 0.0)


# ---- ground-plane footprints ------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _footprint(box: np.ndarray, cx: float, cz: float, out: np.ndarray) -> None:
    """Footprint corners of one box, counter-clockwise in the (x, z) plane, relative to (cx, cz).

    ``corners()`` order 0,1,2,3 is clockwise in (x, z) (the rotation has det +1, and at ry=0 it
    runs (+,+), (+,-), (-,-), (-,+)), so they are stored as 0, 3, 2, 1.
    """
    c, s = np.cos(box[6]), np.sin(box[6])
    hl, hw = 0.5 * box[5], 0.5 * box[4]
    x0, z0 = box[0] - cx, box[2] - cz
    # signs (ox, oz) in the order corners 0, 3, 2, 1
    sx = (1.0, -1.0, -1.0, 1.0)
    sz = (1.0, 1.0, -1.0, -1.0)
    for k in range(4):
        ox, oz = sx[k] * hl, sz[k] * hw
        out[k, 0] = x0 + c * ox + s * oz
        out[k, 1] = z0 - s * ox + c * oz


@numba.njit(cache=True)
def _clip_area(p: np.ndarray, q: np.ndarray, buf_in: np.ndarray, buf_out: np.ndarray) -> float:
    """Area of convex CCW quad ``p`` clipped by convex CCW quad ``q`` (Sutherland-Hodgman).

    Points on a clip edge count as inside, so touching and collinear edges give duplicate or
    degenerate vertices, which add nothing to the shoelace sum. Each half-plane adds at most one
    vertex, so 8 slots suffice.
    """
    n = 4
    for k in range(4):
        buf_in[k, 0] = p[k, 0]
        buf_in[k, 1] = p[k, 1]
    for e in range(4):
        ax, az = q[e, 0], q[e, 1]
        ex, ez = q[(e + 1) % 4, 0] - ax, q[(e + 1) % 4, 1] - az
        m = 0
        sx, sz = buf_in[n - 1, 0], buf_in[n - 1, 1]
        ds = ex * (sz - az) - ez * (sx - ax)  # > 0: left of the edge, i.e. inside for CCW
        for k in range(n):
            px, pz = buf_in[k, 0], buf_in[k, 1]
            dp = ex * (pz - az) - ez * (px - ax)
            if dp >= 0.0:
                if ds < 0.0:
                    t = ds / (ds - dp)  # ds < 0 <= dp: denominator < 0, never 0
                    buf_out[m, 0] = sx + t * (px - sx)
                    buf_out[m, 1] = sz + t * (pz - sz)
                    m += 1
                buf_out[m, 0] = px
                buf_out[m, 1] = pz
                m += 1
            elif ds >= 0.0:
                t = ds / (ds - dp)  # dp < 0 <= ds: denominator > 0
                buf_out[m, 0] = sx + t * (px - sx)
                buf_out[m, 1] = sz + t * (pz - sz)
                m += 1
            sx, sz, ds = px, pz, dp
        n = m
        if n < 3:
            return 0.0
        for k in range(n):
            buf_in[k, 0] = buf_out[k, 0]
            buf_in[k, 1] = buf_out[k, 1]
    twice = 0.0
    for k in range(n):
        j = (k + 1) % n
        twice += buf_in[k, 0] * buf_in[j, 1] - buf_in[j, 0] * buf_in[k, 1]
    return max(0.5 * twice, 0.0)  # CCW in, CCW out; rounding may leave -1e-17 for touching boxes


@numba.njit(cache=True)
def _bev_overlap_kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n, m = a.shape[0], b.shape[0]
    out = np.zeros((n, m))
    p = np.empty((4, 2))
    q = np.empty((4, 2))
    buf_in = np.empty((8, 2))
    buf_out = np.empty((8, 2))
    for i in range(n):
        ra = 0.5 * np.hypot(a[i, 4], a[i, 5])
        for j in range(m):
            dx, dz = b[j, 0] - a[i, 0], b[j, 2] - a[i, 2]
            rb = 0.5 * np.hypot(b[j, 4], b[j, 5])
            if dx * dx + dz * dz >= (ra + rb) * (ra + rb):
                continue  # circumscribed circles apart: no overlap, skip the clipping
            # Coordinates relative to a's centre keep the rounding small for boxes 50 m away.
            _footprint(a[i], a[i, 0], a[i, 2], p)
            _footprint(b[j], a[i, 0], a[i, 2], q)
            out[i, j] = _clip_area(p, q, buf_in, buf_out)
    return out


def bev_overlap(a: Boxes3D | np.ndarray, b: Boxes3D | np.ndarray) -> np.ndarray:
    """(N,M) intersection areas (m^2) of the footprints of 3D boxes ``(x, y, z, h, w, l, ry)``."""
    A, B = _as_array(a, 7, "a"), _as_array(b, 7, "b")
    if A.shape[0] == 0 or B.shape[0] == 0:
        return np.zeros((A.shape[0], B.shape[0]))
    return _bev_overlap_kernel(A, B)


def iou_bev(a: Boxes3D | np.ndarray, b: Boxes3D | np.ndarray) -> np.ndarray:
    """(N,M) footprint IoU in the ground plane (the devkit's ``groundBoxOverlap``, criterion -1)."""
    A, B = _as_array(a, 7, "a"), _as_array(b, 7, "b")
    inter = bev_overlap(A, B)
    area_a = (A[:, 4] * A[:, 5])[:, None]
    area_b = (B[:, 4] * B[:, 5])[None, :]
    return _safe_div(inter, area_a + area_b - inter)


def iou_3d(a: Boxes3D | np.ndarray, b: Boxes3D | np.ndarray) -> np.ndarray:
    """(N,M) 3D IoU (the devkit's ``box3DOverlap``, criterion -1).

    Height overlap: a box spans ``[y - h, y]`` (y down, ``y`` at the bottom), so it is
    ``max(0, min(y_a, y_b) - max(y_a - h_a, y_b - h_b))``.
    """
    A, B = _as_array(a, 7, "a"), _as_array(b, 7, "b")
    ya, yb = A[:, None, 1], B[None, :, 1]
    dy = np.maximum(np.minimum(ya, yb) - np.maximum(ya - A[:, None, 3], yb - B[None, :, 3]), 0.0)
    inter = bev_overlap(A, B) * dy
    vol_a = (A[:, 3] * A[:, 4] * A[:, 5])[:, None]
    vol_b = (B[:, 3] * B[:, 4] * B[:, 5])[None, :]
    return _safe_div(inter, vol_a + vol_b - inter)


def greedy_assign(iou: np.ndarray, scores: np.ndarray, min_iou: float) -> np.ndarray:
    """(D,) index of the GT each detection takes, or -1, from a (D, G) overlap matrix: detections
    best score first (ties in input order), each taking the free GT it overlaps most if that
    reaches ``min_iou``."""
    iou = np.asarray(iou, np.float64)
    d = iou.shape[0]
    out = np.full(d, -1, np.int64)
    if d == 0 or iou.shape[1] == 0:
        return out
    free = np.ones(iou.shape[1], bool)
    for k in np.argsort(-np.asarray(scores, float), kind="stable"):
        cand = np.where(free, iou[k], -1.0)
        g = int(cand.argmax())
        if cand[g] >= min_iou:
            out[k] = g
            free[g] = False
    return out
