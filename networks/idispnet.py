"""iDispNet: the instance disparity network of Disp R-CNN (§3.2), a stacked-hourglass PSMNet.

PSMNet (Chang & Chen, "Pyramid Stereo Matching Network", CVPR 2018) applied to a pair of RoI crops
(left and right, both resized to ``roi_size`` x ``roi_size``). The network reads in four parts:

1. ``FeatureExtractor``: a 2D residual CNN down to 1/4 resolution, then spatial pyramid pooling
   (average pools at several scales, 1x1 conv, bilinear upsample, concat) fused to ``C`` channels.
2. ``build_cost_volume``: a concatenation cost volume over the disparity candidates at 1/4
   resolution, ``(B, 2C, D/4, H/4, W/4)``.
3. ``CostAggregation``: two 3D conv blocks and ``hourglasses`` stacked 3D hourglasses, one cost head
   per hourglass, each giving a cost ``(B, 1, D/4, H/4, W/4)``.
4. ``DisparityRegression``: trilinear upsampling to ``(D, H, W)``, softmax over ``D`` and the
   soft-argmin with the disparity bins ``[min_disp, max_disp)`` (a registered buffer).

Speed on CPU (the demo trains on 2 cores): the 3D part runs in ``channels_last_3d``, where
oneDNN's kernels for a few channels are about twice as fast as in the default layout, and the
trilinear upsampling is three separable matrix products (:func:`trilinear_upsample`) instead of
``F.interpolate``, whose CPU backward is a scalar loop; together a demo training step takes
about 0.6x the time (``disprcnn bench idisp-step``).

Sign convention (the project's one convention, see the calibration docstring): the left image is
the reference and a left pixel at column ``x`` matches the right pixel at column ``x - d``; ``d > 0``
for a point in front of the plane the RoI offset stands for. Instance disparities are relative to
the RoI offset, so they are signed: the range ``[min_disp, max_disp)`` is explicit and may start
below zero (paper: -48..48 px on 224 px RoIs).

Shapes: inputs ``(B, 3, H, W)`` with ``H`` and ``W`` multiples of 16 (1/4 resolution, then the
hourglass halves it twice); ``min_disp`` a multiple of 4 and ``max_disp - min_disp`` a multiple of 16
for the same reason. The module is device-agnostic: it never names a device, and every tensor it
makes follows its inputs or its buffers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from networks.configs import FEATURE_STRIDE, INPUT_MULTIPLE, IDispNetConfig
from networks.configs import check_disparity_range as _check_disparity_range

__all__ = [
    "IDispNetConfig",
    "IDispOutput",
    "IDispNet",
    "FeatureExtractor",
    "CostAggregation",
    "DisparityRegression",
    "build_cost_volume",
    "soft_argmin",
    "linear_upsample_matrix",
    "trilinear_upsample",
    "masked_smooth_l1",
    "count_parameters",
]


# ----------------------------------------------------------------------------------------------
# Output (the configuration is in networks.configs)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IDispOutput:
    """What iDispNet returns.

    ``disparity``: ``(B, H, W)`` the final estimate at input resolution (== ``stages[-1]``).
    ``stages``: one ``(B, H, W)`` estimate per hourglass, in order, in training mode (or with
    ``every_stage=True``); in eval mode the final one alone.
    ``probability``: ``(B, D, H, W)`` the final stage's softmax over the bins ``[min_disp, max_disp)``.
    """

    disparity: Tensor
    stages: tuple[Tensor, ...]
    probability: Tensor


# ----------------------------------------------------------------------------------------------
# 1. Feature extractor (2D)
# ----------------------------------------------------------------------------------------------


def _conv_bn2d(cin: int, cout: int, kernel: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv2d (no bias, "same" padding for stride 1) followed by batch norm."""
    padding = dilation * (kernel - 1) // 2
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    )


class _ResidualBlock(nn.Module):
    """Two 3x3 conv-bn with a ReLU between and an identity (or 1x1 projected) skip.

    As in PSMNet, no ReLU follows the sum.
    """

    def __init__(self, cin: int, cout: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = _conv_bn2d(cin, cout, 3, stride, dilation)
        self.conv2 = _conv_bn2d(cout, cout, 3, 1, dilation)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(x), inplace=True)) + self.skip(x)


def _residual_stage(cin: int, cout: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    layers = [_ResidualBlock(cin, cout, stride, dilation)]
    layers += [_ResidualBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class FeatureExtractor(nn.Module):
    """RGB ``(B, 3, H, W)`` -> fused features ``(B, C, H/4, W/4)``, PSMNet's 2D CNN and SPP module.

    On square crops pyramid level 1 pools to a single pixel per channel, so training (batch-norm
    statistics) needs ``B >= 2`` there; evaluation takes any batch.
    """

    def __init__(self, *, base_channels: int, feature_blocks: Sequence[int], spp_levels: Sequence[int]):
        super().__init__()
        c = base_channels
        n1, n2, n3, n4 = feature_blocks
        self.spp_levels = tuple(int(n) for n in spp_levels)
        self.stem = nn.Sequential(
            _conv_bn2d(3, c, 3, stride=2), nn.ReLU(inplace=True),  # 1/2
            _conv_bn2d(c, c, 3), nn.ReLU(inplace=True),  # 1/2
            _conv_bn2d(c, c, 3), nn.ReLU(inplace=True),  # 1/2
        )
        self.stage1 = _residual_stage(c, c, n1, stride=1, dilation=1)  # 1/2, C
        self.stage2 = _residual_stage(c, 2 * c, n2, stride=2, dilation=1)  # 1/4, 2C
        self.stage3 = _residual_stage(2 * c, 4 * c, n3, stride=1, dilation=1)  # 1/4, 4C
        self.stage4 = _residual_stage(4 * c, 4 * c, n4, stride=1, dilation=2)  # 1/4, 4C, dilated
        # One 1x1 conv per pyramid level, applied to the pooled stage-4 features.
        self.pyramid = nn.ModuleList(
            nn.Sequential(_conv_bn2d(4 * c, c, 1), nn.ReLU(inplace=True)) for _ in self.spp_levels
        )
        fused_in = 2 * c + 4 * c + c * len(self.spp_levels)
        self.fuse = nn.Sequential(
            _conv_bn2d(fused_in, 4 * c, 3), nn.ReLU(inplace=True),  # 1/4, 4C
            nn.Conv2d(4 * c, c, 1, bias=False),  # 1/4, C
        )
        self.out_channels = c

    def forward(self, image: Tensor) -> Tensor:
        x = self.stem(image)  # (B, C, H/2, W/2)
        x = self.stage1(x)  # (B, C, H/2, W/2)
        raw = self.stage2(x)  # (B, 2C, H/4, W/4)
        x = self.stage3(raw)  # (B, 4C, H/4, W/4)
        skip = self.stage4(x)  # (B, 4C, H/4, W/4)
        h, w = skip.shape[-2:]
        parts = [raw, skip]
        for level, branch in zip(self.spp_levels, self.pyramid):
            window = max(1, min(h, w) // level)
            pooled = F.avg_pool2d(skip, window, stride=window)  # (B, 4C, ~level, ~level*w/h)
            parts.append(F.interpolate(branch(pooled), size=(h, w), mode="bilinear", align_corners=False))
        return self.fuse(torch.cat(parts, dim=1))  # (B, C, H/4, W/4)


# ----------------------------------------------------------------------------------------------
# 2. Cost volume
# ----------------------------------------------------------------------------------------------


def build_cost_volume(left: Tensor, right: Tensor, shifts: Sequence[int]) -> Tensor:
    """Concatenation cost volume: ``(B, C, h, w)`` x2 -> ``(B, 2C, len(shifts), h, w)``.

    Slice ``k`` holds, at left column ``x``, ``concat(left[x], right[x - shifts[k]])`` where that right
    column exists and zeros elsewhere (both halves, as PSMNet does). Shifts are signed and in
    feature-map pixels: positive shifts look left in the right image, negative ones look right.
    """
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} must be equal (B,C,h,w)")
    b, c, h, w = left.shape
    slices = []
    for d in shifts:
        a = abs(int(d))
        if a >= w:  # no left column has a partner
            slices.append(left.new_zeros(b, 2 * c, h, w))
        elif d >= 0:  # left columns [d, w) against right columns [0, w - d)
            pair = torch.cat([left[..., a:], right[..., : w - a]], dim=1)
            slices.append(F.pad(pair, (a, 0)))
        else:  # left columns [0, w - a) against right columns [a, w)
            pair = torch.cat([left[..., : w - a], right[..., a:]], dim=1)
            slices.append(F.pad(pair, (0, a)))
    return torch.stack(slices, dim=2)


# ----------------------------------------------------------------------------------------------
# 3. Cost aggregation (3D)
# ----------------------------------------------------------------------------------------------


# The 3D layers' layout: oneDNN's CPU kernels for a few channels run about twice as fast in it.
AGGREGATION_MEMORY_FORMAT = torch.channels_last_3d


def _conv_bn3d(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3x3 Conv3d (no bias, padding 1) followed by batch norm."""
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout))


def _deconv_bn3d(cin: int, cout: int) -> nn.Sequential:
    """3x3x3 transposed conv doubling D, h and w exactly, followed by batch norm."""
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm3d(cout),
    )


class _Hourglass3d(nn.Module):
    """PSMNet's 3D hourglass: down twice, up twice, with skips to itself and to earlier hourglasses.

    ``forward(x, presqu, postsqu) -> (out, pre, post)``: ``pre`` (1/8) is added ``postsqu`` (the
    previous hourglass's ``post``) when given; ``post`` (1/8) adds ``presqu`` (the first hourglass's
    ``pre``) when given, else this hourglass's own ``pre``. Resolutions below are of the input image.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.down1 = nn.Sequential(_conv_bn3d(c, 2 * c, stride=2), nn.ReLU(inplace=True))  # 1/8
        self.conv1 = _conv_bn3d(2 * c, 2 * c)  # 1/8, ReLU after the skip sum
        self.down2 = nn.Sequential(_conv_bn3d(2 * c, 2 * c, stride=2), nn.ReLU(inplace=True))  # 1/16
        self.conv2 = nn.Sequential(_conv_bn3d(2 * c, 2 * c), nn.ReLU(inplace=True))  # 1/16
        self.up1 = _deconv_bn3d(2 * c, 2 * c)  # 1/8, ReLU after the skip sum
        self.up2 = _deconv_bn3d(2 * c, c)  # 1/4

    def forward(self, x: Tensor, presqu: Tensor | None, postsqu: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        pre = self.conv1(self.down1(x))  # (B, 2C, D/8, H/8, W/8)
        pre = F.relu(pre if postsqu is None else pre + postsqu)
        y = self.conv2(self.down2(pre))  # (B, 2C, D/16, H/16, W/16)
        post = F.relu(self.up1(y) + (pre if presqu is None else presqu))  # (B, 2C, D/8, H/8, W/8)
        return self.up2(post), pre, post  # (B, C, D/4, H/4, W/4)


class CostAggregation(nn.Module):
    """Cost volume ``(B, 2C, D/4, H/4, W/4)`` -> one cost ``(B, 1, D/4, H/4, W/4)`` per hourglass.

    Each hourglass refines the previous one's output (plus the stem's, a residual), and each head's
    cost adds the previous head's, as in PSMNet's stacked-hourglass model.
    """

    def __init__(self, *, base_channels: int, hourglasses: int) -> None:
        super().__init__()
        c = base_channels
        self.stem0 = nn.Sequential(
            _conv_bn3d(2 * c, c), nn.ReLU(inplace=True),  # 1/4
            _conv_bn3d(c, c), nn.ReLU(inplace=True),  # 1/4
        )
        self.stem1 = nn.Sequential(
            _conv_bn3d(c, c), nn.ReLU(inplace=True),  # 1/4
            _conv_bn3d(c, c),  # 1/4, residual
        )
        self.hourglasses = nn.ModuleList(_Hourglass3d(c) for _ in range(hourglasses))
        self.heads = nn.ModuleList(
            nn.Sequential(
                _conv_bn3d(c, c), nn.ReLU(inplace=True),  # 1/4
                nn.Conv3d(c, 1, 3, padding=1, bias=False),  # 1/4, one channel: the cost
            )
            for _ in range(hourglasses)
        )

    def forward(self, volume: Tensor) -> list[Tensor]:
        volume = volume.contiguous(memory_format=AGGREGATION_MEMORY_FORMAT)
        x = self.stem0(volume)  # (B, C, D/4, H/4, W/4)
        base = self.stem1(x) + x  # (B, C, D/4, H/4, W/4)
        costs: list[Tensor] = []
        y, first_pre, post = base, None, None
        for hourglass, head in zip(self.hourglasses, self.heads):
            out, pre, post = hourglass(y, first_pre, post)
            if first_pre is None:
                first_pre = pre
            y = out + base  # (B, C, D/4, H/4, W/4)
            cost = head(y)  # (B, 1, D/4, H/4, W/4)
            costs.append(cost if not costs else cost + costs[-1])
        return costs


# ----------------------------------------------------------------------------------------------
# 4. Disparity regression
# ----------------------------------------------------------------------------------------------


def soft_argmin(probability: Tensor, bins: Tensor) -> Tensor:
    """Expected disparity: ``(B, D, H, W)`` probabilities over ``bins`` ``(D,)`` -> ``(B, H, W)``."""
    if probability.dim() != 4 or probability.shape[1] != bins.numel():
        raise ValueError(f"probability {tuple(probability.shape)} does not match {bins.numel()} bins")
    return torch.einsum("bdhw,d->bhw", probability, bins.to(probability.dtype))


def linear_upsample_matrix(n_out: int, n_in: int, dtype: torch.dtype = torch.float32,
                           device: torch.device | str | None = None) -> Tensor:
    """``(n_out, n_in)`` matrix of 1D linear interpolation with ``align_corners=False``: row ``i``
    samples the input at ``(i + 0.5) n_in / n_out - 0.5`` (clamped at 0, the last sample repeated
    past the end), the rule of ``F.interpolate(..., size=...)``."""
    if n_out < 1 or n_in < 1:
        raise ValueError(f"sizes must be positive, got {n_out} from {n_in}")
    source = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp(min=0.0)
    lower = source.floor().to(torch.int64).clamp(max=n_in - 1)
    upper = (lower + 1).clamp(max=n_in - 1)
    frac = source - lower
    rows = torch.arange(n_out)
    matrix = torch.zeros(n_out, n_in, dtype=torch.float64)
    matrix.index_put_((rows, lower), 1.0 - frac, accumulate=True)
    matrix.index_put_((rows, upper), frac, accumulate=True)
    return matrix.to(dtype=dtype, device=device)


def trilinear_upsample(volume: Tensor, size: tuple[int, int, int]) -> Tensor:
    """``(B, d, h, w)`` -> ``(B, D, H, W)``: what ``F.interpolate(volume[:, None], size, "trilinear",
    align_corners=False)[:, 0]`` gives, as one matrix product per axis (trilinear interpolation is
    the product of three linear ones), which autograd differentiates with matrix products too."""
    if volume.dim() != 4:
        raise ValueError(f"volume must be (B, d, h, w), got {tuple(volume.shape)}")
    d, h, w = volume.shape[-3:]
    big_d, big_h, big_w = size
    dtype, device = volume.dtype, volume.device
    x = volume @ linear_upsample_matrix(big_w, w, dtype, device).T  # (B, d, h, W)
    x = linear_upsample_matrix(big_h, h, dtype, device) @ x  # (B, d, H, W)
    along_d = linear_upsample_matrix(big_d, d, dtype, device)
    return (along_d @ x.flatten(2)).unflatten(2, (big_h, big_w))  # (B, D, H, W)


class DisparityRegression(nn.Module):
    """Quarter-resolution cost ``(B, 1, D/4, H/4, W/4)`` -> (disparity ``(B, H, W)``, probability ``(B, D, H, W)``).

    Trilinear upsampling to ``(D, H, W)``, softmax over ``D`` (PSMNet applies it to the cost as a
    score, higher = likelier) and the soft-argmin over the bins ``[min_disp, max_disp)``.

    As in PSMNet, the upsampling uses ``align_corners=False``, so the quarter-resolution slot built
    at shift ``k`` (disparity ``4k``) is centred on the bin ``4k + 1.5``; the heads learn the offset.
    """

    bins: Tensor

    def __init__(self, *, min_disp: int, max_disp: int) -> None:
        super().__init__()
        _check_disparity_range(min_disp, max_disp)
        self.register_buffer("bins", torch.arange(min_disp, max_disp, dtype=torch.float32))

    def forward(self, cost: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        if cost.dim() != 5 or cost.shape[1] != 1:
            raise ValueError(f"cost must be (B, 1, D/4, H/4, W/4), got {tuple(cost.shape)}")
        full = trilinear_upsample(cost[:, 0], (self.bins.numel(), *size))  # (B, D, H, W)
        probability = F.softmax(full, dim=1)  # (B, D, H, W)
        return soft_argmin(probability, self.bins), probability


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


def _init_weights(module: nn.Module) -> None:
    """PSMNet's initialisation: He-normal convolutions (fan-out), unit batch-norm scales, zero biases."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            fan_out = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class IDispNet(nn.Module):
    """iDispNet: left and right RoI crops ``(B, 3, H, W)`` -> ``IDispOutput`` (see the module docstring)."""

    def __init__(
        self,
        *,
        base_channels: int,
        feature_blocks: Sequence[int],
        spp_levels: Sequence[int],
        hourglasses: int,
        min_disp: int,
        max_disp: int,
    ) -> None:
        super().__init__()
        _check_disparity_range(min_disp, max_disp)
        self.min_disp = int(min_disp)
        self.max_disp = int(max_disp)
        self.features = FeatureExtractor(
            base_channels=base_channels, feature_blocks=feature_blocks, spp_levels=spp_levels
        )
        self.aggregation = CostAggregation(base_channels=base_channels, hourglasses=hourglasses)
        self.regression = DisparityRegression(min_disp=min_disp, max_disp=max_disp)
        # Candidate shifts at 1/4 resolution: d/4 for d in [min_disp, max_disp) step 4.
        self.quarter_shifts = tuple(range(min_disp // FEATURE_STRIDE, max_disp // FEATURE_STRIDE))
        _init_weights(self)

    @classmethod
    def from_config(cls, config: IDispNetConfig) -> IDispNet:
        return cls(
            base_channels=config.base_channels,
            feature_blocks=config.feature_blocks,
            spp_levels=config.spp_levels,
            hourglasses=config.hourglasses,
            min_disp=config.min_disp,
            max_disp=config.max_disp,
        )

    @property
    def bins(self) -> Tensor:
        """The candidate disparities ``[min_disp, max_disp)`` at input resolution, ``(D,)``."""
        return self.regression.bins

    def forward(self, left: Tensor, right: Tensor, *, every_stage: bool | None = None) -> IDispOutput:
        """``every_stage`` (default: in training mode) regresses every hourglass's cost, which only
        the loss reads; otherwise only the last one (PSMNet's eval), whose result is the same bytes:
        the three regressions were over a third of a full-frame pass's time on a CPU."""
        if every_stage is None:
            every_stage = self.training
        if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
            raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} must be equal (B,3,H,W)")
        h, w = left.shape[-2:]
        if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE:
            raise ValueError(f"H and W must be multiples of {INPUT_MULTIPLE}, got {h} x {w}")
        feat_left = self.features(left)  # (B, C, H/4, W/4)
        feat_right = self.features(right)  # (B, C, H/4, W/4)
        volume = build_cost_volume(feat_left, feat_right, self.quarter_shifts)  # (B, 2C, D/4, H/4, W/4)
        costs = self.aggregation(volume)  # hourglasses x (B, 1, D/4, H/4, W/4)
        stages, probability = [], None
        for cost in costs if every_stage else costs[-1:]:
            disparity, probability = self.regression(cost, (h, w))  # (B, H, W), (B, D, H, W)
            stages.append(disparity)
        assert probability is not None
        return IDispOutput(disparity=stages[-1], stages=tuple(stages), probability=probability)


# ----------------------------------------------------------------------------------------------
# Loss and helpers
# ----------------------------------------------------------------------------------------------


def masked_smooth_l1(
    output: IDispOutput, target: Tensor, mask: Tensor, weights: Sequence[float], *, beta: float = 1.0
) -> Tensor:
    """``sum_k weights[k] * mean over mask pixels of smooth_l1(stages[k], target)``, a scalar.

    ``target`` ``(B, H, W)`` disparities in the network's convention; ``mask`` ``(B, H, W)`` bool, the
    pixels that carry a target (the instance mask). Pixels outside the mask are never read: their
    target values (even NaN) change neither the loss nor any gradient. With no mask pixel the loss is
    0 and still differentiable (zero gradients).
    """
    if len(weights) != len(output.stages):
        raise ValueError(f"{len(weights)} weights for {len(output.stages)} stages")
    shape = output.disparity.shape
    if target.shape != shape or mask.shape != shape:
        raise ValueError(f"target {tuple(target.shape)} and mask {tuple(mask.shape)} must be {tuple(shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be bool, got {mask.dtype}")
    picked = target[mask].to(output.disparity.dtype)
    if not torch.isfinite(picked).all():
        raise ValueError("target is not finite at some mask pixel")
    count = mask.sum().clamp(min=1).to(output.disparity.dtype)
    total = output.disparity.new_zeros(())
    for weight, stage in zip(weights, output.stages):
        total = total + weight * F.smooth_l1_loss(stage[mask], picked, reduction="sum", beta=beta)
    return total / count


def count_parameters(model: nn.Module, *, trainable_only: bool = False) -> int:
    """The number of parameters (buffers such as batch-norm statistics and the bins not included)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
