"""Benchmarks (``make bench``): speed and quality figures written as JSON artifacts, never timed tests."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np


def _synth_root(pipe) -> tuple[str, Path]:
    """The profile's synth-data version and directory, generated first when missing."""
    result = pipe.run("synth-data")[-1]
    return result.version, result.path


def synth_sgbm(pipe) -> dict:
    """OpenCV SGBM on the synthetic val pairs against the exact GT: background vs car pixels."""
    from pipeline.kitti import KittiLayout, read_image, read_label, read_png_uint16, read_split
    from pipeline.stereo import error_summary, sgbm_disparity

    version, root = _synth_root(pipe)
    layout = KittiLayout(root)
    ids = read_split(layout.split_file("val"))
    acc: dict[str, list] = {"background": [], "car": []}
    seconds = []
    for image_id in ids:
        left, right = read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id))
        gt = np.load(root / "training" / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
        inst = read_png_uint16(root / "training" / "instance_gt_2" / f"{image_id}.png")
        labels = read_label(layout.label_2(image_id))
        car_lines = np.array([0] + [1 if lab.type == "Car" else 0 for lab in labels], bool)
        t0 = time.perf_counter()
        pred = sgbm_disparity(left, right)
        seconds.append(time.perf_counter() - t0)
        for name, mask in (("background", inst == 0), ("car", car_lines[inst])):
            region = mask & (gt > 0)
            valid = region & (pred > 0)
            acc[name].append((np.abs(pred[valid] - gt[valid]), gt[valid], int(region.sum())))
    out: dict = {"synth_data_version": version, "frames": len(ids), "sgbm_seconds_per_frame": float(np.median(seconds))}
    for name, parts in acc.items():  # pooled over all pixels of the split, not averaged per frame
        err = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        gt = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
        out[name] = error_summary(err, gt, sum(p[2] for p in parts))
    return out


def synth_speed(pipe, n_frames: int = 6) -> dict:
    """Seconds per synthetic frame by phase (one process), on the profile's world settings."""
    from pipeline.synthetic import world as W
    from pipeline.synthetic.lidar import LidarSpec, scan
    from pipeline.synthetic.render import RayCaster, render_view

    params = pipe.config["synth_data"]
    spec = params.world()
    phases: dict[str, list[float]] = {k: [] for k in ("layout_and_meshes", "render_two_views", "lidar", "labels", "total")}
    for i in range(n_frames):
        t0 = time.perf_counter()
        rng = W.frame_rng(params.seed + 1000, i)
        calib = spec.calibration()
        layout = W.sample_layout(spec, rng)
        scene, cars = W.build_scene(layout, spec)
        caster = RayCaster(scene)
        t1 = time.perf_counter()
        left = render_view(scene, caster, calib.P2, spec.width, spec.height, rng=rng, view_name="left")
        render_view(scene, caster, calib.P3, spec.width, spec.height, rng=rng, view_name="right")
        t2 = time.perf_counter()
        scan(scene, caster, W.velo_to_rect_matrix(calib), LidarSpec(), rng)
        t3 = time.perf_counter()
        W.make_labels(layout, scene, cars, left.object_id, calib, spec)
        t4 = time.perf_counter()
        for k, v in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            phases[k].append(v)
    return {"frames": n_frames, "width": spec.width, "height": spec.height,
            "median_seconds": {k: float(np.median(v)) for k, v in phases.items()}}


def _library_meshes(pipe) -> tuple[str, list[tuple[np.ndarray, np.ndarray]]]:
    import trimesh

    from stages.cad_library import load_models

    result = pipe.run("cad-library")[-1]
    meshes = []
    for row in load_models(result.path):
        if row["status"] == "ok":
            m = trimesh.load(str(result.path / row["file"]), force="mesh", process=False)
            meshes.append((np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)))
    return result.version, meshes


def _sdf_of(args: tuple) -> float:
    from shape_prior.tsdf import mesh_sdf

    vertices, faces, grid = args
    t0 = time.perf_counter()
    mesh_sdf(vertices, faces, grid)
    return time.perf_counter() - t0


def tsdf(pipe, workers: int = 2) -> dict:
    """Meshes -> signed-distance volumes on the profile's grid: per phase in one process, then the
    whole library with a pool of ``workers`` processes (how the shape-basis stage runs it)."""
    import multiprocessing as mp

    from shape_prior.tsdf import inside_mask, mesh_sdf, unsigned_distance

    grid = pipe.config["shape_basis"].grid()
    version, meshes = _library_meshes(pipe)
    v0, f0 = meshes[0]
    t0 = time.perf_counter()
    mesh_sdf(v0, f0, grid)  # JIT compile (or load from numba's cache)
    warmup = time.perf_counter() - t0
    dist, sign = [], []
    points = grid.points()
    for v, f in meshes[: min(10, len(meshes))]:
        t0 = time.perf_counter()
        ud = unsigned_distance(points, v, f)
        t1 = time.perf_counter()
        inside_mask(v, f, grid, ud.reshape(grid.shape))
        t2 = time.perf_counter()
        dist.append(t1 - t0)
        sign.append(t2 - t1)
    ctx = mp.get_context("spawn")
    t0 = time.perf_counter()
    with ctx.Pool(workers) as pool:
        pool.map(_sdf_of, [(v, f, grid) for v, f in meshes[:workers]])  # warm the workers' JIT
        t1 = time.perf_counter()
        pool.map(_sdf_of, [(v, f, grid) for v, f in meshes], chunksize=4)
        t2 = time.perf_counter()
    return {
        "cad_library_version": version, "meshes": len(meshes), "grid_shape": list(grid.shape),
        "mean_faces": float(np.mean([len(f) for _, f in meshes])),
        "first_call_seconds": round(warmup, 3),
        "one_process": {"distance_seconds": round(float(np.median(dist)), 4),
                        "sign_seconds": round(float(np.median(sign)), 4),
                        "per_mesh_seconds": round(float(np.median(np.add(dist, sign))), 4)},
        "pool": {"workers": workers, "worker_start_seconds": round(t1 - t0, 2),
                 "library_seconds": round(t2 - t1, 2), "meshes_per_second": round(len(meshes) / (t2 - t1), 2)},
    }


def field_sampling(pipe, batch: int = 256, points: int = 1024, k: int = 5, repeats: int = 5) -> dict:
    """Batched trilinear sampling of K-component fields (the shape solver's inner loop), against
    the per-instance reference, on the profile's grid with random components."""
    from shape_prior.field import basis_at_points, reference_sample_field, sample_field, trilinear_stencil

    grid = pipe.config["shape_basis"].grid()
    rng = np.random.default_rng(0)
    mean = rng.normal(size=grid.size).astype(np.float32)
    comps = rng.normal(size=(k, grid.size)).astype(np.float32)
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    pts = lo + (hi - lo) * rng.random((batch, points, 3))
    z = rng.normal(size=(batch, k))

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    out: dict = {"instances": batch, "points_per_instance": points, "k": k, "grid_shape": list(grid.shape)}
    for name, dtype in (("float64", np.float64), ("float32", np.float32)):
        stencil = trilinear_stencil(grid, pts, dtype=dtype)
        out[name] = {
            "stencil_seconds": round(best(lambda: trilinear_stencil(grid, pts, dtype=dtype)), 4),
            "basis_at_points_seconds": round(best(lambda: basis_at_points(mean, comps, grid, pts, stencil=stencil, dtype=dtype)), 4),
            "sample_field_with_gradient_seconds": round(best(lambda: sample_field(mean, comps, z, grid, pts, dtype=dtype)), 4),
        }
    small = (8, 128)
    t_ref = best(lambda: reference_sample_field(mean, comps, z[: small[0]], grid, pts[: small[0], : small[1]]))
    t_fast = out["float64"]["sample_field_with_gradient_seconds"]
    out["reference_us_per_point"] = round(1e6 * t_ref / (small[0] * small[1]), 2)
    out["fast_us_per_point"] = round(1e6 * t_fast / (batch * points), 3)
    out["speedup"] = round(out["reference_us_per_point"] / out["fast_us_per_point"], 1)
    return out


BENCHMARKS: dict[str, Callable] = {"synth-sgbm": synth_sgbm, "synth-speed": synth_speed, "tsdf": tsdf,
                                   "field-sampling": field_sampling}
