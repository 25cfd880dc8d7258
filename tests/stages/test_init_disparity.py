"""init-disparity on the tiny synthetic world (SGBM + left-right check against the exact GT), from a
folder of maps with bad files in it, and on real KITTI frames that have no right image."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_pipeline

from kitti.formats import read_image, read_png_uint16, write_disparity_png, write_image, write_png_uint16
from pipeline.catalog import Artifact
from pipeline.runner import Pipeline, RunOptions
from readers.outputs import kitti_root, load_disparity


def run_stage(store: Path, *overrides: str) -> tuple[Pipeline, Artifact]:
    pipe = tiny_pipeline(store, overrides)
    result = pipe.run("init-disparity", RunOptions(quiet=True))[-1]
    assert result.status in ("published", "up to date"), result.message
    return pipe, pipe.artifact("init-disparity")


def frames_of(out: Artifact) -> dict[str, dict]:
    return {r["image_id"]: r for r in out.rows("frames")}


def synth_root(out: Artifact) -> Path:
    """The KITTI root behind a published init-disparity version (through its dataset input)."""
    return kitti_root(out.input("dataset"))


def gt_of(root: Path, image_id: str) -> tuple[np.ndarray, np.ndarray]:
    gt = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
    return gt, read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")


@pytest.fixture(scope="module")
def sgbm_runs(store_copy: Path) -> dict[str, Artifact]:
    return {"lr": run_stage(store_copy)[1], "plain": run_stage(store_copy, "init_disparity.lr_check=false")[1]}


def test_every_frame_gets_a_map_close_to_the_gt_on_the_background(sgbm_runs: dict[str, Artifact]) -> None:
    out = sgbm_runs["lr"]
    root = synth_root(out)
    frames = frames_of(out)
    assert len(frames) == 5 and all(r["status"] == "ok" and r["error"] == "" for r in frames.values())
    errors, region = [], 0
    for image_id, row in frames.items():
        disp = load_disparity(out, image_id)
        image = read_image(root / "training" / "image_2" / f"{image_id}.png")
        assert disp.dtype == np.float32 and disp.shape == image.shape[:2] == (row["height"], row["width"])
        assert row["density"] == pytest.approx((disp > 0).mean())
        gt, inst = gt_of(root, image_id)
        bg = (inst == 0) & (gt > 0)
        valid = bg & (disp > 0)
        errors.append(np.abs(disp[valid] - gt[valid]))
        region += int(bg.sum())
    err = np.concatenate(errors)
    # Measured on the tiny set: background EPE 0.41 px, density 0.84 of the GT background pixels.
    assert err.mean() < 0.6 and np.median(err) < 0.4
    assert len(err) / region > 0.75
    summary = out.manifest["summary"]
    assert summary["frames"] == summary["frames_ok"] == 5 and summary["source"] == "sgbm"
    assert summary["density_mean"] == pytest.approx(np.mean([r["density"] for r in frames.values()]))
    assert summary["seconds_per_frame"] > 0


def test_left_right_check_rejects_some_pixels_and_lowers_the_error(sgbm_runs: dict[str, Artifact]) -> None:
    lr, plain = sgbm_runs["lr"], sgbm_runs["plain"]
    assert lr != plain  # lr_check is part of the version
    root = synth_root(lr)
    lr_rows, plain_rows = frames_of(lr), frames_of(plain)
    kept_err, all_err = [], []
    for image_id in lr_rows:
        d_lr, d_plain = load_disparity(lr, image_id), load_disparity(plain, image_id)
        kept = d_lr > 0
        # The check only removes pixels: what it keeps is SGBM's value unchanged.
        assert (d_plain[kept] == d_lr[kept]).all()
        assert lr_rows[image_id]["density"] + lr_rows[image_id]["lr_rejected"] == \
            pytest.approx(plain_rows[image_id]["density"])
        assert plain_rows[image_id]["lr_rejected"] == 0.0
        gt, _ = gt_of(root, image_id)
        has_gt = gt > 0
        kept_err.append(np.abs(d_lr - gt)[kept & has_gt])
        all_err.append(np.abs(d_plain - gt)[(d_plain > 0) & has_gt])
    kept_e, all_e = np.concatenate(kept_err), np.concatenate(all_err)
    # Measured: 0.484 -> 0.455 px over all GT pixels, > 3 px outliers 0.92 % -> 0.65 %,
    # 2.2 % of the matched GT pixels rejected (car pixels alone: 1.39 -> 1.20 px).
    assert 0.005 < 1 - len(kept_e) / len(all_e) < 0.2
    assert kept_e.mean() < all_e.mean() - 0.01
    assert (kept_e > 3).mean() < 0.85 * (all_e > 3).mean()


def test_preview_stacks_the_image_over_its_disparity(sgbm_runs: dict[str, Artifact], tmp_path: Path) -> None:
    from disprcnn.inspect import write_preview

    out = sgbm_runs["lr"]
    png = write_preview(out, tmp_path / "p.png", item="000002")
    panel = read_image(png)
    image = read_image(synth_root(out) / "training" / "image_2" / "000002.png")
    h = image.shape[0]
    assert panel.shape == (2 * h, image.shape[1], 3)
    assert (panel[:h] == image).all()
    invalid = load_disparity(out, "000002") <= 0
    assert (panel[h:][invalid] == 0).all() and (panel[h:][~invalid] != 0).any(axis=-1).all()


def test_a_folder_of_maps_with_bad_files(sgbm_runs: dict[str, Artifact], store_copy: Path, tmp_path: Path) -> None:
    src = tmp_path / "maps"
    shutil.copytree(sgbm_runs["lr"].root / "disparity", src)
    (src / "000001.png").unlink()
    truncated = src / "000002.png"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    write_disparity_png(src / "000003.png", np.full((10, 20), 5.0))
    pipe, out = run_stage(store_copy, f"init_disparity.source={src}")
    rows = frames_of(out)
    assert {i: r["status"] for i, r in rows.items()} == \
        {"000000": "ok", "000001": "missing", "000002": "error", "000003": "error", "000004": "ok"}
    assert str(src / "000001.png") in rows["000001"]["error"]
    assert "000002.png" in rows["000002"]["error"] and "truncated" in rows["000002"]["error"]
    assert "000003.png" in rows["000003"]["error"] and "20x10 differs from image_2's 414x125" in rows["000003"]["error"]
    for image_id in ("000000", "000004"):
        copied = read_png_uint16(out.path("disparity", image_id))
        assert (copied == read_png_uint16(src / f"{image_id}.png")).all()
    assert not out.has("disparity", "000001")
    summary = pipe.store.manifest("init-disparity", pipe.resolve("init-disparity").version)["summary"]
    assert summary["source"] == "dir" and summary["frames_ok"] == 2 and summary["frames_error"] == 2
    assert summary["frames_missing"] == 1

    # The folder's content is part of the version: an edited map is a new version, the original the old one.
    before = tiny_pipeline(store_copy, (f"init_disparity.source={src}",)).resolve("init-disparity").version
    original = (src / "000004.png").read_bytes()
    edited = read_png_uint16(src / "000004.png")
    edited[0, -1] += 1
    write_png_uint16(src / "000004.png", edited)
    after = tiny_pipeline(store_copy, (f"init_disparity.source={src}",)).resolve("init-disparity").version
    (src / "000004.png").write_bytes(original)
    reverted = tiny_pipeline(store_copy, (f"init_disparity.source={src}",)).resolve("init-disparity").version
    assert before != after and reverted == before


def test_missing_source_folder_is_a_config_error(store_copy: Path, tmp_path: Path) -> None:
    from pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="init_disparity.source .* is not a directory"):
        tiny_pipeline(store_copy, (f"init_disparity.source={tmp_path / 'nope'}",)).resolve("init-disparity")


def test_real_frames_without_a_right_image_or_a_calib(kitti_fixtures: Path, tmp_path: Path) -> None:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    (root / "training" / "calib" / "000004.txt").unlink()  # a dataset error, but SGBM never reads calib
    pipe, out = run_stage(tmp_path / "artifacts", f"dataset.root={root}")
    assert {r["image_id"]: r["status"] for r in pipe.artifact("dataset").rows("frames")}["000004"] == "error"
    rows = frames_of(out)
    assert rows and all(r["status"] == "missing" and "image_3" in r["error"] for r in rows.values())
    assert out.items("disparity") == []


def _real_root_with_pairs(fixtures: Path, root: Path, frames: int = 2) -> list[str]:
    """The real fixture frames, each given a right view (its left image moved 6 px: SGBM finds a
    plane at disparity 6), trimmed to ``frames`` frames to keep SGBM short."""
    shutil.copytree(fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    ids = sorted(p.stem for p in (root / "training" / "image_2").glob("*.png"))
    for image_id in ids[frames:]:
        for folder, ext in (("image_2", "png"), ("calib", "txt"), ("label_2", "txt"), ("velodyne", "bin")):
            (root / "training" / folder / f"{image_id}.{ext}").unlink(missing_ok=True)
    (root / "training" / "image_3").mkdir()
    for image_id in ids[:frames]:
        left = read_image(root / "training" / "image_2" / f"{image_id}.png")
        write_image(root / "training" / "image_3" / f"{image_id}.png", np.roll(left, -6, axis=1))
    return ids[:frames]


def test_a_label_or_calib_edit_keeps_the_maps_an_image_edit_does_not(kitti_fixtures: Path, tmp_path: Path) -> None:
    """init-disparity reads only the images of a real root: its version follows their content,
    while the dataset and every stage that reads labels (fit-shapes) get new versions."""
    root = tmp_path / "kitti"
    first, second = _real_root_with_pairs(kitti_fixtures, root)
    store = tmp_path / "artifacts"

    def versions() -> dict[str, str]:
        pipe = tiny_pipeline(store, (f"dataset.root={root}",))
        return {name: pipe.resolve(name).version for name in ("dataset", "init-disparity", "fit-shapes")}

    pipe, out = run_stage(store, f"dataset.root={root}")
    assert [r["status"] for r in frames_of(out).values()] == ["ok", "ok"]
    assert out.manifest["read_parts"] == {"dataset": ["images"]}
    assert set(pipe.artifact("dataset").manifest["parts"]) >= {"images", "calib", "labels", "velodyne"}
    before = versions()

    label = root / "training" / "label_2" / f"{first}.txt"
    label.write_text(label.read_text() + "DontCare -1 -1 -10 0.0 0.0 10.0 10.0 -1 -1 -1 -1000 -1000 -1000 -10\n")
    after_label = versions()
    assert after_label["dataset"] != before["dataset"] and after_label["fit-shapes"] != before["fit-shapes"]
    assert after_label["init-disparity"] == before["init-disparity"]
    pipe = tiny_pipeline(store, (f"dataset.root={root}",))
    assert [r.status for r in pipe.run("init-disparity", RunOptions(quiet=True))] == ["published", "up to date"]

    # A malformed label makes the frame a dataset error; its map, made from the images, stays.
    label.write_text("Car 0.00 0 oops\n")
    pipe = tiny_pipeline(store, (f"dataset.root={root}",))
    assert pipe.resolve("init-disparity").version == before["init-disparity"]
    pipe.run("dataset", RunOptions(quiet=True))
    dataset_rows = {r["image_id"]: r for r in pipe.artifact("dataset").rows("frames")}
    assert dataset_rows[first]["status"] == "error" and f"{first}.txt" in dataset_rows[first]["error"]
    assert frames_of(pipe.artifact("init-disparity"))[first]["status"] == "ok"

    calib = root / "training" / "calib" / f"{second}.txt"
    calib.write_text(calib.read_text().replace("P2:", "P2: ", 1))
    after_calib = versions()
    assert after_calib["init-disparity"] == before["init-disparity"] and after_calib["dataset"] != after_label["dataset"]

    right = root / "training" / "image_3" / f"{second}.png"
    write_image(right, np.roll(read_image(right), -2, axis=1)[:-2])  # other pixels, other size
    assert versions()["init-disparity"] != before["init-disparity"]
