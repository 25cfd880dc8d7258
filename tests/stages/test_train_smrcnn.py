"""train-smrcnn, predict-2d and evaluate-2d on the tiny synthetic world: the outputs and their
agreement with each other and with `disprcnn evaluate-kitti`, overfitting two frames, a prediction
that never reads GT, bad frames, a frame without detections, ``kill -9`` and ``torchrun``."""
from __future__ import annotations

import dataclasses
import json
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
from kitti.box_iou import iou_2d
from kitti.formats import KittiLayout, read_image, read_label, read_png_uint16, write_image
from kitti.instances import Instances
from kitti.stereo_detection import greedy_matches
from networks.smrcnn import LOSS_NAMES, StereoMaskRCNNConfig
from networks.smrcnn_data import batch_inputs
from networks.tasks import StereoDetectionTask
from networks.training import TrainSchedule, cpu_has_native_bf16, latest_checkpoint_in, load_checkpoint, train
from pipeline.config import ConfigError, load_config
from readers.outputs import frames_of_split, kitti_root, load_pseudo_gt
from stages import SCHEMA
from stages.train_smrcnn import training_frames
from synthetic.exact_gt import instance_gt_path

STAGES = ("train-smrcnn", "predict-2d", "evaluate-2d")




def _weights(pipe) -> dict[str, torch.Tensor]:
    return load_checkpoint(latest_checkpoint_in(pipe.artifact("train-smrcnn").folder("checkpoints")))["model"]


@pytest.fixture(scope="module")
def pipe(store_copy: Path):
    p = tiny_pipeline(store_copy)
    run_to(p, "evaluate-2d")  # the session's tiny DAG has them: up to date
    return p


def test_training_outputs_and_frame_table(pipe) -> None:
    art = pipe.artifact("train-smrcnn")
    config = pipe.config["smrcnn"]
    assert StereoMaskRCNNConfig.from_dict(art.json("network")) == config
    frames = art.rows("frames")
    train_ids = [f["image_id"] for f in frames_of_split(pipe.artifact("dataset"), "train")]
    assert [f["image_id"] for f in frames] == train_ids and all(f["status"] == "ok" for f in frames)
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    cars = sum(1 for i in train_ids for line in layout.label_2(i).read_text().splitlines() if line.startswith("Car "))
    assert sum(f["cars"] for f in frames) == cars == art.summary["cars"]
    log = art.rows("log")
    assert log[-1]["step"] == pipe.config["train_smrcnn"].steps
    for row in log:
        assert all(np.isfinite(row[f"loss_{name}"]) for name in LOSS_NAMES)


def test_predictions_agree_with_their_files_and_evaluate_kitti(pipe, tmp_path: Path) -> None:
    art = pipe.artifact("predict-2d")
    dets = Instances.from_table(art.table("detections"))
    frames = art.rows("frames")
    assert all(f["status"] == "ok" for f in frames) and sum(f["detections"] for f in frames) == len(dets)
    by_frame = dets.by_frame()
    for f in frames:
        image_id = f["image_id"]
        lines = kitti_eval.read_predictions(art.path("label_2d", image_id))
        mine = by_frame.get(image_id)
        assert len(lines) == f["detections"] == (len(mine) if mine is not None else 0)
        masks = read_png_uint16(art.path("masks", image_id))
        if mine is None:
            assert not masks.any()
            continue
        np.testing.assert_allclose([r.bbox for r in lines], mine.box2d("left"), atol=0.006)  # %.2f
        np.testing.assert_allclose([r.score for r in lines], mine["score"], atol=1e-4)
        assert np.all(np.diff(np.asarray(mine["score"])) <= 0)  # best first
        counts = np.bincount(masks.ravel(), minlength=len(mine) + 1)[1:len(mine) + 1]
        np.testing.assert_array_equal(counts, mine["mask_pixels"])
    # evaluate-2d's left AP is the CLI's on the same folders
    root = kitti_root(pipe.artifact("dataset"))
    out = tmp_path / "ap.json"
    cli = str(Path(sys.executable).parent / "disprcnn")
    pred_dir = art.path("label_2d", frames[0]["image_id"]).parent
    done = subprocess.run([cli, "evaluate-kitti", "--gt", str(root / "training" / "label_2"),
                           "--pred", str(pred_dir), "--classes", "Car", "--out", str(out)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    official = json.loads(out.read_text())["Car"]
    ours = pipe.artifact("evaluate-2d").json("ap")["left"]
    for setting in ("0.7", "0.5"):
        for d in ("R40", "R11"):
            np.testing.assert_allclose(ours[setting][d], official[setting][d]["2d"], atol=0.006)


def test_evaluate_2d_tables(pipe) -> None:
    art = pipe.artifact("evaluate-2d")
    ap = art.json("ap")
    assert set(ap) == {"left", "right", "stereo"}
    for setting in ("0.7", "0.5"):
        # a pair is right only where its left box is: stereo AP never exceeds the left AP
        assert all(s <= left + 1e-9 for s, left in zip(ap["stereo"][setting]["R40"], ap["left"][setting]["R40"]))
    matches = art.rows("matches")
    assert len(matches) == art.summary["cars"] > 0
    pgt = [m["pseudo_gt_mask_iou"] for m in matches if np.isfinite(m["pseudo_gt_mask_iou"])]
    assert art.summary["pseudo_gt_mask_iou_mean"] == pytest.approx(np.mean(pgt), abs=1e-4)
    assert 0.5 < art.summary["pseudo_gt_mask_iou_mean"] <= 1.0
    # the breakdown by the labels' occlusion level, recomputed from the labels and the rows
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    for m in matches:
        assert m["occlusion"] == read_label(layout.label_2(m["image_id"]))[m["line"] - 1].occluded
    assert sum(art.summary[f"occlusion_{k}"]["cars"] for k in (0, 1, 2)) == len(matches)
    for k in (0, 1, 2):
        mine = [m["mask_iou"] for m in matches if m["occlusion"] == k and m["detection"] >= 0
                and np.isfinite(m["mask_iou"])]
        pseudo = [m["pseudo_gt_mask_iou"] for m in matches if m["occlusion"] == k and m["detection"] >= 0
                  and np.isfinite(m["pseudo_gt_mask_iou"])]
        level = art.summary[f"occlusion_{k}"]
        assert level["cars_matched"] == sum(1 for m in matches if m["occlusion"] == k and m["detection"] >= 0)
        assert level["mask_iou_mean"] == (pytest.approx(np.mean(mine), abs=1e-4) if mine else None)
        assert level["pseudo_gt_mask_iou_mean"] == (pytest.approx(np.mean(pseudo), abs=1e-4) if pseudo else None)
    # each car's figures again, from the files themselves: the exact instance maps, the pseudo-GT
    # masks, the predicted masks and boxes
    root = kitti_root(pipe.artifact("dataset"))
    predicted = pipe.artifact("predict-2d")
    dets = Instances.from_table(predicted.table("detections")).by_frame()
    for m in matches:
        exact = read_png_uint16(instance_gt_path(root, m["image_id"], 2)) == m["line"]
        right = read_png_uint16(instance_gt_path(root, m["image_id"], 3)) == m["line"]
        pseudo = load_pseudo_gt(pipe.artifact("render-pseudo-gt"), m["image_id"])[1] == m["line"]
        assert m["pseudo_gt_mask_iou"] == pytest.approx((pseudo & exact).sum() / (pseudo | exact).sum())
        if m["detection"] < 0:
            continue
        d = m["detection"]
        mine = read_png_uint16(predicted.path("masks", m["image_id"])) == d + 1
        assert m["mask_iou"] == pytest.approx((mine & exact).sum() / max((mine | exact).sum(), 1))
        rows, cols = np.nonzero(right)
        gt_right = np.array([[cols.min(), rows.min(), cols.max(), rows.max()]], float)
        det = dets[m["image_id"]]
        assert m["right_iou"] == pytest.approx(iou_2d(det.box2d("right")[d:d + 1], gt_right)[0, 0])
        assert m["score"] == pytest.approx(float(det["score"][d]))


def test_overfits_two_frames_and_every_loss_decreases(pipe, tmp_path: Path) -> None:
    """Two train frames at full resolution: after 140 steps every car of them is found at IoU 0.7
    (AP 100), and each of the five losses falls: four below their first logged value, the box
    loss well below its peak (it starts near 0 because at first the only positive RoIs are the GT
    pairs added to the proposals, whose offsets are 0, and rises as the RPN finds the cars)."""
    dataset, render = pipe.artifact("dataset"), pipe.artifact("render-pseudo-gt")
    frames = frames_of_split(dataset, "train")[:2]
    config = dataclasses.replace(pipe.config["smrcnn"], image_scale=1.0)
    train_set, rows = training_frames(dataset, render, frames, 1.0)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    # bf16 where the CPU computes it natively (the demo's setting), float32 where torch would emulate it
    task = StereoDetectionTask(config, train_set, 0.0, bf16=cpu_has_native_bf16() is True)
    # 140 steps at 5e-3 leave margin on every check here (probed: all cars found from step 100 on,
    # the box loss at 0.51 of its peak); 100 steps at 3e-3 missed cars
    schedule = TrainSchedule(steps=140, batch_size=2, lr=5e-3, warmup_steps=10, weight_decay=1e-4, min_lr_ratio=0.05,
                             checkpoint_every=140, log_every=20, val_every=0)
    result = train(task, schedule, tmp_path, progress=False)
    first, last = result.log[0], result.log[-1]
    for name in ("rpn_objectness", "rpn_box", "classifier", "mask"):
        assert last[f"loss_{name}"] < 0.7 * first[f"loss_{name}"], name
    assert last["loss_box"] < 0.8 * max(r["loss_box"] for r in result.log)
    model = task.build_model()
    model.load_state_dict(load_checkpoint(result.checkpoint)["model"])
    model.eval()
    lp, rp = batch_inputs(train_set.left, train_set.right)
    dets = model.detect(lp, rp, image_size=tuple(train_set.left.shape[-2:]))
    # AP 100 at IoU 0.7 is: every car matched (left and right box) by a detection that outscores
    # every unmatched one. (The devkit's AP itself is 0 here: the tiny world's cars are all below
    # KITTI's 25 px minimum height, which ignores them.)
    tp_scores, fp_scores = [], []
    for k, d in enumerate(dets):
        t = train_set.targets(k)
        match = greedy_matches(t.left.numpy(), d.left.numpy(), d.scores.numpy(), 0.7)
        assert np.all(np.isin(np.arange(len(t.left)), match)), "a car without a detection at IoU 0.7"
        for i, g in enumerate(match):
            right_ok = g >= 0 and iou_2d(d.right[i:i + 1].numpy(), t.right[g:g + 1].numpy())[0, 0] >= 0.7
            (tp_scores if right_ok else fp_scores).append(float(d.scores[i]))
    assert len(tp_scores) == sum(len(train_set.targets(k).left) for k in range(2))
    assert min(tp_scores) > max(fp_scores, default=0.0)


def test_prediction_never_reads_labels_lidar_or_gt(pipe, dag_copy: Path) -> None:
    """predict-2d rebuilt after the labels, LiDAR scans, exact GT and synth-data's object table are
    deleted (the upstream versions verified before, in this process) gives the same files, and of
    the KITTI root it opens image_2 and image_3 files only (Python's audit hook sees every open)."""
    p = tiny_pipeline(dag_copy)
    p.verify_upstream("predict-2d")
    before = {f.relative_to(p.artifact("predict-2d").root): f.read_bytes()
              for f in p.artifact("predict-2d").root.rglob("*") if f.is_file() and f.name != "manifest.json"}
    root = kitti_root(p.artifact("dataset"))
    removed = [root / "training" / d for d in ("label_2", "velodyne", "disparity_gt_2", "disparity_gt_3",
                                               "instance_gt_2", "instance_gt_3")]
    for d in removed:
        assert d.is_dir(), d
        shutil.rmtree(d)
    for f in root.rglob("objects.parquet"):
        f.unlink()
    shutil.rmtree(dag_copy / "predict-2d")
    opened: list[str] = []
    recording = [True]

    def audit(event: str, args: tuple) -> None:
        if recording[0] and event == "open" and isinstance(args[0], (str, Path)) and str(root) in str(args[0]):
            opened.append(str(args[0]))

    sys.addaudithook(audit)  # hooks cannot be removed: the flag turns it off
    try:
        run_to(p, "predict-2d", workers=1)
    finally:
        recording[0] = False
    assert opened and {Path(f).parent.name for f in opened} == {"image_2", "image_3"}, sorted(set(opened))[:5]
    out = p.artifact("predict-2d").root
    after = {f.relative_to(out): f.read_bytes() for f in out.rglob("*") if f.is_file() and f.name != "manifest.json"}
    timing_free = {k for k in before if k.name != "frames.parquet"}
    assert {k: after[k] for k in timing_free} == {k: before[k] for k in timing_free}


def test_bad_frames_get_a_status_and_the_stages_go_on(pipe, dag_copy: Path) -> None:
    p = tiny_pipeline(dag_copy)
    p.verify_upstream("evaluate-2d")
    layout = KittiLayout(kitti_root(p.artifact("dataset")))
    train_ids = [f["image_id"] for f in frames_of_split(p.artifact("dataset"), "train")]
    val_ids = [f["image_id"] for f in frames_of_split(p.artifact("dataset"), "val")]
    layout.image_3(train_ids[0]).unlink()
    right = read_image(layout.image_3(train_ids[1]))
    write_image(layout.image_3(train_ids[1]), right[:-4])
    layout.image_3(val_ids[0]).unlink()
    for stage in STAGES:
        shutil.rmtree(dag_copy / stage)
    run_to(p, "evaluate-2d")
    status = {r["image_id"]: r for r in p.artifact("train-smrcnn").rows("frames")}
    assert status[train_ids[0]]["status"] == "no_right_image" and "image_3" in status[train_ids[0]]["reason"]
    assert status[train_ids[1]]["status"] == "size_mismatch" and "x" in status[train_ids[1]]["reason"]
    assert all(status[i]["status"] == "ok" for i in train_ids[2:])
    predicted = {r["image_id"]: r["status"] for r in p.artifact("predict-2d").rows("frames")}
    assert predicted[val_ids[0]] == "no_right_image" and predicted[train_ids[1]] == "size_mismatch"
    assert not p.artifact("predict-2d").has("label_2d", val_ids[0])
    assert p.artifact("evaluate-2d").summary["frames_not_predicted"] >= 1


def test_a_frame_without_detections_has_empty_files(pipe, dag_copy: Path) -> None:
    p = tiny_pipeline(dag_copy, ("predict_2d.score_floor=0.9999",))
    run_to(p, "evaluate-2d")
    art = p.artifact("predict-2d")
    assert art.summary["detections"] == 0 and len(art.table("detections")) == 0
    assert art.table("detections").schema.field("score").type == "double"
    for image_id in art.items("label_2d"):
        assert art.path("label_2d", image_id).read_text() == ""
        assert not read_png_uint16(art.path("masks", image_id)).any()
    ev = p.artifact("evaluate-2d")
    assert ev.summary["left_ap_R40_0.7"] == [0.0, 0.0, 0.0] and ev.summary["cars_matched"] == 0


@pytest.mark.parametrize("value", ["-0.1", "1.5"])
def test_box_vote_outside_0_1_names_the_field(value: str) -> None:
    with pytest.raises(ConfigError, match=rf"\[predict_2d\]: box_vote must be in \[0, 1\] \(0: no voting\), got {value}"):
        load_config("tiny", (f"predict_2d.box_vote={value}",), SCHEMA)


@pytest.mark.parametrize("value", ["-1", "6", "0.5"])
def test_refine_steps_outside_0_5_or_not_an_integer_names_the_field(value: str) -> None:
    with pytest.raises(ConfigError, match="predict_2d") as err:
        load_config("tiny", (f"predict_2d.refine_steps={value}",), SCHEMA)
    assert "refine_steps" in str(err.value) and f"got {value}" in str(err.value)


def test_previews(pipe, tmp_path: Path) -> None:
    png = write_preview(pipe.artifact("train-smrcnn"), tmp_path / "log.png")
    assert read_image(png).shape[1] >= 800  # the loss, the rate and five loss terms
    ids = pipe.artifact("predict-2d").items("label_2d")
    png = write_preview(pipe.artifact("predict-2d"), tmp_path / "det.png", item=ids[0])
    left = read_image(KittiLayout(kitti_root(pipe.artifact("dataset"))).image_2(ids[0]))
    assert read_image(png).shape == (2 * left.shape[0], left.shape[1], 3)


def _checkpoints(store: Path) -> list[Path]:
    return sorted(store.glob("train-smrcnn/.partial-*/checkpoints/step_*.pt"))


SLOW_ARGS = ("train_smrcnn.steps=6", "training.checkpoint_every=3", "training.log_every=3", "training.threads=1")


@pytest.mark.slow
def test_kill_9_during_training_resumes_to_the_same_weights(pipe, store_copy: Path, tmp_path: Path) -> None:
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    for store in (killed, reference):
        shutil.copytree(store_copy, store, symlinks=True)
    cli = str(Path(sys.executable).parent / "disprcnn")
    args = [a for s in SLOW_ARGS for a in ("--set", s)]
    cmd = [cli, "train-smrcnn", "--profile", "tiny", "--artifacts", str(killed), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not _checkpoints(killed) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert _checkpoints(killed), "no checkpoint was written before the kill"
    resumed = tiny_pipeline(killed, SLOW_ARGS)  # the rerun, in this process
    run_to(resumed, "train-smrcnn")
    # killed at its first checkpoint, so the resumed run had steps left to train (a kill after the
    # last checkpoint would make the weight comparison below trivially true)
    resumed_from = resumed.artifact("train-smrcnn").summary["resumed_from"]
    assert 3 <= resumed_from < resumed.config["train_smrcnn"].steps
    whole = tiny_pipeline(reference, SLOW_ARGS)
    run_to(whole, "train-smrcnn")
    a, b = _weights(resumed), _weights(whole)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0, msg=k)


@pytest.mark.slow
def test_torchrun_two_processes_equal_one_process(pipe, store_copy: Path, tmp_path: Path) -> None:
    """The same global batch of 2 frames: 2 ranks of one frame each under torchrun train the
    weights one process trains (each loss is a mean over images, jitter and sampling seeded per
    frame of the global batch), to float rounding. With SGD: AdamW's m / sqrt(v) turns the rounding
    of a near-zero gradient into a full-size step of either sign (measured: 2e-4 apart after 6 steps
    against 6e-8 with SGD), so it would test the optimiser, not the split. The tolerance is float32
    rounding of the tiny profile's grouped convolutions, whose kernels differ with the batch size (one
    frame against two: up to 2.2e-6 on weights of 0.1 after 6 steps, measured), far below what a
    wrong split moves (training on one of the two frames instead: 2.9e-3 apart, measured)."""
    args = ("train_smrcnn.steps=6", "training.threads=1", "train_smrcnn.bf16=false", "train_smrcnn.optimizer=sgd",
            "train_smrcnn.lr=0.01")
    one, two = tmp_path / "one", tmp_path / "two"
    for store in (one, two):
        shutil.copytree(store_copy, store, symlinks=True)
    single = tiny_pipeline(one, args)
    run_to(single, "train-smrcnn")
    ranks = tiny_pipeline(two, args + ("training.nproc=2",))
    run_to(ranks, "train-smrcnn")
    assert not (ranks.artifact("train-smrcnn").root / "payload.pt").exists()
    a, b = _weights(single), _weights(ranks)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=0, msg=k)
