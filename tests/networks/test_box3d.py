"""The 3D detector: box coder round trips, the canonical frame against kitti.geometry, the corner
loss's flip tolerance, batch independence, the averaging of several draws' boxes, and an overfit
of a handful of instances."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kitti.box_iou import iou_3d
from kitti.geometry import Boxes3D, alpha_from_ry, rotation_y
from networks.box3d import (
    Box3DConfig,
    Box3DNet,
    BoxCoder,
    _corner_loss,
    average_boxes,
    box3d_losses,
    box_corners,
    boxes_to_canonical,
    canonical_to_boxes,
    canonicalise,
    mirror_canonical,
)
from networks.cloud_data import build_cloud_set, canonical_iou, predict_boxes, sample_points


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-10, 10, n), rng.uniform(1, 2, n), rng.uniform(5, 50, n),
                            rng.uniform(1.3, 1.8, n), rng.uniform(1.4, 1.9, n), rng.uniform(3.2, 4.6, n),
                            rng.uniform(-math.pi, math.pi, n)])


def _visible_cloud(box: np.ndarray, n: int, rng: np.random.Generator, noise: float = 0.02) -> np.ndarray:
    """Points on the faces of ``box`` that face the camera (the origin), with Gaussian noise."""
    c = Boxes3D(box[None]).corners()[0]
    centre = c.mean(axis=0)
    pts = []
    for f in ((0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)):
        p0, p1, p3 = c[f[0]], c[f[1]], c[f[3]]
        face_centre = c[list(f)].mean(axis=0)
        normal = np.cross(p1 - p0, p3 - p0)
        normal *= np.sign(np.dot(normal, face_centre - centre))
        if np.dot(normal, -face_centre) > 0:
            u, v = rng.random((2, n))
            pts.append(p0 + u[:, None] * (p1 - p0) + v[:, None] * (p3 - p0))
    p = np.concatenate(pts)
    return p[rng.choice(len(p), n)] + rng.normal(0, noise, (n, 3))


def test_heading_round_trip_at_bin_edges_and_pi() -> None:
    coder = BoxCoder(12)
    w = 2 * math.pi / 12
    edges = [(k + 0.5) * w for k in range(-12, 12)]
    angles = torch.tensor(edges + [math.pi, -math.pi, 0.0, 1e-12, -1e-12, math.pi - 1e-12]
                          + list(np.random.default_rng(0).uniform(-4, 4, 200)), dtype=torch.float64)
    k, res = coder.encode_heading(angles)
    assert int(k.min()) >= 0 and int(k.max()) < 12
    assert float(res.min()) >= -1 - 1e-9 and float(res.max()) < 1 + 1e-9
    back = coder.decode_heading(k, res)
    diff = torch.remainder(back - angles + math.pi, 2 * math.pi) - math.pi
    assert float(diff.abs().max()) < 1e-9
    assert float(back.min()) >= -math.pi and float(back.max()) < math.pi
    # an angle exactly between two bin centres goes to the upper bin, with residual -1
    k_edge, r_edge = coder.encode_heading(torch.tensor([0.5 * w], dtype=torch.float64))
    assert int(k_edge) == 1 and float(r_edge) == pytest.approx(-1.0)


def test_size_round_trip() -> None:
    coder = BoxCoder(12)
    dims = torch.tensor([[1.5, 1.6, 3.9], [0.5, 3.0, 12.0]], dtype=torch.float64)
    assert torch.allclose(coder.decode_size(coder.encode_size(dims)), dims)
    assert torch.allclose(coder.encode_size(torch.tensor([coder.mean_size], dtype=torch.float64)),
                          torch.zeros(1, 3, dtype=torch.float64))


def test_canonical_frame_round_trip_and_rigid() -> None:
    rng = np.random.default_rng(1)
    boxes = _random_boxes(rng, 20)
    for box in boxes:
        cloud = _visible_cloud(box, 200, rng)
        canon, angle, centroid = canonicalise(cloud)
        # the centroid's ray is the z axis, the canonical cloud is centred, distances are kept
        assert centroid[0] == pytest.approx(0.0, abs=1e-9) and centroid[2] > 0
        assert np.allclose(canon.mean(axis=0), 0.0, atol=1e-9)
        assert np.allclose(np.linalg.norm(canon[:, None] - canon[None, :5], axis=2),
                           np.linalg.norm(cloud[:, None] - cloud[None, :5], axis=2))
        c_box = boxes_to_canonical(box[None], np.array([angle]), centroid[None])
        back = canonical_to_boxes(c_box, np.array([angle]), centroid[None])[0]
        assert np.allclose(back[:6], box[:6])
        assert math.remainder(back[6] - box[6], 2 * math.pi) == pytest.approx(0, abs=1e-9)
        # the canonical heading is the observation angle, up to the centroid's offset from the box's ray
        alpha = alpha_from_ry(box[6], box[0], box[2])
        assert abs(math.remainder(c_box[0, 6] - alpha, 2 * math.pi)) < 0.2
        # the canonical box's corners are the real box's corners moved the same way as the points
        corners = box_corners(torch.from_numpy(c_box[:, :3]), torch.from_numpy(c_box[:, 3:6]),
                              torch.from_numpy(c_box[:, 6]))[0].numpy()
        real = Boxes3D(box[None]).corners()[0]
        expect = real @ rotation_y(angle) - centroid  # R_y(angle)^T p - c', row vectors
        assert np.allclose(corners, expect, atol=1e-9)


def test_corner_loss_is_zero_for_the_box_and_its_turn_by_pi() -> None:
    target = torch.tensor([[0.3, -0.1, 0.5, 1.5, 1.6, 3.9, 0.4]], dtype=torch.float64)
    flipped = target.clone()
    flipped[0, 6] += math.pi
    assert float(_corner_loss(target, target)) == pytest.approx(0.0, abs=1e-12)
    assert float(_corner_loss(flipped, target)) == pytest.approx(0.0, abs=1e-9)
    shifted = target.clone()
    shifted[0, 0] += 0.1  # every corner moves 0.1 m: distance sum 0.8, Huber 0.5 * 0.8^2
    assert float(_corner_loss(shifted, target)) == pytest.approx(0.5 * 0.8 ** 2)


def test_canonical_iou_matches_the_devkit_overlap_on_real_boxes() -> None:
    rng = np.random.default_rng(2)
    a = _random_boxes(rng, 10)
    b = a + rng.normal(0, 0.2, a.shape)
    angle = rng.uniform(-1, 1, 10)
    centroid = np.column_stack([np.zeros(10), rng.uniform(1, 2, 10), rng.uniform(5, 40, 10)])
    got = canonical_iou(boxes_to_canonical(a, angle, centroid), boxes_to_canonical(b, angle, centroid))
    expect = np.array([iou_3d(a[k:k + 1], b[k:k + 1])[0, 0] for k in range(10)])
    assert np.allclose(got, expect, atol=1e-9) and expect.min() > 0


def test_sampling_draws_only_each_instances_points() -> None:
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(n, 3)) + [0, 1, 20] for n in (1, 5, 300)]
    data = build_cloud_set(clouds, [None, None, None])
    pts = sample_points(data, torch.tensor([0, 1, 2]), 64, torch.Generator().manual_seed(0))
    assert pts.shape == (3, 64, 3)
    for k in range(3):
        own = data.points[data.offsets[k]:data.offsets[k + 1]]
        assert bool((pts[k][:, None] == own[None]).all(dim=2).any(dim=1).all())
    with pytest.raises(ValueError, match="instance 1 has no point"):
        build_cloud_set([clouds[0], np.zeros((0, 3))], [None, None])


def test_outputs_do_not_depend_on_the_batch() -> None:
    torch.manual_seed(0)
    net = Box3DNet(Box3DConfig(num_points=32, width=0.25)).eval()
    pts = torch.randn(5, 32, 3)
    depth = torch.rand(5) * 40
    with torch.no_grad():
        full = net(pts, depth).boxes
        one = net(pts[2:3], depth[2:3]).boxes
    assert torch.allclose(full[2:3], one, atol=1e-5)


def test_overfits_a_handful_of_instances() -> None:
    rng = np.random.default_rng(4)
    boxes = list(_random_boxes(rng, 4))
    data = build_cloud_set([_visible_cloud(b, 300, rng) for b in boxes], boxes)
    torch.manual_seed(0)
    config = Box3DConfig(num_points=128, width=0.25)
    net = Box3DNet(config)
    opt = torch.optim.AdamW(net.parameters(), 3e-3, weight_decay=0.0)
    g = torch.Generator().manual_seed(0)
    idx = torch.arange(len(data))
    for _ in range(300):
        out = net(sample_points(data, idx, config.num_points, g), data.depth)
        iou = torch.from_numpy(canonical_iou(out.boxes.detach().numpy(), data.target.numpy()))
        loss = sum(box3d_losses(net, out, data.target, data.has_target, iou).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        out = net(sample_points(data, idx, config.num_points, g), data.depth)
    ious = canonical_iou(out.boxes.numpy(), data.target.numpy())
    assert ious.min() > 0.9, ious
    # the confidence follows the IoU it was trained on
    assert np.abs(torch.sigmoid(out.iou_logit).numpy() - ious).max() < 0.15


def test_mirror_is_the_flip_augmentation_and_keeps_the_box_shape() -> None:
    rng = np.random.default_rng(5)
    boxes = _random_boxes(rng, 20)
    boxes[:3, 6] = [-math.pi, 0.0, math.pi / 2]
    mirrored = mirror_canonical(boxes)
    assert np.allclose(mirror_canonical(mirrored)[:, :6], boxes[:, :6])
    assert np.allclose(np.cos(mirror_canonical(mirrored)[:, 6] - boxes[:, 6]), 1.0)
    assert np.all((mirrored[:, 6] >= -math.pi) & (mirrored[:, 6] < math.pi))
    # the mirrored box's corners are the original's with x negated (as a set: the mirror swaps them)
    def corners(b: np.ndarray) -> np.ndarray:
        return box_corners(torch.from_numpy(b[:, :3]), torch.from_numpy(b[:, 3:6]), torch.from_numpy(b[:, 6])).numpy()
    flipped = corners(boxes) * np.array([-1.0, 1.0, 1.0])
    got = corners(mirrored)
    for k in range(len(boxes)):
        dist = np.linalg.norm(got[k][:, None] - flipped[k][None], axis=2)
        assert dist.min(axis=1).max() < 1e-9


def test_average_boxes_against_closed_forms() -> None:
    rng = np.random.default_rng(6)
    base = _random_boxes(rng, 6)
    one = average_boxes(base[None])
    assert np.array_equal(one, base)  # one draw: the box as it is
    est = np.repeat(base[None], 4, axis=0) + rng.normal(0, 0.05, (4, 6, 7)) * [1, 1, 1, 0, 0, 0, 0]
    est[:, :, 3:6] = base[None, :, 3:6] * np.exp(rng.normal(0, 0.05, (4, 6, 3)))
    got = average_boxes(est)
    assert np.allclose(got[:, :3], est[:, :, :3].mean(axis=0))
    assert np.allclose(got[:, 3:6], np.prod(est[:, :, 3:6], axis=0) ** 0.25)
    # headings across the wrap at +-pi average to pi, not to 0
    near_pi = np.repeat(base[:1], 2, axis=0)[:, None]
    near_pi[:, 0, 6] = [math.pi - 0.1, -math.pi + 0.1]
    assert abs(math.cos(average_boxes(near_pi)[0, 6]) + 1) < 1e-12
    # a turned-by-pi estimate is the same box: the axis is kept, and the first estimate's direction
    turned = np.repeat(base[:1], 3, axis=0)[:, None]
    turned[:, 0, 6] = [0.3, 0.5, 0.4 - math.pi]
    assert abs(average_boxes(turned)[0, 6] - 0.4) < 1e-9
    turned[:, 0, 6] = [0.3 - math.pi, 0.5, 0.4]
    assert abs(average_boxes(turned)[0, 6] - (0.4 - math.pi)) < 1e-9
    with pytest.raises(ValueError, match="K >= 1"):
        average_boxes(np.zeros((0, 3, 7)))


def test_predict_boxes_draws() -> None:
    rng = np.random.default_rng(7)
    clouds = [_visible_cloud(b, 200, rng) for b in _random_boxes(rng, 3)]
    torch.manual_seed(0)
    net = Box3DNet(Box3DConfig(num_points=32, width=0.25)).eval()
    seeds = [11, 12, 13]
    one, iou_one = predict_boxes(net, clouds, seeds)
    again, iou_again = predict_boxes(net, clouds, seeds, draws=1)
    assert np.array_equal(one, again) and np.array_equal(iou_one, iou_again)
    # eight draws: the average of the single draws' canonical boxes (the mirrored ones mapped back)
    eight, iou_eight = predict_boxes(net, clouds, seeds, batch_size=2, draws=8)
    assert eight.shape == (3, 7) and np.all(np.isfinite(eight)) and np.all((iou_eight > 0) & (iou_eight < 1))
    assert not np.allclose(eight, one)
    data = build_cloud_set(clouds, [None] * 3)
    est, conf = [], []
    with torch.no_grad():
        for k in range(8):
            pts = torch.cat([sample_points(data, torch.tensor([i]), 32,
                                           torch.Generator().manual_seed(seeds[i] + k * 2**32)) for i in range(3)])
            if k % 2:
                pts[:, :, 0] *= -1
            out = net(pts, data.depth)
            box = out.boxes.double().numpy()
            est.append(mirror_canonical(box) if k % 2 else box)
            conf.append(torch.sigmoid(out.iou_logit).double().numpy())
    expect = canonical_to_boxes(average_boxes(np.stack(est)), data.angle.numpy(), data.centroid.numpy())
    assert np.allclose(eight, expect, atol=1e-5)
    assert np.allclose(iou_eight, np.mean(conf, axis=0), atol=1e-6)
    with pytest.raises(ValueError, match="draws must be >= 1"):
        predict_boxes(net, clouds, seeds, draws=0)
