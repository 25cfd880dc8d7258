"""PNG previews of KITTI-layout frames for ``disprcnn inspect ... --png``."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from kitti.formats import (
    KittiLayout,
    read_calib,
    read_image,
    read_label,
    read_png_uint16,
)
from kitti.geometry import BOX_EDGES, Boxes3D
from shape_prior.surface import field_mesh
from synthetic.exact_gt import disparity_gt_path, instance_gt_path, read_disparity_gt
from synthetic.render import RayCaster
from synthetic.scene import Scene

_FRONT_EDGES = {(0, 1), (4, 5), (0, 4), (1, 5)}


def _pick_frame(layout: KittiLayout) -> str:
    """The frame with the most labelled cars (ties: the lowest id), a telling default."""
    best, best_n = None, -1
    for image_id in layout.ids():
        n = sum(1 for rec in read_label(layout.label_2(image_id)) if rec.type == "Car")
        if n > best_n:
            best, best_n = image_id, n
    if best is None:
        raise FileNotFoundError(f"no frames under {layout.root}")
    return best


def colorize(values: np.ndarray, vmax: float | None = None, invalid: np.ndarray | None = None) -> np.ndarray:
    """Map a float image to RGB with OpenCV's TURBO colour map; ``invalid`` pixels are black."""
    v = values.astype(np.float64)
    top = vmax if vmax is not None else (np.percentile(v[v > 0], 99) if (v > 0).any() else 1.0)
    scaled = np.clip(v / max(top, 1e-9), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if invalid is not None:
        rgb[invalid] = 0
    return rgb


def colorize_instances(ids: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(7)
    palette = rng.integers(60, 255, size=(int(ids.max()) + 1, 3)).astype(np.uint8)
    palette[0] = 0
    return palette[ids]


def draw_boxes(image: np.ndarray, labels: list, calib, camera: int = 2) -> np.ndarray:
    """2D label boxes (green, DontCare grey) and projected 3D boxes (front face red)."""
    canvas = image.copy()
    scale = max(1, round(image.shape[1] / 1242 * 2))
    for line, rec in enumerate(labels, start=1):
        x1, y1, x2, y2 = (int(round(v)) for v in rec.bbox)
        if rec.type == "DontCare":
            cv2.rectangle(canvas, (x1, y1), (x2, y2), (150, 150, 150), 1)
            continue
        cv2.rectangle(canvas, (x1, y1), (x2, y2), (0, 230, 0), 1)
        box = Boxes3D([[*rec.location, *rec.dimensions, rec.rotation_y]])
        corners = box.corners()[0]
        if (corners[:, 2] < 0.1).any():
            continue  # partly behind the camera: the 2D box says enough
        uv, _ = calib.rect_to_img(corners, camera=camera)
        for a, b in BOX_EDGES:
            color = (255, 40, 40) if (int(a), int(b)) in _FRONT_EDGES else (255, 210, 0)
            pa, pb = tuple(int(round(c)) for c in uv[a]), tuple(int(round(c)) for c in uv[b])
            cv2.line(canvas, pa, pb, color, scale, cv2.LINE_AA)
        cv2.putText(canvas, str(line), (x1 + 2, max(y1 - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4 * scale, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def draw_frame_boxes(root: Path, image_id: str | None, png: Path) -> str:
    """Write a panel for one frame: image_2 with its 2D and projected 3D boxes; and, where the
    synthetic GT exists, the GT disparity (TURBO colour map, black = no surface) and instance ids."""
    layout = KittiLayout(root)
    image_id = image_id or _pick_frame(layout)
    image = read_image(layout.image_2(image_id))
    calib = read_calib(layout.calib(image_id))
    labels = read_label(layout.label_2(image_id))
    panels = [draw_boxes(image, labels, calib)]
    inst_path = instance_gt_path(root, image_id)
    if disparity_gt_path(root, image_id).is_file():
        disp = read_disparity_gt(root, image_id)
        panels.append(colorize(disp, invalid=disp <= 0))
    if inst_path.is_file():
        panels.append(colorize_instances(read_png_uint16(inst_path)))
    out = np.concatenate(panels, axis=0)
    if png.suffix.lower() != ".png":
        raise ValueError(f"preview path {png} must end in .png")
    png.parent.mkdir(parents=True, exist_ok=True)
    try:
        ok = cv2.imwrite(str(png), out[..., ::-1])
    except cv2.error as err:
        raise OSError(f"could not write {png}: {err}") from None
    if not ok:
        raise OSError(f"could not write {png}")
    return image_id


def shade_mesh(vertices: np.ndarray, faces: np.ndarray, size: tuple[int, int] = (320, 200),
               azimuth_deg: float = 35.0, elevation_deg: float = 25.0,
               extent: float | None = None) -> np.ndarray:
    """An orthographic, Lambert-shaded view of an object-frame mesh (x forward, y down, z across)
    from the front-left and above, as an RGB (h, w, 3) uint8 image on white.

    ``extent`` is the half-width in metres the view spans (default: fit the mesh); pass the same
    value to compare several meshes at one scale.
    """
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    v = np.asarray(vertices, float)
    if len(faces) == 0:
        return img
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    # Viewing direction (from the camera into the scene) in the object frame; "up" is -y.
    forward = -np.array([np.cos(el) * np.cos(az), -np.sin(el), np.cos(el) * np.sin(az)])
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    half = extent if extent is not None else 0.55 * float(np.max(v.max(axis=0) - v.min(axis=0)))
    px = 2 * half / w
    us, vs = np.meshgrid((np.arange(w) - w / 2 + 0.5) * px, (h / 2 - np.arange(h) - 0.5) * px)
    origins = centre + us.reshape(-1, 1) * right + vs.reshape(-1, 1) * up - 10 * half * forward
    scene = Scene.from_parts([(v, faces, 0, 1)], car_colors=np.zeros((2, 3)))
    hits = RayCaster(scene).cast(origins, np.broadcast_to(forward, origins.shape).copy())
    light = -forward + 0.6 * up
    light /= np.linalg.norm(light)
    lambert = np.clip(hits.normal @ light, 0, 1)
    shade = (40 + 200 * lambert)[hits.mask]
    flat = img.reshape(-1, 3)
    flat[hits.mask] = np.stack([shade * 0.75, shade * 0.85, shade], axis=1).astype(np.uint8)
    return img


def _titled_views(meshes: list[tuple[np.ndarray, np.ndarray, str]], size: tuple[int, int]) -> list[np.ndarray]:
    """One shaded view per (vertices, faces, title), all at one scale so sizes compare."""
    spans = [0.55 * float(np.max(v.max(axis=0) - v.min(axis=0))) for v, f, _ in meshes if len(f)]
    extent = max(spans) if spans else 1.0
    tiles = []
    for v, f, title in meshes:
        tile = shade_mesh(v, f, size, extent=extent)
        cv2.putText(tile, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        tiles.append(tile)
    return tiles


def _write_tiles(tiles: list[np.ndarray], cols: int, png: Path) -> None:
    """Equal-size RGB tiles, row by row, ``cols`` to a row (the last padded with white), as a PNG."""
    cols = min(cols, len(tiles))
    tiles = tiles + [np.full_like(tiles[0], 255)] * (-len(tiles) % cols)
    rows = [np.concatenate(tiles[i:i + cols], axis=1) for i in range(0, len(tiles), cols)]
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))


def mesh_gallery(meshes: list[tuple[np.ndarray, np.ndarray, str]], png: Path, cols: int = 4,
                 size: tuple[int, int] = (320, 200)) -> None:
    """Shaded views of several meshes at one scale, each titled, tiled into one PNG."""
    if not meshes:
        raise ValueError("no meshes to draw")
    _write_tiles(_titled_views(meshes, size), cols, png)


def _curve_panel(values: np.ndarray, size: tuple[int, int], title: str) -> np.ndarray:
    """A line plot of values in [0, 1] against 1..n, with a grid, as an RGB tile."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 40, w - 12, h - 28, 26
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(y0 + (y1 - y0) * frac)
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
        cv2.putText(img, f"{frac:.2f}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    n = len(values)
    xs = [int(x0 + (x1 - x0) * (i / max(n - 1, 1))) for i in range(n)]
    ys = [int(y0 + (y1 - y0) * float(np.clip(v, 0, 1))) for v in values]
    cv2.polylines(img, [np.array(list(zip(xs, ys)), np.int32)], False, (30, 90, 200), 2, cv2.LINE_AA)
    for i, (x, y) in enumerate(zip(xs, ys)):
        cv2.circle(img, (x, y), 3, (30, 90, 200), -1)
        if i < 10 or i == n - 1:
            cv2.putText(img, str(i + 1), (x - 4, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, title, (x0, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def shape_basis_sheet(basis, png: Path, n_components: int = 3, size: tuple[int, int] = (300, 190)) -> None:
    """The mean shape, mean -/+ 2 sigma along the first components (marching cubes, shaded) and
    the cumulative explained variance, as one PNG."""
    k = min(n_components, basis.n_components)
    shapes = [("mean shape", np.zeros(k))]
    for c in range(k):
        for sign in (-2, 2):
            z = np.zeros(k)
            z[c] = sign * basis.sigma[c]
            shapes.append((f"mean {'+' if sign > 0 else '-'} 2 sigma_{c + 1}", z))
    views = _titled_views([(*field_mesh(basis.field(z), basis.grid), title) for title, z in shapes], size)
    curve = _curve_panel(np.cumsum(basis.explained_variance_ratio[:20]), size,
                         "cumulative explained variance")
    # Row 1: the mean and the variance curve; then one row per component: -2 sigma, +2 sigma.
    _write_tiles([views[0], curve, *views[1:]], 2, png)


def _ortho_panel(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, dims: tuple[float, float, float],
                 axes: tuple[int, int], depth_axis: int, title: str, size: tuple[int, int] = (520, 300),
                 extent: tuple[float, float] = (6.0, 3.2)) -> np.ndarray:
    """An orthographic object-frame view: the mesh (painter's algorithm, shaded by facing), the GT
    box outline and the points; ``axes`` are the (horizontal, vertical) object axes."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    scale = min(w / extent[0], h / extent[1])

    def px(p: np.ndarray) -> np.ndarray:
        u = w / 2 + p[..., axes[0]] * scale
        # y is down in the object frame, as in the image; z (across) is drawn upwards in the top view.
        v = h / 2 + (p[..., axes[1]] + (dims[0] / 2 if axes[1] == 1 else 0.0)) * scale * (1 if axes[1] == 1 else -1)
        return np.stack([u, v], axis=-1)

    if len(faces):
        tri = vertices[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = (120 + 110 * np.abs(n[:, depth_axis])).astype(int)
        order = np.argsort(tri[:, :, depth_axis].mean(axis=1) * (-1 if depth_axis == 1 else 1))
        polys = px(tri)
        for i in order:
            c = int(shade[i])
            cv2.fillConvexPoly(img, np.round(polys[i] * 4).astype(np.int32), (c, c, min(255, c + 25)), cv2.LINE_AA, 2)
    hh, ww, ll = dims
    corners = {(0, 2): [(-ll / 2, 0, -ww / 2), (ll / 2, 0, -ww / 2), (ll / 2, 0, ww / 2), (-ll / 2, 0, ww / 2)],
               (0, 1): [(-ll / 2, -hh, 0), (ll / 2, -hh, 0), (ll / 2, 0, 0), (-ll / 2, 0, 0)]}[axes]
    cv2.polylines(img, [np.round(px(np.array(corners, float))).astype(np.int32)], True, (30, 160, 30), 2, cv2.LINE_AA)
    for u, v in np.round(px(np.asarray(points, float).reshape(-1, 3))).astype(int):
        cv2.circle(img, (int(u), int(v)), 2, (220, 30, 30), -1)
    cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def fit_views(basis, z: np.ndarray, points: np.ndarray, dims: tuple[float, float, float],
              shape_scale: np.ndarray, title: str, png: Path, shift: np.ndarray | None = None) -> None:
    """An instance's points (red) over its fitted shape (the basis-frame mesh divided by the fit's
    ``shape_scale``, moved by its ``shift`` in the box) and its GT box (green), from above and from
    the side, in the object frame."""
    v, f = field_mesh(basis.field(np.asarray(z, float)), basis.grid)
    v = v / np.asarray(shape_scale, float) + (0.0 if shift is None else np.asarray(shift, float))
    top = _ortho_panel(v, f, points, dims, (0, 2), 1, "from above (x forward, z left)")
    side = _ortho_panel(v, f, points, dims, (0, 1), 2, "from the side (x forward, y down)")
    banner = np.full((28, top.shape[1], 3), 255, np.uint8)
    cv2.putText(banner, title, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate([banner, top, side], axis=0), cv2.COLOR_RGB2BGR))


def pseudo_gt_frame(root: Path, image_id: str, disparity: np.ndarray, instance: np.ndarray,
                    rows: list[dict], png: Path) -> None:
    """Left image with the pseudo-GT disparity colour-mapped over the object pixels, each mask's
    outline and its left box (green); below, the right image with the right-view boxes (magenta)."""
    layout = KittiLayout(root)
    left = read_image(layout.image_2(image_id)).copy()
    right = read_image(layout.image_3(image_id)).copy() if layout.image_3(image_id).exists() else np.zeros_like(left)
    obj = instance > 0
    if obj.any():
        colour = colorize(disparity, vmax=float(np.percentile(disparity[obj], 99)))
        left[obj] = (0.25 * left[obj] + 0.75 * colour[obj]).astype(np.uint8)
    for r in rows:
        mask = (instance == r["line"]).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(left, contours, -1, (255, 255, 255), 1)
        if np.isfinite(r["left_x1"]):
            cv2.rectangle(left, (int(r["left_x1"]), int(r["left_y1"])), (int(r["left_x2"]), int(r["left_y2"])),
                          (40, 220, 40), 1)
            cv2.putText(left, str(r["line"]), (int(r["left_x1"]) + 2, int(r["left_y1"]) + 12),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 220, 40), 1, cv2.LINE_AA)
        if np.isfinite(r["right_x1"]):
            cv2.rectangle(right, (int(r["right_x1"]), int(r["right_y1"])), (int(r["right_x2"]), int(r["right_y2"])),
                          (230, 40, 230), 1)
    for img, text in ((left, f"{image_id} left: pseudo-GT disparity, masks, left boxes"),
                      (right, "right: right-view boxes (meshes projected with P3)")):
        cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate([left, right], axis=0), cv2.COLOR_RGB2BGR))


def stereo_detections_frame(left: np.ndarray, right: np.ndarray, image_id: str, scores: np.ndarray,
                            boxes_left: np.ndarray, boxes_right: np.ndarray, masks: np.ndarray, png: Path) -> None:
    """Stereo detections: the left image with each detection's mask tinted and its left box and
    score, above the right image with its right box; a line joins each pair's box centres."""
    left, right = left.copy(), right.copy()
    h = left.shape[0]
    palette = colorize(np.arange(max(len(scores), 1), dtype=float)[None], vmax=max(len(scores) - 1, 1))[0]
    for k in range(len(scores)):
        m = masks == k + 1
        left[m] = (0.45 * left[m] + 0.55 * palette[k]).astype(np.uint8)
    canvas = np.concatenate([left, right], axis=0)
    for k, (s, bl, br) in enumerate(zip(scores, boxes_left, boxes_right)):
        colour = tuple(int(c) for c in palette[k])
        x1, y1, x2, y2 = (int(round(v)) for v in bl)
        u1, v1, u2, v2 = (int(round(v)) for v in br)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 1)
        cv2.rectangle(canvas, (u1, v1 + h), (u2, v2 + h), colour, 1)
        cv2.line(canvas, ((x1 + x2) // 2, (y1 + y2) // 2), ((u1 + u2) // 2, (v1 + v2) // 2 + h), colour, 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{s:.2f}", (x1 + 2, max(y1 - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1,
                    cv2.LINE_AA)
    titles = ((16, f"{image_id} left: masks, left boxes, scores"),
              (h + 16, "right: right boxes (lines join each pair)"))
    for y, text in titles:
        cv2.putText(canvas, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))


def _draw_3d_box(canvas: np.ndarray, box: np.ndarray, calib, colour: tuple[int, int, int], width: int) -> None:
    corners = Boxes3D(box[None]).corners()[0]
    if (corners[:, 2] < 0.1).any():
        return  # partly behind the camera
    uv, _ = calib.rect_to_img(corners)
    for a, b in BOX_EDGES:
        pa, pb = tuple(int(round(c)) for c in uv[a]), tuple(int(round(c)) for c in uv[b])
        cv2.line(canvas, pa, pb, colour, width + int((int(a), int(b)) in _FRONT_EDGES), cv2.LINE_AA)


def detections_3d_frame(image: np.ndarray, calib, image_id: str, gt_boxes: np.ndarray, pred_boxes: np.ndarray,
                        scores: np.ndarray, points: np.ndarray, png: Path, bev_range: tuple[float, float] = (60.0, 45.0)
                        ) -> None:
    """3D detections of one frame: the left image with the GT boxes (green) and the predicted
    boxes (orange, score beside them) projected, the front faces drawn thicker; below it a bird's-eye
    view (camera at the bottom centre, ``bev_range`` = (depth, half width) metres) of the instance
    points with both boxes' footprints and each predicted heading."""
    top = image.copy()
    for box in gt_boxes:
        _draw_3d_box(top, box, calib, (60, 220, 60), 1)
    for box, score in zip(pred_boxes, scores):
        _draw_3d_box(top, box, calib, (255, 150, 0), 1)
        uv, _ = calib.rect_to_img(box[None, :3])
        cv2.putText(top, f"{score:.2f}", (int(uv[0, 0]) - 10, int(uv[0, 1]) + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 150, 0), 1, cv2.LINE_AA)
    depth, half = bev_range
    w = image.shape[1]
    scale = w / (2 * half)
    bev = np.full((int(round(depth * scale)), w, 3), 24, np.uint8)

    def to_px(x: np.ndarray, z: np.ndarray) -> np.ndarray:
        return np.stack([(x + half) * scale, (depth - z) * scale], axis=-1)

    for z in range(10, int(depth), 10):  # range rings every 10 m
        y = int(round((depth - z) * scale))
        cv2.line(bev, (0, y), (w - 1, y), (60, 60, 60), 1)
        cv2.putText(bev, f"{z} m", (4, y - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (120, 120, 120), 1, cv2.LINE_AA)
    if len(points):
        px = np.round(to_px(points[:, 0], points[:, 2])).astype(int)
        keep = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < bev.shape[0])
        bev[px[keep, 1], px[keep, 0]] = (200, 200, 200)
    for boxes, colour in ((gt_boxes, (60, 220, 60)), (pred_boxes, (255, 150, 0))):
        for box in boxes:
            foot = Boxes3D(box[None]).corners()[0, :4]
            poly = np.round(to_px(foot[:, 0], foot[:, 2])).astype(np.int32)
            cv2.polylines(bev, [poly], True, colour, 1, cv2.LINE_AA)
            front = np.round(to_px(foot[:2, 0], foot[:2, 2]).mean(axis=0)).astype(int)
            centre = np.round(to_px(foot[:, 0], foot[:, 2]).mean(axis=0)).astype(int)
            cv2.line(bev, tuple(map(int, centre)), tuple(map(int, front)), colour, 1, cv2.LINE_AA)
    cv2.putText(top, f"{image_id}: GT boxes green, predicted orange (score)", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bev, "bird's-eye view: instance points, footprints, predicted headings", (6, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate([top, bev], axis=0), cv2.COLOR_RGB2BGR))


def _series_panel(x: np.ndarray, y: np.ndarray, size: tuple[int, int], title: str, log: bool) -> np.ndarray:
    """A line plot of y against x (log10 y with ``log``), axis ends labelled, as an RGB tile."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 56, w - 12, h - 28, 26
    ok = np.isfinite(y) & ((y > 0) if log else True)
    cv2.putText(img, title, (x0, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    if ok.sum() < 1:
        return img
    xs, ys = x[ok].astype(float), y[ok].astype(float)
    vs = np.log10(ys) if log else ys
    lo, hi = float(vs.min()), float(vs.max())
    hi = hi if hi > lo else lo + 1.0
    px = x0 + (x1 - x0) * (xs - xs.min()) / max(xs.max() - xs.min(), 1.0)
    py = y0 + (y1 - y0) * (vs - lo) / (hi - lo)
    cv2.line(img, (x0, y0), (x1, y0), (200, 200, 200), 1)
    cv2.line(img, (x0, y0), (x0, y1), (200, 200, 200), 1)
    for v, yy in ((lo, y0), (hi, y1)):
        label = f"{10 ** v:.3g}" if log else f"{v:.3g}"
        cv2.putText(img, label, (2, int(yy) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    for v, xx in ((xs.min(), x0), (xs.max(), x1 - 30)):
        cv2.putText(img, f"{v:.0f}", (int(xx), h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.polylines(img, [np.stack([px, py], 1).round().astype(np.int32)], False, (30, 90, 200), 2, cv2.LINE_AA)
    if len(px) < 30:
        for a, b in zip(px, py):
            cv2.circle(img, (int(round(a)), int(round(b))), 3, (30, 90, 200), -1)
    return img


def loss_curves(log_parquet: Path, png: Path, size: tuple[int, int] = (420, 240)) -> None:
    """A training log (``networks.training``): the loss (log scale), the learning rate, each loss
    term ``loss_*`` a task logs (log scale) and every ``val_*`` metric against the step, one panel each."""
    table = pq.read_table(log_parquet).to_pydict()
    if not table.get("step"):
        raise ValueError(f"{log_parquet}: the training log is empty")
    step = np.asarray(table["step"], float)
    panels = [_series_panel(step, np.asarray(table["loss"], float), size, "training loss", True),
              _series_panel(step, np.asarray(table["lr"], float), size, "learning rate", False)]
    for key in (k for k in table if k.startswith("loss_")):
        panels.append(_series_panel(step, np.asarray(table[key], float), size, key[5:].replace("_", " "), True))
    for key in sorted(k for k in table if k.startswith("val_")):
        panels.append(_series_panel(step, np.asarray(table[key], float), size, f"{key} (px)", False))
    _write_tiles(panels, 2, png)


def _scatter_panel(x: np.ndarray, y: np.ndarray, size: tuple[int, int], title: str, x_range: tuple[float, float],
                   y_range: tuple[float, float], x_label: str, y_label: str) -> np.ndarray:
    """Points (x, y) on fixed axes (so panels compare), a zero line, the axes' ends labelled."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 50, w - 12, h - 30, 26
    cv2.putText(img, title, (x0, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    (xa, xb), (ya, yb) = x_range, y_range
    to_px = lambda v: x0 + (x1 - x0) * (np.clip(v, xa, xb) - xa) / (xb - xa)  # noqa: E731
    to_py = lambda v: y0 + (y1 - y0) * (np.clip(v, ya, yb) - ya) / (yb - ya)  # noqa: E731
    cv2.rectangle(img, (x0, y1), (x1, y0), (200, 200, 200), 1)
    if ya < 0 < yb:
        cv2.line(img, (x0, int(to_py(0.0))), (x1, int(to_py(0.0))), (160, 160, 160), 1)
    for v, yy in ((ya, y0), (yb, y1)):
        cv2.putText(img, f"{v:+.3g}", (2, int(yy) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    for v, xx in ((xa, x0), (xb, x1 - 24)):
        cv2.putText(img, f"{v:.0f}", (int(xx), h - 16), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, x_label, ((x0 + x1) // 2 - 30, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, y_label, (x0 + 4, y1 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    ok = np.isfinite(x) & np.isfinite(y)
    clipped = (y[ok] < ya) | (y[ok] > yb)
    for a, b, out in zip(to_px(x[ok]), to_py(y[ok]), clipped):
        # a point beyond the axis is drawn hollow on its edge
        cv2.circle(img, (int(round(a)), int(round(b))), 3 if out else 2, (200, 60, 30) if out else (30, 90, 200),
                   1 if out else -1, cv2.LINE_AA)
    return img


def bias_vs_depth(cars: list[dict], png: Path, size: tuple[int, int] = (420, 260), limit: float = 3.0) -> None:
    """One panel per method: each car's signed disparity bias (px; beyond +-``limit``: a hollow
    point on the edge) against its depth (m), on the same axes."""
    methods = list(dict.fromkeys(c["method"] for c in cars))
    far = max((c["depth"] for c in cars), default=1.0)
    panels = [] if methods else [_scatter_panel(np.zeros(0), np.zeros(0), size, "no reference car to measure",
                                                (0.0, 1.0), (-limit, limit), "depth (m)", "bias (px)")]
    for m in methods:
        mine = [c for c in cars if c["method"] == m]
        x = np.array([c["depth"] for c in mine], float)
        y = np.array([c["bias"] for c in mine], float)
        title = f"{m} vs {mine[0]['reference']}: {len(mine)} cars, median {np.median(y):+.2f} px"
        panels.append(_scatter_panel(x, y, size, title, (0.0, max(far, 1.0)), (-limit, limit), "depth (m)",
                                     "bias (px)"))
    _write_tiles(panels, 2, png)


# One colour per curve, apart for up to seven (Table 1 has six rows with the vob one).
CURVE_COLOURS = ((30, 90, 200), (220, 120, 20), (40, 160, 60), (180, 40, 160), (120, 120, 120), (200, 30, 30),
                 (0, 170, 190))


def precision_recall(curves: list[tuple[str, np.ndarray, np.ndarray]], png: Path, title: str,
                     size: tuple[int, int] = (680, 380)) -> None:
    """Precision-recall curves ``(name, recall, precision)`` on one 0..1 square, one colour each and a
    legend, as a PNG."""
    # The legend goes in a band under the axes, where it cannot hide a curve.
    w, plot_h = size
    h = plot_h + 16 * len(curves) + 8
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 46, w - 14, plot_h - 30, 40
    cv2.putText(img, title, (x0, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y1), (x1, y0), (200, 200, 200), 1)
    for v in (0.0, 0.5, 1.0):
        cv2.putText(img, f"{v:g}", (14, int(y0 + (y1 - y0) * v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1)
        cv2.putText(img, f"{v:g}", (int(x0 + (x1 - x0) * v) - 6, plot_h - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (90, 90, 90), 1)
    cv2.putText(img, "recall", ((x0 + x1) // 2 - 20, plot_h - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, "precision", (6, y1 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    for k, (name, recall, precision) in enumerate(curves):
        colour = CURVE_COLOURS[k % len(CURVE_COLOURS)]
        r, p = np.asarray(recall, float), np.asarray(precision, float)
        pts = np.stack([x0 + (x1 - x0) * r, y0 + (y1 - y0) * p], 1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        y = plot_h + 14 + 16 * k
        cv2.line(img, (x0, y - 4), (x0 + 20, y - 4), colour, 2)
        cv2.putText(img, name[:80], (x0 + 26, y), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (30, 30, 30), 1, cv2.LINE_AA)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def stack_pngs(parts: list[Path], png: Path) -> None:
    """PNGs one under another (narrower ones padded white on the right), as one PNG."""
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in parts]
    if not images or any(i is None for i in images):
        raise ValueError(f"cannot stack {parts}")
    width = max(i.shape[1] for i in images)
    padded = [np.pad(i, ((0, 0), (0, width - i.shape[1]), (0, 0)), constant_values=255) for i in images]
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), np.concatenate(padded, axis=0))
