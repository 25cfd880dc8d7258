"""Table 1's detected-RoI rows on the tiny synthetic world: predict-idisp-detected and the
baselines' clouds (clouds-sgbm, clouds-fullframe, clouds-exact) on predict-2d's detections, their detectors'
label targets, predict-box3d-detected's files, and ``disprcnn infer`` (the same bytes as the DAG,
reading only image_2, image_3 and calib; one user pair; bad pairs)."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_pipeline
from testutil import run_to

from disprcnn.cli import main
from kitti import evaluation as kitti_eval
from kitti.box_iou import iou_2d, iou_3d
from kitti.formats import KittiLayout, read_calib, read_label, read_png_uint16
from kitti.geometry import Boxes3D, Calibration
from networks.instance_data import unclip_right_boxes
from readers.outputs import frames as dataset_frames
from readers.outputs import image_ids_of_splits, instance_clouds, kitti_root, load_disparity
from stages.evaluate import detection_rows
from stages.mask_clouds import mask_points
from stages.predict_idisp import placed_pairs
from synthetic.exact_gt import read_disparity_gt

CLOUD_STAGES = ("predict-idisp-detected", "predict-idisp-detected-vob", "clouds-sgbm", "clouds-fullframe", "clouds-exact")




@pytest.fixture(scope="module")
def pipe(store_copy: Path):
    p = tiny_pipeline(store_copy)
    run_to(p, "evaluate")  # the session's tiny DAG has them: up to date
    return p


def _detections(pipe) -> dict[str, list[dict]]:
    """predict-2d's detections at or above the profile's min_score, per frame."""
    min_score = pipe.config["detected_rois"].min_score
    out: dict[str, list[dict]] = {}
    for r in pipe.artifact("predict-2d").rows("detections"):
        if r["score"] >= min_score:
            out.setdefault(r["image_id"], []).append(r)
    return out


@pytest.mark.parametrize("stage", CLOUD_STAGES)
def test_every_cloud_stage_lifts_the_same_detections_on_their_masks(pipe, stage: str) -> None:
    art = pipe.artifact(stage)
    dets = _detections(pipe)
    if stage == "clouds-fullframe":  # the frames the full-frame network predicted, and only those
        covered = {r["image_id"] for r in pipe.artifact("predict-fullframe").rows("frames")}
        assert sorted(r["image_id"] for r in art.rows("frames")) == sorted(
            i for i in image_ids_of_splits(pipe.artifact("dataset"), pipe.config["mask_clouds"].splits) if i in covered)
        dets = {i: d for i, d in dets.items() if i in covered}
    rows = art.rows("instances")
    assert sorted((r["image_id"], r["line"]) for r in rows) == sorted(
        (i, d["rank"] + 1) for i, ds in dets.items() for d in ds)
    assert sum(r["status"] == "ok" for r in rows) > 0
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    by_key = {(d["image_id"], d["rank"] + 1): d for ds in dets.values() for d in ds}
    for image_id in {r["image_id"] for r in rows}:
        masks = pipe.artifact("predict-2d").read("masks", image_id, read_png_uint16)
        calib = read_calib(layout.calib(image_id))
        clouds = instance_clouds(art, image_id)
        for r in (r for r in rows if r["image_id"] == image_id):
            d = by_key[(image_id, r["line"])]
            assert r["score_2d"] == d["score"] and r["left_x1"] == d["left_x1"] and r["left_y2"] == d["left_y2"]
            pts = clouds.get(r["line"], np.zeros((0, 3)))
            assert len(pts) == r["points"] and (r["status"] == "ok") == (len(pts) > 0)
            if len(pts):  # every point projects back onto a pixel of its detection's mask
                uv, depth = calib.rect_to_img(pts)
                u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
                assert np.all(masks[v, u] == r["line"]) and np.all(depth > 0)
                assert np.abs(uv - np.round(uv)).max() < 1e-3


def _expected_pairs(pipe, image_id: str, dets: list[dict], sgbm: np.ndarray | None) -> dict[int, tuple[float, bool]]:
    """line -> (offset x1_l - x1_r, moved) by the offset prior's rule, recomputed pixel set by
    pixel set from predict-2d's boxes and masks and init-disparity's map (None: no map)."""
    p = pipe.config["predict_idisp"]
    masks = pipe.artifact("predict-2d").read("masks", image_id, read_png_uint16)
    out = {}
    for d in dets:
        line = d["rank"] + 1
        (r,) = unclip_right_boxes([{f"roi_{k}": d[k] for k in ("left_x1", "left_x2", "right_x1", "right_x2")}])
        offset, width = r["roi_left_x1"] - r["roi_right_x1"], r["roi_left_x2"] - r["roi_left_x1"]
        values = [] if sgbm is None else [v for v in sgbm[masks == line].tolist() if v > 0]
        if len(values) >= p.offset_min_pixels and abs(offset - float(np.median(values))) > p.offset_switch * width:
            out[line] = (float(np.median(values)), True)
        else:
            out[line] = (offset, False)
    return out


def test_detected_pairs_follow_the_sgbm_offset_prior(pipe) -> None:
    """Each detection's cropped pair (instances.parquet) against the rule recomputed from
    predict-2d's boxes and masks and init-disparity's maps; the frames' counts add up."""
    assert pipe.config["predict_idisp"].offset_prior == "sgbm"
    art = pipe.artifact("predict-idisp-detected")
    rows = {(r["image_id"], r["line"]): r for r in art.rows("instances")}
    moved = 0
    for image_id, dets in _detections(pipe).items():
        sgbm = load_disparity(pipe.artifact("init-disparity"), image_id)
        for line, (offset, was_moved) in _expected_pairs(pipe, image_id, dets, sgbm).items():
            r = rows[(image_id, line)]
            assert r["offset_moved"] == was_moved and r["pair_offset"] == pytest.approx(offset, abs=1e-6)
            moved += was_moved
    assert moved > 0 and art.summary["offsets_moved"] == moved
    assert sum(f["offsets_moved"] for f in art.rows("frames")) == moved


def test_the_detector_setting_keeps_the_pairs_and_never_computes_sgbm(pipe) -> None:
    params = dataclasses.replace(pipe.config["predict_idisp"], offset_prior="detector")
    dets = _detections(pipe)
    image_id = next(iter(dets))
    rows = [{"line": d["rank"] + 1, **{f"roi_{k}": d[k] for k in ("left_x1", "left_x2", "right_x1", "right_x2")}}
            for d in dets[image_id]]
    masks = pipe.artifact("predict-2d").read("masks", image_id, read_png_uint16)

    def no_sgbm() -> np.ndarray:
        raise AssertionError("the SGBM map was asked for")

    assert placed_pairs(unclip_right_boxes(rows), masks, params, no_sgbm) == (unclip_right_boxes(rows), 0)
    for bad, key in (({"offset_prior": "lidar"}, "offset_prior"), ({"offset_switch": -0.1}, "offset_switch"),
                     ({"offset_min_pixels": 0}, "offset_min_pixels")):
        with pytest.raises(ValueError, match=key):
            dataclasses.replace(params, **bad)


def test_a_frame_without_its_sgbm_map_keeps_the_detectors_pairs(pipe, dag_copy: Path) -> None:
    p = tiny_pipeline(dag_copy)
    p.verify_upstream("predict-idisp-detected")  # before the edit: the runner trusts a version it verified
    dets = _detections(pipe)
    moved_frames = [i for i in dets if any(m for _, m in _expected_pairs(
        pipe, i, dets[i], load_disparity(pipe.artifact("init-disparity"), i)).values())]
    image_id = moved_frames[0]
    p.artifact("init-disparity").path("disparity", image_id).unlink()
    shutil.rmtree(dag_copy / "predict-idisp-detected")
    run_to(p, "predict-idisp-detected")
    art = p.artifact("predict-idisp-detected")
    frame = next(f for f in art.rows("frames") if f["image_id"] == image_id)
    assert frame["status"] == "ok" and frame["offsets_moved"] == 0
    assert "no SGBM map" in frame["reason"] and image_id in frame["reason"]
    rows = {r["line"]: r for r in art.rows("instances") if r["image_id"] == image_id}
    for line, (offset, was_moved) in _expected_pairs(pipe, image_id, dets[image_id], None).items():
        assert not was_moved and not rows[line]["offset_moved"] and rows[line]["pair_offset"] == pytest.approx(offset)
    others = {f["image_id"]: f["offsets_moved"] for f in pipe.artifact("predict-idisp-detected").rows("frames")}
    assert {f["image_id"]: f["offsets_moved"] for f in art.rows("frames") if f["image_id"] != image_id} == {
        i: n for i, n in others.items() if i != image_id}


@pytest.mark.parametrize("stage", ("clouds-sgbm", "clouds-fullframe", "clouds-exact"))
def test_baseline_clouds_are_their_maps_on_the_masks(pipe, stage: str) -> None:
    """The points of every detection recomputed pixel by pixel from the map and the mask."""
    art = pipe.artifact(stage)
    root = kitti_root(pipe.artifact("dataset"))
    layout = KittiLayout(root)
    frames = [f for f in art.rows("frames") if f["status"] == "ok" and f["points"]]
    assert frames
    for f in frames[:3]:
        image_id = f["image_id"]
        maps = {"clouds-sgbm": "init-disparity", "clouds-fullframe": "predict-fullframe"}
        disp = (load_disparity(pipe.artifact(maps[stage]), image_id) if stage in maps
                else read_disparity_gt(root, image_id))
        masks = pipe.artifact("predict-2d").read("masks", image_id, read_png_uint16)
        calib = read_calib(layout.calib(image_id))
        clouds = instance_clouds(art, image_id)
        for line, pts in clouds.items():
            expected = []
            for v, u in zip(*np.nonzero(masks == line)):
                if disp[v, u] > 0:
                    z = calib.fu * calib.baseline / float(disp[v, u])
                    expected.append(calib.img_to_rect([u], [v], [z])[0])
            np.testing.assert_allclose(pts, np.array(expected), atol=1e-4)


def test_mask_points_against_the_pinhole_model() -> None:
    """Only mask pixels with a positive, finite disparity become points, at Z = f B / d and X, Y
    of the pinhole model (P2 without a translation column, so the closed form is exact)."""
    f, cu, cv, baseline = 721.5377, 609.5593, 172.854, 0.5327
    p2 = np.array([[f, 0, cu, 0], [0, f, cv, 0], [0, 0, 1, 0]])
    p3 = p2.copy()
    p3[0, 3] = -f * baseline
    calib = Calibration(P2=p2, P3=p3, R0_rect=np.eye(3), Tr_velo_to_cam=np.eye(3, 4))
    disp = np.zeros((4, 5), np.float32)
    disp[1, 2], disp[2, 3], disp[3, 4], disp[0, 0] = 10.0, 0.0, np.nan, 5.0
    mask = np.zeros((4, 5), bool)
    mask[1, 2] = mask[2, 3] = mask[3, 4] = True  # (0, 0) has a disparity but is off the mask
    pts = mask_points(disp, mask, calib)
    z = f * baseline / 10.0
    np.testing.assert_allclose(pts, [[(2 - cu) * z / f, (1 - cv) * z / f, z]], atol=1e-9)
    assert mask_points(disp, np.zeros_like(mask), calib).shape == (0, 3)


def test_detected_targets_are_greedy_2d_matches(pipe) -> None:
    """train-box3d-detected's statuses recomputed: best 2D score first, each detection takes the
    free Car its left box overlaps most at >= match_iou."""
    art = pipe.artifact("train-box3d-detected")
    clouds = pipe.artifact("predict-idisp-detected")
    p = pipe.config["train_box3d"]
    match_iou = pipe.config["detected_rois"].match_iou
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    rows = {(r["image_id"], r["line"]): r for r in art.rows("instances")}
    assert {k[0] for k in rows} <= set(image_ids_of_splits(pipe.artifact("dataset"), ("train", "val")))
    by_frame: dict[str, list[dict]] = {}
    for r in clouds.rows("instances"):
        by_frame.setdefault(r["image_id"], []).append(r)
    matched = 0
    for image_id, dets in by_frame.items():
        cars = [c for c in read_label(layout.label_2(image_id)) if c.type == "Car"]
        free = [True] * len(cars)
        for d in sorted(dets, key=lambda d: (-d["score_2d"], d["line"])):
            box = np.array([[d["left_x1"], d["left_y1"], d["left_x2"], d["left_y2"]]])
            ious = [iou_2d(box, np.array([c.bbox]))[0, 0] if free[g] else -1.0 for g, c in enumerate(cars)]
            g = int(np.argmax(ious)) if cars else -1
            hit = g >= 0 and ious[g] >= match_iou
            if hit:
                free[g] = False
            row = rows[(image_id, d["line"])]
            n = d["points"]
            want = "not_predicted" if n == 0 else "too_few_points" if n < p.min_points else (
                "ok" if hit else "unmatched")
            assert row["status"] == want, (image_id, d["line"])
            matched += want == "ok"
    assert matched > 0
    assert art.summary["steps"] == p.steps


def test_predicted_files_carry_the_2d_detections(pipe) -> None:
    art = pipe.artifact("predict-box3d-detected")
    clouds = {(r["image_id"], r["line"]): r for r in pipe.artifact("predict-idisp-detected").rows("instances")}
    boxes = art.rows("boxes")
    assert any(b["status"] == "ok" for b in boxes)
    for image_id in {b["image_id"] for b in boxes}:
        records = art.read("label_2", image_id, kitti_eval.read_predictions)
        mine = [b for b in boxes if b["image_id"] == image_id and b["status"] == "ok"]
        assert len(records) == len(mine)
        for rec, b in zip(records, mine):
            c = clouds[(image_id, b["line"])]
            assert rec.bbox == pytest.approx((c["left_x1"], c["left_y1"], c["left_x2"], c["left_y2"]), abs=0.006)
            assert b["score"] == pytest.approx(c["score_2d"] * b["predicted_iou"], rel=1e-9)


def test_table1_rows_recomputed_from_each_rows_label_files(pipe) -> None:
    """Every Table 1 row, again from its stage's label files on evaluate's frames (those of its
    split that predict-fullframe covers): the devkit's APs, the GT car count, and the share of cars found at
    3D IoU 0.7 by a one-to-one assignment done here (best score first, each taking its
    highest-IoU free car)."""
    art = pipe.artifact("evaluate")
    rows = art.rows("detection")
    assert {r["method"] for r in rows} == {name for _, name in detection_rows(pipe.config["pseudo_gt"].variant, pipe.config["evaluate"].vob_row)}
    md = art.path("report_md").read_text()
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    covered = set(r["image_id"] for r in pipe.artifact("predict-fullframe").rows("frames"))
    split = pipe.config["evaluate"].split
    ids = [f["image_id"] for f in dataset_frames(pipe.artifact("dataset"), ok_only=True)
           if f["image_id"] in covered and (split == "all" or split in f["split"].split(","))]
    gt = {i: read_label(layout.label_2(i)) for i in ids}
    for stage, name in detection_rows(pipe.config["pseudo_gt"].variant, pipe.config["evaluate"].vob_row):
        assert f"| {name} |" in md
        files = pipe.artifact(stage)
        pred = {i: files.read("label_2", i, kitti_eval.read_predictions) for i in ids}
        ap = kitti_eval.evaluate(gt, pred, ["Car"])["Car"]
        mine = [r for r in rows if r["stage"] == stage]
        assert len(mine) == 8  # (bev, 3d) x (R11, R40) x IoU (0.7, 0.5)
        for r in mine:
            expected = ap[f"{r['iou']:g}"][r["definition"]][r["metric"]]
            np.testing.assert_allclose([r["easy"], r["moderate"], r["hard"]], expected, atol=1e-9)
        cars = found = 0
        for i in ids:
            g = Boxes3D.from_labels([x for x in gt[i] if x.type == "Car"]).array
            dets = sorted((x for x in pred[i] if x.type == "Car"), key=lambda x: -x.score)
            cars += len(g)
            if not len(g) or not dets:
                continue
            iou = iou_3d(Boxes3D.from_labels(dets).array, g)
            free = np.ones(len(g), bool)
            for k in range(len(dets)):
                cand = np.where(free & (iou[k] >= 0.7), iou[k], -1.0)
                if cand.max() >= 0.7:
                    free[int(cand.argmax())] = False
                    found += 1
        assert all(r["cars"] == cars > 0 for r in mine)
        assert mine[0]["found_share_0_7"] == pytest.approx(found / cars)


def test_exact_clouds_on_a_root_without_exact_gt(pipe, dag_copy: Path) -> None:
    """Real KITTI ships no exact disparity: every frame of clouds-exact gets no_exact_gt, the stage
    publishes, and the label files of its row are empty."""
    p = tiny_pipeline(dag_copy)
    p.verify_upstream("clouds-exact")  # before the edit: the runner trusts a version it verified
    root = kitti_root(p.artifact("dataset"))
    shutil.rmtree(root / "training" / "disparity_gt_2")
    shutil.rmtree(dag_copy / "clouds-exact")
    run_to(p, "clouds-exact")
    frames = p.artifact("clouds-exact").rows("frames")
    assert frames and {f["status"] for f in frames} == {"no_exact_gt"}
    assert "exact disparity" in frames[0]["reason"]


def test_a_missing_right_image_is_a_frame_status_everywhere(pipe, dag_copy: Path) -> None:
    p = tiny_pipeline(dag_copy)
    for stage in ("predict-2d", *CLOUD_STAGES, "predict-box3d-detected"):
        p.verify_upstream(stage)  # before the edit: the runner trusts a version it verified
    val = image_ids_of_splits(p.artifact("dataset"), ("val",))
    layout = KittiLayout(kitti_root(p.artifact("dataset")))
    layout.image_3(val[0]).unlink()
    for stage in ("predict-2d", *CLOUD_STAGES, "predict-box3d-detected"):
        shutil.rmtree(dag_copy / stage, ignore_errors=True)
    for stage in CLOUD_STAGES[1:]:
        run_to(p, stage)
    run_to(p, "predict-box3d-detected")
    for stage in (*CLOUD_STAGES, "predict-box3d-detected"):
        status = {f["image_id"]: f["status"] for f in p.artifact(stage).rows("frames")}
        assert status[val[0]] == "no_right_image", stage
        assert sum(s == "ok" for s in status.values()) == len(status) - 1, stage
    assert p.artifact("predict-box3d-detected").path("label_2", val[0]).read_text() == ""


def _kitti_copy_without_gt(src: Path, dst: Path, ids: list[str]) -> Path:
    """A KITTI root with image_2, image_3 and calib of ``ids`` only."""
    for folder, ext in (("image_2", "png"), ("image_3", "png"), ("calib", "txt")):
        (dst / "training" / folder).mkdir(parents=True)
        for i in ids:
            shutil.copyfile(src / "training" / folder / f"{i}.{ext}", dst / "training" / folder / f"{i}.{ext}")
    return dst


def test_infer_writes_the_dags_bytes_and_reads_only_images_and_calib(pipe, tmp_path: Path) -> None:
    """``disprcnn infer --root`` on a root holding image_2, image_3 and calib only (no label, LiDAR
    or GT) gives predict-box3d-detected's label files byte for byte, and of that root it opens
    image_2, image_3 and calib files only (Python's audit hook in a child process)."""
    art = pipe.artifact("predict-box3d-detected")
    ids = [f["image_id"] for f in art.rows("frames") if f["status"] == "ok"][:3]
    root = _kitti_copy_without_gt(kitti_root(pipe.artifact("dataset")), tmp_path / "kitti", ids)
    out = tmp_path / "out"
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        f"root = {str(root)!r}\n"
        "opened = []\n"
        "sys.addaudithook(lambda e, a: opened.append(str(a[0])) if e == 'open' and isinstance(a[0], (str, Path))"
        " and str(a[0]).startswith(root) else None)\n"
        "from disprcnn.cli import main\n"
        "try:\n"
        f"    main(['infer', '--profile', 'tiny', '--artifacts', {str(pipe.store.root)!r}, '--root', root,"
        f" '--out', {str(out)!r}])\n"
        "except SystemExit as e:\n"
        "    assert not e.code, e.code\n"
        f"Path({str(tmp_path / 'opened.txt')!r}).write_text('\\n'.join(opened))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    opened = (tmp_path / "opened.txt").read_text().split("\n")
    assert opened and {Path(f).parent.name for f in opened if f} == {"image_2", "image_3", "calib"}
    for image_id in ids:
        assert (out / f"{image_id}.txt").read_bytes() == art.path("label_2", image_id).read_bytes(), image_id
    summary = json.loads((out / "infer.json").read_text())
    assert set(summary["frames"]) == set(ids) and summary["versions"]["train-box3d-detected"] == \
        pipe.artifact("train-box3d-detected").version
    assert set(summary["seconds_per_frame"]) == {"detection_2d", "offset_prior", "idispnet", "box3d", "total"}


def test_infer_one_pair_and_bad_inputs(pipe, tmp_path: Path) -> None:
    art = pipe.artifact("predict-box3d-detected")
    image_id = next(f["image_id"] for f in art.rows("frames") if f["status"] == "ok")
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    runner = CliRunner()
    base = ["infer", "--profile", "tiny", "--artifacts", str(pipe.store.root)]
    one = ["--left", str(layout.image_2(image_id)), "--right", str(layout.image_3(image_id)),
           "--calib", str(layout.calib(image_id))]
    result = runner.invoke(main, [*base, *one, "--out", str(tmp_path / "one")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "one" / f"{image_id}.txt").read_bytes() == art.path("label_2", image_id).read_bytes()
    # a missing right image: the frame's status, an empty file, and the command fails (nothing done)
    bad = [*one[:2], "--right", str(tmp_path / "nope.png"), *one[4:]]
    result = runner.invoke(main, [*base, *bad, "--out", str(tmp_path / "bad")])
    assert result.exit_code == 1 and "nope.png" in result.output
    frames = json.loads((tmp_path / "bad" / "infer.json").read_text())["frames"]
    assert frames[image_id]["status"] == "unreadable" and (tmp_path / "bad" / f"{image_id}.txt").read_text() == ""
    # neither a pair nor a root; a store without the trained networks
    result = runner.invoke(main, [*base, "--left", str(layout.image_2(image_id)), "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "--root" in result.output
    empty = ["infer", "--profile", "tiny", "--artifacts", str(tmp_path / "empty"), *one, "--out", str(tmp_path / "x")]
    result = runner.invoke(main, empty)
    assert result.exit_code == 2 and "train-smrcnn" in result.output and "make detect" in result.output


@pytest.mark.parametrize("stage", ("predict-idisp-detected", "clouds-sgbm", "predict-box3d-detected"))
def test_previews(pipe, tmp_path: Path, stage: str) -> None:
    from disprcnn.inspect import write_preview
    from kitti.formats import read_image

    art = pipe.artifact(stage)
    png = write_preview(art, tmp_path / "p.png")
    left = read_image(KittiLayout(kitti_root(pipe.artifact("dataset"))).image_2(art.rows("frames")[0]["image_id"]))
    image = read_image(png)
    assert image.shape[1] == left.shape[1] and image.shape[0] > left.shape[0]
    with pytest.raises(ValueError, match="no frame"):
        write_preview(art, tmp_path / "x.png", item="nope")


def test_box3d_seed_bench_retrains_with_only_the_seed_changed(pipe) -> None:
    """``bench box3d-seeds``: retrained with the profile's own seed, a row's detector gives the
    store's APs exactly (the same recipe, clouds and prediction path), so the other seeds' spread
    is the seed's alone; the store gains no version."""
    from disprcnn.bench import box3d_seeds

    seed = pipe.config["training"].seed
    versions = set(pipe.store.versions("train-box3d-sgbm"))
    out = box3d_seeds(pipe, seeds=(seed, seed + 1), rows=("predict-box3d-sgbm",), subset_frames=1)
    runs = out["rows"]["predict-box3d-sgbm"]["runs"]
    assert [r["seed"] for r in runs] == [seed, seed, seed + 1]
    assert out["subset_frames"] == 1 < out["frames"]
    keys = [k for k in runs[0] if k.startswith(("bev_", "3d_"))]
    assert len(keys) == 5 and "3d_R11_subset" in keys and all(runs[1][k] == runs[0][k] for k in keys)
    # the same label files, byte for byte; another seed trains another detector
    assert runs[1]["labels_sha256"] == runs[0]["labels_sha256"] != runs[2]["labels_sha256"]
    moderate = [r["3d_R11"][1] for r in runs]
    assert out["rows"]["predict-box3d-sgbm"]["ap_3d_R11_moderate_spread"] == pytest.approx(max(moderate) - min(moderate), abs=0.006)
    first = [r["3d_R11_subset"][1] for r in runs]
    assert out["rows"]["predict-box3d-sgbm"]["ap_3d_R11_moderate_mean_subset"] == pytest.approx(sum(first) / 3, abs=0.006)
    assert set(pipe.store.versions("train-box3d-sgbm")) == versions


def test_fullframe_clouds_cover_only_the_frames_the_network_predicted(pipe) -> None:
    """The tiny profile's full-frame network predicts every frame, so the filter is checked here
    with a predict-fullframe that covered two of them: clouds-fullframe's items are exactly those
    two, in its splits' order."""
    import dataclasses

    import pyarrow as pa

    from stages.mask_clouds import FULLFRAME_STAGE

    ids = image_ids_of_splits(pipe.artifact("dataset"), pipe.config["mask_clouds"].splits)
    kept = [ids[-1], ids[0]]

    class TwoFrames:
        def table(self, name, columns=None):
            return pa.table({"image_id": kept})

    ctx = pipe.context("clouds-fullframe")
    ctx = dataclasses.replace(ctx, inputs={**ctx.inputs, "predict-fullframe": TwoFrames()})
    assert FULLFRAME_STAGE.items(ctx) == [ids[0], ids[-1]]
