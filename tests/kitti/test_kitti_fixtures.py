"""The data layer on real KITTI frames (disprcnn.fixtures.kitti_fixtures(), see their README)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from kitti.formats import (
    KittiFormatError,
    KittiLayout,
    read_calib,
    read_image,
    read_label,
    read_velodyne,
    write_calib,
)
from kitti.geometry import Boxes2D, Boxes3D

# The README's table: id -> ((width, height), LiDAR points, baseline, [(label line, points in box, z)]).
EXPECTED = {
    "000000": ((1224, 370), 115_384, 0.5373, []),
    "000001": ((1242, 375), 120_268, 0.5327, [(2, 9, 58.49)]),
    "000002": ((1242, 375), 126_891, 0.5327, [(2, 67, 34.38)]),
    "000003": ((1242, 375), 113_110, 0.5327, [(1, 680, 13.22)]),
    "000004": ((1242, 375), 115_976, 0.5327, [(1, 77, 38.26), (2, 26, 51.17)]),
    "000008": (
        (1242, 375),
        122_555,
        0.5327,
        [(1, 6237, 3.68), (2, 1940, 7.86), (3, 1041, 6.15), (4, 668, 14.44), (5, 53, 33.2), (6, 164, 19.96)],
    ),
}


@pytest.fixture(scope="module")
def layout(kitti_fixtures: Path) -> KittiLayout:
    return KittiLayout(kitti_fixtures)


@pytest.fixture(scope="module")
def frames(layout: KittiLayout) -> dict:
    """Everything parsed once per module (the LiDAR files are the slow part)."""
    out = {}
    for i in layout.ids():
        calib = read_calib(layout.calib(i))
        velo = read_velodyne(layout.velodyne(i))
        out[i] = dict(
            calib=calib,
            labels=read_label(layout.label_2(i)),
            velo=velo,
            rect=calib.velo_to_rect(velo[:, :3]),
            image=read_image(layout.image_2(i)),
        )
    return out


def cars(labels: list) -> tuple[list[int], list]:
    pairs = [(n, r) for n, r in enumerate(labels, start=1) if r.type == "Car"]
    return [n for n, _ in pairs], [r for _, r in pairs]


def test_ids(layout: KittiLayout) -> None:
    assert layout.ids() == sorted(EXPECTED)


@pytest.mark.parametrize("image_id", sorted(EXPECTED))
def test_frame_matches_readme(frames: dict, image_id: str) -> None:
    (w, h), n_points, baseline, car_rows = EXPECTED[image_id]
    f = frames[image_id]
    assert f["image"].shape == (h, w, 3) and f["image"].dtype == np.uint8
    assert f["velo"].shape == (n_points, 4) and f["velo"].dtype == np.float32
    assert round(f["calib"].baseline, 4) == baseline
    lines, records = cars(f["labels"])
    boxes = Boxes3D.from_labels(records)
    inside = boxes.points_in_boxes(f["rect"])
    got = [(n, int(inside[:, k].sum()), r.location[2]) for k, (n, r) in enumerate(zip(lines, records))]
    assert got == car_rows


def test_label_contents(frames: dict) -> None:
    types = [r.type for r in frames["000001"]["labels"]]
    assert types == ["Truck", "Car", "Cyclist"] + ["DontCare"] * 4
    assert frames["000000"]["labels"][0].type == "Pedestrian"
    assert [r.type for r in frames["000002"]["labels"]] == ["Misc", "Car"]
    assert all(r.score is None for f in frames.values() for r in f["labels"])


def test_image_is_rgb(layout: KittiLayout, frames: dict) -> None:
    bgr = cv2.imread(str(layout.image_2("000003")), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(frames["000003"]["image"], bgr[..., ::-1])


@pytest.mark.parametrize("image_id", sorted(EXPECTED))
def test_lidar_projects_into_image(frames: dict, image_id: str) -> None:
    f = frames[image_id]
    h, w = f["image"].shape[:2]
    uv, depth = f["calib"].rect_to_img(f["rect"])
    front = depth > 0.1
    in_columns = front & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1)
    in_image = in_columns & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    # The 64-beam LiDAR sees a bit above and well below the camera's vertical field: of the points in
    # front within the image's columns, most (about 70 %) land in the image; about 20k per frame.
    assert in_image.sum() / in_columns.sum() > 0.6
    assert 15_000 < in_image.sum() < 25_000
    lines, records = cars(f["labels"])
    if not records:
        return
    boxes3d = Boxes3D.from_labels(records)
    labelled = Boxes2D.from_labels(records)
    inside = boxes3d.points_in_boxes(f["rect"])
    for k in range(len(records)):
        sel = inside[:, k] & in_image
        assert sel.sum() > 0
        hits = labelled[k].contains_points(uv[sel], tol=3.0)[:, 0]
        assert hits.mean() > 0.99, f"{image_id} line {lines[k]}: in-box LiDAR outside its 2D box"
    # The projected 3D boxes, clipped to the image, agree with the annotated 2D boxes.
    projected = boxes3d.project(f["calib"], camera=2, image_size=(w, h))
    iou = np.diag(projected.iou(labelled))
    assert np.all(iou > 0.9), iou


@pytest.mark.parametrize("image_id", sorted(EXPECTED))
def test_calib_rewrite_is_exact(frames: dict, layout: KittiLayout, tmp_path: Path, image_id: str) -> None:
    calib = frames[image_id]["calib"]
    write_calib(tmp_path / "c.txt", calib)
    assert (tmp_path / "c.txt").read_text() == layout.calib(image_id).read_text().rstrip("\n") + "\n"
    back = read_calib(tmp_path / "c.txt")
    for name in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calib, name))
    velo = frames[image_id]["velo"][::50, :3].astype(np.float64)
    np.testing.assert_allclose(calib.rect_to_velo(calib.velo_to_rect(velo)), velo, atol=1e-9)


def test_truncated_fixture_png(layout: KittiLayout, tmp_path: Path) -> None:
    data = layout.image_2("000001").read_bytes()
    half = tmp_path / "000001.png"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(KittiFormatError) as exc:
        read_image(half)
    assert str(half) in str(exc.value) and "truncated" in str(exc.value)
