"""render-pseudo-gt on the tiny synthetic world: maps and boxes against independent recomputations
(marching cubes -> rect frame -> P3; a brute-force ray cast for depth), the quality table against
the exact GT, and the preview."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import tiny_pipeline

from kitti.formats import read_calib
from kitti.geometry import Boxes3D
from pipeline.runner import RunOptions
from readers.outputs import kitti_root, load_instances, load_points
from shape_prior.pca import ShapeBasis
from shape_prior.surface import field_mesh
from stages.render_pseudo_gt import STAGE

RENDERED = ("ok", "mean_shape", "no_points")  # with render_mean_shapes = true (the tiny profile)


SCALED = ("shape_basis.canonical_size=true", "fit_shapes.box_normalise=true")
SHIFTED = ("fit_shapes.shift_rounds=2", "fit_shapes.shift_sigma=[0.0,0.1,0.3]")  # shapes moved in their boxes


def box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to the box [lo, hi]: outside, to the nearest point of the box; inside, minus
    the distance to the nearest face."""
    outside = np.linalg.norm(p - np.clip(p, lo, hi), axis=-1)
    inside = np.minimum(p - lo, hi - p).min(axis=-1)
    return np.where(outside > 0, outside, -inside)


class Run:
    def __init__(self, store: Path, variant: str, *overrides: str) -> None:
        self.pipe = tiny_pipeline(store, (f"pseudo_gt.variant={variant}", *overrides))
        result = self.pipe.run("render-pseudo-gt", RunOptions(quiet=True))[-1]
        assert result.status in ("published", "up to date"), result.message
        self.out = result.path
        self.manifest = json.loads((self.out / "manifest.json").read_text())
        v = self.pipe.resolve
        self.root = kitti_root(self.pipe.artifact("dataset"))
        self.fit_dir = self.pipe.artifact("fit-shapes")
        self.basis = ShapeBasis.load(self.pipe.store.version_dir("shape-basis", v("shape-basis").version)
                                     / "shape_basis.npz")
        self.frames = pq.read_table(self.out / "frames.parquet").to_pylist()
        self.instances = pq.read_table(self.out / "instances.parquet").to_pylist()
        dataset_frames = pq.read_table(self.pipe.store.version_dir("dataset", v("dataset").version)
                                       / "frames.parquet").to_pylist()
        self.size = {f["image_id"]: (f["height"], f["width"]) for f in dataset_frames}
        self.fits = load_instances(self.fit_dir)

    def maps(self, image_id: str) -> tuple[np.ndarray, np.ndarray]:
        with np.load(self.out / "pseudo_gt" / f"{image_id}.npz") as z:
            return z["disparity"], z["instance"]

    def meshes(self, image_id: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Line -> the rendered instance's mesh in the rect frame, rebuilt from the fit table
        (each row's z: the fit, or for a mean-shape row the prior mean fit-shapes gave it), moved
        by the row's shift: the box seen from the shape at -shift, the mesh at +shift."""
        params = self.pipe.config["render_pseudo_gt"]
        out = {}
        for r in self.fits:
            if r["image_id"] != image_id or r["status"] not in RENDERED:
                continue
            s, shift = np.asarray(r["shape_scale"]), np.asarray(r["shift"])
            field = self.basis.field(np.asarray(r["z"], float))
            if params.clip_to_box:
                m = params.clip_margin * s
                lo = np.array([-r["l"] * s[0] / 2, -r["h"] * s[1], -r["w"] * s[2] / 2]) - m - shift * s
                hi = np.array([r["l"] * s[0] / 2, 0.0, r["w"] * s[2] / 2]) + m - shift * s
                field = np.maximum(field, box_distance(self.basis.grid.centres(), lo, hi))
            v, f = field_mesh(field, self.basis.grid)
            v = v / s + shift  # the fit's basis frame back to the car's own box
            box = Boxes3D.from_rows([r])
            out[r["line"]] = (box.object_to_rect(v, 0), f)
        return out


def test_shifted_shapes_sit_where_their_fit_put_them(runs: dict[str, Run]) -> None:
    """The convention both stages share, checked independently: a fit's l_pc is its shape's field
    (scipy's interpolation of the basis) at its points moved by -shift, and the rendered uncut
    mesh of the moved cars lies closer to their points at +shift than it would at -shift."""
    from scipy.interpolate import RegularGridInterpolator

    from shape_prior.tsdf import unsigned_distance

    run = runs["shifted"]
    grid = run.basis.grid
    axes = tuple(grid.axis_centres(a) for a in range(3))
    gains = []
    for r in run.fits:
        if r["status"] != "ok":
            continue
        pts = load_points(run.fit_dir, r["image_id"])[r["line"]].astype(np.float64)
        shift = np.asarray(r["shift"])
        field = run.basis.field(np.asarray(r["z"], float))
        phi = RegularGridInterpolator(axes, field / grid.voxel_size, method="linear", bounds_error=False,
                                      fill_value=None)(pts - shift)
        assert float(np.mean(phi**2)) == pytest.approx(r["l_pc"], rel=1e-4, abs=1e-8)
        if np.abs(shift).max() > 0.005:
            u, f = field_mesh(field, grid)
            gains.append(np.mean(unsigned_distance(pts, u - shift, f)) - np.mean(unsigned_distance(pts, u + shift, f)))
    # The synthetic labels are exact, so the shifts are small: on average, not car by car.
    assert len(gains) >= 3 and np.mean(gains) > 0, gains


def test_box_normalised_shapes_fill_their_own_boxes(runs: dict[str, Run]) -> None:
    """A canonical basis's shapes fill its reference box, so a box-normalised fit, scaled back,
    spans the car's own labelled box (to about a voxel of the reference grid per axis), whatever
    the car's size; the metric default leaves the size to the basis (shape_scale all ones)."""
    run = runs["scaled"]
    assert run.basis.canonical
    ok = [r for r in run.fits if r["status"] == "ok"]
    assert len(ok) >= 10
    for r in ok:
        v, _ = field_mesh(run.basis.field(np.asarray(r["z"])), run.basis.grid)
        v = v / np.asarray(r["shape_scale"])
        extent = np.array([-v[:, 1].min(), np.ptp(v[:, 2]), np.ptp(v[:, 0])])
        np.testing.assert_allclose(extent, [r["h"], r["w"], r["l"]], atol=0.12)
    assert all(r["shape_scale"] == [1.0, 1.0, 1.0] for r in runs["vob"].fits)


@pytest.mark.parametrize("name", ["vob", "shifted"])
def test_shapes_are_cut_to_their_boxes_and_measured_uncut(runs: dict[str, Run], name: str) -> None:
    """clip_to_box (the profile's default): every rendered vertex lies in its GT box plus the
    margin, while vertices_inside_box is the share of the *uncut* fitted shape's vertices inside
    the box (the L_dim ablation's measure), which is below 1 for some car, so the cut did work."""
    from stages.render_pseudo_gt import instance_mesh

    run = runs[name]
    params = run.pipe.config["render_pseudo_gt"]
    assert params.clip_to_box
    rows = {(i["image_id"], i["line"]): i for i in run.instances}
    shares = []
    for r in run.fits:
        if r["status"] not in RENDERED:
            continue
        v, f, _ = instance_mesh(run.basis, r, params)  # the stage's mesh, object frame
        m, tol = params.clip_margin, 1e-6
        assert np.all(np.abs(v[:, 0]) <= r["l"] / 2 + m + tol) and np.all(np.abs(v[:, 2]) <= r["w"] / 2 + m + tol)
        assert np.all(v[:, 1] >= -r["h"] - m - tol) and np.all(v[:, 1] <= m + tol)
        # ... and the rendered rect-frame mesh the maps tests check is that mesh.
        box = Boxes3D.from_rows([r])
        np.testing.assert_allclose(box.object_to_rect(v, 0), run.meshes(r["image_id"])[r["line"]][0], atol=1e-9)
        u, _ = field_mesh(run.basis.field(np.asarray(r["z"], float)), run.basis.grid)
        u = u + np.asarray(r["shift"])  # the shape where the fit put it in its box
        inside = (np.abs(u[:, 0]) <= r["l"] / 2) & (np.abs(u[:, 2]) <= r["w"] / 2) & (u[:, 1] >= -r["h"]) & (u[:, 1] <= 0)
        assert rows[(r["image_id"], r["line"])]["vertices_inside_box"] == pytest.approx(inside.mean(), abs=1e-12)
        shares.append(inside.mean())
    # Some uncut shape pokes out of its box, so the bounds above held because of the cut.
    assert len(shares) >= 10 and min(shares) < 0.999
    moved = [abs(r["shift"][0]) for r in run.fits if r["status"] == "ok"]
    assert (max(moved) > 0.01) == (name == "shifted")  # the shifted run did move shapes


@pytest.fixture(scope="module")
def runs(store_copy: Path) -> dict[str, Run]:
    runs = {v: Run(store_copy, v) for v in ("vob", "pob")}
    runs["scaled"] = Run(store_copy, "vob", *SCALED)  # canonical basis, box-normalised fits
    runs["shifted"] = Run(store_copy, "vob", *SHIFTED)
    return runs


@pytest.mark.parametrize("name", ["vob", "scaled", "shifted"])
def test_maps_masks_and_boxes_of_every_frame(runs: dict[str, Run], name: str) -> None:
    run = runs[name]
    assert len(run.frames) == 5 and all(f["status"] == "ok" for f in run.frames)
    by_frame: dict[str, list[dict]] = {}
    for i in run.instances:
        by_frame.setdefault(i["image_id"], []).append(i)
    n_checked = 0
    for frame in run.frames:
        image_id = frame["image_id"]
        height, width = run.size[image_id]
        disparity, instance = run.maps(image_id)
        assert disparity.dtype == np.float32 and instance.dtype == np.uint16
        assert disparity.shape == instance.shape == (height, width)
        assert np.all(np.isfinite(disparity))
        assert np.array_equal(disparity > 0, instance > 0)
        fitted = {r["line"]: r for r in run.fits if r["image_id"] == image_id}
        rendered = {ln for ln, r in fitted.items() if r["status"] in RENDERED}
        rows = {i["line"]: i for i in by_frame.get(image_id, [])}
        assert set(rows) == rendered and frame["instances_rendered"] == len(rendered)
        ids = set(np.unique(instance).tolist()) - {0}
        assert ids <= rendered
        assert frame["object_pixels"] == int((instance > 0).sum())
        calib = read_calib(run.root / "training" / "calib" / f"{image_id}.txt")
        meshes = run.meshes(image_id)
        min_depth = run.pipe.config["render_pseudo_gt"].min_depth
        for line, row in rows.items():
            assert row["fit_status"] == fitted[line]["status"]
            vs, us = np.nonzero(instance == line)
            assert row["pixels"] == len(us)
            left = [row[k] for k in ("left_x1", "left_y1", "left_x2", "left_y2")]
            if len(us):
                assert left == [us.min(), vs.min(), us.max(), vs.max()]
                assert row["mean_disparity"] == pytest.approx(float(disparity[vs, us].mean()), rel=1e-6)
            else:
                assert np.all(np.isnan(left))
            # The right box: the mesh through P3, in front of the near plane, clipped to the image.
            v, _ = meshes[line]
            v = v[v[:, 2] > min_depth]

            def projected(P: np.ndarray, only_seen: bool = False) -> list[float]:
                uvw = np.c_[v, np.ones(len(v))] @ P.T
                if only_seen:  # the vertices camera 2 sees inside its image
                    u2, v2 = (uvw2 := np.c_[v, np.ones(len(v))] @ calib.P2.T)[:, 0] / uvw2[:, 2], uvw2[:, 1] / uvw2[:, 2]
                    uvw = uvw[(u2 >= -0.5) & (u2 <= width - 0.5) & (v2 >= -0.5) & (v2 <= height - 0.5)]
                u, w = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
                return [u.min(), w.min(), u.max(), w.max()]

            def clipped(box: list[float]) -> list[float]:
                return [max(0.0, box[0]), max(0.0, box[1]), min(width - 1.0, box[2]), min(height - 1.0, box[3])]

            expect = clipped(projected(calib.P3))
            right = [row[k] for k in ("right_x1", "right_y1", "right_x2", "right_y2")]
            np.testing.assert_allclose(right, expect, rtol=1e-9, atol=1e-6)
            # The RoI pair: the in-view vertices through P2 and P3, unclipped.
            roi_left = [row[k] for k in ("roi_left_x1", "roi_left_y1", "roi_left_x2", "roi_left_y2")]
            roi_right = [row[k] for k in ("roi_right_x1", "roi_right_y1", "roi_right_x2", "roi_right_y2")]
            np.testing.assert_allclose(roi_left, projected(calib.P2, True), rtol=1e-9, atol=1e-6)
            np.testing.assert_allclose(roi_right, projected(calib.P3, True), rtol=1e-9, atol=1e-6)
            assert -0.5 <= roi_left[0] and roi_left[2] <= width - 0.5
            if len(us):  # the visible mask lies within the whole shape's projection (pixel centres)
                assert roi_left[0] - 1 <= left[0] and left[2] <= roi_left[2] + 1
            # The right box is the left one shifted by about the disparity (same rows, cars in view).
            if len(us) and 0 < left[0] and left[2] < width - 1 and 0 < expect[0]:
                assert abs((left[0] - right[0]) - row["mean_disparity"]) < 0.5 * (left[2] - left[0])
            n_checked += 1
    assert n_checked >= 10


@pytest.mark.parametrize("name", ["vob", "scaled"])
def test_depth_matches_a_brute_force_ray_cast(runs: dict[str, Run], name: str) -> None:
    from synthetic.render import ReferenceRayCaster
    from synthetic.scene import Scene

    run = runs[name]
    frame = max(run.frames, key=lambda f: (f["instances_rendered"], f["object_pixels"]))
    image_id = frame["image_id"]
    assert frame["instances_rendered"] >= 2  # occlusion between instances can show up
    disparity, instance = run.maps(image_id)
    calib = read_calib(run.root / "training" / "calib" / f"{image_id}.txt")
    meshes = run.meshes(image_id)
    parts = [(v, f, 0, line) for line, (v, f) in meshes.items()]
    scene = Scene.from_parts(parts, car_colors=np.zeros((max(meshes) + 1, 3)))
    # Object pixels away from silhouettes (their 3x3 neighbourhood is one instance), where a
    # float32 (Embree) and a float64 caster must agree on which surface is hit.
    pad = np.pad(instance, 1)
    same = np.ones(instance.shape, bool)
    for dv in (0, 1, 2):
        for du in (0, 1, 2):
            same &= pad[dv:dv + instance.shape[0], du:du + instance.shape[1]] == instance
    vs, us = np.nonzero((instance > 0) & same)
    # Up to 100 pixels of each instance (the nearest car would otherwise take most of them).
    rng = np.random.default_rng(0)
    ids = instance[vs, us]
    pick = np.concatenate([rng.permutation(np.flatnonzero(ids == i))[:100] for i in np.unique(ids)])
    assert len(pick) >= 200 and len(np.unique(ids[pick])) >= 3
    vs, us = vs[pick], us[pick]
    # Rays through pixel centres from camera 2's centre C (P2 [C; 1] = 0).
    m = calib.P2[:, :3]
    centre = -np.linalg.solve(m, calib.P2[:, 3])
    dirs = np.linalg.solve(m, np.stack([us, vs, np.ones(len(us))]).astype(float)).T
    dirs *= np.sign(np.linalg.det(m))
    hits = ReferenceRayCaster(scene, chunk=64).cast(centre, dirs)
    assert np.all(hits.mask), "every object pixel's ray hits a rendered mesh"
    depth = hits.point[:, 2]
    assert np.array_equal(scene.face_object[hits.face], instance[vs, us].astype(scene.face_object.dtype))
    expect = calib.fu * calib.baseline / depth
    np.testing.assert_allclose(disparity[vs, us], expect, rtol=0, atol=1e-4)
    # And nothing is hit where the map is empty (a sample of background pixels in the meshes' boxes).
    bv, bu = np.nonzero(instance == 0)
    pick = np.random.default_rng(1).choice(len(bu), size=min(300, len(bu)), replace=False)
    bdirs = np.linalg.solve(m, np.stack([bu[pick], bv[pick], np.ones(len(pick))]).astype(float)).T
    bdirs *= np.sign(np.linalg.det(m))
    bg = ReferenceRayCaster(scene, chunk=64).cast(centre, bdirs)
    near_edge = ~same[bv[pick], bu[pick]]
    assert not np.any(bg.mask & ~near_edge)


def test_quality_table_against_the_exact_gt(runs: dict[str, Run]) -> None:
    for name, run in runs.items():
        variant = "vob" if name in ("scaled", "shifted") else name
        summary = run.manifest["summary"]
        assert summary["variant"] == variant
        assert summary["frames"] == 5 and summary["instances"] == len(run.instances)
        quality = summary["quality_vs_exact_gt"]
        expected = {"frames", "instance", "full_frame", "mask_iou"}
        if variant == "pob":
            expected |= {"sgbm_instance", "sgbm_full_frame"}
        assert set(quality) == expected | {"all_cars", "occluded_by_objects"}
        cars = quality["all_cars"]
        # one entry per GT car with a mask: at most the matched instances, and a share in (0, 1]
        assert 1 <= cars["cars"] <= quality["mask_iou"]["instances"]
        assert 0 < cars["mask_precision_mean"] <= 1 and cars["mask_epe_mean"] >= 0
        assert quality["occluded_by_objects"]["cars"] <= cars["cars"]
        for name in expected - {"frames", "mask_iou"}:
            table = quality[name]
            assert {"pixel_epe", "object_epe", "d1", "density", "pixels", "valid_pixels"} <= set(table)
            assert table["pixels"] > 0 and 0 < table["density"] <= 1
            assert table["instances"] - table["instances_unmatched"] >= 1
        assert quality["frames"] == 5
        assert 0.5 < quality["mask_iou"]["mean_iou"] <= 1 and quality["mask_iou"]["instances"] >= 10
        # Shapes fitted to the points follow the cars closely: well under a pixel of disparity error.
        assert quality["instance"]["object_epe"] < 0.5
    pob = runs["pob"].manifest["summary"]["quality_vs_exact_gt"]
    # The point of pseudo-GT: fitted shapes beat the SGBM they were fitted to, on the same pixels.
    assert pob["instance"]["object_epe"] < pob["sgbm_instance"]["object_epe"]
    assert pob["instance"]["pixel_epe"] < pob["sgbm_instance"]["pixel_epe"]
    assert pob["instance"]["pixels"] == pob["sgbm_instance"]["pixels"]


def test_preview_writes_a_png(runs: dict[str, Run], tmp_path: Path) -> None:
    run = runs["vob"]
    png = tmp_path / "frame.png"
    STAGE.preview(run.pipe.artifact("render-pseudo-gt"), png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    item = run.frames[0]["image_id"]
    png2 = tmp_path / "item.png"
    STAGE.preview(run.pipe.artifact("render-pseudo-gt"), png2, item=item)
    assert png2.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_labelled_pedestrian_in_front_of_a_car_takes_its_pixels(kitti_fixtures: Path, store_copy: Path,
                                                                   tmp_path: Path) -> None:
    """A real frame (fixture 000003, one car at 13 m) given a Pedestrian label 3 m in front of the
    car on its line of sight: rendered with occluders, the car loses exactly the pixels it has in a
    render without them that the pedestrian now covers, and counts them; nothing is written where
    the pedestrian stands."""
    import shutil

    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    label = root / "training" / "label_2" / "000003.txt"
    car = label.read_text().splitlines()[0].split()
    x, y, z = (float(v) for v in car[11:14])
    k = (z - 3.0) / z
    label.write_text(label.read_text() + f"Pedestrian 0.00 0 0.0 0 0 10 10 1.75 0.60 0.80 {x * k:.2f} {y:.2f} "
                                         f"{z * k:.2f} 0.0\n")
    base = (f"dataset.root={root}", "pseudo_gt.variant=vob", "render_pseudo_gt.evidence_rule=false")
    runs = {}
    for name, extra in (("with", ()), ("without", ("render_pseudo_gt.occluder_classes=[]",))):
        pipe = tiny_pipeline(store_copy, (*base, *extra))
        result = pipe.run("render-pseudo-gt", RunOptions(quiet=True))[-1]
        assert result.status in ("published", "up to date"), result.message
        art = pipe.artifact("render-pseudo-gt")
        row = next(r for r in art.rows("instances") if r["image_id"] == "000003" and r["line"] == 1)
        frame = next(f for f in art.rows("frames") if f["image_id"] == "000003")
        with np.load(result.path / "pseudo_gt" / "000003.npz") as npz:
            runs[name] = (row, frame, npz["instance"].copy())
    (with_row, with_frame, with_map), (plain_row, plain_frame, plain_map) = runs["with"], runs["without"]
    assert with_frame["occluders"] == 1 and plain_frame["occluders"] == 0
    assert plain_row["pixels_hidden_by_objects"] == 0 and with_row["pixels_hidden_by_objects"] > 100
    assert with_row["pixels"] + with_row["pixels_hidden_by_objects"] == plain_row["pixels"]
    assert np.all(plain_map[with_map == 1] == 1)  # the car keeps no pixel it did not have
    # the pedestrian's pixels (the car's lost ones) are written as nothing, not as a car
    lost = (plain_map == 1) & (with_map != 1)
    assert lost.sum() == with_row["pixels_hidden_by_objects"] and np.all(with_map[lost] == 0)


def test_lidar_in_front_of_a_car_takes_its_pixels_out_of_the_mask(kitti_fixtures: Path, store_copy: Path,
                                                                   tmp_path: Path) -> None:
    """The second occlusion rule, vob: a dense patch of LiDAR points (an unlabelled board, 0.6 m
    square) added about 3 m in front of the fixture car on its line of sight. The car loses the mask
    pixels the patch's points cover, spread to evidence_support_px squares as the stage does, and
    no other (computed here from the points and the calibration alone); it counts them; the rest
    of its mask is unchanged."""
    import shutil

    from scipy import ndimage

    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    calib = read_calib(root / "training" / "calib" / "000003.txt")
    car = (root / "training" / "label_2" / "000003.txt").read_text().splitlines()[0].split()
    x, y, z = (float(v) for v in car[11:14])
    h = float(car[8])
    k = (z - 5.0) / z  # 5 m before the box centre, about 3 m before the car's near face
    centre = np.array([x * k, (y - h / 2) * k, z * k])
    a, b = np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.3, 0.3, 61))
    board = centre + np.stack([a.ravel(), b.ravel(), np.zeros(a.size)], axis=1)  # facing the camera
    velo_path = root / "training" / "velodyne" / "000003.bin"
    velo = np.fromfile(velo_path, np.float32).reshape(-1, 4)
    # rect -> velodyne: invert x_rect = R0 (Tr [x_velo; 1])
    tr = calib.Tr_velo_to_cam
    cam = np.linalg.solve(calib.R0_rect, board.T).T
    board_velo = np.linalg.solve(tr[:, :3], (cam - tr[:, 3]).T).T
    added = np.hstack([board_velo, np.full((len(board_velo), 1), 0.5)]).astype(np.float32)
    np.concatenate([velo, added]).tofile(velo_path)
    base = (f"dataset.root={root}", "pseudo_gt.variant=vob", "render_pseudo_gt.occluder_classes=[]")
    maps = {}
    for name, rule in (("with", "true"), ("without", "false")):
        pipe = tiny_pipeline(store_copy, (*base, f"render_pseudo_gt.evidence_rule={rule}"))
        result = pipe.run("render-pseudo-gt", RunOptions(quiet=True))[-1]
        assert result.status in ("published", "up to date"), result.message
        art = pipe.artifact("render-pseudo-gt")
        row = next(r for r in art.rows("instances") if r["image_id"] == "000003" and r["line"] == 1)
        with np.load(result.path / "pseudo_gt" / "000003.npz") as npz:
            maps[name] = (row, npz["instance"].copy())
    (with_row, with_map), (plain_row, plain_map) = maps["with"], maps["without"]
    support = pipe.config["render_pseudo_gt"].evidence_support_px
    uv, _ = calib.rect_to_img(board, 2)
    covered = np.zeros(plain_map.shape, bool)
    covered[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)] = True
    covered = ndimage.binary_dilation(covered, np.ones((support, support), bool))
    lost = (plain_map == 1) & (with_map != 1)
    expected = (plain_map == 1) & covered
    assert expected.sum() > 200
    assert plain_row["pixels_removed_by_evidence"] == 0
    assert with_row["pixels_removed_by_evidence"] == lost.sum() == plain_row["pixels"] - with_row["pixels"]
    assert np.all(with_map[lost] == 0) and not np.any(lost & ~expected)
    assert lost.sum() >= 0.95 * expected.sum()  # the opening trims at most the patch's rim
