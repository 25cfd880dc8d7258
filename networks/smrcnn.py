"""The stereo Mask R-CNN of Disp R-CNN §3.1 (after Stereo R-CNN, Li et al. 2019), from torchvision's
detection parts, trained from scratch.

* **Backbone:** a torchvision ResNet or RegNetX (``weights=None``) with GroupNorm, which suits
  from-scratch training with a batch of a few images, and an FPN (levels P2..P5 plus a max-pooled
  P6), shared by the left and the right image (one pass over both).
* **Stereo RPN:** per FPN level the left and right features are concatenated; a 3x3 conv, then per
  anchor an objectness and six offsets ``[du_l, dv, dw_l, dh, du_r, dw_r]``: the left box
  (``du_l, dv, dw_l, dh``) and the right box, which shares its rows (``du_r, dv, dw_r, dh``).
  Anchors are matched against the *union* of each object's left and right box.
* **Stereo box head:** ``MultiScaleRoIAlign`` on the left features with the left box and on the right
  features with the right box, concatenated, two FC layers, the car score and the refined six
  offsets. A proposal matches a GT pair by the smaller of its left and right IoU.
* **Mask head** on the left RoI features (14 x 14 -> 28 x 28 logits), Mask R-CNN's layout.

Objects whose right box or mask is unknown (``right_valid`` / ``mask_valid`` false: pseudo-GT
could not render them) keep their left box and take no part in the right-box and mask losses.

The network works in its input's pixels: the caller resizes (``networks.smrcnn_data``) and scales
boxes back.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import regnet, resnet
from torchvision.models.detection import _utils as det_utils
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import paste_masks_in_image, project_masks_on_boxes
from torchvision.ops import MultiScaleRoIAlign, box_iou
from torchvision.ops import boxes as box_ops
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from networks.configs import BACKBONES, StereoMaskRCNNConfig

__all__ = ["StereoMaskRCNNConfig", "StereoMaskRCNN", "StereoTargets", "Detections", "union_boxes",
           "stereo_iou", "LOSS_NAMES", "SIZE_DIVISIBLE"]

SIZE_DIVISIBLE = 32
LOSS_NAMES = ("rpn_objectness", "rpn_box", "classifier", "box", "mask")
# RegNetX-400MF's trunk (group convolutions of width 16) runs in a third of ResNet-18's trunk time on
# a CPU: the tiny profile's; the demo trained worse with it at 1.3x the steps (docs/notebook.md).
# Their stage widths are multiples of 16, so norm_groups = 1, 2, 4, 8 or 16 divides each.
_BACKBONES: dict[str, Callable[..., nn.Module]] = {
    "resnet18": resnet.resnet18, "resnet34": resnet.resnet34, "resnet50": resnet.resnet50,
    "resnet101": resnet.resnet101, "regnet_x_400mf": regnet.regnet_x_400mf,
    "regnet_x_800mf": regnet.regnet_x_800mf}
assert tuple(_BACKBONES) == BACKBONES, "networks.configs.BACKBONES lists the trunks built here"


def _trunk(name: str, groups: int) -> tuple[nn.Module, dict[str, str], list[int]]:
    """The classification network without its head, as a module whose children include the four
    stages at strides 4, 8, 16, 32 (what ``BackboneWithFPN`` takes): the module, which children
    feed the FPN (child -> level name) and their channels."""
    net = _BACKBONES[name](weights=None, norm_layer=_group_norm(groups))
    if isinstance(net, resnet.ResNet):
        stages = ["layer1", "layer2", "layer3", "layer4"]
    else:  # RegNet: a stem, then trunk_output's block1..block4
        net = nn.Sequential(OrderedDict([("stem", net.stem), *net.trunk_output.named_children()]))
        stages = ["block1", "block2", "block3", "block4"]
    channels = []
    for stage in stages:
        convs = [m for m in getattr(net, stage).modules() if isinstance(m, nn.Conv2d)]
        channels.append(convs[-1].out_channels)
    return net, {stage: str(i) for i, stage in enumerate(stages)}, channels


@dataclass
class StereoTargets:
    """One image's GT, in network pixels: left and right boxes (G, 4), which right boxes and masks
    are known, and the masks (G, H, W) uint8 (rows of unknown masks are ignored)."""

    left: torch.Tensor
    right: torch.Tensor
    right_valid: torch.Tensor  # (G,) bool
    masks: torch.Tensor  # (G, H, W) uint8
    mask_valid: torch.Tensor  # (G,) bool


@dataclass
class Detections:
    """One image's detections, in network pixels, best first."""

    left: torch.Tensor  # (K, 4)
    right: torch.Tensor  # (K, 4)
    scores: torch.Tensor  # (K,)
    mask_logits: torch.Tensor  # (K, 28, 28)

    def mask_probabilities(self, height: int, width: int, to_image: Sequence[float] = (1.0, 1.0, 1.0, 1.0)
                           ) -> torch.Tensor:
        """(K, height, width) float32 mask probabilities pasted into an image of that size (0
        outside each box); ``to_image`` (sx, sy, sx, sy) maps the left boxes from network pixels
        to it."""
        if not len(self.scores):
            return torch.zeros((0, height, width))
        probs = self.mask_logits.float().sigmoid()[:, None]
        boxes = self.left.float() * torch.tensor(to_image, dtype=torch.float32)
        return paste_masks_in_image(probs, boxes, (height, width), padding=1)[:, 0]


def union_boxes(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """The smallest boxes holding each left and right box pair."""
    return torch.stack([torch.minimum(left[:, 0], right[:, 0]), torch.minimum(left[:, 1], right[:, 1]),
                        torch.maximum(left[:, 2], right[:, 2]), torch.maximum(left[:, 3], right[:, 3])], dim=1)


def stereo_iou(left_a: torch.Tensor, right_a: torch.Tensor, left_b: torch.Tensor, right_b: torch.Tensor,
               right_valid_b: torch.Tensor | None = None) -> torch.Tensor:
    """(A, B) IoU of box pairs: the smaller of the left and the right IoU (the left one alone for
    a ``b`` whose right box is unknown)."""
    iou = box_iou(left_a, left_b)
    right = box_iou(right_a, right_b)
    if right_valid_b is not None:
        right = torch.where(right_valid_b[None, :], right, iou)
    return torch.minimum(iou, right)


def _nonzero(mask: torch.Tensor) -> torch.Tensor:
    return torch.nonzero(mask, as_tuple=False).reshape(-1)


def _balanced_sample(labels: torch.Tensor, batch: int, positive_fraction: float,
                     generator: torch.Generator | None) -> torch.Tensor:
    """Indices of at most ``batch`` elements, at most ``positive_fraction`` of them positive
    (label 1), the rest negative (label 0); -1 is never sampled. Random subsets drawn from
    ``generator``, in index order."""
    pos, neg = _nonzero(labels == 1), _nonzero(labels == 0)
    n_pos = min(len(pos), int(batch * positive_fraction))
    n_neg = min(len(neg), batch - n_pos)
    pos = pos[torch.randperm(len(pos), generator=generator)[:n_pos]]
    neg = neg[torch.randperm(len(neg), generator=generator)[:n_neg]]
    return torch.sort(torch.cat([pos, neg])).values


def _group_norm(groups: int) -> Callable[[int], nn.Module]:
    return lambda channels: nn.GroupNorm(min(groups, channels), channels)


def _to_pairs(deltas6: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[du_l, dv, dw_l, dh, du_r, dw_r] -> the left and right (dx, dy, dw, dh) of a box coder."""
    left = deltas6[..., 0:4]
    right = torch.stack([deltas6[..., 4], deltas6[..., 1], deltas6[..., 5], deltas6[..., 3]], dim=-1)
    return left, right


def _encode6(coder: det_utils.BoxCoder, left: torch.Tensor, right: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    tl = coder.encode_single(left, ref)
    tr = coder.encode_single(right, ref)
    return torch.cat([tl, tr[:, 0:1], tr[:, 2:3]], dim=1)


def _decode6(coder: det_utils.BoxCoder, deltas6: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    dl, dr = _to_pairs(deltas6)
    return coder.decode_single(dl, ref), coder.decode_single(dr, ref)


def _delta_loss(pred6: torch.Tensor, target6: torch.Tensor, right_valid: torch.Tensor, beta: float) -> torch.Tensor:
    """Smooth L1 over the six offsets, the right box's two only where it is known (a sum)."""
    per = F.smooth_l1_loss(pred6, target6, beta=beta, reduction="none")
    weight = torch.ones_like(per)
    weight[:, 4:] = right_valid[:, None].to(per.dtype)
    return (per * weight).sum()


class StereoRPNHead(nn.Module):
    def __init__(self, channels: int, anchors_per_location: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, channels, 3, padding=1)
        self.objectness = nn.Conv2d(channels, anchors_per_location, 1)
        self.deltas = nn.Conv2d(channels, anchors_per_location * 6, 1)
        for layer in (self.conv, self.objectness, self.deltas):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    def forward(self, left: list[torch.Tensor], right: list[torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """Per image, every anchor's objectness (N, M) and offsets (N, M, 6), levels in order
        (H, W, A within a level, as AnchorGenerator lays anchors out), and each level's M."""
        logits, deltas, counts = [], [], []
        for fl, fr in zip(left, right):
            t = F.relu(self.conv(torch.cat([fl, fr], dim=1)))
            n, a, h, w = t.shape[0], self.objectness.out_channels, t.shape[2], t.shape[3]
            logits.append(self.objectness(t).permute(0, 2, 3, 1).reshape(n, -1))
            deltas.append(self.deltas(t).view(n, a, 6, h, w).permute(0, 3, 4, 1, 2).reshape(n, -1, 6))
            counts.append(h * w * a)
        return torch.cat(logits, 1), torch.cat(deltas, 1), counts


class StereoBoxHead(nn.Module):
    def __init__(self, channels: int, resolution: int, representation: int) -> None:
        super().__init__()
        self.fc6 = nn.Linear(2 * channels * resolution * resolution, representation)
        self.fc7 = nn.Linear(representation, representation)
        self.score = nn.Linear(representation, 2)
        self.deltas = nn.Linear(representation, 6)
        nn.init.normal_(self.score.weight, std=0.01)
        nn.init.normal_(self.deltas.weight, std=0.001)
        nn.init.zeros_(self.score.bias)
        nn.init.zeros_(self.deltas.bias)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([left, right], dim=1).flatten(1)
        x = F.relu(self.fc7(F.relu(self.fc6(x))))
        return self.score(x), self.deltas(x)


class MaskHead(nn.Module):
    def __init__(self, in_channels: int, channels: int, convs: int, groups: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for k in range(convs):
            layers += [nn.Conv2d(in_channels if k == 0 else channels, channels, 3, padding=1, bias=False),
                       nn.GroupNorm(groups, channels), nn.ReLU(inplace=True)]
        self.convs = nn.Sequential(*layers)
        self.up = nn.ConvTranspose2d(channels, channels, 2, stride=2)
        self.logits = nn.Conv2d(channels, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.logits(F.relu(self.up(self.convs(x))))[:, 0]


class StereoMaskRCNN(nn.Module):
    """``forward(left, right, targets)`` -> the five losses (training) ;
    ``detect(left, right)`` -> one :class:`Detections` per image (eval mode).

    ``left``/``right``: float (N, 3, H, W) normalised images of one size (network pixels)."""

    def __init__(self, config: StereoMaskRCNNConfig) -> None:
        super().__init__()
        self.config = c = config
        trunk, levels, widths = _trunk(c.backbone, c.norm_groups)
        self.backbone = BackboneWithFPN(trunk, levels, widths, c.fpn_channels, extra_blocks=LastLevelMaxPool(),
                                        norm_layer=_group_norm(c.norm_groups))
        self.anchors = AnchorGenerator(tuple((s,) for s in c.anchor_sizes), (tuple(c.aspect_ratios),) * 5)
        self.rpn_head = StereoRPNHead(c.fpn_channels, len(c.aspect_ratios))
        self.rpn_coder = det_utils.BoxCoder((1.0, 1.0, 1.0, 1.0))
        self.rpn_matcher = det_utils.Matcher(c.rpn_fg_iou, c.rpn_bg_iou, allow_low_quality_matches=True)
        self.box_pool = MultiScaleRoIAlign(["0", "1", "2", "3"], 7, 2)
        self.box_head = StereoBoxHead(c.fpn_channels, 7, c.representation)
        self.box_coder = det_utils.BoxCoder((10.0, 10.0, 5.0, 5.0))
        self.roi_matcher = det_utils.Matcher(c.roi_fg_iou, c.roi_fg_iou, allow_low_quality_matches=False)
        self.mask_pool = MultiScaleRoIAlign(["0", "1", "2", "3"], 14, 2)
        self.mask_head = MaskHead(c.fpn_channels, c.mask_channels, c.mask_convs, c.norm_groups)

    # -- shared parts ------------------------------------------------------------------------
    def _features(self, left: torch.Tensor, right: torch.Tensor):
        n = left.shape[0]
        feats = self.backbone(torch.cat([left, right], dim=0))
        fl = {k: v[:n] for k, v in feats.items()}
        fr = {k: v[n:] for k, v in feats.items()}
        return fl, fr

    def _rpn(self, left: torch.Tensor, fl: dict, fr: dict):
        h, w = left.shape[-2:]
        levels = list(fl)
        logits, deltas, counts = self.rpn_head([fl[k] for k in levels], [fr[k] for k in levels])
        anchors = self.anchors(ImageList(left, [(h, w)] * left.shape[0]), [fl[k] for k in levels])
        return logits, deltas, counts, anchors

    def _proposals(self, logits, deltas, counts, anchors, size, training: bool):
        c = self.config
        post = c.rpn_post_nms_train if training else c.rpn_post_nms_test
        level_of = torch.cat([torch.full((m,), i, dtype=torch.int64) for i, m in enumerate(counts)])
        out = []
        for obj, d6, anc in zip(logits.detach(), deltas.detach(), anchors):
            keep_idx = []
            start = 0
            for m in counts:
                k = min(c.rpn_pre_nms, m)
                keep_idx.append(obj[start:start + m].topk(k).indices + start)
                start += m
            idx = torch.cat(keep_idx)
            left, right = _decode6(self.rpn_coder, d6[idx].float(), anc[idx])
            left, right = box_ops.clip_boxes_to_image(left, size), box_ops.clip_boxes_to_image(right, size)
            union = union_boxes(left, right)
            ok = box_ops.remove_small_boxes(union, 1e-3)
            ok = ok[((left[ok, 2] - left[ok, 0]) > 1e-3) & ((right[ok, 2] - right[ok, 0]) > 1e-3)]
            score = obj[idx][ok].float()
            keep = box_ops.batched_nms(union[ok], score, level_of[idx][ok], c.rpn_nms)[:post]
            out.append((left[ok][keep], right[ok][keep], score[keep]))
        return out

    # -- training ----------------------------------------------------------------------------
    def forward(self, left: torch.Tensor, right: torch.Tensor, targets: list[StereoTargets],
                generators: list[torch.Generator] | None = None) -> dict[str, torch.Tensor]:
        """The five losses, each the mean over the images of that image's loss, so that a batch
        split across processes (DistributedDataParallel averages their gradients) trains as the
        whole batch does. ``generators``: one per image for its anchor and RoI sampling (the
        global RNG without)."""
        size = tuple(left.shape[-2:])
        gens = generators if generators is not None else [None] * len(targets)
        fl, fr = self._features(left, right)
        logits, deltas, counts, anchors = self._rpn(left, fl, fr)
        per_image: dict[str, list[torch.Tensor]] = {name: [] for name in LOSS_NAMES}
        for i, (anc, t) in enumerate(zip(anchors, targets)):
            obj, box = self._rpn_loss(logits[i].float(), deltas[i].float(), anc, t, gens[i])
            per_image["rpn_objectness"].append(obj)
            per_image["rpn_box"].append(box)
        proposals = self._proposals(logits, deltas, counts, anchors, size, training=True)
        boxes_l, boxes_r, labels, matched, reg, right_valid = [], [], [], [], [], []
        for (pl, pr, _), t, gen in zip(proposals, targets, gens):
            # The GT pairs join the proposals (Mask R-CNN's practice: every object has a positive).
            pl = torch.cat([pl, t.left.to(pl.dtype)])
            pr = torch.cat([pr, torch.where(t.right_valid[:, None], t.right, t.left).to(pr.dtype)])
            if len(t.left):
                q = self.roi_matcher(stereo_iou(pl, pr, t.left, t.right, t.right_valid).T)
            else:
                q = torch.full((len(pl),), -1, dtype=torch.int64)
            lab = (q >= 0).to(torch.int64)
            chosen = _balanced_sample(lab, self.config.roi_batch, self.config.roi_positive_fraction, gen)
            pl, pr, q, lab = pl[chosen], pr[chosen], q[chosen].clamp(min=0), lab[chosen]
            boxes_l.append(pl)
            boxes_r.append(pr)
            labels.append(lab)
            matched.append(q)
            if len(t.left):
                reg.append(_encode6(self.box_coder, t.left[q], t.right[q], pl))
                right_valid.append(t.right_valid[q])
            else:
                reg.append(torch.zeros((len(pl), 6)))
                right_valid.append(torch.zeros(len(pl), dtype=torch.bool))
        shapes = [size] * len(targets)
        score, d6 = self._box_outputs(fl, fr, boxes_l, boxes_r, shapes)
        start = 0
        for lab, target6, rv in zip(labels, reg, right_valid):
            sl = slice(start, start + len(lab))
            start += len(lab)
            per_image["classifier"].append(F.cross_entropy(score[sl].float(), lab) if len(lab) else score.sum() * 0.0)
            fg = _nonzero(lab > 0)
            per_image["box"].append(_delta_loss(d6[sl][fg].float(), target6[fg], rv[fg], 1.0 / 9) / max(len(lab), 1))
        per_image["mask"] = self._mask_losses(fl, boxes_l, labels, matched, targets, shapes)
        return {name: torch.stack(values).mean() for name, values in per_image.items()}

    def _rpn_loss(self, logits: torch.Tensor, deltas: torch.Tensor, anchors: torch.Tensor, t: StereoTargets,
                  generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """One image's objectness and offset losses over its sampled anchors."""
        if len(t.left):
            union = union_boxes(t.left, torch.where(t.right_valid[:, None], t.right, t.left))
            q = self.rpn_matcher(box_iou(union, anchors))
            lab = (q >= 0).to(torch.int64)
            lab[q == det_utils.Matcher.BETWEEN_THRESHOLDS] = -1
            g = q.clamp(min=0)
            reg = _encode6(self.rpn_coder, t.left[g], t.right[g], anchors)
            right_valid = t.right_valid[g]
        else:
            lab = torch.zeros(len(anchors), dtype=torch.int64)
            reg = torch.zeros((len(anchors), 6))
            right_valid = torch.zeros(len(anchors), dtype=torch.bool)
        sampled = _balanced_sample(lab, self.config.rpn_batch, 0.5, generator)
        pos = sampled[lab[sampled] > 0]
        objectness = F.binary_cross_entropy_with_logits(logits[sampled], lab[sampled].to(logits.dtype))
        box = _delta_loss(deltas[pos], reg[pos], right_valid[pos], 1.0 / 9) / max(len(sampled), 1)
        return objectness, box

    def _mask_losses(self, fl, boxes_l, labels, matched, targets, shapes) -> list[torch.Tensor]:
        """Per image, the mean mask loss of its positive RoIs whose car has a mask (0 without)."""
        rois, idx = [], []
        for pl, lab, q, t in zip(boxes_l, labels, matched, targets):
            keep = _nonzero((lab > 0) & (t.mask_valid[q] if len(t.left) else torch.zeros_like(lab, dtype=torch.bool)))
            rois.append(pl[keep])
            idx.append(q[keep])
        zero = sum(p.sum() for p in self.mask_head.parameters()) * 0.0  # keeps every parameter in the graph
        if sum(len(r) for r in rois) == 0:
            return [zero] * len(targets)
        logits = self.mask_head(self.mask_pool(fl, rois, shapes)).float()
        side = logits.shape[-1]
        out, start = [], 0
        for r, i, t in zip(rois, idx, targets):
            if not len(r):
                out.append(zero)
                continue
            target = project_masks_on_boxes(t.masks.to(torch.float32), r, i, side)
            out.append(F.binary_cross_entropy_with_logits(logits[start:start + len(r)], target) + zero)
            start += len(r)
        return out

    # -- inference ---------------------------------------------------------------------------
    @torch.no_grad()
    def detect(self, left: torch.Tensor, right: torch.Tensor, image_size: tuple[int, int] | None = None,
               score_floor: float = 0.05, nms: float = 0.5, max_detections: int = 50,
               box_vote: float = 0.0, refine_steps: int = 0,
               timings: dict[str, float] | None = None) -> list[Detections]:
        """Detections per image: those scoring above ``score_floor``, after NMS of the left boxes
        at IoU ``nms``, at most ``max_detections``, best first; boxes are clipped to ``image_size``
        (the images before padding; default their padded size). With ``box_vote`` > 0 each kept
        pair becomes the score-weighted mean of the candidate pairs whose left and right boxes both
        overlap its own at IoU >= ``box_vote`` (itself included), its score unchanged. With
        ``refine_steps`` > 0 the box head is applied again that many times to its own decoded pairs
        (iterative box regression), each pass refining the pairs of the one before; the scores stay
        those of the first pass, the one the classifier was trained on (proposals). ``timings`` (if
        given) gains the seconds of each part."""
        size = tuple(image_size) if image_size is not None else tuple(left.shape[-2:])
        clock = _Clock(timings)
        fl, fr = self._features(left, right)
        clock("backbone")
        logits, deltas, counts, anchors = self._rpn(left, fl, fr)
        proposals = self._proposals(logits, deltas, counts, anchors, size, training=False)
        clock("rpn")
        shapes = [tuple(left.shape[-2:])] * left.shape[0]
        lefts, rights = [p[0] for p in proposals], [p[1] for p in proposals]
        score, d6 = self._box_outputs(fl, fr, lefts, rights, shapes)
        prob = F.softmax(score.float(), -1)[:, 1]
        for step in range(refine_steps + 1):
            if step:
                _, d6 = self._box_outputs(fl, fr, lefts, rights, shapes)
            pairs = self._decode_pairs(d6, lefts, size)
            lefts, rights = [bl for bl, _ in pairs], [br for _, br in pairs]
        out, start = [], 0
        for bl, br in pairs:
            n = len(bl)
            s = prob[start:start + n]
            start += n
            ok = _nonzero((s > score_floor) & ((bl[:, 2] - bl[:, 0]) > 1e-2) & ((bl[:, 3] - bl[:, 1]) > 1e-2)
                                   & ((br[:, 2] - br[:, 0]) > 1e-2))
            cand_l, cand_r, cand_s = bl[ok], br[ok], s[ok]
            keep = box_ops.nms(cand_l, cand_s, nms)[:max_detections]
            left_kept, right_kept = cand_l[keep], cand_r[keep]
            if box_vote > 0 and len(keep):
                left_kept, right_kept = _vote(cand_l, cand_r, cand_s, left_kept, right_kept, box_vote)
            out.append(Detections(left_kept, right_kept, cand_s[keep], torch.zeros((len(keep), 28, 28))))
        clock("heads")
        if any(len(d.scores) for d in out):
            logits = self.mask_head(self.mask_pool(fl, [d.left for d in out], shapes)).float()
            start = 0
            for d in out:
                d.mask_logits = logits[start:start + len(d.scores)]
                start += len(d.scores)
        clock("masks")
        return out

    def _box_outputs(self, fl: dict, fr: dict, lefts: list[torch.Tensor], rights: list[torch.Tensor],
                     shapes: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
        """The stereo box head on each image's pairs: class logits and the six offsets per RoI."""
        return self.box_head(self.box_pool(fl, lefts, shapes), self.box_pool(fr, rights, shapes))

    def _decode_pairs(self, d6: torch.Tensor, references: list[torch.Tensor], size: tuple[int, int]
                      ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The box head's offsets (all images' RoIs, in order) decoded against each image's left
        reference boxes, both views clipped to ``size``."""
        out, start = [], 0
        for ref in references:
            bl, br = _decode6(self.box_coder, d6[start:start + len(ref)].float(), ref)
            start += len(ref)
            out.append((box_ops.clip_boxes_to_image(bl, size), box_ops.clip_boxes_to_image(br, size)))
        return out


def _vote(left: torch.Tensor, right: torch.Tensor, scores: torch.Tensor, left_kept: torch.Tensor,
          right_kept: torch.Tensor, iou: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Box voting for stereo pairs: each kept pair, the score-weighted mean of the candidates whose
    left and right boxes both reach ``iou`` with its own. A candidate pair must agree on both views,
    so that a box of the right car at the wrong disparity does not move the right box."""
    voters = (box_ops.box_iou(left_kept, left) >= iou) & (box_ops.box_iou(right_kept, right) >= iou)
    weights = voters.to(scores.dtype) * scores[None]
    weights = weights / weights.sum(1, keepdim=True)
    return weights @ left, weights @ right


class _Clock:
    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings, self.t = timings, time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + now - self.t
            self.t = now
