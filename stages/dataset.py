"""``dataset``: validate and index the KITTI object root every later stage reads.

The root is the synthetic world of ``synth-data`` when ``dataset.root`` is empty, or a real KITTI
object folder (``training/{image_2,image_3,calib,label_2,velodyne}``, ``ImageSets/*.txt``). Each
frame is parsed once here; a frame that cannot be read (a malformed label line, a missing calib, a
truncated PNG) gets status ``error`` and a message naming the file, line and field, and the stage
goes on. Later stages read ``frames.parquet`` and skip frames whose status is not ``ok``, except a
stage that reads only some parts of the root (init-disparity: the images), which checks those
itself. On a real root the version hashes one content fingerprint per part (images, calib,
labels, velodyne, splits, other: ``root_parts``), and such a stage depends on its parts only.

Output: ``dataset.json`` (where the root is), ``frames.parquet``, ``objects.parquet`` (every label
line with its KITTI difficulty).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import KittiFormatError, KittiLayout, difficulty, read_calib, read_image, read_label, read_split
from pipeline.catalog import Artifact, Output
from pipeline.config import ConfigError
from pipeline.stage import Stage, StageContext
from readers.outputs import kitti_root
from viz.previews import draw_frame_boxes

CODE_VERSION = 3  # 3: an empty velodyne scan is a frame error, not 0 points
SPLIT_NAMES = ("train", "val", "trainval", "test")


@dataclass(frozen=True)
class DatasetParams:
    root: str


def _upstream(config) -> tuple[str, ...]:
    return () if config["dataset"].root else ("synth-data",)


# Which part of a KITTI root a file belongs to, by its folder (``Stage.parts``): a stage that reads
# only some parts (init-disparity: the pair and its calib) keeps its version when another changes.
ROOT_PARTS = {"training/image_2": "images", "training/image_3": "images", "training/calib": "calib",
              "training/label_2": "labels", "training/velodyne": "velodyne", "ImageSets": "splits"}
OTHER_PART = "other"


def root_parts(params: DatasetParams) -> dict[str, str] | None:
    """Content fingerprints of a real KITTI root, one per part (``ROOT_PARTS``, the rest under
    ``other``): every file's relative path and size, plus the bytes of the small text files (labels,
    calib, splits), where edits are likely. Images and LiDAR are covered by their sizes only, which
    keeps this to seconds for all of KITTI. None for the synthetic world (synth-data's version
    covers it)."""
    if not params.root:
        return None
    root = Path(params.root).resolve()
    if not root.is_dir():
        # Checked here, not when the profile loads, so commands that never read the root
        # (synth-data, say) work while it is not mounted.
        raise ConfigError(f"dataset.root {params.root!r} is not a directory")
    hashes = {part: hashlib.sha256() for part in (*sorted(set(ROOT_PARTS.values())), OTHER_PART)}
    seen: set[Path] = set()
    for sub in ("training", "ImageSets"):
        base = root / sub
        if not base.is_dir():
            continue
        # followlinks: image_2 -> /other/disk is a common layout; `seen` guards against link loops.
        for dirpath, dirnames, filenames in os.walk(base, followlinks=True):
            real = Path(dirpath).resolve()
            if real in seen:
                dirnames[:] = []
                continue
            seen.add(real)
            dirnames.sort()
            for fname in sorted(filenames):
                path = Path(dirpath) / fname
                rel = path.relative_to(root).as_posix()
                folder = rel.rsplit("/", 1)[0]
                h = hashes[next((p for f, p in ROOT_PARTS.items() if folder == f or folder.startswith(f + "/")),
                                OTHER_PART)]
                h.update(f"{rel}\0{path.stat().st_size}\0".encode())
                if path.suffix == ".txt":
                    h.update(path.read_bytes())
    return {part: h.hexdigest()[:16] for part, h in hashes.items()}


OUTPUTS = (
    Output("dataset", "dataset.json", "json", description="where the indexed KITTI root is (readers.outputs.kitti_root)"),
    Output("frames", "frames.parquet", "table", description="per frame: status, error, size, LiDAR points"),
    Output("objects", "objects.parquet", "table", description="every label line with its KITTI difficulty"),
)


def resolve_root(ctx: StageContext) -> Path:
    if ctx.params.root:
        return Path(ctx.params.root).resolve()
    return ctx.inputs["synth-data"].kitti_root().resolve()


def _split_membership(layout: KittiLayout) -> dict[str, list[str]]:
    member: dict[str, list[str]] = {}
    for name in SPLIT_NAMES:
        path = layout.split_file(name)
        if path.is_file():
            for image_id in read_split(path):
                member.setdefault(image_id, []).append(name)
    return member


def _items(ctx: StageContext) -> list[str]:
    layout = KittiLayout(resolve_root(ctx))
    ids = layout.ids()
    if not ids:
        raise FileNotFoundError(f"no images under {layout.root / 'training' / 'image_2'}")
    return ids


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    layout = KittiLayout(resolve_root(ctx))
    member = _split_membership(layout)
    rows = []
    for image_id in ids:
        row: dict = {"image_id": image_id, "split": ",".join(member.get(image_id, [])), "status": "ok",
                     "error": "", "width": 0, "height": 0, "has_image_3": False, "has_velodyne": False,
                     "n_lidar_points": 0, "n_objects": 0, "n_cars": 0, "objects": []}
        try:
            read_calib(layout.calib(image_id))
            img = read_image(layout.image_2(image_id))
            row["height"], row["width"] = int(img.shape[0]), int(img.shape[1])
            if layout.image_3(image_id).exists():
                right = read_image(layout.image_3(image_id))
                if right.shape != img.shape:
                    raise KittiFormatError(layout.image_3(image_id),
                                           f"size {right.shape[1]}x{right.shape[0]} differs from image_2's "
                                           f"{img.shape[1]}x{img.shape[0]}", field="image")
                row["has_image_3"] = True
            velo = layout.velodyne(image_id)
            if velo.exists():
                size = velo.stat().st_size
                if size % 16:
                    raise KittiFormatError(velo, f"size {size} bytes is not a multiple of 16 (x, y, z, r float32)")
                if size == 0:
                    # Not a frame without LiDAR (its cars would silently get the mean shape): a
                    # scan that was cut off, which the user must see.
                    raise KittiFormatError(velo, "empty scan (0 points); remove the file if the frame has no LiDAR")
                row["has_velodyne"], row["n_lidar_points"] = True, size // 16
            records = read_label(layout.label_2(image_id)) if layout.label_2(image_id).exists() else []
        except (KittiFormatError, FileNotFoundError, OSError) as err:
            row["status"], row["error"] = "error", str(err)
            rows.append(row)
            continue
        for line, rec in enumerate(records, start=1):
            row["objects"].append({
                "image_id": image_id, "line": line, "type": rec.type, "truncated": rec.truncated,
                "occluded": rec.occluded, "alpha": rec.alpha,
                "x1": rec.bbox[0], "y1": rec.bbox[1], "x2": rec.bbox[2], "y2": rec.bbox[3],
                "h": rec.dimensions[0], "w": rec.dimensions[1], "l": rec.dimensions[2],
                "x": rec.location[0], "y": rec.location[1], "z": rec.location[2], "rotation_y": rec.rotation_y,
                "difficulty": difficulty(rec),
            })
        row["n_objects"] = len(records)
        row["n_cars"] = sum(1 for r in records if r.type == "Car")
        rows.append(row)
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    root = resolve_root(ctx)
    if ctx.params.root:
        info = {"source": "kitti", "root": str(root)}
    else:
        info = {"source": "synthetic", "root": str(root), "synth_data_version": root.name}
    atomic_write_text(ctx.output("dataset"), json.dumps(info, indent=2) + "\n")
    frames = [{k: v for k, v in r.items() if k != "objects"} for r in rows]
    objects = [o for r in rows for o in r["objects"]]
    write_table(ctx.output("frames"), frames)
    write_table(ctx.output("objects"), objects)
    errors = [r for r in rows if r["status"] != "ok"]
    for r in errors[:20]:
        print(f"dataset: frame {r['image_id']} skipped: {r['error']}", file=sys.stderr)
    if len(errors) > 20:
        print(f"dataset: ... and {len(errors) - 20} more frames with errors (see frames.parquet)", file=sys.stderr)
    cars = [o for o in objects if o["type"] == "Car"]
    return {
        "source": info["source"],
        "frames": len(rows),
        "frames_ok": len(rows) - len(errors),
        "frames_error": len(errors),
        "objects": len(objects),
        "cars": len(cars),
        "cars_easy": sum(1 for o in cars if o["difficulty"] == "easy"),
        "cars_moderate": sum(1 for o in cars if o["difficulty"] == "moderate"),
        "cars_hard": sum(1 for o in cars if o["difficulty"] == "hard"),
    }


def _preview(dataset: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    draw_frame_boxes(kitti_root(dataset), item, png)


STAGE = Stage(
    name="dataset",
    section="dataset",
    params_cls=DatasetParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    parts=root_parts,
    preview=_preview,
    chunk_size=50,
    description="Validate and index the KITTI root (synthetic, or dataset.root) for every later stage.",
)
