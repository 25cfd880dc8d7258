"""``predict-fullframe``: the full-frame baseline network's disparity over whole frames of a split.

Each frame is padded to a multiple of 16 (bottom and right), run once, and cropped back;
``batch_size`` frames of one size share a forward pass (``networks.tasks.predict_full_frames``).
Output as init-disparity's, so that every consumer reads both the same way: ``disparity/<image_id>.png``
(KITTI 16-bit, value * 256, 0 = invalid) and ``frames.parquet`` (image_id, status, error, seconds).
``max_frames`` > 0 keeps the first frames of the split only (a full-frame pass is the slow part
of the demo on a CPU); the evaluation compares every method on the frames this stage covers.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fileio.arrays import write_table
from kitti.formats import KittiLayout, read_image, write_png_uint16
from pipeline.catalog import Output
from pipeline.stage import Stage, StageContext
from readers.outputs import cached_network, disparity_preview, frames_of_split, kitti_root

CODE_VERSION = 1


@dataclass(frozen=True)
class PredictFullFrameParams:
    split: str
    max_frames: int  # 0 = every frame of the split
    # torch's intra-op threads per worker process: the maps' bytes depend on it (versioned)
    threads: int
    # frames per forward pass (versioned: the kernels, and so the last bits, depend on it)
    batch_size: int

    def __post_init__(self) -> None:
        if not self.split or self.max_frames < 0 or self.threads < 1 or self.batch_size < 1:
            raise ValueError("split must be named, max_frames >= 0, threads >= 1 and batch_size >= 1")


def _items(ctx: StageContext) -> list[str]:
    ids = [f["image_id"] for f in frames_of_split(ctx.inputs["dataset"], ctx.params.split) if f["has_image_3"]]
    return ids[: ctx.params.max_frames] if ctx.params.max_frames else ids


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    from networks.training import fixed_threads

    with fixed_threads(ctx.params.threads):
        return _predict(ctx, ids)


def _predict(ctx: StageContext, ids: list[str]) -> list[dict]:
    import torch

    from networks.instance_data import image_tensor
    from networks.tasks import predict_full_frames

    _, model = cached_network(ctx.inputs["train-fullframe"])
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    t0 = time.perf_counter()
    pairs = [(image_tensor(read_image(layout.image_2(i))).to(torch.uint8),
              image_tensor(read_image(layout.image_3(i))).to(torch.uint8)) for i in ids]
    with torch.no_grad():  # predict_full_frames makes the passes of batch_size frames
        disparities = [d.numpy() for d in predict_full_frames(model, pairs, ctx.params.batch_size, "cpu")]
    seconds = (time.perf_counter() - t0) / max(len(ids), 1)  # the chunk's mean: its frames share passes
    rows = []
    for image_id, disp in zip(ids, disparities):
        raw = np.round(np.clip(disp, 0, 65535 / 256.0) * 256.0).astype(np.uint16)
        write_png_uint16(ctx.output("disparity", image_id), raw)
        rows.append({"image_id": image_id, "status": "ok", "error": "", "width": disp.shape[1],
                     "height": disp.shape[0], "density": float((raw > 0).mean()), "seconds": round(seconds, 4)})
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    write_table(ctx.output("frames"), rows)
    seconds = [r["seconds"] for r in rows]
    return {"split": ctx.params.split, "frames": len(rows),
            "seconds_per_frame": round(float(np.mean(seconds)), 4) if seconds else 0.0}


OUTPUTS = (
    Output("disparity", "disparity/{item}.png", "png", required=False,
           description="KITTI 16-bit disparity of image_2, as init-disparity's (readers.outputs.load_disparity)"),
    Output("frames", "frames.parquet", "table", description="per frame: status, size, density, seconds"),
)


STAGE = Stage(
    name="predict-fullframe",
    section="predict_fullframe",
    params_cls=PredictFullFrameParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "train-fullframe"),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=disparity_preview,
    chunk_size=6,  # a multiple of the demo's batch of 2
    description="The full-frame baseline network's disparity over whole frames (Table 3's PSMNet row).",
)
