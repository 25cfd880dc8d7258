"""The dataset stage on real KITTI frames: indexing, and bad frames recorded rather than fatal."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from conftest import tiny_pipeline

from pipeline.runner import RunOptions
from pipeline.store import Store
from readers.outputs import kitti_root


@pytest.fixture()
def kitti_copy(kitti_fixtures: Path, tmp_path: Path) -> Path:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return root


def run_dataset(tmp_path: Path, root: Path):
    pipe = tiny_pipeline(tmp_path / "artifacts", (f"dataset.root={root}",))
    results = pipe.run("dataset", RunOptions(quiet=True))
    assert [r.stage for r in results] == ["dataset"]  # a real root needs no synth-data
    return pipe, pipe.artifact("dataset")


def test_real_root_is_indexed(kitti_copy: Path, tmp_path: Path) -> None:
    pipe, out = run_dataset(tmp_path, kitti_copy)
    frames = out.rows("frames")
    assert [f["image_id"] for f in frames] == ["000000", "000001", "000002", "000003", "000004", "000008"]
    assert all(f["status"] == "ok" for f in frames)
    assert frames[0]["width"] == 1224 and frames[0]["height"] == 370 and frames[1]["width"] == 1242
    assert frames[0]["n_lidar_points"] == 115384 and not frames[0]["has_image_3"]
    cars = [o for o in out.rows("objects") if o["type"] == "Car"]
    assert len(cars) == 1 + 1 + 1 + 2 + 6  # the fixture README's table
    assert kitti_root(out) == kitti_copy.resolve()
    m = pipe.store.manifest("dataset", pipe.resolve("dataset").version)
    assert m["summary"]["source"] == "kitti" and m["fingerprint"]


def test_bad_frames_get_an_error_row_naming_file_line_and_field(kitti_copy: Path, tmp_path: Path) -> None:
    t = kitti_copy / "training"
    png = t / "image_2" / "000002.png"
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])  # truncated PNG
    label = t / "label_2" / "000003.txt"
    lines = label.read_text().splitlines()
    fields = lines[0].split()
    fields[9] = "abc"  # width of the first object
    label.write_text("\n".join([" ".join(fields)] + lines[1:]) + "\n")
    (t / "calib" / "000004.txt").unlink()
    velo = t / "velodyne" / "000008.bin"
    velo.write_bytes(velo.read_bytes()[:-3])
    _, out = run_dataset(tmp_path, kitti_copy)
    rows = {f["image_id"]: f for f in out.rows("frames")}
    assert rows["000000"]["status"] == rows["000001"]["status"] == "ok"
    assert rows["000002"]["status"] == "error" and "000002.png" in rows["000002"]["error"]
    assert "truncat" in rows["000002"]["error"].lower() or "corrupt" in rows["000002"]["error"].lower()
    err = rows["000003"]["error"]
    assert "000003.txt:1:" in err and "dimensions" in err and "abc" in err
    assert "000004.txt" in rows["000004"]["error"]
    assert "000008.bin" in rows["000008"]["error"] and "16" in rows["000008"]["error"]


def test_an_empty_lidar_scan_is_a_frame_error_not_zero_points(kitti_copy: Path, tmp_path: Path) -> None:
    (kitti_copy / "training" / "velodyne" / "000001.bin").write_bytes(b"")
    _, out = run_dataset(tmp_path, kitti_copy)
    rows = {f["image_id"]: f for f in out.rows("frames")}
    assert rows["000001"]["status"] == "error"
    assert "000001.bin" in rows["000001"]["error"] and "empty scan (0 points)" in rows["000001"]["error"]
    assert rows["000000"]["status"] == "ok" and rows["000000"]["n_lidar_points"] > 0


def test_fingerprint_follows_label_edits(kitti_copy: Path, tmp_path: Path) -> None:
    before = tiny_pipeline(tmp_path / "a", (f"dataset.root={kitti_copy}",)).resolve("dataset").version
    label = kitti_copy / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))
    after = tiny_pipeline(tmp_path / "a", (f"dataset.root={kitti_copy}",)).resolve("dataset").version
    assert before != after


def test_missing_root_is_a_config_error(tmp_path: Path) -> None:
    from pipeline.config import ConfigError

    pipe = tiny_pipeline(tmp_path, (f"dataset.root={tmp_path / 'nope'}",))
    pipe.resolve("synth-data")  # stages that do not read the root still work
    with pytest.raises(ConfigError, match="is not a directory"):
        pipe.resolve("dataset")


def test_synthetic_dataset_indexes_synth_data(tiny_run) -> None:
    out = tiny_run.artifact("dataset")
    assert kitti_root(out) == tiny_run.store.version_dir("synth-data", tiny_run.resolve("synth-data").version)
    frames = out.rows("frames")
    assert len(frames) == 5 and all(f["status"] == "ok" and f["has_image_3"] for f in frames)
    splits = {f["split"] for f in frames}
    assert splits == {"train", "val"}


def test_preview_draws_a_real_frame(kitti_copy: Path, tmp_path: Path) -> None:
    from disprcnn.inspect import write_preview
    from kitti.formats import read_image

    pipe, out = run_dataset(tmp_path, kitti_copy)
    png = write_preview(out, tmp_path / "f.png")
    panel = read_image(png)
    image = read_image(kitti_copy / "training" / "image_2" / "000008.png")  # the frame with most cars
    assert panel.shape == image.shape and (panel != image).any()


def test_fingerprint_follows_symlinked_folders(kitti_copy: Path, tmp_path: Path) -> None:
    moved = tmp_path / "other_disk" / "image_2"
    moved.parent.mkdir()
    (kitti_copy / "training" / "image_2").rename(moved)
    (kitti_copy / "training" / "image_2").symlink_to(moved)
    before = tiny_pipeline(tmp_path / "a", (f"dataset.root={kitti_copy}",)).resolve("dataset").version
    (moved / "000003.png").unlink()
    after = tiny_pipeline(tmp_path / "a", (f"dataset.root={kitti_copy}",)).resolve("dataset").version
    assert before != after


def test_synthetic_root_resolves_through_a_symlinked_store(tiny_run, tmp_path: Path) -> None:
    link = tmp_path / "link"
    link.symlink_to(tiny_run.store.root)
    v = tiny_run.resolve("dataset").version
    root = kitti_root(Store(link).artifact("dataset", v, tiny_run.outputs_of))
    assert (root / "training" / "image_2" / "000000.png").is_file()
