"""train-box3d, predict-box3d and evaluate's Table 1 on the tiny synthetic world: the instance
tables against predict-idisp and the labels, label files that round-trip through the devkit's
reader and scorer, instances with too few points, a frame without instances, and ``kill -9``."""
from __future__ import annotations

import dataclasses
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_pipeline
from testutil import run_to

from disprcnn.inspect import write_preview
from kitti import evaluation as kitti_eval
from kitti.formats import KittiLayout, LabelRecord, read_image, read_label
from kitti.geometry import alpha_from_ry
from networks.box3d import BOX3D_LOSS_NAMES, Box3DConfig
from networks.training import latest_checkpoint_in, load_checkpoint
from readers.outputs import image_ids_of_splits, instance_clouds, kitti_root


@pytest.fixture(scope="module")
def pipe(store_copy: Path):
    p = tiny_pipeline(store_copy)
    run_to(p, "evaluate")  # the session's tiny DAG has them: up to date
    return p


def test_training_instances_follow_predict_idisp_and_the_labels(pipe) -> None:
    art = pipe.artifact("train-box3d")
    assert Box3DConfig(**art.json("network")) == pipe.config["box3d"]
    idisp = pipe.artifact("predict-idisp")
    rows = art.rows("instances")
    expected = sorted((r["image_id"], r["line"]) for r in idisp.rows("instances"))
    assert sorted((r["image_id"], r["line"]) for r in rows) == expected
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    min_points = pipe.config["train_box3d"].min_points
    for r in rows:
        n = len(instance_clouds(idisp, r["image_id"]).get(r["line"], np.zeros((0, 3))))
        assert r["points"] == n
        label = read_label(layout.label_2(r["image_id"]))[r["line"] - 1]
        want = "not_predicted" if n == 0 else "too_few_points" if n < min_points else (
            "ok" if label.type == "Car" else "not_a_car")
        assert r["status"] == want
    log = art.rows("log")
    assert log[-1]["step"] == pipe.config["train_box3d"].steps
    for row in log:
        assert all(np.isfinite(row[f"loss_{name}"]) for name in BOX3D_LOSS_NAMES)


def test_label_files_round_trip_and_score_with_the_devkit(pipe) -> None:
    art = pipe.artifact("predict-box3d")
    ids = image_ids_of_splits(pipe.artifact("dataset"), pipe.config["predict_box3d"].splits)
    boxes = art.rows("boxes")
    assert [f["image_id"] for f in art.rows("frames")] == ids
    for image_id in ids:
        preds = art.read("label_2", image_id, kitti_eval.read_predictions)
        mine = [b for b in boxes if b["image_id"] == image_id and b["status"] == "ok"]
        assert len(preds) == len(mine)
        for rec, b in zip(preds, mine):
            # KITTI's two decimals, alpha from the box, the score kept to 4 decimals
            assert np.allclose(rec.location, (b["x"], b["y"], b["z"]), atol=0.006)
            assert np.allclose(rec.dimensions, (b["h"], b["w"], b["l"]), atol=0.006)
            assert rec.rotation_y == pytest.approx(b["ry"], abs=0.006)
            assert rec.alpha == pytest.approx(float(alpha_from_ry(b["ry"], b["x"], b["z"])), abs=0.006)
            assert rec.score == pytest.approx(b["score"], abs=1e-4) and 0 <= b["score"] <= 1
    # the devkit's scorer on our files: the boxes used as GT of themselves score 100. The 2D boxes
    # are made 50 px tall (every car "easy") and the frames repeated: the devkit samples precision
    # at one threshold per GT recall step, so it needs over 40 cars to reach 100.
    def tall(rec: LabelRecord) -> LabelRecord:
        return dataclasses.replace(rec, bbox=(rec.bbox[0], 10.0, rec.bbox[0] + 20.0, 60.0))

    files = {i: [tall(p) for p in art.read("label_2", i, kitti_eval.read_predictions)] for i in ids}
    preds = {f"{i}_{k}": files[i] for i in ids for k in range(50)}
    gt = {key: [dataclasses.replace(p, truncated=0.0, occluded=0, score=None) for p in dets]
          for key, dets in preds.items()}
    assert sum(map(len, gt.values())) > 40
    ap = kitti_eval.evaluate(gt, preds, ["Car"])
    assert ap["Car"]["0.7"]["R40"]["3d"] == pytest.approx([100.0] * 3)
    assert ap["Car"]["0.7"]["R11"]["bev"] == pytest.approx([100.0] * 3)


def test_table1_in_the_evaluation(pipe) -> None:
    art = pipe.artifact("evaluate")
    rows = art.rows("detection")
    assert {(r["definition"], r["metric"], r["iou"]) for r in rows} == {
        (d, m, i) for d in ("R11", "R40") for m in ("bev", "3d") for i in (0.7, 0.5)}
    assert all(0 <= r[k] <= 100 for r in rows for k in ("easy", "moderate", "hard"))
    assert "## Table 1" in art.path("report_md").read_text()


def test_too_few_points_and_frames_without_instances(pipe, dag_copy: Path) -> None:
    few = tiny_pipeline(dag_copy, ("predict_box3d.min_points=1000000",))
    run_to(few, "predict-box3d")
    art = few.artifact("predict-box3d")
    assert {b["status"] for b in art.rows("boxes")} <= {"too_few_points", "not_predicted"}
    for image_id in image_ids_of_splits(few.artifact("dataset"), few.config["predict_box3d"].splits):
        assert art.path("label_2", image_id).read_text() == ""


def test_previews(pipe, tmp_path: Path) -> None:
    art = pipe.artifact("predict-box3d")
    item = art.items("label_2")[0]
    png = write_preview(art, tmp_path / "boxes.png", item=item)
    left = read_image(KittiLayout(kitti_root(pipe.artifact("dataset"))).image_2(item))
    image = read_image(png)
    assert image.shape[1] == left.shape[1] and image.shape[0] > left.shape[0]
    with pytest.raises(ValueError, match="no frame"):
        write_preview(art, tmp_path / "x.png", item="nope")
    png = write_preview(pipe.artifact("train-box3d"), tmp_path / "log.png")
    assert read_image(png).shape[1] >= 800  # the loss, the rate and seven loss terms


def _checkpoints(store: Path) -> list[Path]:
    return sorted(store.glob("train-box3d/.partial-*/checkpoints/step_*.pt"))


# Only train-box3d's own settings: a shared one (training.threads) would retrain train-idisp and
# predict-idisp in both stores first.
SLOW_ARGS = ("train_box3d.steps=30", "training.checkpoint_every=10", "training.log_every=10",
             "train_box3d.val_every=0")


@pytest.mark.slow
def test_kill_9_during_training_resumes_to_the_same_weights(pipe, store_copy: Path, tmp_path: Path) -> None:
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    for store in (killed, reference):
        shutil.copytree(store_copy, store, symlinks=True)
    cli = str(Path(sys.executable).parent / "disprcnn")
    args = [a for s in SLOW_ARGS for a in ("--set", s)]
    cmd = [cli, "train-box3d", "--profile", "tiny", "--artifacts", str(killed), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not _checkpoints(killed) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert _checkpoints(killed), "no checkpoint was written before the kill"
    resumed = tiny_pipeline(killed, SLOW_ARGS)  # the rerun, in this process
    run_to(resumed, "train-box3d")
    # killed at its first checkpoint, so the rerun had steps left (else the comparison is trivial)
    assert 10 <= resumed.artifact("train-box3d").summary["resumed_from"] < resumed.config["train_box3d"].steps
    whole = tiny_pipeline(reference, SLOW_ARGS)
    run_to(whole, "train-box3d")

    def weights(p) -> dict[str, torch.Tensor]:
        return load_checkpoint(latest_checkpoint_in(p.artifact("train-box3d").folder("checkpoints")))["model"]

    a, b = weights(resumed), weights(whole)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0, msg=k)
