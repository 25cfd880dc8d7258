"""``evaluate``: the numbers the project claims, in one artifact with a report.

- **Disparity** on object pixels (paper Table 2 definitions, ``pipeline.disparity_metrics``) of every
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
- **KITTI AP** (``pipeline.kitti_eval``, the devkit's rules) once a stage writes 3D detections.
- **Runtime**: each upstream stage's wall time per frame (or per model), from the manifests.

Output: ``disparity.parquet``, ``runtime.parquet``, ``report.md`` and a self-contained
``report.html`` (tables and the PNG previews inlined). ``disprcnn inspect evaluate`` prints them.
"""
from __future__ import annotations

import base64
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.arrays import write_table
from pipeline.stage import Stage, StageContext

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


def lidar_disparity(points_rect: np.ndarray, calib, height: int, width: int, min_depth: float) -> np.ndarray:
    """Sparse image_2 disparity from rect-frame LiDAR points: f*B/Z at the pixel each point projects
    to (rounded), the nearest return where several share a pixel, 0 elsewhere."""
    p = points_rect[points_rect[:, 2] > min_depth]
    uv, z = calib.rect_to_img(p, 2)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, z = u[ok], v[ok], z[ok]
    order = np.argsort(-z, kind="stable")  # far first: the nearest is written last and wins
    disp = np.zeros((height, width))
    disp[v[order], u[order]] = calib.fu * calib.baseline / z[order]
    return disp


def _frames(ctx: StageContext) -> list[dict]:
    from stages.dataset import load_frames

    frames = load_frames(ctx.inputs["dataset"], ok_only=True)
    if ctx.params.split != "all":
        frames = [f for f in frames if ctx.params.split in f["split"].split(",")]
    # Every method on the same frames: those the (slow) full-frame network predicted.
    import pyarrow.parquet as pq

    covered = set(pq.read_table(ctx.inputs["predict-fullframe"] / "frames.parquet", columns=["image_id"])
                  .column("image_id").to_pylist())
    frames = [f for f in frames if f["image_id"] in covered]
    if not frames:
        raise ValueError(f"evaluate: no usable frame in split {ctx.params.split!r}")
    return frames


def _disparity_table(ctx: StageContext, frames: list[dict]) -> list[dict]:
    from pipeline.disparity_metrics import DisparityAccumulator
    from pipeline.kitti import KittiLayout, read_calib, read_velodyne
    from stages.dataset import dataset_root
    from stages.init_disparity import load_disparity
    from stages.predict_idisp import load_prediction
    from stages.synth_data import exact_car_truth, has_exact_gt

    root = dataset_root(ctx.inputs["dataset"])
    layout = KittiLayout(root)
    synthetic = has_exact_gt(root)
    acc: dict[tuple[str, str, str], DisparityAccumulator] = {}

    def add(method: str, reference: str, region: str, pred, ref, masks, fb, valid=None) -> None:
        acc.setdefault((method, reference, region), DisparityAccumulator()).add(pred, ref, masks, fb, valid)

    for f in frames:
        image_id = f["image_id"]
        calib = read_calib(layout.calib(image_id))
        fb = calib.fu * calib.baseline
        with np.load(ctx.inputs["render-pseudo-gt"] / "pseudo_gt" / f"{image_id}.npz") as z:
            pgt, pinst = z["disparity"].astype(np.float64), z["instance"].astype(np.int64)
        refs: dict[str, np.ndarray] = {}
        if synthetic:
            refs["exact"], masks, _ = exact_car_truth(root, image_id)
        else:
            masks = pinst
        if layout.velodyne(image_id).exists():
            pts = calib.velo_to_rect(read_velodyne(layout.velodyne(image_id))[:, :3])
            refs["lidar"] = lidar_disparity(pts, calib, f["height"], f["width"], ctx.params.lidar_min_depth)
        idisp = load_prediction(ctx.inputs["predict-idisp"], image_id)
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


def _runtime_table(ctx: StageContext, stages_dir: Path) -> list[dict]:
    """Wall seconds per item of every stage this evaluation depends on, from their manifests."""
    rows, seen = [], set()
    todo = list(ctx.inputs.items())
    while todo:
        name, path = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        manifest = json.loads((Path(path) / "manifest.json").read_text())
        items = (manifest.get("items") or {}).get("total") or 0
        wall = float(manifest.get("wall_seconds", 0.0))
        rows.append({"stage": name, "version": manifest["version"], "items": int(items), "wall_seconds": wall,
                     "seconds_per_item": wall / items if items else None})
        for up, version in manifest.get("inputs", {}).items():
            todo.append((up, stages_dir / up / version))
    from stages import STAGES

    order = {st.name: i for i, st in enumerate(STAGES)}
    return sorted(rows, key=lambda r: order.get(r["stage"], 99))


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
    runtime = _runtime_table(ctx, Path(ctx.inputs["dataset"]).parent.parent)
    ctx.workdir.mkdir(parents=True, exist_ok=True)
    write_table(ctx.workdir / "disparity.parquet", disparity)
    write_table(ctx.workdir / "runtime.parquet", runtime)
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
    (ctx.workdir / "report.md").write_text("\n".join(md))
    _write_html(ctx, md)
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


def _write_html(ctx: StageContext, md_lines: list[str]) -> None:
    """A self-contained page: the Markdown tables as HTML and a pseudo-GT preview inlined."""
    import html

    from stages.render_pseudo_gt import STAGE as RENDER

    png = ctx.workdir / "pseudo_gt_preview.png"
    RENDER.preview(Path(ctx.inputs["render-pseudo-gt"]), png)
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>Disp R-CNN evaluation</title>",
             "<style>body{font-family:sans-serif;max-width:1300px;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}</style></head><body>"]
    in_table = False
    for line in md_lines:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if set(line) <= set("|-"):
                continue
            if not in_table:
                parts.append("<table>")
                in_table = True
                parts.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
            else:
                parts.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            parts.append("</table>")
            in_table = False
        if line.startswith("## "):
            parts.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("# "):
            parts.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line:
            parts.append(f"<p>{html.escape(line)}</p>")
    if in_table:
        parts.append("</table>")
    data = base64.b64encode(png.read_bytes()).decode()
    parts.append(f"<h2>Pseudo-GT preview</h2><img style='max-width:100%' src='data:image/png;base64,{data}'>")
    parts.append("</body></html>")
    (ctx.workdir / "report.html").write_text("\n".join(parts))


def _preview(version_dir: Path, png: Path, item: str | None = None, instance: str | None = None) -> None:
    import shutil

    shutil.copyfile(version_dir / "pseudo_gt_preview.png", png)


STAGE = Stage(
    name="evaluate",
    section="evaluate",
    params_cls=EvaluateParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    reads=("pseudo_gt",),
    run=_run,
    preview=_preview,
    description="Disparity quality on object pixels against every reference, KITTI AP, runtime; report.",
)
