"""KITTI devkit overlaps: hand cases, a brute-force sampling check, invariances, shapes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from kitti.box_iou import bev_overlap, iou_2d, iou_3d, iou_bev
from kitti.geometry import Boxes2D, Boxes3D


def box(x=0.0, y=0.0, z=0.0, h=1.0, w=1.0, l=1.0, ry=0.0) -> list[float]:
    return [x, y, z, h, w, l, ry]


def one(fn, a, b) -> float:
    out = fn(np.array([a]), np.array([b]))
    assert out.shape == (1, 1)
    return float(out[0, 0])


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """Boxes 0.5..5 m, near each other so that most pairs overlap."""
    return np.column_stack(
        [
            rng.uniform(-2, 2, n),
            rng.uniform(0.5, 2.5, n),
            rng.uniform(-2, 2, n),
            rng.uniform(0.5, 5, n),
            rng.uniform(0.5, 5, n),
            rng.uniform(0.5, 5, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )


# ---- hand cases: BEV and 3D -------------------------------------------------------------------


@pytest.mark.parametrize("ry", [0.0, 0.7, -2.9, np.pi / 2])
def test_identical_boxes(ry):
    b = box(x=3.0, y=1.6, z=40.0, h=1.5, w=1.7, l=4.2, ry=ry)
    assert one(bev_overlap, b, b) == pytest.approx(1.7 * 4.2, rel=1e-12)
    assert one(iou_bev, b, b) == pytest.approx(1.0, rel=1e-12)
    assert one(iou_3d, b, b) == pytest.approx(1.0, rel=1e-12)


def test_disjoint_boxes():
    a, b = box(l=4, w=2), box(x=10.0, l=4, w=2, ry=0.3)
    assert one(bev_overlap, a, b) == 0.0
    assert one(iou_3d, a, b) == 0.0
    # Circumscribed circles overlap, rectangles do not: the clipping itself must give 0.
    c = box(x=2.2, z=1.2, l=4, w=2, ry=0.0)
    assert one(bev_overlap, box(l=4, w=2), box(x=3.0, z=2.2, l=4, w=2)) == 0.0
    diamond = box(z=1.0 + math.sqrt(0.5) + 0.01, l=1, w=1, ry=np.pi / 4)  # lowest vertex 1 cm off
    assert one(bev_overlap, box(l=4, w=2), diamond) == 0.0
    assert one(bev_overlap, box(l=4, w=2), c) == pytest.approx((4 - 2.2) * (2 - 1.2), rel=1e-12)


def test_touching_edges_give_zero():
    # side by side along the length, along the width, and only at a corner
    assert one(bev_overlap, box(l=4, w=2), box(x=4.0, l=4, w=2)) == 0.0
    assert one(bev_overlap, box(l=4, w=2), box(z=2.0, l=4, w=2)) == 0.0
    assert one(bev_overlap, box(l=4, w=2), box(x=4.0, z=2.0, l=4, w=2)) == 0.0
    # rotated pair touching front to back: exact 0 up to rounding
    ry = 0.5
    shift = 4.0 * np.array([np.cos(ry), -np.sin(ry)])  # heading direction in (x, z), as corners() has it
    a, b = box(l=4, w=2, ry=ry), box(x=shift[0], z=shift[1], l=4, w=2, ry=ry)
    assert abs(one(bev_overlap, a, b)) < 1e-12
    # the same pair pushed 1 cm into each other overlaps by 0.01 * w
    b2 = box(x=shift[0] * 0.9975, z=shift[1] * 0.9975, l=4, w=2, ry=ry)
    assert one(bev_overlap, a, b2) == pytest.approx(0.01 * 2, rel=1e-9)


def test_box_inside_another():
    big, small = box(l=6, w=4, h=3), box(x=1.0, z=-0.5, l=2, w=1, h=1, y=-0.5, ry=0.4)
    assert one(bev_overlap, big, small) == pytest.approx(2.0, rel=1e-12)
    assert one(bev_overlap, small, big) == pytest.approx(2.0, rel=1e-12)
    assert one(iou_bev, big, small) == pytest.approx(2.0 / 24.0, rel=1e-12)
    assert one(iou_3d, big, small) == pytest.approx(2.0 / 72.0, rel=1e-12)


def test_collinear_edges():
    a = box(l=4, w=2)  # x in [-2, 2], z in [-1, 1]
    assert one(bev_overlap, a, box(x=1.0, l=4, w=2)) == pytest.approx(6.0, rel=1e-12)  # z edges shared
    assert one(bev_overlap, a, box(x=1.0, z=1.0, l=4, w=2)) == pytest.approx(3.0, rel=1e-12)
    assert one(bev_overlap, a, box(x=1.0, l=2, w=2)) == pytest.approx(4.0, rel=1e-12)  # 3 edges shared
    assert one(bev_overlap, a, box(x=2.0, l=2, w=2)) == pytest.approx(2.0, rel=1e-12)


def test_rotated_90_degrees_about_same_centre():
    a, b = box(l=4, w=2, h=1), box(l=4, w=2, h=1, ry=np.pi / 2)
    assert one(bev_overlap, a, b) == pytest.approx(4.0, rel=1e-12)
    assert one(iou_bev, a, b) == pytest.approx(1.0 / 3.0, rel=1e-12)
    assert one(iou_3d, a, b) == pytest.approx(1.0 / 3.0, rel=1e-12)


def test_45_degree_square_against_axis_aligned():
    # Square of side s and the same square turned 45 deg: a regular octagon of side s(sqrt2 - 1)
    # remains, area 2(1 + sqrt2) (s (sqrt2 - 1))^2 = 2 (sqrt2 - 1) s^2.
    s = 2.0
    inter = 2.0 * (math.sqrt(2.0) - 1.0) * s * s
    a, b = box(l=s, w=s, z=25.0), box(l=s, w=s, z=25.0, ry=np.pi / 4)
    assert one(bev_overlap, a, b) == pytest.approx(inter, rel=1e-12)
    assert one(iou_bev, a, b) == pytest.approx(inter / (2 * s * s - inter), rel=1e-12)


def test_3d_half_height_overlap():
    a = box(y=1.0, h=2.0, l=4, w=2)  # spans y in [-1, 1]
    b = box(y=2.0, h=2.0, l=4, w=2)  # spans y in [0, 2]
    assert one(iou_3d, a, b) == pytest.approx(8.0 / (16.0 + 16.0 - 8.0), rel=1e-12)
    assert one(iou_bev, a, b) == pytest.approx(1.0, rel=1e-12)  # BEV ignores heights
    # stacked boxes touch in y: no volume in common
    assert one(iou_3d, a, box(y=3.0, h=2.0, l=4, w=2)) == 0.0
    # different heights: overlap is min(bottom) - max(top) = 1 - 0.5
    c = box(y=1.0, h=0.5, l=4, w=2)
    assert one(iou_3d, a, c) == pytest.approx(4.0 / 16.0, rel=1e-12)


def test_footprint_follows_corner_convention():
    """A small square centred on each bottom corner of ``corners()`` and turned with the box
    covers exactly a quarter of itself: so the clipper's rectangles are ``corners()``'s."""
    big = np.array([box(x=1.0, z=20.0, l=4.0, w=1.5, ry=ry) for ry in (0.3, 1.2, -2.0, 2.8)])
    corners = Boxes3D(big).corners()[:, :4, :]
    for i in range(len(big)):
        for k in range(4):
            cx, _, cz = corners[i, k]
            tiny = box(x=cx, z=cz, l=0.2, w=0.2, ry=big[i, 6])
            assert one(bev_overlap, big[i], tiny) == pytest.approx(0.01, rel=1e-9)
    # and a box along the heading: at ry = pi/2 the length runs along -z (x = 0 column of R_y)
    long = box(l=4.0, w=0.5, ry=np.pi / 2)
    assert one(bev_overlap, long, box(z=-1.5, l=0.5, w=0.5)) == pytest.approx(0.25, rel=1e-12)
    assert one(bev_overlap, long, box(x=1.5, l=0.5, w=0.5)) == 0.0


def test_ry_plus_pi_gives_same_footprint():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 15), random_boxes(rng, 12)
    flipped = a.copy()
    flipped[:, 6] += np.pi
    np.testing.assert_allclose(bev_overlap(flipped, b), bev_overlap(a, b), rtol=0, atol=1e-9)
    np.testing.assert_allclose(iou_3d(flipped, b), iou_3d(a, b), rtol=0, atol=1e-9)
    # swapping l and w with a quarter turn is the same rectangle too
    swapped = a.copy()
    swapped[:, [4, 5]] = a[:, [5, 4]]
    swapped[:, 6] += np.pi / 2
    np.testing.assert_allclose(bev_overlap(swapped, b), bev_overlap(a, b), rtol=0, atol=1e-9)


# ---- brute force against dense sampling -------------------------------------------------------


def _inside(box_: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Point in footprint, straight from the object-frame definition in ``Boxes3D``."""
    dx, dz = x - box_[0], z - box_[2]
    c, s = np.cos(box_[6]), np.sin(box_[6])
    xo, zo = c * dx - s * dz, s * dx + c * dz
    return (np.abs(xo) <= box_[5] / 2) & (np.abs(zo) <= box_[4] / 2)


def _sampled_overlap(a: np.ndarray, b: np.ndarray, step: float) -> tuple[float, float, float, float]:
    """Grid estimates of the footprint intersection area and of the height overlap, with bounds.

    Cell-centred counting misclassifies only cells that the boundary crosses, each by at most a
    cell. A convex region of perimeter P has a bounding box with W + H <= P / sqrt2, so its
    boundary crosses at most sqrt2 P / step + 4 grid lines and touches at most sqrt2 P / step + 5
    cells: |area error| <= sqrt2 P step + 5 step^2. The intersection is convex and its perimeter is
    at most that of either rectangle. In 1D the two interval ends cost at most one cell each.
    """
    # axis-aligned bounds of each footprint from the definition (half extents of a rotated rectangle)
    def aabb(bx):
        c, s = abs(np.cos(bx[6])), abs(np.sin(bx[6]))
        hx, hz = c * bx[5] / 2 + s * bx[4] / 2, s * bx[5] / 2 + c * bx[4] / 2
        return bx[0] - hx, bx[0] + hx, bx[2] - hz, bx[2] + hz

    ax0, ax1, az0, az1 = aabb(a)
    bx0, bx1, bz0, bz1 = aabb(b)
    x0, x1, z0, z1 = max(ax0, bx0), min(ax1, bx1), max(az0, bz0), min(az1, bz1)
    perim = 2 * min(a[4] + a[5], b[4] + b[5])
    area_bound = math.sqrt(2) * perim * step + 5 * step * step
    area = 0.0
    if x1 > x0 and z1 > z0:
        xs = x0 + (np.arange(math.ceil((x1 - x0) / step)) + 0.5) * step
        zs = z0 + (np.arange(math.ceil((z1 - z0) / step)) + 0.5) * step
        X, Z = np.meshgrid(xs, zs, indexing="ij")
        area = np.count_nonzero(_inside(a, X, Z) & _inside(b, X, Z)) * step * step
    ys = np.arange(-5.0, 3.0, step) + step / 2  # covers every y range random_boxes makes
    in_y = (ys >= a[1] - a[3]) & (ys <= a[1]) & (ys >= b[1] - b[3]) & (ys <= b[1])
    height = np.count_nonzero(in_y) * step
    return area, area_bound, height, 2 * step


def test_brute_force_against_sampling():
    rng = np.random.default_rng(20240607)
    n = 200
    a, b = random_boxes(rng, n), random_boxes(rng, n)
    # put each pair somewhere in a KITTI-like scene: the result must not depend on the place
    offset = np.column_stack([rng.uniform(-15, 15, n), rng.uniform(5, 60, n)])
    a[:, [0, 2]] += offset
    b[:, [0, 2]] += offset
    inter = np.diagonal(bev_overlap(a, b))
    ibev = np.diagonal(iou_bev(a, b))
    i3d = np.diagonal(iou_3d(a, b))
    area_a, area_b = a[:, 4] * a[:, 5], b[:, 4] * b[:, 5]
    vol_a, vol_b = area_a * a[:, 3], area_b * b[:, 3]
    step = 0.01
    errors, overlapping = [], 0
    for i in range(n):
        area, area_bound, height, h_bound = _sampled_overlap(a[i], b[i], step)
        overlapping += area > 0
        assert abs(inter[i] - area) <= area_bound, (i, inter[i], area, area_bound)
        # iou_bev and iou_3d recovered as intersections: inter = iou (A + B) / (1 + iou)
        assert abs(ibev[i] * (area_a[i] + area_b[i]) / (1 + ibev[i]) - area) <= area_bound
        # The 3D indicator is the footprint indicator times the y-interval indicator, so a 3D grid
        # count is exactly (2D count) x (1D count); |AH - A'H'| <= |A - A'| H' + A |H - H'|.
        vol = area * height
        vol_bound = area_bound * height + inter[i] * h_bound + 1e-12
        got = i3d[i] * (vol_a[i] + vol_b[i]) / (1 + i3d[i])
        assert abs(got - vol) <= vol_bound, (i, got, vol, vol_bound)
        errors.append(abs(inter[i] - area))
    assert overlapping > 120  # most pairs exercise the clipping, not the early exit
    # the rigorous bound is loose; the observed errors are far below it (a wrong corner would not be)
    assert np.mean(errors) < 0.01


# ---- invariances --------------------------------------------------------------------------------


def test_symmetry():
    rng = np.random.default_rng(11)
    a, b = random_boxes(rng, 20), random_boxes(rng, 30)
    for fn in (bev_overlap, iou_bev, iou_3d):
        np.testing.assert_allclose(fn(a, b), fn(b, a).T, rtol=1e-10, atol=1e-12)
    assert (iou_3d(a, b) > 0).mean() > 0.3  # the symmetry is not only 0 = 0


def test_invariance_to_translation_and_common_rotation():
    rng = np.random.default_rng(5)
    a, b = random_boxes(rng, 15), random_boxes(rng, 15)
    ref_bev, ref_3d = iou_bev(a, b), iou_3d(a, b)
    moved_a, moved_b = a.copy(), b.copy()
    for m in (moved_a, moved_b):
        m[:, :3] += [7.5, -0.4, 33.0]
    np.testing.assert_allclose(iou_bev(moved_a, moved_b), ref_bev, atol=1e-9)
    np.testing.assert_allclose(iou_3d(moved_a, moved_b), ref_3d, atol=1e-9)
    # Turn the scene by t about the vertical axis through (x, z) = (3, 10): positions rotate
    # with R_y(t) as corners() applies it, headings gain t.
    t, centre = 0.83, np.array([3.0, 10.0])
    c, s = np.cos(t), np.sin(t)
    turned = []
    for m in (a, b):
        r = m.copy()
        d = m[:, [0, 2]] - centre
        r[:, 0] = centre[0] + c * d[:, 0] + s * d[:, 1]
        r[:, 2] = centre[1] - s * d[:, 0] + c * d[:, 1]
        r[:, 6] += t
        turned.append(r)
    np.testing.assert_allclose(iou_bev(*turned), ref_bev, atol=1e-9)
    np.testing.assert_allclose(iou_3d(*turned), ref_3d, atol=1e-9)


# ---- image boxes ------------------------------------------------------------------------------


def test_iou_2d_criteria():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 5.0, 15.0, 25.0]])  # inter 5 x 5, areas 100 and 200
    assert iou_2d(a, b)[0, 0] == pytest.approx(25.0 / 275.0, rel=1e-12)
    assert iou_2d(a, b, criterion=0)[0, 0] == pytest.approx(0.25, rel=1e-12)
    assert iou_2d(a, b, criterion=1)[0, 0] == pytest.approx(0.125, rel=1e-12)
    assert iou_2d(a, b, criterion=0)[0, 0] != iou_2d(b, a, criterion=0)[0, 0]
    # continuous coordinates: touching boxes share no pixel row (no +1)
    assert iou_2d(a, [[10.0, 0.0, 20.0, 10.0]])[0, 0] == 0.0
    assert iou_2d(a, a)[0, 0] == 1.0
    inner = [[2.0, 3.0, 4.0, 8.0]]
    assert iou_2d(a, inner)[0, 0] == pytest.approx(10.0 / 100.0)
    assert iou_2d(a, inner, criterion=1)[0, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="criterion"):
        iou_2d(a, b, criterion=2)


def test_iou_2d_matches_boxes2d_and_handles_no_box():
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 300, (12, 2))
    wh = rng.uniform(1, 150, (12, 2))
    boxes = Boxes2D(np.hstack([xy, xy + wh]))
    other = Boxes2D(np.vstack([boxes.array[:5] + 20.0, [np.nan] * 4]))
    out = iou_2d(boxes, other)
    np.testing.assert_allclose(out, boxes.iou(other), rtol=1e-12)
    assert np.all(out[:, -1] == 0.0)
    np.testing.assert_allclose(iou_2d(boxes, other, 0), iou_2d(other, boxes, 1).T, rtol=1e-12)


# ---- shapes -------------------------------------------------------------------------------------


def test_shapes_and_empty_inputs():
    rng = np.random.default_rng(0)
    a = random_boxes(rng, 3)
    for fn in (bev_overlap, iou_bev, iou_3d):
        assert fn(a, random_boxes(rng, 5)).shape == (3, 5)
        assert fn(np.zeros((0, 7)), a).shape == (0, 3)
        assert fn(a, []).shape == (3, 0)
        assert fn(Boxes3D(a), Boxes3D([])).shape == (3, 0)
        assert fn(Boxes3D(a), a).shape == (3, 3)
        with pytest.raises(ValueError, match="shape"):
            fn(np.zeros((2, 6)), a)
    b2 = [[0.0, 0.0, 1.0, 1.0]]
    assert iou_2d([], b2).shape == (0, 1)
    assert iou_2d(Boxes2D(b2), np.zeros((0, 4))).shape == (1, 0)
    with pytest.raises(ValueError, match="shape"):
        iou_2d([[0.0, 1.0, 2.0]], b2)
