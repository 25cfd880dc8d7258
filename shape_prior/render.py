"""Depth rendering of fitted shapes: every instance of an image in one ray-cast z-buffer.

Each instance's marching-cubes mesh, moved into the rect camera frame by its box, joins one Embree
scene; a ray per pixel centre of camera 2 returns the nearest surface, so occlusions between
instances are resolved exactly by depth. Rays are cast only inside the image rectangle the meshes
project to, which is most of the saving on a 1242x375 frame with a few cars.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage

from kitti.geometry import Boxes3D
from synthetic.render import RayCaster, camera_center
from synthetic.scene import Scene

# The scene id of occluder proxies: never an instance (label line numbers stay far below it).
OCCLUDER_ID = 65535


@dataclass(frozen=True)
class InstanceRender:
    depth: np.ndarray  # (H, W) float64 rect-frame Z of the nearest instance surface, 0 where none
    instance: np.ndarray  # (H, W) uint16: the instance id of that surface, 0 where none
    # (H, W) uint16: where an occluder is the nearest surface, the instance it hides there (0: none)
    hidden: np.ndarray | None = None


def project_box(vertices_rect: np.ndarray, P: np.ndarray, width: int, height: int,
                min_depth: float, clip: bool = True) -> tuple[float, float, float, float] | None:
    """The image box (x1, y1, x2, y2) of the vertices in front of the camera (Z > min_depth)
    projected with P, clipped to the image (``clip=False``: the whole projection, which may reach
    past the borders); None when nothing projects into the image."""
    v = np.asarray(vertices_rect, float)
    v = v[v[:, 2] > min_depth]
    if not len(v):
        return None
    uvw = v @ P[:, :3].T + P[:, 3]
    uv = uvw[:, :2] / uvw[:, 2:3]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    x1, y1 = max(0.0, float(lo[0])), max(0.0, float(lo[1]))
    x2, y2 = min(width - 1.0, float(hi[0])), min(height - 1.0, float(hi[1]))
    if x2 < x1 or y2 < y1:
        return None
    return (x1, y1, x2, y2) if clip else (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def in_view(vertices_rect: np.ndarray, P: np.ndarray, width: int, height: int, min_depth: float) -> np.ndarray:
    """Bool per vertex: in front of the camera (Z > min_depth) and projecting inside the image
    (pixel centres ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``)."""
    v = np.asarray(vertices_rect, float)
    uvw = v @ P[:, :3].T + P[:, 3]
    front = v[:, 2] > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        u, w = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    return front & (u >= -0.5) & (u <= width - 0.5) & (w >= -0.5) & (w <= height - 0.5)


def render_instances(meshes: list[tuple[np.ndarray, np.ndarray, int]], P: np.ndarray, width: int, height: int,
                     min_depth: float = 0.5, occluders: Sequence[tuple[np.ndarray, np.ndarray]] = ()
                     ) -> InstanceRender:
    """Render ``(vertices in the rect frame, faces, instance id >= 1)`` meshes with camera P.
    ``occluders`` (vertices, faces) take part in the depth test but are never written: a pixel
    where one is nearest is empty, and ``hidden`` says which instance, if any, it hides there
    (a second cast of those rays without the occluders)."""
    depth = np.zeros((height, width))
    instance = np.zeros((height, width), np.uint16)
    hidden = np.zeros((height, width), np.uint16)
    parts = [(v, f, 0, int(i)) for v, f, i in meshes if len(f)]
    boxes = [project_box(v, P, width, height, min_depth) for v, f, _ in meshes if len(f)]
    boxes = [b for b in boxes if b is not None]
    if not parts or not boxes:
        return InstanceRender(depth, instance, hidden)
    blockers = [(np.asarray(v, float), np.asarray(f), 0, OCCLUDER_ID) for v, f in occluders if len(f)]
    # One ray per pixel centre inside any instance's projected box (a pixel outside all of them
    # cannot see an instance).
    covered = np.zeros((height, width), bool)
    for x1, y1, x2, y2 in boxes:
        covered[int(np.floor(y1)):int(np.ceil(y2)) + 1, int(np.floor(x1)):int(np.ceil(x2)) + 1] = True
    vv, uu = np.nonzero(covered)
    uu, vv = uu.astype(np.float64), vv.astype(np.float64)
    m_inv = np.linalg.inv(P[:, :3])
    dirs = np.stack([uu, vv, np.ones(uu.size)], axis=1) @ m_inv.T
    dirs *= np.sign(np.linalg.det(P[:, :3])) / np.linalg.norm(dirs, axis=1, keepdims=True)
    ray, z, ids = _nearest(parts + blockers, P, dirs, min_depth)
    blocked = ids == OCCLUDER_ID
    rows, cols = vv[ray].astype(int), uu[ray].astype(int)
    depth[rows[~blocked], cols[~blocked]] = z[~blocked]
    instance[rows[~blocked], cols[~blocked]] = ids[~blocked]
    if blocked.any():  # the rays an occluder won, cast again without occluders
        again = ray[blocked]
        ray2, _, behind = _nearest(parts, P, dirs[again], min_depth)
        hidden[vv[again[ray2]].astype(int), uu[again[ray2]].astype(int)] = behind
    return InstanceRender(depth, instance, hidden)


def _nearest(parts: list, P: np.ndarray, dirs: np.ndarray, min_depth: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ray index, Z, scene id) of each ray's nearest surface in front of ``min_depth``."""
    scene = Scene.from_parts(parts, car_colors=np.zeros((max(part[3] for part in parts) + 1, 3)))
    idx, hits = RayCaster(scene, indexed=True).cast_compact(camera_center(P), dirs)
    z = hits.point[:, 2]
    front = z > min_depth
    return idx[front], z[front], scene.face_object[hits.face[front]].astype(np.uint16)


PERSON_CLASSES = ("Pedestrian", "Person_sitting", "Cyclist")


def occluder_mesh(row: dict, sides: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A labelled non-car object's proxy in the rect frame (vertices, faces): its box, or for a
    person or rider an upright elliptic prism inscribed in it (a person fills little of the box)."""
    h, w, l = row["h"], row["w"], row["l"]
    if row["type"] in PERSON_CLASSES:
        t = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
        ring = np.stack([l / 2 * np.cos(t), np.zeros(sides), w / 2 * np.sin(t)], 1)
    else:
        ring = np.array([[l / 2, 0, w / 2], [-l / 2, 0, w / 2], [-l / 2, 0, -w / 2], [l / 2, 0, -w / 2]])
    n = len(ring)
    top = ring + [0.0, -h, 0.0]
    vertices = np.vstack([ring, top, [[0.0, 0.0, 0.0], [0.0, -h, 0.0]]])
    k = np.arange(n)
    sides_ = np.concatenate([np.stack([k, (k + 1) % n, n + k], 1), np.stack([(k + 1) % n, n + (k + 1) % n, n + k], 1)])
    caps = np.concatenate([np.stack([np.full(n, 2 * n), (k + 1) % n, k], 1),
                           np.stack([np.full(n, 2 * n + 1), n + k, n + (k + 1) % n], 1)])
    return Boxes3D.from_rows([row]).object_to_rect(vertices, 0), np.concatenate([sides_, caps]).astype(np.int64)


def mask_boxes(instance: np.ndarray) -> dict[int, tuple[float, float, float, float]]:
    """Instance id (> 0, present) -> the (x1, y1, x2, y2) box of its pixels, inclusive pixel
    indices as the synthetic labels' boxes, in one pass over the map."""
    out = {}
    for i, sl in enumerate(ndimage.find_objects(np.asarray(instance, np.int64)), start=1):
        if sl is not None:
            out[i] = (float(sl[1].start), float(sl[0].start), float(sl[1].stop - 1), float(sl[0].stop - 1))
    return out


def nearest_disparity_map(uv: np.ndarray, disparity: np.ndarray, width: int, height: int) -> np.ndarray:
    """A sparse disparity map (0 = no sample) from points at image positions ``uv`` (N, 2): each
    pixel keeps its largest disparity, the nearest surface that projects there."""
    out = np.zeros((height, width))
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    keep = (u >= 0) & (v >= 0) & (u < width) & (v < height) & np.isfinite(disparity) & (disparity > 0)
    np.maximum.at(out, (v[keep], u[keep]), disparity[keep])
    return out


def nearer_evidence(instance: np.ndarray, disparity: np.ndarray, evidence: np.ndarray, margin_px: float,
                    margin_rel: float, support_px: int) -> np.ndarray:
    """Bool (H, W): instance pixels where the source the shapes were fitted to (a disparity map,
    0 = none) shows a surface clearly in front of the rendered one, by more than ``margin_px``
    and more than ``margin_rel`` of the rendered disparity (as KITTI's D1 outlier test, so that
    stereo noise on the car itself does not count), kept where such pixels form a
    ``support_px`` square at least (a morphological opening: an isolated outlier of the source
    removes nothing). ``support_px`` <= 1 keeps every such pixel."""
    front = (instance > 0) & (evidence > 0) & (disparity > 0)
    gap = np.where(front, evidence - disparity, 0.0)
    front &= (gap > margin_px) & (gap > margin_rel * disparity)
    if support_px > 1 and front.any():
        front = ndimage.binary_opening(front, structure=np.ones((support_px, support_px), bool))
    return front
