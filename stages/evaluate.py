"""``evaluate``: the numbers the project claims, in one artifact with a report.

- **Disparity** on object pixels (paper Table 2 definitions, ``kitti.disparity_metrics``) of every
  disparity the pipeline made -- the init-disparity SGBM maps, the pseudo-GT, iDispNet's
  (predict-idisp) and the full-frame network's (predict-fullframe) -- against every reference the
  dataset has: the synthetic world's exact disparity, LiDAR projected into image_2 (nearest return
  per pixel), and the pseudo-GT itself for the other methods. The object pixels are the GT car
  masks on the synthetic world, the pseudo-GT masks elsewhere (real KITTI ships no masks). Three
  readings: ``full_frame`` (a method's map, whatever instance it shows, on every reference car
  pixel), ``instance`` (for the instance methods: car k's map where its mask and the reference mask
  of k agree) and ``idisp_pixels`` (every method on the pixels where iDispNet predicted the
  reference car: the same pixels for all, paper Table 2). The frames are the split's frames that
  predict-fullframe covers.
- **KITTI AP** (``kitti.evaluation``, the devkit's rules) once a stage writes 3D detections.
- **Runtime**: each upstream stage's wall time per frame (or per model), from the manifests.

Output: ``disparity.parquet``, ``runtime.parquet``, ``report.md`` and a self-contained
``report.html`` (tables and the PNG previews inlined). ``disprcnn inspect evaluate`` prints them.
"""
from __future__ import annotations

import base64
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import markdown
import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.disparity_metrics import DisparityAccumulator
from kitti.formats import KittiLayout, read_calib, read_velodyne
from kitti.geometry import lidar_disparity
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames as frames_of
from readers.outputs import kitti_root, load_disparity, load_pseudo_gt, pseudo_gt_preview
from synthetic.exact_gt import exact_car_truth, has_exact_gt

CODE_VERSION = 2


@dataclass(frozen=True)
class EvaluateParams:
    split: str  # the frames evaluated: a split of the dataset (val), or "all"
    lidar_min_depth: float  # metres: LiDAR returns closer than this are not projected

    def __post_init__(self) -> None:
        if not self.split or self.lidar_min_depth <= 0:
            raise ValueError("split must be named and lidar_min_depth > 0")


def _upstream(config) -> tuple[str, ...]:
    # init-disparity is Table 2's SGBM row, whichever point source the pseudo-GT used.
    return ("dataset", "render-pseudo-gt", "init-disparity", "predict-idisp", "predict-fullframe")


def _frames(ctx: StageContext) -> list[dict]:
    frames = frames_of(ctx.inputs["dataset"], ok_only=True)
    if ctx.params.split != "all":
        frames = [f for f in frames if ctx.params.split in f["split"].split(",")]
    # Every method on the same frames: those the (slow) full-frame network predicted.
    covered = set(ctx.inputs["predict-fullframe"].table("frames", columns=["image_id"]).column("image_id").to_pylist())
    frames = [f for f in frames if f["image_id"] in covered]
    if not frames:
        raise ValueError(f"evaluate: no usable frame in split {ctx.params.split!r}")
    return frames


def _disparity_table(ctx: StageContext, frames: list[dict]) -> list[dict]:
    root = kitti_root(ctx.inputs["dataset"])
    layout = KittiLayout(root)
    synthetic = has_exact_gt(root)
    acc: dict[tuple[str, str, str], DisparityAccumulator] = {}

    def add(method: str, reference: str, region: str, pred, ref, masks, fb, valid=None) -> None:
        acc.setdefault((method, reference, region), DisparityAccumulator()).add(pred, ref, masks, fb, valid)

    for f in frames:
        image_id = f["image_id"]
        calib = read_calib(layout.calib(image_id))
        fb = calib.fu * calib.baseline
        pgt, pinst = load_pseudo_gt(ctx.inputs["render-pseudo-gt"], image_id)
        pgt, pinst = pgt.astype(np.float64), pinst.astype(np.int64)
        refs: dict[str, np.ndarray] = {}
        if synthetic:
            refs["exact"], masks, _ = exact_car_truth(root, image_id)
        else:
            masks = pinst
        if layout.velodyne(image_id).exists():
            pts = calib.velo_to_rect(read_velodyne(layout.velodyne(image_id))[:, :3])
            refs["lidar"] = lidar_disparity(pts, calib, f["height"], f["width"], ctx.params.lidar_min_depth)
        idisp = ctx.inputs["predict-idisp"].npz("predictions", image_id)
        idisp_inst = idisp["instance"].astype(np.int64)
        methods = {"pseudo_gt": pgt, "sgbm": load_disparity(ctx.inputs["init-disparity"], image_id),
                   "idispnet": idisp["disparity"].astype(np.float64),
                   "fullframe_net": load_disparity(ctx.inputs["predict-fullframe"], image_id)}
        refs["pseudo_gt"] = pgt
        for ref_name, ref in refs.items():
            ref_masks = pinst if ref_name == "pseudo_gt" else masks
            for name, pred in methods.items():
                if name == "pseudo_gt" and ref_name == "pseudo_gt":
                    continue
                add(name, ref_name, "full_frame", pred, ref, ref_masks, fb)
                if name in ("pseudo_gt", "idispnet"):
                    inst = pinst if name == "pseudo_gt" else idisp_inst
                    add(name, ref_name, "instance", pred, ref, ref_masks, fb, valid=(inst == ref_masks))
                # Table 2: every method on the same pixels, those of each reference car where
                # iDispNet predicted that car.
                add(name, ref_name, "idisp_pixels", pred, ref, ref_masks, fb, valid=(idisp_inst == ref_masks))
    rows = []
    for (method, reference, region), a in sorted(acc.items()):
        rows.append({"method": method, "reference": reference, "region": region, **a.summary()})
    return rows


def _runtime_table(ctx: StageContext) -> list[dict]:
    """Wall seconds per item of every stage this evaluation depends on, from their manifests, in
    the order the stages first ran."""
    rows, seen = [], set()
    todo = list(ctx.inputs.values())
    while todo:
        art = todo.pop()
        if art.stage in seen:
            continue
        seen.add(art.stage)
        manifest = art.manifest
        items = (manifest.get("items") or {}).get("total") or 0
        wall = float(manifest.get("wall_seconds", 0.0))
        rows.append({"stage": art.stage, "version": manifest["version"], "items": int(items), "wall_seconds": wall,
                     "seconds_per_item": wall / items if items else None, "_created": manifest.get("created", "")})
        todo += [art.input(up) for up in manifest.get("inputs", {})]
    rows.sort(key=lambda r: (r["_created"], r["stage"]))
    return [{k: v for k, v in r.items() if k != "_created"} for r in rows]


def _markdown_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(title for _, title, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append("" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


DISPARITY_COLUMNS = [("method", "method", ""), ("reference", "reference", ""), ("region", "pixels", ""),
                     ("object_epe", "object EPE (px)", ".3f"), ("pixel_epe", "pixel EPE (px)", ".3f"),
                     ("depth_rmse", "depth RMSE (m)", ".3f"), ("d1", "D1", ".2%"), ("density", "density", ".3f"),
                     ("instances", "instances", "d")]
TABLE2_COLUMNS = [DISPARITY_COLUMNS[1], DISPARITY_COLUMNS[0], *DISPARITY_COLUMNS[3:]]
RUNTIME_COLUMNS = [("stage", "stage", ""), ("version", "version", ""), ("items", "items", "d"),
                   ("wall_seconds", "wall (s)", ".1f"), ("seconds_per_item", "s per item", ".3f")]


def _run(ctx: StageContext) -> dict:
    t0 = time.perf_counter()
    frames = _frames(ctx)
    disparity = _disparity_table(ctx, frames)
    runtime = _runtime_table(ctx)
    write_table(ctx.output("disparity"), disparity)
    write_table(ctx.output("runtime"), runtime)
    table2 = table2_rows(disparity)
    md = [f"# Evaluation ({ctx.params.split}: {len(frames)} frames)", "",
          "## Table 2: disparity on the same object pixels", "",
          "Every method on the pixels of each reference car where iDispNet predicted that car "
          "(`idisp_pixels`). References: the synthetic world's exact disparity, the pseudo-GT, LiDAR.", "",
          _markdown_table(table2, TABLE2_COLUMNS), "",
          "## Disparity on object pixels, every reading", "",
          "Object EPE: mean error per car, then over cars; pixel EPE: over all pixels; D1: error > 3 px "
          "and > 5 %. `instance`: a car's pseudo-GT where its mask agrees with the reference mask; "
          "`full_frame`: the map whatever instance it shows.", "",
          _markdown_table(disparity, DISPARITY_COLUMNS), "",
          "## Runtime", "", _markdown_table(runtime, RUNTIME_COLUMNS), ""]
    atomic_write_text(ctx.output("report_md"), "\n".join(md))
    _write_html(ctx, "\n".join(md))
    best = {(r["method"], r["reference"], r["region"]): r for r in disparity}
    summary: dict = {"split": ctx.params.split, "frames": len(frames), "seconds": round(time.perf_counter() - t0, 2)}
    for key in (("pseudo_gt", "exact", "instance"), ("sgbm", "exact", "full_frame"),
                ("pseudo_gt", "lidar", "instance"), ("sgbm", "lidar", "full_frame")):
        if key in best:
            summary["_".join(key) + "_object_epe"] = round(best[key]["object_epe"], 4)
    for r in table2:
        summary[f"table2_{r['method']}_{r['reference']}_object_epe"] = round(r["object_epe"], 4)
    for reference in ("exact", "pseudo_gt", "lidar"):
        gain = idisp_gain(table2, reference)
        if gain is not None:
            summary[f"table2_idispnet_gain_vs_best_full_frame_{reference}"] = round(gain, 4)
    return summary


FULL_FRAME_METHODS = ("sgbm", "fullframe_net")


def table2_rows(disparity: list[dict]) -> list[dict]:
    """The ``idisp_pixels`` rows, ordered by reference then method (paper Table 2's layout)."""
    order = {m: i for i, m in enumerate(("idispnet", *FULL_FRAME_METHODS, "pseudo_gt"))}
    refs = {r: i for i, r in enumerate(("exact", "pseudo_gt", "lidar"))}
    rows = [r for r in disparity if r["region"] == "idisp_pixels"]
    return sorted(rows, key=lambda r: (refs.get(r["reference"], 9), order.get(r["method"], 9)))


def idisp_gain(table2: list[dict], reference: str) -> float | None:
    """1 - iDispNet's object EPE / the best full-frame method's, against one reference."""
    by = {r["method"]: r["object_epe"] for r in table2 if r["reference"] == reference}
    base = [by[m] for m in FULL_FRAME_METHODS if m in by and np.isfinite(by[m])]
    if "idispnet" not in by or not base:
        return None
    return 1.0 - by["idispnet"] / min(base)


def _write_html(ctx: StageContext, markdown_text: str) -> None:
    """A self-contained page: the report rendered by the ``markdown`` package (its tables
    extension) and a pseudo-GT preview inlined."""
    png = ctx.output("preview")
    pseudo_gt_preview(ctx.inputs["render-pseudo-gt"], png)
    body = markdown.markdown(markdown_text, extensions=["tables"], output_format="html")
    data = base64.b64encode(png.read_bytes()).decode()
    page = ("<!doctype html>\n<html><head><meta charset='utf-8'><title>Disp R-CNN evaluation</title>\n"
            "<style>body{font-family:sans-serif;max-width:1300px;margin:2em auto}"
            "table{border-collapse:collapse;margin:1em 0}"
            "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}</style>"
            f"</head><body>\n{body}\n<h2>Pseudo-GT preview</h2>\n"
            f"<img style='max-width:100%' alt='pseudo-GT preview' src='data:image/png;base64,{data}'>\n"
            "</body></html>\n")
    atomic_write_text(ctx.output("report_html"), page)


def _preview(evaluation: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    evaluation.read("preview", None, lambda path: shutil.copyfile(path, png))


OUTPUTS = (
    Output("disparity", "disparity.parquet", "table",
           description="per (method, reference, region): pooled object-pixel metrics"),
    Output("runtime", "runtime.parquet", "table", description="per upstream stage: version, items, wall seconds"),
    Output("report_md", "report.md", "text", description="the tables as Markdown"),
    Output("report_html", "report.html", "text", description="the report as a self-contained page"),
    Output("preview", "pseudo_gt_preview.png", "png", description="a pseudo-GT frame"),
)


STAGE = Stage(
    name="evaluate",
    section="evaluate",
    params_cls=EvaluateParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    outputs=OUTPUTS,
    reads=("pseudo_gt",),
    run=_run,
    preview=_preview,
    description="Disparity quality on object pixels against every reference, KITTI AP, runtime; report.",
)
