"""networks.smrcnn and networks.smrcnn_data: the box-pair coding, sampling, targets and the model's
shapes, against closed forms and torchvision's own box IoU."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchvision.models.detection import _utils as det_utils
from torchvision.ops import box_iou

from kitti.box_iou import iou_2d
from kitti.formats import LabelRecord
from kitti.instances import Instances
from networks.smrcnn import (
    LOSS_NAMES,
    StereoMaskRCNN,
    StereoMaskRCNNConfig,
    StereoTargets,
    _balanced_sample,
    _decode6,
    _encode6,
    _trunk,
    _vote,
    stereo_iou,
    union_boxes,
)
from networks.smrcnn_data import StereoFrameSet, box_scale, frame_targets, network_size

SMALL = StereoMaskRCNNConfig(fpn_channels=16, norm_groups=4, mask_convs=1, mask_channels=16, representation=32,
                             anchor_sizes=(8, 16, 32, 64, 128), rpn_batch=64, rpn_pre_nms=200,
                             rpn_post_nms_train=64, rpn_post_nms_test=32, roi_batch=32)


def _one_car_64x192() -> StereoTargets:
    """One image's GT for a 64 x 192 input: a car with its right box 10-12 px to the left and a
    box-shaped mask."""
    masks = torch.zeros(1, 64, 192, dtype=torch.uint8)
    masks[0, 20:50, 40:110] = 1
    return StereoTargets(torch.tensor([[40.0, 20, 110, 50]]), torch.tensor([[30.0, 20, 98, 50]]),
                         torch.tensor([True]), masks, torch.tensor([True]))


def _car(bbox, line_type="Car") -> LabelRecord:
    return LabelRecord(line_type, 0.0, 0, 0.0, bbox, (1.5, 1.6, 3.9), (0.0, 1.6, 10.0), 0.0, None)


def test_union_and_stereo_iou_against_torchvision() -> None:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(6, 2, generator=g) * 100
    left = torch.cat([xy, xy + 10 + torch.rand(6, 2, generator=g) * 40], 1)
    right = left - torch.tensor([15.0, 0, 12.0, 0])
    u = union_boxes(left, right)
    assert torch.all(u[:, :2] <= torch.minimum(left[:, :2], right[:, :2]))
    assert torch.equal(u[:, 2], torch.maximum(left[:, 2], right[:, 2]))
    s = stereo_iou(left, right, left[:3], right[:3])
    expected = torch.minimum(box_iou(left, left[:3]), box_iou(right, right[:3]))
    torch.testing.assert_close(s, expected)
    only_left = stereo_iou(left, right, left[:3], right[:3] + 500, torch.tensor([False, True, False]))
    torch.testing.assert_close(only_left[:, 0], box_iou(left, left[:1])[:, 0])  # unknown right box: left IoU
    assert torch.all(only_left[:, 1] == 0)  # a right box far away: no stereo overlap


def test_six_offsets_decode_back_to_the_pair() -> None:
    coder = det_utils.BoxCoder((10.0, 10.0, 5.0, 5.0))
    ref = torch.tensor([[10.0, 20, 60, 50], [100, 40, 140, 90]])
    left = torch.tensor([[12.0, 18, 70, 55], [95, 42, 150, 88]])
    right = torch.tensor([[2.0, 18, 55, 55], [80, 42, 131, 88]])  # same rows as the left box
    d6 = _encode6(coder, left, right, ref)
    assert d6.shape == (2, 6)
    got_l, got_r = _decode6(coder, d6, ref)
    torch.testing.assert_close(got_l, left, atol=1e-4, rtol=0)
    torch.testing.assert_close(got_r, right, atol=1e-4, rtol=0)


def test_balanced_sample_respects_counts_fraction_and_ignores() -> None:
    labels = torch.tensor([1] * 10 + [0] * 100 + [-1] * 50)
    a = _balanced_sample(labels, 32, 0.25, torch.Generator().manual_seed(3))
    b = _balanced_sample(labels, 32, 0.25, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and len(a) == 32
    assert int((labels[a] == 1).sum()) == 8 and int((labels[a] == 0).sum()) == 24
    assert not torch.any(labels[a] == -1) and len(torch.unique(a)) == 32
    few = _balanced_sample(torch.tensor([1, 0, -1]), 32, 0.5, None)
    assert few.tolist() == [0, 1]


def test_frame_targets_shift_the_label_box_by_the_roi_pair() -> None:
    labels = [_car((100.0, 50.0, 200.0, 120.0)), _car((-1.0, -1.0, -1.0, -1.0), "DontCare"),
              _car((300.0, 60.0, 340.0, 90.0)), _car((10.0, 10.0, 30.0, 30.0), "Pedestrian"),
              _car((400.0, 60.0, 440.0, 90.0))]
    pgt = Instances({"image_id": ["a", "a"], "line": [1, 3], "pixels": [500, 0]})
    pgt.with_box2d("roi_left", np.array([[101.0, 51, 199, 119], [300, 60, 340, 90]]))
    pgt.with_box2d("roi_right", np.array([[81.0, 51, 183, 119], [np.nan] * 4]))
    t = frame_targets(labels, pgt)
    assert t.lines.tolist() == [1, 3, 5]  # DontCare and Pedestrian left out
    np.testing.assert_allclose(t.left[0], [100, 50, 200, 120])
    # x1 moves by 101 - 81 = 20, x2 by 199 - 183 = 16; rows stay
    np.testing.assert_allclose(t.right[0], [80, 50, 184, 120])
    assert t.right_valid.tolist() == [True, False, False]  # NaN RoI, no pseudo-GT row
    assert t.mask_valid.tolist() == [True, False, False]  # no rendered pixel, no row
    empty = frame_targets([], None)
    assert empty.left.shape == (0, 4) and empty.lines.shape == (0,)


def test_frame_set_scales_boxes_with_the_images() -> None:
    left = np.zeros((100, 300, 3), np.uint8)
    inst = np.zeros((100, 300), np.uint16)
    inst[20:60, 40:120] = 1
    t = frame_targets([_car((40.0, 20.0, 119.0, 59.0))], None)
    fs = StereoFrameSet.build([(left, left, inst, t)], 0.5)
    assert network_size(100, 300, 0.5) == (50, 150) and fs.left.shape == (1, 3, 50, 150)
    np.testing.assert_allclose(box_scale((100, 300), (50, 150)), [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(fs.boxes_left[0].numpy(), [20, 10, 59.5, 29.5])
    m = fs.targets(0).masks[0]
    assert m.shape == (50, 150) and int(m.sum()) == 20 * 40  # the mask resized with its image


def test_model_losses_and_detections_have_their_shapes() -> None:
    torch.manual_seed(0)
    model = StereoMaskRCNN(SMALL)
    h, w = 96, 320
    left, right = torch.randn(2, 3, h, w), torch.randn(2, 3, h, w)
    masks = torch.zeros(1, h, w, dtype=torch.uint8)
    masks[0, 30:60, 50:120] = 1
    t = StereoTargets(torch.tensor([[50.0, 30, 120, 60]]), torch.tensor([[40.0, 30, 108, 60]]),
                      torch.tensor([True]), masks, torch.tensor([True]))
    none = StereoTargets(torch.zeros(0, 4), torch.zeros(0, 4), torch.zeros(0, dtype=torch.bool),
                         torch.zeros(0, h, w, dtype=torch.uint8), torch.zeros(0, dtype=torch.bool))
    losses = model(left, right, [t, none])  # an image without a car is a negative, not an error
    assert set(losses) == set(LOSS_NAMES) and all(torch.isfinite(v) and v.ndim == 0 for v in losses.values())
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    model.eval()
    timings: dict[str, float] = {}
    dets = model.detect(left, right, image_size=(90, 300), score_floor=0.0, max_detections=7, timings=timings)
    assert len(dets) == 2 and set(timings) == {"backbone", "rpn", "heads", "masks"}
    for d in dets:
        assert len(d.scores) <= 7 and torch.all(d.scores[:-1] >= d.scores[1:])
        assert torch.all(d.left[:, 2] <= 300) and torch.all(d.left[:, 3] <= 90)
        assert d.mask_logits.shape == (len(d.scores), 28, 28)
        probs = d.mask_probabilities(180, 600, (2.0, 2.0, 2.0, 2.0))
        assert probs.shape == (len(d.scores), 180, 600) and float(probs.min()) >= 0 and float(probs.max()) <= 1
    floor = float(dets[0].scores.median()) if len(dets[0].scores) else 0.5
    high = model.detect(left, right, image_size=(90, 300), score_floor=floor, max_detections=7)[0]
    assert torch.all(high.scores > floor) and len(high.scores) <= len(dets[0].scores)


def test_box_voting_against_a_brute_force_mean() -> None:
    """Each kept pair is the score-weighted mean of the candidates whose left and right boxes both
    reach the IoU with its own (checked pair by pair with the devkit's IoU); a candidate on the same
    car in the left view but at another disparity does not move the pair."""
    rng = np.random.default_rng(3)
    base_l = np.array([[100.0, 50, 180, 100], [300, 60, 340, 90]])
    base_r = base_l - np.array([[20.0, 0, 20, 0], [8, 0, 8, 0]])
    left, right, scores = [], [], []
    for bl, br in zip(base_l, base_r):
        for _ in range(6):
            jitter = rng.normal(0, 2.0, 4)
            left.append(bl + jitter)
            right.append(br + jitter + rng.normal(0, 1.0, 4))
            scores.append(rng.uniform(0.2, 1.0))
    left.append(base_l[0] + 0.5)
    right.append(base_r[0] - np.array([30.0, 0, 30, 0]))  # the first car's left box, far right box
    scores.append(0.99)
    left, right, scores = (np.array(a) for a in (left, right, scores))
    kept = np.array([0, 6])
    tl, tr, ts = (torch.tensor(a, dtype=torch.float32) for a in (left, right, scores))
    got_l, got_r = _vote(tl, tr, ts, tl[kept], tr[kept], 0.8)
    voted = []
    for row, k in enumerate(kept):
        voters = [j for j in range(len(left))
                  if iou_2d(left[k][None], left[j][None])[0, 0] >= 0.8 and iou_2d(right[k][None], right[j][None])[0, 0] >= 0.8]
        assert k in voters and len(left) - 1 not in voters
        voted.append(len(voters))
        w = scores[voters] / scores[voters].sum()
        np.testing.assert_allclose(got_l[row].numpy(), w @ left[voters], atol=1e-4)
        np.testing.assert_allclose(got_r[row].numpy(), w @ right[voters], atol=1e-4)
    assert voted[0] > 1, "nothing voted for the first car"
    # voting at IoU 1 leaves every pair as it was
    same_l, same_r = _vote(tl, tr, ts, tl[kept], tr[kept], 1.0)
    assert torch.equal(same_l, tl[kept]) and torch.equal(same_r, tr[kept])


def test_detect_with_box_voting_keeps_scores_and_count() -> None:
    torch.manual_seed(0)
    model = StereoMaskRCNN(SMALL).eval()
    left, right = torch.randn(1, 3, 96, 320), torch.randn(1, 3, 96, 320)
    plain = model.detect(left, right, score_floor=0.0, max_detections=20)[0]
    voted = model.detect(left, right, score_floor=0.0, max_detections=20, box_vote=0.5)[0]
    assert torch.equal(plain.scores, voted.scores) and len(plain.scores) > 1
    assert voted.left.shape == plain.left.shape and not torch.equal(voted.left, plain.left)
    # a voted box stays on its own detection
    assert torch.all(box_iou(voted.left, plain.left).diagonal() >= 0.5)


def test_refinement_applies_the_box_head_again_to_its_own_pairs() -> None:
    """With the box head's offsets made constant, a second pass must move each pair by the box
    coder's decode of those offsets once more, relative to the first pass's left box (the reference
    of both views), clipped to the image; the scores stay the first pass's."""
    torch.manual_seed(0)
    model = StereoMaskRCNN(SMALL).eval()
    offsets = torch.tensor([0.05, -0.03, 0.1, -0.05, -0.2, 0.08])  # [du_l, dv, dw_l, dh, du_r, dw_r]
    with torch.no_grad():
        model.box_head.deltas.weight.zero_()
        model.box_head.deltas.bias.copy_(offsets)
    left, right = torch.randn(1, 3, 96, 320), torch.randn(1, 3, 96, 320)
    size = (90, 300)
    kwargs = dict(image_size=size, score_floor=0.0, nms=1.0, max_detections=500)
    once = model.detect(left, right, **kwargs)[0]
    assert len(once.scores) > 5
    twice = model.detect(left, right, refine_steps=1, **kwargs)[0]
    assert torch.equal(twice.scores, once.scores)
    coder = det_utils.BoxCoder(weights=(10.0, 10.0, 5.0, 5.0))
    d = offsets.repeat(len(once.left), 1)
    want_l = coder.decode_single(d[:, :4], once.left)
    want_r = coder.decode_single(torch.stack([d[:, 4], d[:, 1], d[:, 5], d[:, 3]], 1), once.left)
    clip = torch.tensor([size[1], size[0], size[1], size[0]], dtype=torch.float32)
    np.testing.assert_allclose(twice.left.numpy(), torch.minimum(want_l.clamp(min=0), clip).numpy(), atol=1e-3)
    np.testing.assert_allclose(twice.right.numpy(), torch.minimum(want_r.clamp(min=0), clip).numpy(), atol=1e-3)
    assert torch.equal(model.detect(left, right, refine_steps=0, **kwargs)[0].left, once.left)


def test_bf16_autocast_losses_are_finite_and_near_float32() -> None:
    """The demo trains under bf16 autocast (the tiny profile does not: CPUs without AMX emulate it
    slowly), so one step of both on the same weights: every loss finite, within bf16's rounding of
    float32's, and gradients in float32 for every parameter."""
    torch.manual_seed(0)
    model = StereoMaskRCNN(SMALL)
    left, right = torch.rand(1, 3, 64, 192), torch.rand(1, 3, 64, 192)
    t = _one_car_64x192()

    def losses(bf16: bool) -> dict[str, torch.Tensor]:
        gens = [torch.Generator().manual_seed(1)]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return model(left, right, [t], gens)

    full, half = losses(False), losses(True)
    for name in LOSS_NAMES:
        assert torch.isfinite(half[name]), name
        assert float(half[name].detach()) == pytest.approx(float(full[name].detach()), rel=0.1, abs=0.02), name
    sum(v.float() for v in half.values()).backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.parameters() if p.requires_grad)


@pytest.mark.parametrize("backbone", ["resnet18", "regnet_x_400mf"])
def test_backbone_pyramid_strides_and_channels(backbone: str) -> None:
    """Each trunk feeds the FPN its four stages at strides 4..32 with the channels it declares
    (checked by running the stages), and the whole model trains a step on it."""
    trunk, levels, channels = _trunk(backbone, 4)
    x = torch.randn(1, 3, 64, 128)
    outs = {}
    for name, child in trunk.named_children():
        x = child(x)
        if name in levels:
            outs[levels[name]] = x
        if len(outs) == 4:
            break
    assert [tuple(outs[str(i)].shape[1:]) for i in range(4)] == [
        (c, 64 // s, 128 // s) for c, s in zip(channels, (4, 8, 16, 32))]
    model = StereoMaskRCNN(StereoMaskRCNNConfig(**{**SMALL.to_dict(), "backbone": backbone}))
    feats = model.backbone(torch.randn(1, 3, 64, 128))
    assert [tuple(v.shape[-2:]) for v in feats.values()] == [(16, 32), (8, 16), (4, 8), (2, 4), (1, 2)]
    losses = model(torch.rand(1, 3, 64, 192), torch.rand(1, 3, 64, 192), [_one_car_64x192()])
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


@pytest.mark.parametrize("field,value,message", [
    ("backbone", "vgg", "smrcnn.backbone must be one of"), ("anchor_sizes", (8, 16), "smrcnn.anchor_sizes needs 5"),
    ("fpn_channels", 30, "smrcnn.fpn_channels = 30 is not a multiple"), ("image_scale", 0.0, "smrcnn.image_scale"),
    ("rpn_bg_iou", 0.9, "rpn_bg_iou <= rpn_fg_iou")])
def test_bad_configs_name_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        StereoMaskRCNNConfig(**{field: value})
