"""check-pseudo-gt: the pseudo-GT's depth against LiDAR, on the tiny synthetic world (pob: an
independent check; its simulated scans hit the exact surfaces) and on real KITTI frames (vob: a
fit residual), with a frame whose scan is missing."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_pipeline

from pipeline.runner import Pipeline, RunOptions
from readers.outputs import frames, load_instances, load_pseudo_gt


def test_every_fitted_car_is_checked_and_the_summary_pools_the_table(tiny_dag: Pipeline) -> None:
    check = tiny_dag.artifact("check-pseudo-gt")
    summary, rows = check.manifest["summary"], check.rows("cars")
    assert summary["variant"] == "pob" and summary["kind"].startswith("independent")
    fit, render = tiny_dag.artifact("fit-shapes"), tiny_dag.artifact("render-pseudo-gt")
    ok_frames = {f["image_id"] for f in frames(tiny_dag.artifact("dataset"), ok_only=True)}
    cars = {(r["image_id"], r["line"]) for r in load_instances(fit).rows() if r["type"] == "Car"
            and r["image_id"] in ok_frames}
    assert {(r["image_id"], r["line"]) for r in rows} == cars and summary["cars"] == len(cars)
    for r in rows:  # the mask the check read is the rendered one
        _, instance = load_pseudo_gt(render, r["image_id"])
        assert r["mask_pixels"] == int((instance == r["line"]).sum())
    ok = [r for r in rows if r["status"] == "ok"]
    assert ok and summary["cars_checked"] == len(ok)
    errors = np.array([r["median_abs_depth_error_m"] for r in ok])
    assert summary["median_of_car_medians_m"] == pytest.approx(np.median(errors), abs=1e-4)
    assert summary["share_within_0.1m"] == pytest.approx(np.mean(errors < 0.1), abs=1e-4)
    # the synthetic scans lie on the exact surfaces, which the stereo fit approximates to centimetres
    assert summary["median_of_car_medians_m"] < 0.25


def test_real_frames_with_vob_are_a_fit_residual_and_a_frame_without_a_scan_goes_on(
        kitti_fixtures: Path, store_copy: Path, tmp_path: Path) -> None:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    labels = sorted((root / "training" / "label_2").glob("*.txt"))
    no_scan = next(p.stem for p in labels if any(line.startswith("Car ") for line in p.read_text().splitlines()))
    (root / "training" / "velodyne" / f"{no_scan}.bin").unlink()
    store = tmp_path / "artifacts"
    shutil.copytree(store_copy, store, symlinks=True)
    pipe = tiny_pipeline(store, (f"dataset.root={root}", "pseudo_gt.variant=vob"))
    result = pipe.run("check-pseudo-gt", RunOptions(quiet=True))[-1]
    assert result.status == "published", result.message
    check = pipe.artifact("check-pseudo-gt")
    summary, rows = check.manifest["summary"], check.rows("cars")
    assert summary["kind"].startswith("fit residual")
    assert rows and all(r["status"] == "no_lidar" for r in rows if r["image_id"] == no_scan)
    assert any(r["image_id"] == no_scan for r in rows)
    checked = [r for r in rows if r["status"] == "ok"]
    assert checked and all(r["lidar_in_mask_and_box"] <= r["lidar_in_mask"] for r in checked)
    assert summary["by_status"]["no_lidar"] == sum(r["image_id"] == no_scan for r in rows)
