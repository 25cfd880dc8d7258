"""``predict-2d``: the trained stereo Mask R-CNN on every frame of the profile's splits: per frame the
left box, right box, score and left mask of each car detected above ``score_floor``, after NMS. It
sees what an inference user has: ``image_2`` and ``image_3`` (and the dataset's frame index, for
which frames and splits exist); never a label, a LiDAR scan or any GT.

Output: ``detections.parquet`` (per detection, best first within a frame: score, left and right
boxes in image pixels, mask pixels), ``label_2d/<image_id>.txt`` (KITTI detections, ``Car -1 -1 -10
x1 y1 x2 y2 -1 -1 -1 -1000 -1000 -1000 -10 score``, which ``disprcnn evaluate-kitti`` scores; empty
for a frame without a detection), ``masks/<image_id>.png`` (uint16, detection k of the frame = k + 1;
where masks overlap the better-scoring detection keeps the pixel) and ``frames.parquet`` (status,
detections, seconds of the backbone, the RPN, the box head and the masks). A frame without a right
image or with images of different sizes gets that status and no files.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import (
    KittiLayout,
    LabelRecord,
    StereoPairError,
    format_label_line,
    read_image,
    read_png_uint16,
    read_stereo_pair,
    write_png_uint16,
)
from kitti.instances import Instances, box2d_columns
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import cached_detector, image_ids_of_splits, kitti_root, preview_item
from viz.previews import stereo_detections_frame

CODE_VERSION = 1
PREVIEW_MIN_SCORE = 0.5
PART_NAMES = ("backbone", "rpn", "heads", "masks")
DETECTION_COLUMNS = ("image_id", "rank", "score", *box2d_columns("left"), *box2d_columns("right"), "mask_pixels")


@dataclass(frozen=True)
class Predict2DParams:
    splits: tuple[str, ...]
    score_floor: float
    nms: float  # IoU of the left boxes' NMS
    max_detections: int
    # torch's intra-op threads per worker process: the predictions' bytes depend on it (versioned)
    threads: int
    # Box voting: each kept pair averaged with the candidates overlapping both its boxes at this
    # IoU, by score (0: off). See StereoMaskRCNN.detect.
    box_vote: float
    # Iterative box regression: passes of the box head over its own pairs after the first (0: off).
    refine_steps: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))
        if not self.splits or self.threads < 1 or self.max_detections < 1:
            raise ValueError("splits must be named, threads and max_detections >= 1")
        if not (0 <= self.score_floor < 1 and 0 < self.nms <= 1):
            raise ValueError(f"score_floor must be in [0, 1) and nms in (0, 1], got {self.score_floor}, {self.nms}")
        if not 0 <= self.box_vote <= 1:
            raise ValueError(f"box_vote must be in [0, 1] (0: no voting), got {self.box_vote}")
        if not 0 <= self.refine_steps <= 5:
            raise ValueError(f"refine_steps must be an integer in [0, 5] (0: no refinement), got {self.refine_steps}")


def _items(ctx: StageContext) -> list[str]:
    return image_ids_of_splits(ctx.inputs["dataset"], ctx.params.splits)


def detect_frame(model, config, left: np.ndarray, right: np.ndarray, params: Predict2DParams,
                 timings: dict[str, float] | None = None):
    """One stereo pair (HxWx3 uint8 each) -> (scores (K,), left boxes (K, 4), right boxes (K, 4) in
    image pixels, mask probabilities (K, H, W) float32), best first."""
    import torch

    from networks.smrcnn_data import batch_inputs, box_scale, network_size, resize_image

    height, width = left.shape[:2]
    size = network_size(height, width, config.image_scale)
    k = box_scale((height, width), size)
    lt = torch.from_numpy(np.ascontiguousarray(resize_image(left, size).transpose(2, 0, 1)))[None]
    rt = torch.from_numpy(np.ascontiguousarray(resize_image(right, size).transpose(2, 0, 1)))[None]
    lp, rp = batch_inputs(lt, rt)
    det = model.detect(lp, rp, image_size=size, score_floor=params.score_floor, nms=params.nms,
                       max_detections=params.max_detections, box_vote=params.box_vote,
                       refine_steps=params.refine_steps, timings=timings)[0]
    t0 = time.perf_counter()
    masks = det.mask_probabilities(height, width, tuple(1.0 / k)).numpy()
    if timings is not None:
        timings["masks"] = timings.get("masks", 0.0) + time.perf_counter() - t0
    return (det.scores.numpy().astype(np.float64), det.left.numpy().astype(np.float64) / k,
            det.right.numpy().astype(np.float64) / k, masks)


def instance_png(probabilities: np.ndarray) -> np.ndarray:
    """(K, H, W) mask probabilities, best detection first -> uint16 map: detection k's mask is its
    pixels of probability >= 0.5 (value k + 1), and where masks overlap the better-scoring
    detection keeps the pixel. (Giving each pixel to the most confident mask instead measured
    worse on the demo val set, mask IoU 0.712 against 0.752: a low-scoring duplicate with a sure
    mask takes pixels from the detection that matches the car.)"""
    out = np.zeros(probabilities.shape[1:], np.uint16)
    for k in range(len(probabilities) - 1, -1, -1):
        out[probabilities[k] >= 0.5] = k + 1
    return out


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    from networks.training import fixed_threads

    with fixed_threads(ctx.params.threads):
        return _predict(ctx, ids)


def _predict(ctx: StageContext, ids: list[str]) -> list[dict]:
    config, model = cached_detector(ctx.inputs["train-smrcnn"])
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    rows = []
    for image_id in ids:
        t0 = time.perf_counter()
        row = {"image_id": image_id, "status": "ok", "reason": "", "detections": 0, "seconds": 0.0,
               **{f"{name}_seconds": 0.0 for name in PART_NAMES}, "detection_rows": []}
        rows.append(row)
        try:
            left, right = read_stereo_pair(layout, image_id)
        except StereoPairError as err:
            row.update(status=err.status, reason=str(err))
            continue
        timings: dict[str, float] = {}
        scores, boxes_l, boxes_r, masks = detect_frame(model, config, left, right, ctx.params, timings)
        instance = instance_png(masks)
        pixels = np.bincount(instance.ravel(), minlength=len(scores) + 1)[1:]
        write_png_uint16(ctx.output("masks", image_id), instance)
        lines = [format_label_line(LabelRecord("Car", -1.0, -1, -10.0, tuple(bl), (-1.0, -1.0, -1.0),
                                               (-1000.0, -1000.0, -1000.0), -10.0, float(s)))
                 for s, bl in zip(scores, boxes_l)]
        atomic_write_text(ctx.output("label_2d", image_id), "".join(line + "\n" for line in lines))
        dets = Instances({"image_id": [image_id] * len(scores), "rank": np.arange(len(scores), dtype=np.int64),
                          "score": scores})
        dets.with_box2d("left", boxes_l).with_box2d("right", boxes_r).set("mask_pixels", pixels.astype(np.int64))
        row.update(detections=len(scores), seconds=round(time.perf_counter() - t0, 4),
                   detection_rows=dets.rows(), **{f"{k}_seconds": round(v, 4) for k, v in timings.items()})
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    dets = Instances.from_rows([d for r in rows for d in r["detection_rows"]], DETECTION_COLUMNS)
    write_table(ctx.output("detections"), dets.to_table(DETECTIONS_SCHEMA))
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "detection_rows"} for r in rows])
    ok = [r for r in rows if r["status"] == "ok"]
    parts = {name: round(float(np.mean([r[f"{name}_seconds"] for r in ok])), 4) if ok else None for name in PART_NAMES}
    return {"frames": dict(sorted(Counter(r["status"] for r in rows).items())), "detections": len(dets),
            "seconds_per_frame": round(float(np.mean([r["seconds"] for r in ok])), 4) if ok else None,
            "seconds_per_frame_parts": parts, "threads": ctx.params.threads}


def _preview(predicted: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    frames = predicted.rows("frames")
    item = preview_item(predicted, [f for f in frames if f["status"] == "ok"], item, lambda f: f["detections"],
                        known={f["image_id"] for f in frames})
    layout = KittiLayout(kitti_root(predicted.input("dataset")))
    dets = Instances.from_table(predicted.table("detections", filters=[("image_id", "=", item)]))
    masks = predicted.read("masks", item, read_png_uint16)
    # The confident detections only: the score floor keeps many weak ones for the AP's curve.
    shown = np.asarray(dets["score"], float) >= PREVIEW_MIN_SCORE if len(dets) else np.zeros(0, bool)
    masks = np.where(np.isin(masks, np.flatnonzero(shown) + 1), masks, 0)
    dets = dets.select(shown)
    stereo_detections_frame(read_image(layout.image_2(item)), read_image(layout.image_3(item)),
                            f"{item} (score >= {PREVIEW_MIN_SCORE}: {int(shown.sum())} of {len(shown)})",
                            np.asarray(dets["score"], float), dets.box2d("left"), dets.box2d("right"), masks, png)


DETECTIONS_SCHEMA = pa.schema([("image_id", pa.string()), ("rank", pa.int64()), ("score", pa.float64())]
                              + [(c, pa.float64()) for c in (*box2d_columns("left"), *box2d_columns("right"))]
                              + [("mask_pixels", pa.int64())])

OUTPUTS = (
    Output("detections", "detections.parquet", "table",
           description="per detection (best first per frame): score, left and right boxes (image pixels), mask pixels"),
    Output("label_2d", "label_2d/{item}.txt", "kitti", required=False,
           description="KITTI 2D detections (Car, left box, score), what evaluate-kitti scores"),
    Output("masks", "masks/{item}.png", "png", required=False,
           description="uint16 left-view instance masks, detection k of the frame = k + 1"),
    Output("frames", "frames.parquet", "table", description="per frame: status, detections, seconds per part"),
)


STAGE = Stage(
    name="predict-2d",
    section="predict_2d",
    params_cls=Predict2DParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "train-smrcnn"),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=25,
    description="Stereo Mask R-CNN detections (left and right boxes, scores, masks) from image_2 and image_3 only.",
)
