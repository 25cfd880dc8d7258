"""Calibration frames, the disparity sign convention, and 3D/2D box geometry."""
from __future__ import annotations

import numpy as np
import pytest

from kitti.geometry import (
    Boxes2D,
    Boxes3D,
    Calibration,
    alpha_from_ry,
    rotation_y,
    ry_from_alpha,
    wrap_angle,
)

# KITTI object frame 000001's calibration (typed from the file), with its P[:,3] columns intact.
KITTI_P2 = [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884]
KITTI_P3 = [721.5377, 0, 609.5593, -339.5242, 0, 721.5377, 172.854, 2.199936, 0, 0, 1, 0.002729905]
KITTI_R0 = [0.9999239, 0.00983776, -0.007445048, -0.009869795, 0.9999421, -0.004278459,
            0.007402527, 0.004351614, 0.9999631]  # fmt: skip
KITTI_TR = [0.007533745, -0.9999714, -0.000616602, -0.004069766, 0.01480249, 0.0007280733, -0.9998902, -0.07631618,
            0.9998621, 0.00752379, 0.01480755, -0.2717806]  # fmt: skip


@pytest.fixture
def kitti_calib() -> Calibration:
    return Calibration(P2=KITTI_P2, P3=KITTI_P3, R0_rect=KITTI_R0, Tr_velo_to_cam=KITTI_TR)


@pytest.fixture
def ideal_calib() -> Calibration:
    return Calibration.from_stereo(fu=721.5377, cu=609.5593, cv=172.854, baseline=0.5327)


def random_points(rng: np.random.Generator, n: int = 500) -> np.ndarray:
    return np.stack([rng.uniform(-20, 20, n), rng.uniform(-2, 3, n), rng.uniform(2, 80, n)], axis=1)


# ---- calibration --------------------------------------------------------------------------------


def test_intrinsics_and_baseline(kitti_calib: Calibration) -> None:
    c = kitti_calib
    assert (c.fu, c.fv, c.cu, c.cv) == (721.5377, 721.5377, 609.5593, 172.854)
    assert round(c.baseline, 4) == 0.5327
    np.testing.assert_array_equal(c.camera_matrix(3), np.array(KITTI_P3).reshape(3, 4)[:, :3])


@pytest.mark.parametrize("camera", [2, 3])
def test_rect_img_round_trip(kitti_calib: Calibration, camera: int) -> None:
    pts = random_points(np.random.default_rng(camera))
    uv, depth = kitti_calib.rect_to_img(pts, camera)
    np.testing.assert_array_equal(depth, pts[:, 2])
    back = kitti_calib.img_to_rect(uv[:, 0], uv[:, 1], depth, camera)
    np.testing.assert_allclose(back, pts, rtol=0, atol=1e-9)


def test_rect_to_img_uses_full_projection(kitti_calib: Calibration) -> None:
    pts = random_points(np.random.default_rng(3), 20)
    P3 = np.array(KITTI_P3).reshape(3, 4)
    h = np.hstack([pts, np.ones((20, 1))]) @ P3.T
    uv, _ = kitti_calib.rect_to_img(pts, camera=3)
    np.testing.assert_allclose(uv, h[:, :2] / h[:, 2:], rtol=1e-12)


def test_disparity_sign_convention_is_pinned(ideal_calib: Calibration, kitti_calib: Calibration) -> None:
    pts = random_points(np.random.default_rng(7))
    for calib, rtol in ((ideal_calib, 1e-12), (kitti_calib, 2e-3)):
        u2 = calib.rect_to_img(pts, 2)[0][:, 0]
        u3 = calib.rect_to_img(pts, 3)[0][:, 0]
        disp = u2 - u3  # left minus right: positive
        assert np.all(disp > 0)
        np.testing.assert_allclose(disp, calib.fu * calib.baseline / pts[:, 2], rtol=rtol)
        np.testing.assert_allclose(calib.disparity_to_depth(disp), pts[:, 2], rtol=rtol)


def test_disparity_depth_invalid_and_shapes(ideal_calib: Calibration) -> None:
    c = ideal_calib
    d = np.array([[10.0, 0.0], [-3.0, np.nan]])
    z = c.disparity_to_depth(d)
    assert z.shape == (2, 2)
    assert z[0, 0] == pytest.approx(c.fu * c.baseline / 10.0)
    assert np.all(z.ravel()[1:] == 0)
    np.testing.assert_array_equal(c.depth_to_disparity(np.array([0.0, -1.0, np.nan])), 0.0)
    assert float(c.depth_to_disparity(c.disparity_to_depth(37.5))) == pytest.approx(37.5)
    img = np.random.default_rng(0).uniform(1, 90, (4, 5, 6))
    np.testing.assert_allclose(c.depth_to_disparity(c.disparity_to_depth(img)), img)


def test_camera_centres(kitti_calib: Calibration) -> None:
    for cam in (2, 3):
        centre = kitti_calib.camera_center(cam)
        P = kitti_calib.projection(cam)
        np.testing.assert_allclose(P @ np.append(centre, 1.0), 0.0, atol=1e-9)
    dx = kitti_calib.camera_center(3)[0] - kitti_calib.camera_center(2)[0]
    # Not exactly the baseline: KITTI's P2 and P3 differ slightly in P[2,3] too.
    assert dx == pytest.approx(kitti_calib.baseline, abs=1e-4)


def test_velo_rect_round_trip(kitti_calib: Calibration) -> None:
    velo = np.random.default_rng(1).uniform(-50, 50, (300, 3))
    rect = kitti_calib.velo_to_rect(velo)
    # LiDAR x forward is camera z forward, LiDAR y left is camera -x.
    assert np.corrcoef(velo[:, 0], rect[:, 2])[0, 1] > 0.999
    assert np.corrcoef(velo[:, 1], -rect[:, 0])[0, 1] > 0.999
    np.testing.assert_allclose(kitti_calib.rect_to_velo(rect), velo, atol=1e-9)


def test_calibration_validation() -> None:
    good = dict(P2=KITTI_P2, P3=KITTI_P3, R0_rect=KITTI_R0, Tr_velo_to_cam=KITTI_TR)
    with pytest.raises(ValueError, match="P2.*shape"):
        Calibration(**{**good, "P2": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="R0_rect.*NaN"):
        Calibration(**{**good, "R0_rect": [np.nan] * 9})
    with pytest.raises(ValueError, match="baseline"):
        Calibration(**{**good, "P2": KITTI_P3, "P3": KITTI_P2})
    with pytest.raises(ValueError, match="intrinsics"):
        p3 = list(KITTI_P3)
        p3[0] = 700.0
        Calibration(**{**good, "P3": p3})
    with pytest.raises(ValueError, match="no P0"):
        Calibration(**good).projection(0)  # P0 absent
    c = Calibration(**good)
    with pytest.raises(ValueError):
        c.P2[0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        c.velo_to_rect(np.zeros((4, 4)))


# ---- angles -------------------------------------------------------------------------------------


def test_alpha_ry() -> None:
    # KITTI 000001 line 2: alpha 1.85, ry 1.57 at x=-16.53, z=58.49.
    assert float(alpha_from_ry(1.57, -16.53, 58.49)) == pytest.approx(1.85, abs=0.005)
    rng = np.random.default_rng(2)
    ry, x, z = rng.uniform(-np.pi, np.pi, 100), rng.uniform(-20, 20, 100), rng.uniform(-5, 60, 100)
    a = alpha_from_ry(ry, x, z)
    assert np.all((a >= -np.pi) & (a < np.pi))
    np.testing.assert_allclose(wrap_angle(ry_from_alpha(a, x, z) - ry), 0.0, atol=1e-12)


# ---- 3D boxes -----------------------------------------------------------------------------------


def random_boxes(rng: np.random.Generator, n: int = 6) -> Boxes3D:
    loc = np.stack([rng.uniform(-10, 10, n), rng.uniform(0, 2, n), rng.uniform(5, 40, n)], axis=1)
    dims = np.stack([rng.uniform(1.2, 2, n), rng.uniform(1.4, 2, n), rng.uniform(3, 5, n)], axis=1)
    return Boxes3D(np.hstack([loc, dims, rng.uniform(-np.pi, np.pi, (n, 1))]))


def test_corners_brute_force() -> None:
    boxes = random_boxes(np.random.default_rng(4))
    got = boxes.corners()
    assert got.shape == (len(boxes), 8, 3)
    for i, (x, y, z, h, w, l, ry) in enumerate(boxes.array):
        R = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
        # Docstring order: bottom 0 front-left, 1 front-right, 2 rear-right, 3 rear-left; top 4..7 above.
        bottom = [(l / 2, 0, w / 2), (l / 2, 0, -w / 2), (-l / 2, 0, -w / 2), (-l / 2, 0, w / 2)]
        obj = np.array(bottom + [(px, -h, pz) for px, _, pz in bottom])
        np.testing.assert_allclose(got[i], obj @ R.T + [x, y, z], atol=1e-12)


def test_corner_semantics_at_ry_zero() -> None:
    c = Boxes3D([[1.0, 2.0, 10.0, 1.5, 1.8, 4.0, 0.0]]).corners()[0]
    np.testing.assert_allclose(c[0], [3.0, 2.0, 10.9])  # front (+x) left (+z, far side) bottom
    np.testing.assert_allclose(c[4], [3.0, 0.5, 10.9])  # top is up, i.e. smaller y
    np.testing.assert_allclose(c.mean(axis=0), [1.0, 1.25, 10.0])


def test_object_frame_round_trip_and_formula() -> None:
    boxes = random_boxes(np.random.default_rng(5))
    pts = random_points(np.random.default_rng(6), 50)
    for i in range(len(boxes)):
        obj = boxes.rect_to_object(pts, i)
        ry = boxes.ry[i]
        d = pts - boxes.location[i]
        np.testing.assert_allclose(obj[:, 0], np.cos(ry) * d[:, 0] - np.sin(ry) * d[:, 2])
        np.testing.assert_allclose(obj[:, 2], np.sin(ry) * d[:, 0] + np.cos(ry) * d[:, 2])
        np.testing.assert_allclose(obj, d @ rotation_y(ry), atol=1e-12)
        np.testing.assert_allclose(boxes.object_to_rect(obj, i), pts, atol=1e-12)


@pytest.mark.parametrize("enlarge", [0.0, 0.3])
def test_points_in_boxes_brute_force(enlarge: float) -> None:
    rng = np.random.default_rng(8)
    boxes = random_boxes(rng, 4)
    # Points scattered around each box so that both outcomes occur often.
    pts = np.concatenate([b[:3] + rng.uniform(-2.5, 2.5, (400, 3)) for b in boxes.array])
    got = boxes.points_in_boxes(pts, enlarge=enlarge)
    assert got.shape == (len(pts), len(boxes)) and got.dtype == bool
    for n, (x, y, z, h, w, l, ry) in enumerate(boxes.array):
        for m, p in enumerate(pts):
            q = rotation_y(ry).T @ (p - [x, y, z])
            e = enlarge
            want = abs(q[0]) <= l / 2 + e and abs(q[2]) <= w / 2 + e and -h - e <= q[1] <= e
            assert got[m, n] == want
    assert 50 < got.any(axis=1).sum() < len(pts) - 50


def test_points_in_boxes_boundary_is_inclusive() -> None:
    boxes = Boxes3D([[0.0, 1.0, 10.0, 2.0, 1.0, 4.0, 0.0]])
    pts = np.array([[2.0, 1.0, 10.5], [2.0 + 1e-9, 1.0, 10.0], [0.0, -1.0, 10.0], [0.0, -1.0 - 1e-9, 10.0]])
    np.testing.assert_array_equal(boxes.points_in_boxes(pts)[:, 0], [True, False, True, False])


def test_boxes3d_validation_indexing_and_empty() -> None:
    boxes = random_boxes(np.random.default_rng(9), 5)
    sub = boxes[boxes.array[:, 2] > 20]
    assert isinstance(sub, Boxes3D) and len(sub) == int((boxes.array[:, 2] > 20).sum())
    assert len(boxes[0]) == 1 and boxes.tensor is boxes.array
    empty = Boxes3D(np.zeros((0, 7)))
    assert empty.corners().shape == (0, 8, 3)
    assert empty.points_in_boxes(np.zeros((3, 3))).shape == (3, 0)
    assert len(empty.project(Calibration.from_stereo(700, 600, 180, 0.5))) == 0
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        Boxes3D(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="> 0"):
        Boxes3D([[0, 0, 10, 1.5, -1.0, 4, 0]])
    with pytest.raises(ValueError, match="finite"):
        Boxes3D([[0, 0, np.inf, 1.5, 1.0, 4, 0]])


def test_project_box_in_front(kitti_calib: Calibration) -> None:
    boxes = random_boxes(np.random.default_rng(10))
    for cam in (2, 3):
        got = boxes.project(kitti_calib, camera=cam)
        uv, _ = kitti_calib.rect_to_img(boxes.corners().reshape(-1, 3), cam)
        uv = uv.reshape(len(boxes), 8, 2)
        want = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
        np.testing.assert_allclose(got.array, want, rtol=1e-12)
        assert got.valid.all()


def test_project_box_straddling_camera_plane(ideal_calib: Calibration) -> None:
    # A long box (l = 8 m along z at ry = -pi/2) from z = -3 to z = 5, beside the camera.
    boxes = Boxes3D([[2.5, 1.5, 1.0, 1.5, 1.8, 8.0, -np.pi / 2]])
    assert boxes.corners()[0, :, 2].min() < 0 < boxes.corners()[0, :, 2].max()
    assert np.all(np.isfinite(boxes.project(ideal_calib, near=0.1).array))
    got = boxes.project(ideal_calib, near=1.0).array[0]
    # Brute force: dense samples of every edge, kept where z >= 1 (where sampling is accurate), projected.
    c = boxes.corners()[0]
    t = np.linspace(0, 1, 20001)[:, None]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    samples = np.concatenate([c[a] + t * (c[b] - c[a]) for a, b in edges])
    samples = samples[samples[:, 2] >= 1.0]
    uv, _ = ideal_calib.rect_to_img(samples)
    want = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    np.testing.assert_allclose(got, want, rtol=1e-3)
    clipped = boxes.project(ideal_calib, image_size=(1242, 375)).array[0]
    assert clipped[2] == 1241.0 and clipped[0] >= 0  # runs off the right edge


def test_project_box_behind_camera(ideal_calib: Calibration) -> None:
    boxes = Boxes3D([[0.0, 1.5, -10.0, 1.5, 1.8, 4.0, 0.3], [0.0, 1.5, 20.0, 1.5, 1.8, 4.0, 0.3]])
    out = boxes.project(ideal_calib, image_size=(1242, 375))
    np.testing.assert_array_equal(out.valid, [False, True])
    assert np.all(np.isnan(out.array[0]))
    assert out.area()[0] == 0 and out.area()[1] > 0


# ---- 2D boxes -----------------------------------------------------------------------------------


def test_boxes2d_area_iou_clip_contains() -> None:
    a = Boxes2D([[0, 0, 10, 10], [5, 5, 15, 15], [np.nan] * 4])
    b = Boxes2D([[0, 0, 10, 10], [10, 10, 20, 20], [2, 2, 4, 4]])
    np.testing.assert_allclose(a.area(), [100, 100, 0])
    iou = a.iou(b)
    assert iou.shape == (3, 3)
    np.testing.assert_allclose(iou[0], [1.0, 0.0, 0.04])
    np.testing.assert_allclose(iou[1, 0], 25 / 175)
    np.testing.assert_allclose(iou[2], 0.0)
    c = Boxes2D([[-5, -3, 1300, 400]]).clip(1242, 375)
    np.testing.assert_array_equal(c.array, [[0, 0, 1241, 374]])
    cont = a.contains(b)
    np.testing.assert_array_equal(cont[0], [True, False, True])
    assert not cont[2].any()
    assert a.contains(Boxes2D([[0, 0, 10.5, 10]]), tol=0.5)[0, 0]
    np.testing.assert_array_equal(b[0].contains_points([[5, 5], [11, 5]])[:, 0], [True, False])
    assert isinstance(a[a.valid], Boxes2D) and len(a[a.valid]) == 2
    assert Boxes2D(np.zeros((0, 4))).iou(b).shape == (0, 3)


def test_boxes2d_validation() -> None:
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        Boxes2D([[1, 2, 3]])
    with pytest.raises(ValueError, match="x2 >= x1"):
        Boxes2D([[10, 0, 5, 5]])
    with pytest.raises(ValueError, match="finite"):
        Boxes2D([[0, 0, np.nan, 5]])


def test_axis_shuffle_and_object_box_test() -> None:
    from kitti.geometry import hwl_to_xyz, in_object_box, xyz_to_hwl

    assert hwl_to_xyz((1.5, 1.6, 3.9)).tolist() == [3.9, 1.5, 1.6]
    assert xyz_to_hwl(hwl_to_xyz((1.5, 1.6, 3.9))).tolist() == [1.5, 1.6, 3.9]
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 1, size=(2000, 3))
    h, w, l = 1.5, 1.6, 3.9
    # Brute force by the faces: x in [-l/2, l/2], y in [-h, 0] (y down), z in [-w/2, w/2].
    expect = [(-l / 2 <= x <= l / 2) and (-h <= y <= 0) and (-w / 2 <= z <= w / 2) for x, y, z in pts]
    assert in_object_box(pts, (h, w, l)).tolist() == expect
    grown = [(-l / 2 - 0.2 <= x <= l / 2 + 0.2) and (-h - 0.2 <= y <= -0.1) and (-w / 2 - 0.2 <= z <= w / 2 + 0.2)
             for x, y, z in pts]
    assert in_object_box(pts, (h, w, l), 0.2, floor=-0.1).tolist() == grown


def test_boxes_from_instance_rows() -> None:
    rows = [{"loc_x": 1.0, "loc_y": 1.6, "loc_z": 20.0, "h": 1.5, "w": 1.6, "l": 3.9, "ry": 0.3, "line": 2},
            {"loc_x": -2.0, "loc_y": 1.7, "loc_z": 9.5, "h": 1.4, "w": 1.7, "l": 4.2, "ry": -1.2}]
    boxes = Boxes3D.from_rows(rows)
    assert np.array_equal(boxes.array, [[1.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.3], [-2.0, 1.7, 9.5, 1.4, 1.7, 4.2, -1.2]])
    assert len(Boxes3D.from_rows([])) == 0
