"""synth-data on the tiny profile, checked against independent computations.

Each check recomputes something the generator also produced, by another route: label files parsed
by a plain whitespace parser, car depth by a brute-force ray-triangle intersection with the mesh
rebuilt from objects.parquet, LiDAR against the GT disparity, points in boxes against the car's surface.

The ``test_frame_*`` checks run on every frame of any published synth-data version when
``DISPRCNN_SYNTH_ROOT`` names its directory (e.g. the demo set:
``DISPRCNN_SYNTH_ROOT=artifacts/synth-data/<version> pytest tests/stages/test_synth_data.py -k frame``);
otherwise on the tiny profile's run.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import tiny_pipeline
from scipy.ndimage import binary_erosion, map_coordinates
from scipy.spatial import cKDTree
from testutil import REPO, tree_digest

from pipeline.runner import RunOptions


def plain_label_lines(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def plain_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            out[key.strip()] = np.array([float(v) for v in values.split()])
    return out


def first_hit_depth(origin: np.ndarray, dirs: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Brute-force Moller-Trumbore over every (ray, triangle) pair in float64: z of the nearest hit."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    p = np.cross(dirs[:, None, :], e2[None])  # (R, T, 3)
    det = np.einsum("rtk,tk->rt", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = origin - v0  # (T, 3)
        u = np.einsum("rtk,tk->rt", p, s) * inv
        q = np.cross(s, e1)  # (T, 3)
        v = np.einsum("rk,tk->rt", dirs, q) * inv
        t = np.einsum("tk,tk->t", e2, q)[None] * inv
    hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    t = np.where(hit, t, np.inf).min(axis=1)
    return origin[2] + t * dirs[:, 2]


def rotation_y(ry: float) -> np.ndarray:
    c, s = np.cos(ry), np.sin(ry)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def car_meshes(root: Path, image_id: str) -> dict[int, "object"]:
    """label line -> the car's mesh rebuilt from objects.parquet and placed in the rect frame."""
    from synthetic.cars import CarParams, build_car_mesh

    table = pq.read_table(root / "objects.parquet").to_pylist()
    out = {}
    for row in table:
        if row["image_id"] != image_id or row["label_type"] != "Car":
            continue
        params = CarParams(**{k[5:]: v for k, v in row.items() if k.startswith("mesh_")})
        mesh = build_car_mesh(params).mesh.copy()
        mesh.vertices = mesh.vertices @ rotation_y(row["rotation_y"]).T + np.array([row["x"], row["y"], row["z"]])
        out[row["label_line"]] = mesh
    return out


@pytest.fixture(scope="module")
def root(tiny_synth_root: Path) -> Path:
    chosen = os.environ.get("DISPRCNN_SYNTH_ROOT")
    return Path(chosen).resolve() if chosen else tiny_synth_root


def params_of(root: Path):
    """The synth_data params a published version was made with (from its manifest)."""
    import json

    from stages.synth_data import SynthDataParams

    return SynthDataParams(**json.loads((root / "manifest.json").read_text())["params"])


def ids_of(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "training" / "image_2").glob("*.png"))


def test_layout_splits_and_sizes(tiny_synth_root: Path, tiny_run) -> None:
    params = tiny_run.config["synth_data"]
    ids = ids_of(tiny_synth_root)
    assert len(ids) == params.n_train + params.n_val
    train = (tiny_synth_root / "ImageSets" / "train.txt").read_text().split()
    val = (tiny_synth_root / "ImageSets" / "val.txt").read_text().split()
    assert len(train) == params.n_train and len(val) == params.n_val and set(train) | set(val) == set(ids)
    for sub in ("image_3", "calib", "label_2", "velodyne", "disparity_gt_2", "disparity_gt_3",
                "instance_gt_2", "instance_gt_3"):
        assert len(list((tiny_synth_root / "training" / sub).iterdir())) == len(ids), sub
    import cv2

    img = cv2.imread(str(tiny_synth_root / "training" / "image_2" / f"{ids[0]}.png"), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(tiny_synth_root / "training" / "instance_gt_2" / f"{ids[0]}.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (params.height, params.width, 3) and img.dtype == np.uint8
    assert inst.shape == (params.height, params.width) and inst.dtype == np.uint16


def test_frame_files_read_back_by_a_plain_parser_equal_what_was_generated(root: Path) -> None:
    spec = params_of(root).world()
    calib = spec.calibration()
    objects = pq.read_table(root / "objects.parquet").to_pylist()
    for image_id in ids_of(root):
        cal = plain_calib(root / "training" / "calib" / f"{image_id}.txt")
        np.testing.assert_allclose(cal["P2"].reshape(3, 4), calib.P2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cal["P3"].reshape(3, 4), calib.P3, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cal["Tr_velo_to_cam"].reshape(3, 4), calib.Tr_velo_to_cam, atol=1e-12)
        baseline = (cal["P2"][3] - cal["P3"][3]) / cal["P2"][0]
        assert baseline == pytest.approx(spec.baseline, abs=1e-9)
        lines = plain_label_lines(root / "training" / "label_2" / f"{image_id}.txt")
        rows = sorted((o for o in objects if o["image_id"] == image_id), key=lambda o: o["label_line"])
        assert len(lines) == len(rows)
        for fields, row in zip(lines, rows):
            assert len(fields) == 15
            assert fields[0] == row["label_type"]
            if fields[0] != "Car":
                continue
            h, w, l, x, y, z, ry = map(float, fields[8:15])
            assert (h, w, l) == (row["mesh_height"], row["mesh_width"], row["mesh_length"])
            assert (x, y, z, ry) == (row["x"], row["y"], row["z"], row["rotation_y"])
            alpha = float(fields[3])
            expect = np.arctan2(np.sin(ry - np.arctan2(x, z)), np.cos(ry - np.arctan2(x, z)))
            assert abs(np.angle(np.exp(1j * (alpha - expect)))) <= 0.006  # 2-decimal rounding
            assert int(fields[2]) == row["occlusion"] and 0 <= float(fields[1]) <= 1
        velo = np.fromfile(root / "training" / "velodyne" / f"{image_id}.bin", dtype=np.float32).reshape(-1, 4)
        assert len(velo) > 1000 and np.isfinite(velo).all()
        assert ((velo[:, 3] >= 0) & (velo[:, 3] <= 1)).all()


def test_frame_cars_have_kitti_dimensions_and_disjoint_footprints(root: Path) -> None:
    objects = [o for o in pq.read_table(root / "objects.parquet").to_pylist() if o["label_type"] == "Car"]
    assert objects
    for o in objects:
        assert 3.2 <= o["mesh_length"] <= 5.5 and 1.4 <= o["mesh_width"] <= 2.0 and 1.3 <= o["mesh_height"] <= 2.0
    # Footprints as dense point sets in the ground plane: no point of one car lies inside another.
    u = np.linspace(-0.5, 0.5, 25)
    for image_id in ids_of(root):
        cars = [o for o in objects if o["image_id"] == image_id]
        for a in cars:
            gx, gz = np.meshgrid(u * a["mesh_length"], u * a["mesh_width"])
            c, s = np.cos(a["rotation_y"]), np.sin(a["rotation_y"])
            px, pz = gx * c + gz * s + a["x"], -gx * s + gz * c + a["z"]
            for b in cars:
                if b is a:
                    continue
                dx, dz = px - b["x"], pz - b["z"]
                cb, sb = np.cos(b["rotation_y"]), np.sin(b["rotation_y"])
                xo, zo = cb * dx - sb * dz, sb * dx + cb * dz
                inside = (np.abs(xo) <= b["mesh_length"] / 2) & (np.abs(zo) <= b["mesh_width"] / 2)
                assert not inside.any(), (image_id, a["label_line"], b["label_line"])


def test_frame_projected_3d_box_contains_2d_box(root: Path) -> None:
    from kitti.formats import read_calib, read_label
    from kitti.geometry import Boxes3D

    n_checked = 0
    for image_id in ids_of(root):
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        labels = [r for r in read_label(root / "training" / "label_2" / f"{image_id}.txt") if r.type == "Car"]
        if not labels:
            continue
        boxes = Boxes3D.from_labels(labels).project(calib, camera=2).array
        for rec, proj in zip(labels, boxes):
            x1, y1, x2, y2 = rec.bbox
            assert proj[0] - 1.0 <= x1 and proj[1] - 1.0 <= y1, (image_id, rec)
            assert x2 <= proj[2] + 1.0 and y2 <= proj[3] + 1.0, (image_id, rec)
            n_checked += 1
    assert n_checked >= 5


def test_frame_gt_disparity_is_fB_over_depth_of_an_independent_ray_cast(root: Path) -> None:
    from kitti.formats import read_calib, read_png_uint16

    n_pixels = 0
    for image_id in ids_of(root):
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        disp = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        K = calib.P2[:, :3]
        centre = -np.linalg.solve(K, calib.P2[:, 3])
        for line, mesh in car_meshes(root, image_id).items():
            interior = binary_erosion(inst == line, iterations=2)
            vs, us = np.nonzero(interior)
            if len(us) == 0:
                continue
            pick = np.linspace(0, len(us) - 1, min(len(us), 40)).astype(int)
            dirs = np.stack([us[pick], vs[pick], np.ones(len(pick))], 1) @ np.linalg.inv(K).T
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            depth = first_hit_depth(centre, dirs, mesh.vertices[mesh.faces])
            ok = np.isfinite(depth)
            expect = calib.fu * calib.baseline / depth[ok]
            got = disp[vs[pick][ok], us[pick][ok]]
            np.testing.assert_allclose(got, expect, rtol=0, atol=2e-3)
            n_pixels += int(ok.sum())
    assert n_pixels > 50


def test_gt_disparity_equals_fB_over_rendered_depth(tiny_run, tiny_synth_root: Path) -> None:
    from synthetic.world import generate_frame

    params = tiny_run.config["synth_data"]
    frame = generate_frame(params.world(), params.seed, 0)
    stored = np.load(tiny_synth_root / "training" / "disparity_gt_2" / "000000.npz")["disparity"]
    np.testing.assert_array_equal(stored, frame.disparity_2)  # generation is deterministic
    hit = frame.depth_2 > 0
    fb = params.focal * params.baseline
    np.testing.assert_allclose(stored[hit], fb / frame.depth_2[hit].astype(np.float64), rtol=0, atol=1e-4)
    assert (stored[~hit] == 0).all()
    hit3 = frame.depth_3 > 0
    stored3 = np.load(tiny_synth_root / "training" / "disparity_gt_3" / "000000.npz")["disparity"]
    np.testing.assert_allclose(stored3[hit3], fb / frame.depth_3[hit3].astype(np.float64), rtol=0, atol=1e-4)


def test_frame_lidar_agrees_with_rendered_depth(root: Path) -> None:
    from kitti.formats import read_calib, read_velodyne

    agree, total = 0, 0
    for image_id in ids_of(root):
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        disp = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"].astype(np.float64)
        pts = calib.velo_to_rect(read_velodyne(root / "training" / "velodyne" / f"{image_id}.bin")[:, :3])
        pts = pts[pts[:, 2] > 2.0]
        uv, depth = calib.rect_to_img(pts, camera=2)
        h, w = disp.shape
        inside = (uv[:, 0] >= 1) & (uv[:, 0] < w - 2) & (uv[:, 1] >= 1) & (uv[:, 1] < h - 2)
        uv, depth = uv[inside], depth[inside]
        u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        quad = np.stack([disp[v0, u0], disp[v0, u0 + 1], disp[v0 + 1, u0], disp[v0 + 1, u0 + 1]], 1)
        smooth = (quad.min(1) > 0) & (quad.max(1) - quad.min(1) < 0.5)  # no depth edge under the point
        interp = map_coordinates(disp, [uv[smooth, 1], uv[smooth, 0]], order=1)
        lidar_disp = calib.fu * calib.baseline / depth[smooth]
        noise = calib.fu * calib.baseline * 4 * 0.02 / depth[smooth] ** 2  # 4 sigma of 2 cm range noise
        agree += int((np.abs(interp - lidar_disp) <= noise + 0.05).sum())
        total += int(smooth.sum())
    assert total > 2000
    assert agree / total > 0.97, agree / total


def test_frame_lidar_points_in_a_labelled_box_lie_on_that_car_or_the_ground(root: Path) -> None:
    from kitti.formats import read_calib, read_label, read_velodyne
    from kitti.geometry import Boxes3D

    n_on_car = 0
    for image_id in ids_of(root):
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        labels = read_label(root / "training" / "label_2" / f"{image_id}.txt")
        pts = calib.velo_to_rect(read_velodyne(root / "training" / "velodyne" / f"{image_id}.bin")[:, :3])
        meshes = car_meshes(root, image_id)
        for line, rec in enumerate(labels, start=1):
            if rec.type != "Car":
                continue
            inside = Boxes3D.from_labels([rec]).points_in_boxes(pts)[:, 0]
            if not inside.any():
                continue
            samples = np.asarray(meshes[line].sample(60000, seed=1))  # ~2 cm apart on the surface
            dist, _ = cKDTree(samples).query(pts[inside])
            on_ground = np.abs(pts[inside, 1] - 1.65) < 0.08
            on_car = dist < 0.08 + 0.03  # 4 sigma of range noise + surface sampling spacing
            assert (on_car | on_ground).all(), (image_id, line, float(dist[~(on_car | on_ground)].min()))
            n_on_car += int(on_car.sum())
    assert n_on_car > 100


def test_frame_instance_maps_name_label_lines(root: Path) -> None:
    from kitti.formats import read_label, read_png_uint16

    for image_id in ids_of(root):
        labels = read_label(root / "training" / "label_2" / f"{image_id}.txt")
        for view in ("2", "3"):
            inst = read_png_uint16(root / "training" / f"instance_gt_{view}" / f"{image_id}.png")
            assert inst.max() <= len(labels)
        inst2 = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        for line, rec in enumerate(labels, start=1):
            vs, us = np.nonzero(inst2 == line)
            assert len(us) > 0, "every label line has visible pixels in image_2"
            assert (us.min(), vs.min(), us.max(), vs.max()) == tuple(int(v) for v in rec.bbox)
            if rec.type == "DontCare":
                assert vs.max() - vs.min() + 1 < 10


def test_resolution_of_versions_follows_the_seed(tmp_path: Path) -> None:
    a = tiny_pipeline(tmp_path)
    b = tiny_pipeline(tmp_path, ("synth_data.seed=7",))
    assert a.resolve("synth-data").version != b.resolve("synth-data").version
    assert a.resolve("dataset").version != b.resolve("dataset").version


@pytest.mark.slow
def test_kill_9_then_resume_equals_an_uninterrupted_run(tmp_path: Path) -> None:
    overrides = ("chunk_size.synth_data=1", "synth_data.n_train=4", "synth_data.n_val=1")
    clean = tiny_pipeline(tmp_path / "clean", overrides)
    clean.run("synth-data", RunOptions(quiet=True))
    version = clean.resolve("synth-data").version
    killed_root = tmp_path / "killed"
    cmd = [sys.executable, "-c", "from disprcnn.cli import main; main()", "synth-data", "--profile", "tiny",
           "--artifacts", str(killed_root)] + [a for o in overrides for a in ("--set", o)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = killed_root / "synth-data" / f".partial-{version}" / "_chunks"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if chunks.is_dir() and len(list(chunks.glob("*.json"))) >= 2:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    resumed = tiny_pipeline(killed_root, overrides)
    assert not resumed.store.is_complete("synth-data", version)
    assert resumed.run("synth-data", RunOptions(quiet=True))[0].status == "published"
    assert tree_digest(resumed.store.version_dir("synth-data", version)) == \
        tree_digest(clean.store.version_dir("synth-data", version))


def test_standalone_out_dir_equals_the_stage_output(tmp_path: Path, tiny_run, tiny_synth_root: Path) -> None:
    from click.testing import CliRunner

    from disprcnn.cli import main

    out = tmp_path / "standalone"
    result = CliRunner().invoke(main, ["synth-data", "--profile", "tiny", "--out", str(out), "--workers", "1",
                                       "--artifacts", str(tmp_path / "unused")])
    assert result.exit_code == 0, result.output
    assert "wrote 5 frames" in result.output
    assert tree_digest(out) == tree_digest(tiny_synth_root)


def test_sgbm_matches_background_well_and_cars_worse(tiny_synth_root: Path) -> None:
    from kitti.formats import read_image, read_label, read_png_uint16
    from kitti.stereo import sgbm_disparity

    errs = {"background": [], "car": []}
    for image_id in ids_of(tiny_synth_root):
        left = read_image(tiny_synth_root / "training" / "image_2" / f"{image_id}.png")
        right = read_image(tiny_synth_root / "training" / "image_3" / f"{image_id}.png")
        gt = np.load(tiny_synth_root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(tiny_synth_root / "training" / "instance_gt_2" / f"{image_id}.png")
        is_car = np.array([False] + [r.type == "Car" for r in read_label(tiny_synth_root / "training" / "label_2" / f"{image_id}.txt")])
        pred = sgbm_disparity(left, right, num_disparities=64)
        for name, mask in (("background", inst == 0), ("car", is_car[inst])):
            valid = mask & (gt > 0) & (pred > 0)
            errs[name].append(np.abs(pred[valid] - gt[valid]))
    bg, car = np.concatenate(errs["background"]), np.concatenate(errs["car"])
    assert np.median(bg) < 1.0
    assert car.mean() > 1.5 * bg.mean()


def test_frames_table_and_summary(tiny_run, tiny_synth_root: Path) -> None:
    m = tiny_run.store.manifest("synth-data", tiny_run.resolve("synth-data").version)
    assert m["items"]["by_status"] == {"ok": 5}
    assert m["summary"]["frames"] == 5 and m["summary"]["cars"] >= 5
    frames = pq.read_table(tiny_synth_root / "frames.parquet").to_pylist()
    assert [f["image_id"] for f in frames] == ids_of(tiny_synth_root)



def test_shards_publish_a_union_identical_to_the_unsharded_run(tmp_path: Path, tiny_run, tiny_synth_root: Path) -> None:
    sharded = tiny_pipeline(tmp_path)
    first = sharded.run("synth-data", RunOptions(shard=(1, 2), quiet=True))[-1]
    assert first.status == "incomplete"
    last = sharded.run("synth-data", RunOptions(shard=(0, 2), quiet=True))[-1]
    assert last.status == "published"
    assert tree_digest(last.path) == tree_digest(tiny_synth_root)


def test_inspect_png_draws_the_frame_with_its_boxes(tiny_run, tmp_path: Path) -> None:
    from disprcnn.inspect import write_preview
    from kitti.formats import read_image, read_label

    version = tiny_run.resolve("synth-data").version
    png = write_preview(tiny_run.artifact("synth-data"), tmp_path / "frame.png", item="000001")
    panel = read_image(png)
    root = tiny_run.store.version_dir("synth-data", version)
    image = read_image(root / "training" / "image_2" / "000001.png")
    h, w = image.shape[:2]
    assert panel.shape == (3 * h, w, 3)  # image with boxes, GT disparity, instance ids
    cars = [r for r in read_label(root / "training" / "label_2" / "000001.txt") if r.type == "Car"]
    drawn = np.any(panel[:h] != image, axis=2)
    for rec in cars:  # the 2D box outline changes pixels on the box's left edge
        x1, y1, x2, y2 = (int(round(v)) for v in rec.bbox)
        assert drawn[y1:y2 + 1, x1].mean() > 0.5


@pytest.mark.slow
def test_two_concurrent_shard_processes_publish_the_unsharded_result(tmp_path: Path, tiny_synth_root: Path) -> None:
    art = tmp_path / "artifacts"
    base = [sys.executable, "-c", "from disprcnn.cli import main; main()", "synth-data", "--profile", "tiny",
            "--artifacts", str(art)]
    procs = [subprocess.Popen(base + ["--shard", f"{i}/2"], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert sum("published" in o for o in outputs) == 1, outputs  # exactly one shard publishes
    version = tiny_pipeline(art).resolve("synth-data").version
    assert tree_digest(art / "synth-data" / version) == tree_digest(tiny_synth_root)


def test_frame_street_objects_fill_their_labelled_boxes(root: Path) -> None:
    """Every pixel the exact GT gives a pedestrian, cyclist, van or truck, back-projected with its
    exact disparity, lies inside that object's labelled 3D box (KITTI's convention: bottom
    centre, h w l, rotation about y); and the world has such objects at all."""
    from kitti.formats import read_calib, read_label, read_png_uint16

    kinds = set()
    for image_id in ids_of(root):
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        disp = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        for line, rec in enumerate(read_label(root / "training" / "label_2" / f"{image_id}.txt"), start=1):
            if rec.type in ("Car", "DontCare"):
                continue
            kinds.add(rec.type)
            vs, us = np.nonzero(inst == line)
            assert len(us), (image_id, line)
            depth = calib.fu * calib.baseline / disp[vs, us].astype(np.float64)
            pts = calib.img_to_rect(us, vs, depth, 2)
            local = (pts - np.array(rec.location)) @ rotation_y(rec.rotation_y)  # rect -> object frame
            h, w, l = rec.dimensions
            tol = 0.03  # labels carry 2 decimals; the disparity is float32
            assert np.all(np.abs(local[:, 0]) <= l / 2 + tol), (image_id, rec.type)
            assert np.all(np.abs(local[:, 2]) <= w / 2 + tol), (image_id, rec.type)
            assert np.all((local[:, 1] <= tol) & (local[:, 1] >= -h - tol)), (image_id, rec.type)
    assert kinds, "no pedestrian, cyclist, van or truck in any frame"


def test_frame_hidden_by_others_is_the_car_silhouette_a_non_car_shows(root: Path) -> None:
    """objects.parquet's hidden_by_others_2: of the car's own silhouette (its mesh alone, cast here
    by brute force), the pixels where the exact instance map shows a non-car object."""
    from kitti.formats import read_calib, read_png_uint16

    objects = pq.read_table(root / "objects.parquet").to_pylist()
    n_cars = 0
    for image_id in ids_of(root)[:2]:
        calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        rows = {o["label_line"]: o for o in objects if o["image_id"] == image_id}
        others = np.array([0] + [rows[i]["object_class"] != "Car" for i in range(1, len(rows) + 1)], bool)
        K = calib.P2[:, :3]
        centre = -np.linalg.solve(K, calib.P2[:, 3])
        for line, mesh in car_meshes(root, image_id).items():
            uv = mesh.vertices @ calib.P2[:, :3].T + calib.P2[:, 3]
            front = uv[:, 2] > 0.1
            uv = uv[front, :2] / uv[front, 2:]
            u0, v0 = np.floor(np.maximum(uv.min(0), 0)).astype(int)
            u1 = int(min(np.ceil(uv[:, 0].max()), inst.shape[1] - 1))
            v1 = int(min(np.ceil(uv[:, 1].max()), inst.shape[0] - 1))
            vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
            vv, uu = vv.ravel(), uu.ravel()
            dirs = np.stack([uu, vv, np.ones(len(uu))], 1) @ np.linalg.inv(K).T
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            tris = mesh.vertices[mesh.faces]
            seen = np.concatenate([np.isfinite(first_hit_depth(centre, dirs[i:i + 64], tris))
                                   for i in range(0, len(dirs), 64)])
            expect = int(others[inst[vv[seen], uu[seen]]].sum())
            got = rows[line]["hidden_by_others_2"]
            assert abs(got - expect) <= 2 + 0.02 * expect, (image_id, line, got, expect)
            n_cars += 1
    assert n_cars >= 3
