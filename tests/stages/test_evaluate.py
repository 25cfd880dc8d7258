"""The evaluate stage on the tiny profile: tables against an independent recomputation, the report."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import tiny_pipeline

from kitti.geometry import lidar_disparity
from pipeline.runner import RunOptions
from readers.outputs import kitti_root, load_disparity, load_pseudo_gt


@pytest.fixture(scope="module")
def evaluated(tiny_dag):
    return tiny_dag, tiny_dag.artifact("evaluate").root


def test_lidar_projection_keeps_the_nearest_return() -> None:
    from kitti.geometry import Calibration

    calib = Calibration.from_stereo(fu=700.0, cu=300.0, cv=100.0, baseline=0.5)
    # Two points on the same ray (same pixel), the near one second; one point behind the camera.
    pts = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 10.0], [0.0, 0.0, -5.0], [1.0, 0.5, 14.0]])
    disp = lidar_disparity(pts, calib, 200, 600, 1.0)
    fb = calib.fu * calib.baseline
    assert np.isclose(disp[100, 300], fb / 10.0)
    u, v = 300 + 700 * 1.0 / 14.0, 100 + 700 * 0.5 / 14.0
    assert np.isclose(disp[int(round(v)), int(round(u))], fb / 14.0)
    assert np.count_nonzero(disp) == 2


def test_tables_match_an_independent_recomputation(evaluated) -> None:
    from kitti.formats import KittiLayout, read_label, read_png_uint16

    pipe, out = evaluated
    rows = {(r["method"], r["reference"], r["region"]): r for r in pq.read_table(out / "disparity.parquet").to_pylist()}
    assert {("pseudo_gt", "exact", "instance"), ("sgbm", "exact", "full_frame"), ("pseudo_gt", "lidar", "full_frame"),
            ("sgbm", "pseudo_gt", "full_frame")} <= set(rows)
    # Recompute the pseudo-GT's object EPE against the exact GT by plain loops over cars.
    root = kitti_root(pipe.artifact("dataset"))
    render = pipe.artifact("render-pseudo-gt")
    layout = KittiLayout(root)
    per_car = []
    for image_id in layout.ids():
        gt = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        pgt, pinst = load_pseudo_gt(render, image_id)
        for line, rec in enumerate(read_label(layout.label_2(image_id)), start=1):
            if rec.type != "Car":
                continue
            sel = (inst == line) & (gt > 0) & (pgt > 0) & (pinst == line)
            if sel.any():
                per_car.append(float(np.mean(np.abs(pgt[sel] - gt[sel]))))
    assert np.isclose(rows[("pseudo_gt", "exact", "instance")]["object_epe"], np.mean(per_car), rtol=1e-9)
    # The pseudo-GT is far better than the SGBM it was fitted to, on the same GT.
    assert rows[("pseudo_gt", "exact", "instance")]["object_epe"] < rows[("sgbm", "exact", "full_frame")]["object_epe"]


def test_detected_roi_disparity_and_per_car_bias_recomputed_by_loops(evaluated) -> None:
    """iDispNet on detected RoIs has its full-frame reading, and each car's signed bias (method -
    exact over the car's pixels the method covers; detected RoIs: those in its own detection, the
    one covering most of the car) is a plain loop's mean; the report tabulates it by depth and the
    page inlines its plot."""
    from kitti.formats import KittiLayout, read_calib, read_label, read_png_uint16

    pipe, out = evaluated
    rows = {(r["method"], r["reference"], r["region"]) for r in pq.read_table(out / "disparity.parquet").to_pylist()}
    assert ("idispnet_detected", "exact", "full_frame") in rows
    cars = pq.read_table(out / "car_bias.parquet").to_pylist()
    assert {c["method"] for c in cars} == {"idispnet", "idispnet_detected", "sgbm", "fullframe_net"}
    root = kitti_root(pipe.artifact("dataset"))
    layout = KittiLayout(root)
    detected = pipe.artifact("predict-idisp-detected")
    checked = 0
    for image_id in sorted({c["image_id"] for c in cars}):
        gt = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        fb = read_calib(layout.calib(image_id)).fu * read_calib(layout.calib(image_id)).baseline
        predicted = detected.npz("predictions", image_id)
        maps = {"idispnet_detected": predicted["disparity"],
                "sgbm": load_disparity(pipe.artifact("init-disparity"), image_id)}
        mine = {(c["method"], c["car"]): c for c in cars if c["image_id"] == image_id}
        for line, rec in enumerate(read_label(layout.label_2(image_id)), start=1):
            for method, pred in maps.items():
                sel = (inst == line) & (gt > 0) & (pred > 0)
                if method == "idispnet_detected":
                    ids, counts = np.unique(predicted["instance"][(inst == line) & (predicted["instance"] > 0)],
                                            return_counts=True)
                    sel &= predicted["instance"] == (ids[np.argmax(counts)] if len(ids) else -1)
                if rec.type != "Car" or not sel.any():
                    assert (method, line) not in mine
                    continue
                c = mine[(method, line)]
                assert c["bias"] == pytest.approx(float(np.mean(pred[sel].astype(float) - gt[sel])), abs=1e-9)
                assert c["depth"] == pytest.approx(fb / float(np.median(gt[sel])))
                assert c["pixels"] == int(sel.sum())
                checked += 1
    assert checked > 0
    md = (out / "report.md").read_text()
    assert "## Per-car disparity bias against depth" in md and "| idispnet_detected | exact |" in md
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 4
    summary = pipe.artifact("evaluate").summary
    detected_bias = [c["bias"] for c in cars if c["method"] == "idispnet_detected"]
    assert summary["car_bias_idispnet_detected_median_abs"] == pytest.approx(np.median(np.abs(detected_bias)), abs=1e-4)


def test_table3_compares_every_method_on_idispnet_pixels(evaluated) -> None:
    """Table 3's rows, and SGBM's and the full-frame network's object EPE recomputed by loops over
    cars on the pixels where iDispNet predicted each car."""
    from kitti.formats import KittiLayout, read_label, read_png_uint16

    pipe, out = evaluated
    rows = {(r["method"], r["reference"]): r for r in pq.read_table(out / "disparity.parquet").to_pylist()
            if r["region"] == "idisp_pixels"}
    methods = ("idispnet", "sgbm", "fullframe_net")
    assert {(m, ref) for m in methods for ref in ("exact", "lidar", "pseudo_gt")} <= set(rows)
    root = kitti_root(pipe.artifact("dataset"))
    dirs = {name: pipe.artifact(name) for name in ("init-disparity", "predict-fullframe", "predict-idisp")}
    layout = KittiLayout(root)
    per_car: dict[str, list[float]] = {"sgbm": [], "fullframe_net": []}
    for image_id in layout.ids():
        gt = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        idisp_inst = dirs["predict-idisp"].npz("predictions", image_id)["instance"]
        maps = {"sgbm": load_disparity(dirs["init-disparity"], image_id),
                "fullframe_net": load_disparity(dirs["predict-fullframe"], image_id)}
        for line, rec in enumerate(read_label(layout.label_2(image_id)), start=1):
            for name, pred in maps.items():
                sel = (inst == line) & (gt > 0) & (pred > 0) & (idisp_inst == line)
                if rec.type == "Car" and sel.any():
                    per_car[name].append(float(np.mean(np.abs(pred[sel] - gt[sel]))))
    for name, values in per_car.items():
        assert values and np.isclose(rows[(name, "exact")]["object_epe"], np.mean(values), rtol=1e-6)
    md = (out / "report.md").read_text()
    assert "## Table 3" in md and "| exact | idispnet |" in md
    summary = pipe.store.manifest("evaluate", out.name)["summary"]
    best = min(rows[(m, "exact")]["object_epe"] for m in ("sgbm", "fullframe_net"))
    assert np.isclose(summary["table3_idispnet_gain_vs_best_full_frame_exact"],
                      1 - rows[("idispnet", "exact")]["object_epe"] / best, atol=1e-4)


def test_runtime_and_report(evaluated) -> None:
    _, out = evaluated
    runtime = {r["stage"]: r for r in pq.read_table(out / "runtime.parquet").to_pylist()}
    assert {"dataset", "shape-basis", "fit-shapes", "render-pseudo-gt", "init-disparity", "synth-data"} <= set(runtime)
    from stages import STAGES

    per_item = {st.name for st in STAGES if st.per_item}
    assert {"train-idisp", "train-fullframe", "predict-idisp", "predict-fullframe", "train-box3d",
            "predict-box3d"} <= set(runtime)
    assert all(r["wall_seconds"] >= 0 for r in runtime.values())
    # Per-item stages report seconds per item; training stages are one job.
    assert all((r["items"] > 0) == (name in per_item) for name, r in runtime.items())
    md = (out / "report.md").read_text()
    assert "| pseudo_gt | exact | instance |" in md and "## Runtime" in md
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "src='http" not in page
    # The page as a browser reads it: each Markdown table a <table> with a header row and one row
    # per table row, every row as wide as its header.
    tables = _html_tables(page)
    md_tables = _markdown_tables(md)
    # Table 1 (R11, R40, the claims, box errors), Table 3, every disparity reading, the per-car
    # bias by depth, Table 4, runtime
    assert len(tables) == len(md_tables) == 9
    for html_rows, md_rows in zip(tables, md_tables):
        assert [len(r) for r in html_rows] == [len(r) for r in md_rows]
        assert html_rows == md_rows  # the same cells, in the same places
    assert tables[0][0][:4] == ["method", "AP_bev @0.7 E", "AP_bev @0.7 M", "AP_bev @0.7 H"]
    assert tables[-1][0] == ["stage", "version", "items", "wall (s)", "s per item"]
    # Table 4: each part's seconds per frame is its stage's own figure, and the whole is their sum
    pipe = evaluated[0]
    # init-disparity: the SGBM map of the detected pairs' offset prior ([predict_idisp] offset_prior)
    parts = {stage: pipe.artifact(stage)
             for stage in ("predict-2d", "init-disparity", "predict-idisp-detected", "predict-box3d-detected")}
    table4 = {row[1]: float(row[2]) for row in tables[-2][1:]}
    for stage, art in parts.items():
        assert table4[stage] == pytest.approx(art.summary["seconds_per_frame"], abs=6e-4)
    assert table4[""] == pytest.approx(sum(a.summary["seconds_per_frame"] for a in parts.values()), abs=2e-3)
    # the claims: ours against SGBM + 15, the full-frame network and 70 % of the exact disparity,
    # from Table 1's own cells
    ap = {r["stage"]: r["moderate"] for r in pq.read_table(out / "detection.parquet").to_pylist()
          if r["definition"] == "R11" and r["metric"] == "3d" and r["iou"] == 0.7}
    claims = {row[0]: row for row in tables[2][1:]}
    sgbm = next(v for k, v in claims.items() if "SGBM" in k)
    assert float(sgbm[3]) == pytest.approx(ap["predict-box3d-sgbm"] + 15, abs=0.006)
    assert sgbm[4] == str(ap["predict-box3d-detected"] >= ap["predict-box3d-sgbm"] + 15)
    network = next(v for k, v in claims.items() if "full-frame" in k)
    assert float(network[3]) == pytest.approx(ap["predict-box3d-fullframe"], abs=0.006)
    assert network[4] == str(ap["predict-box3d-detected"] >= ap["predict-box3d-fullframe"])
    vob = next(v for k, v in claims.items() if "(vob)" in k)  # the tiny profile builds the row
    assert float(vob[2]) == pytest.approx(ap["predict-box3d-vob"], abs=0.006)
    assert float(vob[3]) == pytest.approx(0.95 * ap["predict-box3d-vob"], abs=0.006)
    assert vob[4] == str(ap["predict-box3d-detected"] >= 0.95 * ap["predict-box3d-vob"])
    assert "make vob-row" not in md  # the hint is for profiles without the row


def _markdown_tables(md: str) -> list[list[list[str]]]:
    """Each table of a Markdown text as rows of cells, its |---| rule left out."""
    tables, current = [], None
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if current is None:
                current = []
                tables.append(current)
            if not all(set(c) <= set("-:") and c for c in cells):
                current.append(cells)
        else:
            current = None
    return tables


def _html_tables(page: str) -> list[list[list[str]]]:
    """Each <table> of a page as rows of cell texts, parsed by the standard library's HTML parser."""
    from html.parser import HTMLParser

    class Tables(HTMLParser):
        def __init__(self) -> None:
            super().__init__()
            self.tables: list[list[list[str]]] = []
            self.cell: list[str] | None = None

        def handle_starttag(self, tag, attrs):
            if tag == "table":
                self.tables.append([])
            elif tag == "tr":
                self.tables[-1].append([])
            elif tag in ("td", "th"):
                self.cell = []

        def handle_endtag(self, tag):
            if tag in ("td", "th"):
                self.tables[-1][-1].append("".join(self.cell).strip())
                self.cell = None

        def handle_data(self, data):
            if self.cell is not None:
                self.cell.append(data)

    parser = Tables()
    parser.feed(page)
    return parser.tables


def test_inspect_prints_the_tables(evaluated) -> None:
    from disprcnn.inspect import inspect_version

    pipe, out = evaluated
    text = inspect_version(pipe.artifact("evaluate"))
    assert "| method | reference |" in text and "## Runtime" in text


def test_an_empty_split_is_a_clear_error(dag_copy: Path) -> None:
    pipe = tiny_pipeline(dag_copy, ("evaluate.split=test",))
    with pytest.raises(ValueError, match="no usable frame in split 'test'"):
        pipe.run("evaluate", RunOptions(quiet=True))


def test_table_4_has_no_whole_when_a_part_recorded_no_time() -> None:
    """A stage published before it recorded seconds_per_frame leaves the whole chain unknown and
    named, never a sum of the parts that happen to be known."""
    from types import SimpleNamespace

    from stages.evaluate import inference_runtime

    def art(stage: str, seconds, inputs=None):
        return SimpleNamespace(stage=stage, summary={} if seconds is None else {"seconds_per_frame": seconds},
                               manifest={"params": {"threads": 1}}, input=lambda name: inputs[name])

    detect = art("predict-2d", 0.5)
    clouds = art("predict-idisp-detected", None, {"predict-2d": detect})
    box3d = art("predict-box3d-detected", 0.1, {"predict-idisp-detected": clouds})
    rows = inference_runtime(box3d)
    assert [r["seconds_per_frame"] for r in rows] == [0.5, None, 0.1, None]
    assert "predict-idisp-detected" in rows[-1]["detail"]
    clouds.summary["seconds_per_frame"] = 0.25
    assert inference_runtime(box3d)[-1]["seconds_per_frame"] == pytest.approx(0.85)


def test_bias_by_depth_against_hand_computed_bins() -> None:
    """Two cars at 12 m and 18 m (f*B = 360: disparities 30 and 20), three at 40-60 m: the bins hold
    them, with their median signed and absolute bias, the spread about the median, the share off by
    more than 1 px and the depth error Z - f*B / (d + b)."""
    from stages.evaluate import bias_by_depth

    cars = [{"method": "m", "reference": "exact", "bias": b, "disparity": 360.0 / z, "depth": z}
            for b, z in ((0.3, 12.0), (-0.5, 18.0), (0.1, 45.0), (-1.5, 50.0), (0.2, 60.0))]
    rows = {r["depth"]: r for r in bias_by_depth(cars)}
    assert set(rows) == {"10-20 m", ">= 40 m"}
    near, far = rows["10-20 m"], rows[">= 40 m"]
    assert near["cars"] == 2 and near["median_bias"] == pytest.approx(-0.1) and near["median_abs_bias"] == pytest.approx(0.4)
    assert near["bias_spread"] == pytest.approx(0.4) and near["share_over_1px"] == 0.0  # |0.3 + 0.1|, |-0.5 + 0.1|
    errors = [abs(12.0 - 360.0 / 30.3), abs(18.0 - 360.0 / 19.5)]
    assert near["median_depth_error"] == pytest.approx(np.median(errors))
    # far: median 0.1; distances 0, 1.6, 0.1 -> 0.1; one car of three beyond 1 px
    assert far["cars"] == 3 and far["bias_spread"] == pytest.approx(0.1) and far["share_over_1px"] == pytest.approx(1 / 3)
    assert far["median_depth_error"] == pytest.approx(np.median(
        [abs(z - 360.0 / (360.0 / z + b)) for b, z in ((0.1, 45.0), (-1.5, 50.0), (0.2, 60.0))]))


def test_every_precision_recall_curve_has_a_colour_of_its_own(tmp_path: Path) -> None:
    """Table 1's six rows (seven curves here) in the PR plot: each legend swatch in another colour,
    the one its curve is drawn in."""
    import cv2

    from viz.previews import CURVE_COLOURS, precision_recall

    curves = [(f"row {k}", np.linspace(0, 1, 11), np.full(11, 0.1 + 0.1 * k)) for k in range(7)]
    png = tmp_path / "pr.png"
    precision_recall(curves, png, "title")
    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    swatches = [tuple(int(c) for c in img[380 + 14 + 16 * k - 4, 46 + 10]) for k in range(7)]
    assert swatches == [tuple(c) for c in CURVE_COLOURS[:7]] and len(set(swatches)) == 7
