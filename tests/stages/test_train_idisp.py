"""train-idisp, predict-idisp, train-fullframe and predict-fullframe on the tiny synthetic world:
the sample tables, training outputs, the prediction chain against an oracle network, bad instances,
a corrupt checkpoint, ``kill -9`` during training, and ``torchrun`` with two processes."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import tiny_pipeline
from testutil import run_to

from kitti.formats import KittiLayout, read_calib, read_image
from networks.instance_data import STATUSES, build_roi_set
from pipeline.catalog import Artifact
from pipeline.runner import RunOptions
from readers.outputs import (
    frames_of_split,
    kitti_root,
    load_disparity,
    load_network,
    load_pseudo_gt,
    pseudo_gt_instances,
)


class Run:
    def __init__(self, store: Path) -> None:
        self.pipe = tiny_pipeline(store)
        for target in ("predict-idisp", "predict-fullframe"):
            result = self.pipe.run(target, RunOptions(quiet=True))[-1]
            assert result.status in ("published", "up to date"), result.message
        self.dir = {name: self.pipe.store.version_dir(name, self.pipe.resolve(name).version)
                    for name in ("dataset", "render-pseudo-gt", "train-idisp", "predict-idisp", "train-fullframe",
                                 "predict-fullframe")}
        self.art = {name: self.pipe.artifact(name) for name in self.dir}
        self.root = kitti_root(self.art["dataset"])
        self.layout = KittiLayout(self.root)

    def manifest(self, name: str) -> dict:
        return json.loads((self.dir[name] / "manifest.json").read_text())


@pytest.fixture(scope="module")
def run(store_copy: Path) -> Run:
    return Run(store_copy)  # the session's tiny DAG: every stage here is up to date


def test_roi_table_training_log_and_checkpoint(run: Run) -> None:
    p = run.pipe.config["train_idisp"]
    rows = pq.read_table(run.dir["train-idisp"] / "rois.parquet").to_pylist()
    by_frame = pseudo_gt_instances(run.art["render-pseudo-gt"])
    train_ids = {f["image_id"] for f in frames_of_split(run.art["dataset"], "train")}
    # One row per pseudo-GT instance and RoI copy (0: the exact pair) of every train frame, each
    # with a known status; the val RoIs are never moved.
    expected = sorted((i, r["line"]) for i in train_ids for r in by_frame.get(i, []))
    assert p.jitter_copies > 0
    for copy in range(p.jitter_copies + 1):
        assert sorted((r["image_id"], r["line"]) for r in rows
                      if r["image_id"] in train_ids and r["copy"] == copy) == expected
    assert all(r["copy"] == 0 for r in rows if r["image_id"] not in train_ids)
    moved = {(r["image_id"], r["line"], r["copy"]): r["offset"] for r in rows if r["status"] == "ok"}
    assert any(abs(off - moved[(i, line, 0)]) > 1e-3 for (i, line, c), off in moved.items()
               if c and (i, line, 0) in moved)
    assert {r["status"] for r in rows} <= set(STATUSES)
    summary = run.manifest("train-idisp")["summary"]
    assert summary["train_rois"] == sum(1 for r in rows if r["image_id"] in train_ids and r["status"] == "ok") > 0
    assert summary["jittered_train_rois"] == sum(1 for r in rows if r["copy"] and r["status"] == "ok") > 0
    assert summary["steps"] == p.steps and summary["resumed_from"] == 0
    ckpts = sorted((run.dir["train-idisp"] / "checkpoints").glob("step_*.pt"))
    assert [c.name for c in ckpts] == [f"step_{p.steps:07d}.pt"]
    log = pq.read_table(run.dir["train-idisp"] / "log.parquet").to_pylist()
    # A row every log_every steps and at every validation.
    log_every = run.pipe.config["training"].log_every
    logged = set(range(log_every, p.steps + 1, log_every)) | set(range(p.val_every, p.steps + 1, p.val_every))
    assert [r["step"] for r in log] == sorted(logged)
    assert all(np.isfinite(r["loss"]) for r in log)
    validated = [r["step"] for r in log if np.isfinite(r["val_pixel_epe"])]
    assert validated == list(range(p.val_every, p.steps + 1, p.val_every))
    config, model = load_network(run.art["train-idisp"])
    assert config.roi_size == 32 and not model.training


@pytest.mark.parametrize("jitter", [0.0, 0.05])
def test_roi_samples_match_the_pseudo_gt(run: Run, jitter: float) -> None:
    """A sample's target, mapped back with its offset and width, is the pseudo-GT disparity at the
    image pixel each crop pixel's centre falls in; also for a moved (jittered) RoI pair, whose
    targets follow the moved offset."""
    from networks.instance_data import jitter_roi_boxes

    image_id = max(pseudo_gt_instances(run.art["render-pseudo-gt"]).items(), key=lambda kv: len(kv[1]))[0]
    disparity, instance = load_pseudo_gt(run.art["render-pseudo-gt"], image_id)
    rows = pseudo_gt_instances(run.art["render-pseudo-gt"])[image_id]
    if jitter:
        rows = jitter_roi_boxes(rows, jitter, np.random.default_rng(3))
    samples, status = build_roi_set(read_image(run.layout.image_2(image_id)), read_image(run.layout.image_3(image_id)),
                                    disparity, instance, rows, 32, (-1000, 1000))
    assert len(samples) == sum(1 for s in status if s["status"] == "ok") > 0
    for k, row in enumerate(samples.rows):
        src = next(r for r in rows if r["line"] == row["line"])
        x0, y0 = src["roi_left_x1"] + 0.5, min(src["roi_left_y1"], src["roi_right_y1"]) + 0.5
        h = max(src["roi_left_y2"], src["roi_right_y2"]) + 0.5 - y0
        w = row["roi_width"]
        i, j = np.nonzero(samples.valid[k].numpy())
        u = np.floor(x0 + (j + 0.5) * w / 32).astype(int)
        v = np.floor(y0 + (i + 0.5) * h / 32).astype(int)
        assert np.all(instance[v, u] == row["line"])
        np.testing.assert_allclose(samples.target[k].numpy()[i, j] * w / 32 + row["offset"], disparity[v, u], rtol=1e-5)


class _Oracle(torch.nn.Module):
    """Returns, batch by batch, the targets crop_targets makes from the pseudo-GT for these RoIs."""

    def __init__(self, targets: torch.Tensor) -> None:
        super().__init__()
        self.targets, self.done = targets, 0

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        from types import SimpleNamespace

        out = self.targets[self.done:self.done + len(left)]
        self.done += len(left)
        return SimpleNamespace(disparity=out.to(torch.float32))


def test_prediction_chain_with_an_oracle_network_gives_back_the_pseudo_gt(run: Run) -> None:
    from networks.instance_data import frame_rois, instance_rois
    from networks.roi_align import crop_targets
    from stages.predict_idisp import predict_frame

    config, _ = load_network(run.art["train-idisp"])
    by_frame = pseudo_gt_instances(run.art["render-pseudo-gt"])
    errors, n_frames = [], 0
    for image_id, rows in by_frame.items():
        disparity, instance = load_pseudo_gt(run.art["render-pseudo-gt"], image_id)
        usable, _ = instance_rois(rows, *instance.shape)
        if not usable:
            continue
        rois = frame_rois(usable, *instance.shape)
        masks = torch.from_numpy(instance.astype(np.int64))[None] == torch.tensor([r["line"] for r in usable])[:, None, None]
        target, _ = crop_targets(torch.from_numpy(disparity)[None], masks, rois, (config.roi_size,) * 2)
        calib = read_calib(run.layout.calib(image_id))
        pred, out_rows, points, point_line = predict_frame(
            _Oracle(target), config, read_image(run.layout.image_2(image_id)), read_image(run.layout.image_3(image_id)),
            instance, rows, calib, batch_size=2)
        covered = pred > 0
        assert np.all(instance[covered] > 0)  # predictions only on mask pixels
        errors.append(np.abs(pred[covered] - disparity[covered]))
        # Points: one per predicted pixel, Z = f B / D, projecting back onto their pixels.
        assert len(points) == int(covered.sum()) == sum(r["points"] for r in out_rows if r["status"] == "ok")
        uv, z = calib.rect_to_img(points.astype(np.float64), 2)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        np.testing.assert_allclose(z, calib.fu * calib.baseline / pred[v, u], rtol=1e-4)
        assert np.all(instance[v, u] == point_line)
        n_frames += 1
    err = np.concatenate(errors)
    assert n_frames >= 2 and len(err) > 500
    # Nearest resampling there and back lands on a neighbouring pixel of the same car at worst.
    # (A wrong offset or scale would be off by pixels everywhere.)
    assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.5


def test_predict_idisp_outputs(run: Run) -> None:
    frames = pq.read_table(run.dir["predict-idisp"] / "frames.parquet").to_pylist()
    split_ids = {f["image_id"] for s in ("train", "val") for f in frames_of_split(run.art["dataset"], s)}
    assert {f["image_id"] for f in frames} == split_ids
    instances = pq.read_table(run.dir["predict-idisp"] / "instances.parquet").to_pylist()
    for f in frames:
        with np.load(run.dir["predict-idisp"] / "predictions" / f"{f['image_id']}.npz") as z:
            disp, inst, pts, line = z["disparity"], z["instance"], z["points"], z["point_line"]
        assert len(pts) == f["points"] == int((disp > 0).sum()) and np.all((inst > 0) == (disp > 0))
        for r in (r for r in instances if r["image_id"] == f["image_id"] and r["status"] == "ok"):
            assert r["points"] == int((line == r["line"]).sum()) == int((inst == r["line"]).sum())


def test_bad_instances_get_a_status_not_a_crash(run: Run) -> None:
    from stages.predict_idisp import predict_frame

    image_id, table = next(iter(pseudo_gt_instances(run.art["render-pseudo-gt"]).items()))
    rows = table.rows()
    disparity, instance = load_pseudo_gt(run.art["render-pseudo-gt"], image_id)
    h, w = instance.shape
    good = rows[0]
    bad = [
        {**good, "line": 90, "roi_left_x1": float("nan")},
        {**good, "line": 91, "roi_left_x2": good["roi_left_x1"]},  # zero width
        {**good, "line": 92, "roi_right_x1": w + 10.0, "roi_right_x2": w + 50.0},  # outside the image
        {**good, "line": 93, "pixels": 0},  # nothing rendered
        {**good, "line": 94},  # boxes fine, but no pixel of the instance map carries line 94
    ]
    left, right = read_image(run.layout.image_2(image_id)), read_image(run.layout.image_3(image_id))
    samples, status = build_roi_set(left, right, disparity, instance, bad, 32, (-8, 8))
    got = {r["line"]: (r["status"], r["reason"]) for r in status}
    assert len(samples) == 0
    assert got[90][0] == "bad_box" and "non-finite" in got[90][1] and "left" in got[90][1]
    assert got[91][0] == "bad_box" and "zero or negative width" in got[91][1]
    assert got[92][0] == "bad_box" and "outside" in got[92][1] and "right" in got[92][1]
    assert got[93][0] == "empty_mask" and got[94][0] == "empty_mask"
    config, model = load_network(run.art["train-idisp"])
    pred, out_rows, points, _ = predict_frame(model, config, left, right, instance, bad,
                                              read_calib(run.layout.calib(image_id)), batch_size=4)
    assert {r["line"]: r["status"] for r in out_rows} == {90: "bad_box", 91: "bad_box", 92: "bad_box",
                                                         93: "empty_mask", 94: "empty_mask"}
    assert not (pred > 0).any() and len(points) == 0


@pytest.mark.parametrize("copies", [0, 2])
def test_a_frame_without_a_right_image_is_skipped_with_a_status(run: Run, copies: int) -> None:
    """A frame the dataset indexed without image_3 (a real root may lack one) gives its instances
    the status no_right_image; the other frames' samples are built as before, moved copies
    included (their draws depend on the frame, not on the frames read before it)."""
    from stages.train_idisp import roi_samples

    frames = frames_of_split(run.art["dataset"], "train")
    config = run.pipe.config["idispnet"]
    rng = (config.min_disp, config.max_disp)
    args = (run.art["dataset"], run.art["render-pseudo-gt"])
    jitter = dict(jitter=0.05, copies=copies) if copies else {}
    full, full_rows = roi_samples(*args, frames, config.roi_size, rng, 0.5, **jitter)
    gone = frames[0]["image_id"]
    cut = [dict(f, has_image_3=False) if f["image_id"] == gone else f for f in frames]
    part, rows = roi_samples(*args, cut, config.roi_size, rng, 0.5, **jitter)
    lost = [r for r in rows if r["image_id"] == gone]
    assert lost and all(r["status"] == "no_right_image" and "image_3" in r["reason"] for r in lost)
    assert [r for r in rows if r["image_id"] != gone] == [r for r in full_rows if r["image_id"] != gone]
    assert len(part) == len(full) - sum(1 for r in full_rows if r["image_id"] == gone and r["status"] == "ok")


def test_corrupt_checkpoint_is_a_clear_error(run: Run, tmp_path: Path) -> None:
    from networks.training import CheckpointError

    copy = Artifact("train-idisp", run.art["train-idisp"].version, tmp_path, run.pipe.outputs_of)
    shutil.copytree(run.dir["train-idisp"], copy.root)
    ckpt = next((copy.root / "checkpoints").glob("step_*.pt"))
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=str(ckpt)):
        load_network(copy)


def test_full_frame_baseline_targets_and_predictions(run: Run) -> None:
    from kitti.formats import read_velodyne
    from kitti.geometry import lidar_disparity
    from stages.train_fullframe import lidar_frames

    p = run.pipe.config["train_fullframe"]
    frames = frames_of_split(run.art["dataset"], "train")
    data, rows = lidar_frames(run.art["dataset"], frames, p.lidar_min_depth)
    assert len(data) == len(frames) == sum(r["status"] == "ok" for r in rows)
    for k, f in enumerate(frames):
        calib = read_calib(run.layout.calib(f["image_id"]))
        pts = calib.velo_to_rect(read_velodyne(run.layout.velodyne(f["image_id"]))[:, :3])
        expect = lidar_disparity(pts, calib, f["height"], f["width"], p.lidar_min_depth)
        np.testing.assert_allclose(data.dense(k).numpy(), expect, rtol=1e-6)
        assert np.array_equal(data.left[k].numpy().transpose(1, 2, 0), read_image(run.layout.image_2(f["image_id"])))
    summary = run.manifest("train-fullframe")["summary"]
    assert summary["steps"] == p.steps and summary["train_frames"] == len(frames)
    predicted = pq.read_table(run.dir["predict-fullframe"] / "frames.parquet").to_pylist()
    assert len(predicted) == len(frames_of_split(run.art["dataset"], "all"))
    for r in predicted:
        disp = load_disparity(run.art["predict-fullframe"], r["image_id"])
        assert disp.shape == (r["height"], r["width"]) and np.all(disp >= 0)
    # The map is the trained network's output on the whole frame, to the PNG's 1/256 px.
    from networks.instance_data import image_tensor
    from networks.tasks import predict_full_frame

    _, model = load_network(run.art["train-fullframe"])
    image_id = predicted[0]["image_id"]
    with torch.no_grad():
        expect = predict_full_frame(model, image_tensor(read_image(run.layout.image_2(image_id))).to(torch.uint8),
                                    image_tensor(read_image(run.layout.image_3(image_id))).to(torch.uint8), "cpu")[0]
    np.testing.assert_allclose(load_disparity(run.art["predict-fullframe"], image_id), expect.clamp(min=0).numpy(),
                               atol=0.5 / 256 + 1e-4)


def _checkpoints(store: Path) -> list[Path]:
    return sorted(store.glob("train-idisp/.partial-*/checkpoints/step_*.pt"))


@pytest.mark.slow
def test_kill_9_during_training_resumes_to_the_planned_steps(store_copy: Path, run: Run, tmp_path: Path) -> None:
    store = tmp_path / "artifacts"
    shutil.copytree(store_copy, store, symlinks=True)
    # 40 steps: the kill lands right after the first checkpoint (step 10), 30 steps before the end
    args = ["--set", "train_idisp.steps=40", "--set", "training.checkpoint_every=10",
            "--set", "training.log_every=10", "--set", "train_idisp.val_every=0"]
    cli = str(Path(sys.executable).parent / "disprcnn")
    cmd = [cli, "train-idisp", "--profile", "tiny", "--artifacts", str(store), *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not _checkpoints(store) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = _checkpoints(store)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert left, "no checkpoint was written before the kill"
    pipe = tiny_pipeline(store, tuple(a for a in args if a != "--set"))
    run_to(pipe, "train-idisp")  # the rerun, in this process
    out = pipe.store.version_dir("train-idisp", pipe.resolve("train-idisp").version)
    summary = json.loads((out / "manifest.json").read_text())["summary"]
    assert summary["steps"] == 40 and 10 <= summary["resumed_from"] < 40
    log = pq.read_table(out / "log.parquet").to_pylist()
    assert [r["step"] for r in log] == list(range(10, 41, 10))


@pytest.mark.slow
def test_torchrun_two_processes_trains_the_tiny_profile(idisp_torchrun) -> None:
    """The stage under ``torchrun`` with 2 ranks (the session's run, ``conftest.idisp_torchrun``)."""
    art = idisp_torchrun.artifact("train-idisp")
    steps = idisp_torchrun.config["train_idisp"].steps
    assert [c.name for c in art.folder("checkpoints").glob("step_*.pt")] == [f"step_{steps:07d}.pt"]
    assert art.summary["steps"] == steps
    assert not (art.root / "payload.pt").exists()
    log = pq.read_table(art.root / "log.parquet").to_pylist()
    assert log[-1]["step"] == steps and np.isfinite(log[-1]["loss"])


def test_weights_and_predictions_do_not_depend_on_the_thread_count_of_the_run(run: Run, dag_copy: Path) -> None:
    """The bytes of a version do not depend on how it was scheduled: train-idisp trained again in a
    process with one torch thread (the session ran it with torch's default) gives the same tensors,
    and predict-idisp run in this process (not in 2 workers of one thread each) the same files."""
    from networks.training import latest_checkpoint_in, load_checkpoint

    before = torch.get_num_threads()
    pipe = tiny_pipeline(dag_copy)
    for stage in ("train-idisp", "predict-idisp"):
        shutil.rmtree(dag_copy / stage)
    try:
        torch.set_num_threads(1)
        assert [r.status for r in pipe.run("train-idisp", RunOptions(quiet=True))][-1] == "published"
        torch.set_num_threads(2)
        assert pipe.run("predict-idisp", RunOptions(workers=1, quiet=True))[-1].status == "published"
    finally:
        torch.set_num_threads(before)
    assert pipe.resolve("train-idisp").version == run.art["train-idisp"].version
    old = load_checkpoint(latest_checkpoint_in(run.art["train-idisp"].folder("checkpoints")))["model"]
    new = load_checkpoint(latest_checkpoint_in(pipe.artifact("train-idisp").folder("checkpoints")))["model"]
    assert old.keys() == new.keys() and all(torch.equal(old[k], new[k]) for k in old)
    a, b = run.art["predict-idisp"], pipe.artifact("predict-idisp")
    assert a.items("predictions") == b.items("predictions")
    for image_id in a.items("predictions"):
        assert a.path("predictions", image_id).read_bytes() == b.path("predictions", image_id).read_bytes()
