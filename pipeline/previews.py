"""PNG previews of KITTI-layout frames for ``disprcnn inspect ... --png``."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry import BOX_EDGES, Boxes3D
from pipeline.kitti import KittiLayout, read_calib, read_image, read_label, read_png_uint16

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
    disp_path = root / "training" / "disparity_gt_2" / f"{image_id}.npz"
    inst_path = root / "training" / "instance_gt_2" / f"{image_id}.png"
    if disp_path.is_file():
        disp = np.load(disp_path)["disparity"]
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
