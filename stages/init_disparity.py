"""``init-disparity``: the full-frame left disparity that the LiDAR-free pseudo-GT ("pob") lifts to points.

Per frame the dataset lists, whatever its dataset status (the stage reads only the images, and
its version depends on that part of a real root only: a label or calib edit keeps its maps),
either

* ``source = ""``: OpenCV SGBM on the rectified pair (``kitti.stereo.sgbm_disparity``), and with
  ``lr_check`` a left-right consistency check against the right view's SGBM disparity
  (``left_right_check``: |d_L(x) - d_R(round(x - d_L(x)))| <= ``lr_max_diff``, nearest pixel).
  OpenCV's own ``disp12MaxDiff`` is always off: its 3-way SGBM mode ignores it, and one check in one
  place keeps ``lr_rejected`` meaningful; or
* ``source = DIR``: the maps of any other stereo method, ``DIR/<image_id>.png`` in KITTI's 16-bit
  format, taken as they are. A missing file is status ``missing``, an unreadable one or one whose size
  differs from image_2 is ``error``; the message names the file. The folder's content is
  fingerprinted, so editing a map gives a new version.

Output: ``disparity/<image_id>.png`` (KITTI 16-bit, value * 256, 0 = invalid) for every ``ok`` frame,
``frames.parquet`` (image_id, status, error, width, height, density = valid fraction of the image,
lr_rejected = fraction of the image SGBM matched but the check rejected, so density + lr_rejected is
SGBM's own density; seconds), and summary metrics. The stage reads no ground truth: its quality
against the synthetic GT is the evaluation's business (and the tests').
"""
from __future__ import annotations

import hashlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from fileio.arrays import write_table
from kitti.formats import KittiFormatError, KittiLayout, read_image, read_png_uint16, write_png_uint16
from kitti.stereo import left_right_check, sgbm_disparity, sgbm_disparity_right
from pipeline.catalog import Output
from pipeline.config import ConfigError
from pipeline.stage import Stage, StageContext
from readers.outputs import disparity_preview, kitti_root

CODE_VERSION = 1

FRAMES_SCHEMA = pa.schema([
    ("image_id", pa.string()), ("status", pa.string()), ("error", pa.string()), ("width", pa.int64()),
    ("height", pa.int64()), ("density", pa.float64()), ("lr_rejected", pa.float64()), ("seconds", pa.float64()),
])  # fmt: skip


@dataclass(frozen=True)
class InitDisparityParams:
    # "" = compute with SGBM; else a folder of KITTI 16-bit disparity PNGs <image_id>.png.
    source: str
    num_disparities: int
    block_size: int
    uniqueness: int
    speckle_window: int
    speckle_range: int
    p1_scale: int
    p2_scale: int
    lr_check: bool
    lr_max_diff: float

    def __post_init__(self) -> None:
        # A multiple of 16 (OpenCV would round up silently) and <= 256 (KITTI's 16-bit PNG range).
        if self.num_disparities % 16 or not 16 <= self.num_disparities <= 256:
            raise ValueError("num_disparities must be a multiple of 16 in 16..256")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError("block_size must be odd and >= 1")
        if self.uniqueness < 0 or self.speckle_window < 0 or self.speckle_range < 0:
            raise ValueError("uniqueness, speckle_window and speckle_range must be >= 0")
        if not 0 < self.p1_scale < self.p2_scale:
            raise ValueError("need 0 < p1_scale < p2_scale (SGBM requires P1 < P2)")
        if self.lr_max_diff < 0:
            raise ValueError("lr_max_diff must be >= 0 pixels")

    def sgbm_kwargs(self) -> dict:
        return {"num_disparities": self.num_disparities, "block_size": self.block_size,
                "uniqueness": self.uniqueness, "speckle_window": self.speckle_window,
                "speckle_range": self.speckle_range, "p1_scale": self.p1_scale, "p2_scale": self.p2_scale,
                "lr_max_diff": -1}


def fingerprint_source(params: InitDisparityParams) -> str | None:
    """Content hash of the source folder's ``*.png`` files (names and bytes). Unlike the dataset's
    images these maps are the stage's whole input and an edit may keep a file's size, so the bytes
    are read: about a second per GB, i.e. a few seconds for all of KITTI."""
    if not params.source:
        return None
    root = Path(params.source).resolve()
    if not root.is_dir():
        raise ConfigError(f"init_disparity.source {params.source!r} is not a directory")
    h = hashlib.sha256()
    for path in sorted(root.glob("*.png")):
        h.update(f"{path.name}\0{path.stat().st_size}\0".encode())
        with path.open("rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()[:16]


OUTPUTS = (
    Output("disparity", "disparity/{item}.png", "png", required=False,
           description="KITTI 16-bit disparity of image_2 (value / 256 = px, 0 = invalid): readers.outputs.load_disparity"),
    Output("frames", "frames.parquet", "table", description="per frame: status, density, left-right rejects, seconds"),
)


def _items(ctx: StageContext) -> list[str]:
    # Every frame the dataset lists, whatever its status: the stage reads only the images (its
    # version keys on that part of the root, Stage.reads_parts) and checks them itself, so a bad
    # label or a missing calib, which SGBM never reads, does not cost the frame its map.
    return [r["image_id"] for r in ctx.inputs["dataset"].rows("frames", columns=["image_id"])]


def _from_sgbm(params: InitDisparityParams, layout: KittiLayout, image_id: str,
               left: np.ndarray) -> tuple[np.ndarray, float]:
    """(uint16 KITTI map, lr_rejected fraction) computed from the stereo pair."""
    if not layout.image_3(image_id).exists():
        raise FileNotFoundError(f"{layout.image_3(image_id)}: no right image, SGBM needs the pair")
    right = read_image(layout.image_3(image_id))
    if right.shape != left.shape:
        raise KittiFormatError(layout.image_3(image_id), f"size {right.shape[1]}x{right.shape[0]} differs from "
                                                         f"image_2's {left.shape[1]}x{left.shape[0]}", field="image")
    disp, rejected = sgbm_map(params, left, right)
    # SGBM's 1/16 px steps are exact in KITTI's 1/256 px scale, so the PNG loses nothing.
    return np.round(disp * 256.0).astype(np.uint16), rejected


def sgbm_map(params: InitDisparityParams, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, float]:
    """(disparity in px, 0 = invalid; lr_rejected fraction) of one pair, as the stage stores it
    (``disprcnn infer`` computes the same map for its offset prior)."""
    disp = sgbm_disparity(left, right, **params.sgbm_kwargs())
    rejected = 0.0
    if params.lr_check:
        keep = left_right_check(disp, sgbm_disparity_right(left, right, **params.sgbm_kwargs()), params.lr_max_diff)
        rejected = float(((disp > 0) & ~keep).mean())
        disp = np.where(keep, disp, 0.0)
    return disp, rejected


def _from_source(params: InitDisparityParams, image_id: str, left: np.ndarray) -> np.ndarray:
    path = Path(params.source).resolve() / f"{image_id}.png"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such disparity map")
    raw = read_png_uint16(path)  # the integer map, copied bit for bit
    if raw.shape != left.shape[:2]:
        raise KittiFormatError(path, f"size {raw.shape[1]}x{raw.shape[0]} differs from image_2's "
                                     f"{left.shape[1]}x{left.shape[0]}")
    return raw


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    params: InitDisparityParams = ctx.params
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    rows = []
    for image_id in ids:
        row = {"image_id": image_id, "status": "ok", "error": "", "width": 0, "height": 0, "density": 0.0,
               "lr_rejected": 0.0, "seconds": 0.0}
        rows.append(row)
        start = time.perf_counter()
        try:
            left = read_image(layout.image_2(image_id))
            row["height"], row["width"] = int(left.shape[0]), int(left.shape[1])
            if params.source:
                raw, rejected = _from_source(params, image_id, left), 0.0
            else:
                raw, rejected = _from_sgbm(params, layout, image_id, left)
            write_png_uint16(ctx.output("disparity", image_id), raw)
        except FileNotFoundError as err:
            row["status"], row["error"] = "missing", str(err)
            continue
        except (KittiFormatError, OSError, ValueError) as err:
            row["status"], row["error"] = "error", str(err)
            continue
        row["density"], row["lr_rejected"] = float((raw > 0).mean()), rejected
        row["seconds"] = time.perf_counter() - start
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    write_table(ctx.output("frames"), rows, schema=FRAMES_SCHEMA)
    bad = [r for r in rows if r["status"] != "ok"]
    for r in bad[:20]:
        print(f"init-disparity: frame {r['image_id']} {r['status']}: {r['error']}", file=sys.stderr)
    if len(bad) > 20:
        print(f"init-disparity: ... and {len(bad) - 20} more frames without a map (see frames.parquet)",
              file=sys.stderr)
    ok = [r for r in rows if r["status"] == "ok"]

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in ok])) if ok else float("nan")

    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "missing", "error")}
    return {
        "source": "dir" if ctx.params.source else "sgbm",
        "frames": len(rows),
        "density_mean": mean("density"),
        "seconds_per_frame": mean("seconds"),
        "lr_rejected_mean": mean("lr_rejected"),
        **{f"frames_{s}": n for s, n in counts.items()},
    }


STAGE = Stage(
    name="init-disparity",
    section="init_disparity",
    params_cls=InitDisparityParams,
    code_version=CODE_VERSION,
    upstream=("dataset",),
    # The images only: a label, calib or LiDAR edit keeps this version and its SGBM maps.
    reads_parts={"dataset": ("images",)},
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    fingerprint=fingerprint_source,
    preview=disparity_preview,
    chunk_size=10,
    description="Full-frame disparity for the LiDAR-free pseudo-GT: SGBM with a left-right check, or a folder of maps.",
)
