"""Free-space samples of sensor rays (kitti.instance_points.FrameRays) against an independent
clip of every ray against the box."""
from __future__ import annotations

import numpy as np
import pytest

from kitti.geometry import Boxes3D
from kitti.instance_points import FrameRays

STEP, MARGIN, CLEARANCE = 0.1, 0.2, 0.05


def brute_free_space(origin: np.ndarray, returns: np.ndarray, box: Boxes3D) -> list[np.ndarray]:
    """Per return (in order), its free samples: the ray o + t (q - o), t in [0, 1], clipped
    against the box's six faces one at a time (Liang-Barsky); kept if it leaves the box MARGIN
    before the return, then cut into ceil(length / STEP) + 1 equal pieces whose midpoints are the
    samples."""
    h, w, l = box.dimensions[0]
    lower, upper = (-l / 2, -h, -w / 2), (l / 2, -CLEARANCE, w / 2)
    out = []
    for p in returns:
        o, q = box.rect_to_object(origin[None], 0)[0], box.rect_to_object(p[None], 0)[0]
        d = q - o
        length = float(np.linalg.norm(d))
        t0, t1 = 0.0, 1.0
        for a in range(3):
            for bound, sign in ((lower[a], -1.0), (upper[a], 1.0)):
                # keep sign * (o + t d - bound) <= 0
                num, den = sign * (bound - o[a]), sign * d[a]
                if den == 0:
                    if num < 0:
                        t0, t1 = 1.0, 0.0
                elif den > 0:
                    t1 = min(t1, num / den)
                else:
                    t0 = max(t0, num / den)
        if t1 <= t0 or t1 > 1.0 - MARGIN / length:
            out.append(np.zeros((0, 3)))
            continue
        n = int(np.ceil(round((t1 - t0) * length / STEP, 9))) + 1
        ts = t0 + (np.arange(n) + 0.5) / n * (t1 - t0)
        out.append(o + ts[:, None] * d)
    return out


@pytest.fixture(scope="module")
def scene():
    """A sensor at 1.7 m above the road and returns all around it (the road, a wall, random
    points), plus boxes ahead, to the side, behind (azimuth +-pi) and around the sensor."""
    rng = np.random.default_rng(5)
    origin = np.array([0.0, -0.08, -0.27])
    returns = np.concatenate([
        rng.uniform([-30, 1.6, -30], [30, 1.7, 30], size=(400, 3)),  # the road, every direction
        rng.uniform([-12, -2, 14], [12, 1.6, 14.5], size=(300, 3)),  # a wall ahead
        rng.uniform([-20, -2, -25], [20, 1.6, -15], size=(300, 3)),  # behind
        rng.normal(size=(100, 3)) * 6,
    ])
    boxes = [Boxes3D([[2.0, 1.65, 9.0, 1.5, 1.7, 4.2, 0.3]]),  # ahead, turned
             Boxes3D([[-6.0, 1.65, 1.0, 1.6, 1.8, 4.5, 1.4]]),  # to the side
             Boxes3D([[0.05, 1.65, -12.0, 1.5, 1.7, 4.0, 1.57]]),  # behind: its azimuth window wraps
             Boxes3D([[0.0, 1.65, 0.5, 2.0, 2.0, 4.0, 0.0]])]  # the sensor inside its footprint
    return origin, returns, boxes


def test_free_space_equals_a_brute_force_march_along_every_ray(scene) -> None:
    origin, returns, boxes = scene
    rays = FrameRays(origin, returns)
    for box in boxes:
        got = rays.free_space(box, MARGIN, STEP, CLEARANCE, 10**9, [0])
        ref = brute_free_space(origin, returns, box)
        ref = np.concatenate([r for r in ref if len(r)])
        assert len(ref) > 20, "each box is crossed by some rays"
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=1e-9)
        h, w, l = box.dimensions[0]
        assert np.all(np.abs(got[:, 0]) <= l / 2 + 1e-9) and np.all(np.abs(got[:, 2]) <= w / 2 + 1e-9)
        assert np.all((got[:, 1] >= -h - 1e-9) & (got[:, 1] <= -CLEARANCE + 1e-9))


def test_a_capped_sample_is_a_seeded_ordered_subset(scene) -> None:
    origin, returns, boxes = scene
    rays = FrameRays(origin, returns)
    full = rays.free_space(boxes[0], MARGIN, STEP, CLEARANCE, 10**9, [1])
    cap = len(full) // 3
    a = rays.free_space(boxes[0], MARGIN, STEP, CLEARANCE, cap, [1, 2])
    b = rays.free_space(boxes[0], MARGIN, STEP, CLEARANCE, cap, [1, 2])
    c = rays.free_space(boxes[0], MARGIN, STEP, CLEARANCE, cap, [1, 3])
    assert len(a) == cap and np.array_equal(a, b) and not np.array_equal(a, c)
    rows = [int(np.flatnonzero(np.all(full == s, axis=1))[0]) for s in a]
    assert rows == sorted(rows)
    assert len(rays.free_space(boxes[0], MARGIN, STEP, CLEARANCE, 0, [1])) == 0


def test_only_rays_that_leave_the_box_before_their_return_count() -> None:
    """A return inside the box (on the car, or inside it through a window) and one just past it
    (less than the margin): nothing; a return well past the box: the whole crossing; a
    non-finite return is dropped, a return at the origin gives nothing."""
    box = Boxes3D([[0.0, 1.0, 10.0, 2.0, 2.0, 2.0, 0.0]])  # z from 9 to 11, y from -2 to 0
    origin = np.zeros(3)
    returns = np.array([[0.0, 0.0, 10.5], [0.0, 0.0, 11.1], [0.0, 0.0, 20.0], [np.nan, 0.0, 10.0],
                        [0.0, 0.0, 0.0]])
    rays = FrameRays(origin, returns)
    got = rays.free_space(box, MARGIN, STEP, 0.0, 10**6, [0])
    assert len(rays.returns) == 4
    # Only the third ray: 2 m inside the box, 21 equal pieces.
    assert len(got) == 21
    np.testing.assert_allclose(got[:, 2], -1 + (np.arange(21) + 0.5) * 2 / 21, atol=1e-12)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="origin must be finite"):
        FrameRays(np.array([np.nan, 0, 0]), np.zeros((1, 3)))
    rays = FrameRays(np.zeros(3), np.ones((2, 3)))
    box = Boxes3D([[0.0, 1.0, 10.0, 2.0, 2.0, 2.0, 0.0]])
    with pytest.raises(ValueError, match="free space needs"):
        rays.free_space(box, MARGIN, 0.0, 0.0, 10, [0])
    with pytest.raises(ValueError, match="free space needs"):
        rays.free_space(box, -1.0, STEP, 0.0, 10, [0])



# -- the pseudo-GT against LiDAR (lidar_depth_check) ------------------------------------------------


def test_lidar_check_equals_a_point_by_point_projection() -> None:
    """One car's rendered mask (a rectangle at a constant disparity) and LiDAR points: some on the
    car, well inside its box; some 3 m behind it (the road the LiDAR sees past the car's edge)
    projecting into the mask; some outside the mask; a NaN. Counts and median errors against a loop
    that projects each point with P2 itself and tests the box in the car's own frame."""
    from kitti.geometry import Calibration
    from kitti.instance_points import lidar_depth_check

    calib = Calibration.from_stereo(fu=720.0, cu=620.0, cv=180.0, baseline=0.54)
    height, width = 370, 1240
    car = {"line": 3, "loc_x": 0.5, "loc_y": 1.6, "loc_z": 15.0, "h": 1.5, "w": 1.7, "l": 4.0, "ry": 0.3}
    rng = np.random.default_rng(0)
    c, s = np.cos(car["ry"]), np.sin(car["ry"])
    # car points in its object frame (x along the heading, y down from the bottom), well inside
    obj = np.stack([rng.uniform(-1.6, 1.6, 200), rng.uniform(-1.3, -0.4, 200), rng.uniform(-0.6, 0.6, 200)], 1)
    on_car = np.stack([c * obj[:, 0] + s * obj[:, 2], obj[:, 1], -s * obj[:, 0] + c * obj[:, 2]], 1) \
        + [car["loc_x"], car["loc_y"], car["loc_z"]]
    behind = on_car[:60] * (18.0 / on_car[:60, 2:3])  # the same rays, 3 m further: outside the box
    far_side = on_car[:20] + [30.0, 0.0, 0.0]  # off to the right: outside the mask
    points = np.vstack([on_car, behind, far_side, [[np.nan, 0.0, 10.0]]])
    disparity = np.zeros((height, width), np.float32)
    instance = np.zeros((height, width), np.uint16)
    uv = on_car[:, :2] / on_car[:, 2:3] * calib.fu + [620.0, 180.0]
    x0, y0 = np.floor(uv.min(0)).astype(int) - 2
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
    instance[y0:y1, x0:x1] = 3
    disparity[y0:y1, x0:x1] = calib.fu * calib.baseline / 15.2  # the car rendered at 15.2 m
    instance[5:9, 5:9] = 4  # a car with pixels and no point on it
    disparity[5:9, 5:9] = 10.0
    cars = [car, {**car, "line": 4}, {**car, "line": 9}]  # line 9 has no pixel
    got = {r["line"]: r for r in lidar_depth_check(calib, points, disparity, instance, cars, 0.2, 0.05)}

    # brute force: P2 @ [x y z 1], nearest pixel, the car's frame by the inverse rotation
    in_mask, own, errors_own, errors_mask = 0, 0, [], []
    for p in points:
        if not np.all(np.isfinite(p)) or p[2] <= 0.5:
            continue
        x, y, w = calib.P2 @ np.append(p, 1.0)
        u, v = int(round(x / w)), int(round(y / w))
        if not (0 <= u < width and 0 <= v < height) or instance[v, u] != 3:
            continue
        err = calib.fu * calib.baseline / float(disparity[v, u]) - p[2]
        in_mask += 1
        errors_mask.append(err)
        d = p - [car["loc_x"], car["loc_y"], car["loc_z"]]
        xo, yo, zo = c * d[0] - s * d[2], d[1], s * d[0] + c * d[2]
        if abs(xo) < 2.0 and abs(zo) < 0.85 and -1.5 < yo < -0.05:
            own += 1
            errors_own.append(err)
    assert own == 200 and in_mask == 260
    assert got[3]["status"] == "ok" and got[3]["lidar_in_mask"] == in_mask and got[3]["lidar_in_mask_and_box"] == own
    assert got[3]["median_abs_depth_error_m"] == pytest.approx(np.median(np.abs(errors_own)))
    assert got[3]["median_depth_error_m"] == pytest.approx(np.median(errors_own))
    assert got[3]["median_abs_depth_error_all_in_mask_m"] == pytest.approx(np.median(np.abs(errors_mask)))
    assert got[4]["status"] == "no_points" and got[4]["mask_pixels"] == 16 and got[4]["median_abs_depth_error_m"] is None
    assert got[9]["status"] == "not_rendered" and got[9]["lidar_in_mask"] == 0
