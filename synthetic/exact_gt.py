"""The synthetic world's exact ground truth, kept beside its KITTI files (read only by evaluation).

``training/disparity_gt_{2,3}/<id>.npz`` (key ``disparity``, float32 pixels, 0 where no surface
was hit) and ``training/instance_gt_{2,3}/<id>.png`` (uint16, k = the object on line k of
label_2). A real KITTI root has neither.
"""
from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from kitti.formats import KittiFormatError, KittiLayout, read_label, read_png_uint16

# Folders of the exact GT below a KITTI root, per camera (2 left, 3 right); the files are <id>.npz
# and <id>.png. synth-data declares its outputs with these.
DISPARITY_GT = "training/disparity_gt_{camera}"
INSTANCE_GT = "training/instance_gt_{camera}"


def disparity_gt_path(root: Path, image_id: str, camera: int = 2) -> Path:
    return Path(root) / DISPARITY_GT.format(camera=camera) / f"{image_id}.npz"


def instance_gt_path(root: Path, image_id: str, camera: int = 2) -> Path:
    return Path(root) / INSTANCE_GT.format(camera=camera) / f"{image_id}.png"


def has_exact_gt(root: Path) -> bool:
    """Whether a KITTI root carries the synthetic world's exact GT."""
    return (Path(root) / DISPARITY_GT.format(camera=2)).is_dir()


def read_disparity_gt(root: Path, image_id: str, camera: int = 2) -> np.ndarray:
    path = disparity_gt_path(root, image_id, camera)
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["disparity"]
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        raise KittiFormatError(path, f"unreadable exact disparity ({type(err).__name__}: {err})") from err


def exact_car_truth(root: Path, image_id: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A synthetic frame's exact image_2 disparity, its instance map kept to the Car label lines
    (others 0), and those lines: what the pseudo-GT and disparity evaluations measure against."""
    disparity = read_disparity_gt(root, image_id)
    instance = read_png_uint16(instance_gt_path(root, image_id)).astype(np.int64)
    cars = [i for i, rec in enumerate(read_label(KittiLayout(root).label_2(image_id)), start=1) if rec.type == "Car"]
    return disparity, np.where(np.isin(instance, cars), instance, 0), cars


def exact_objects(root: Path) -> dict[tuple[str, int], dict]:
    """synth-data's object rows (``objects.parquet`` beside the KITTI folders) by (image id, label
    line); empty for a root without it."""
    path = Path(root) / "objects.parquet"
    if not path.exists():
        return {}
    import pyarrow.parquet as pq

    return {(r["image_id"], int(r["label_line"])): r for r in pq.read_table(path).to_pylist()}
