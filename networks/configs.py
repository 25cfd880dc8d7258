"""The networks' configurations and the checkpoint error, free of torch.

Profiles, the stage registry and the CLI read these to validate settings and compute version ids;
keeping them apart from the modules that build the networks lets `disprcnn`, its data stages and
their worker processes start without importing torch and torchvision (about 6 s each on 2 cores).
The network modules re-export them under their old names.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["StereoMaskRCNNConfig", "BACKBONES", "IDispNetConfig", "check_disparity_range", "FEATURE_STRIDE",
           "HOURGLASS_STRIDE", "INPUT_MULTIPLE", "Box3DConfig", "MEAN_CAR_HWL", "TrainSchedule", "CheckpointError"]

# The stereo Mask R-CNN's trunks (networks.smrcnn maps each to its torchvision constructor).
BACKBONES = ("resnet18", "resnet34", "resnet50", "resnet101", "regnet_x_400mf", "regnet_x_800mf")


# ----------------------------------------------------------------------------------------------
# The stereo Mask R-CNN
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoMaskRCNNConfig:
    """The architecture (profile section ``[smrcnn]``): every size is part of the version id.
    Pixel sizes are in the network's input pixels (after ``image_scale``)."""

    backbone: str = "resnet18"
    fpn_channels: int = 64
    norm_groups: int = 16  # GroupNorm groups of the backbone, FPN and mask head
    image_scale: float = 0.5  # input images are resized by this before the network
    anchor_sizes: tuple[int, ...] = (12, 24, 48, 96, 192)  # one per FPN level, P2..P6
    aspect_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # height / width
    rpn_fg_iou: float = 0.7
    rpn_bg_iou: float = 0.3
    rpn_batch: int = 256
    rpn_pre_nms: int = 1000
    rpn_post_nms_train: int = 500
    rpn_post_nms_test: int = 300
    rpn_nms: float = 0.7
    roi_batch: int = 128
    roi_fg_iou: float = 0.5
    roi_positive_fraction: float = 0.25
    representation: int = 256
    mask_convs: int = 4
    mask_channels: int = 64

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"smrcnn.backbone must be one of {', '.join(BACKBONES)}, got {self.backbone!r}")
        if len(self.anchor_sizes) != 5:
            raise ValueError(f"smrcnn.anchor_sizes needs 5 sizes (P2..P6), got {list(self.anchor_sizes)}")
        if not 0 < self.image_scale <= 2:
            raise ValueError(f"smrcnn.image_scale must be in (0, 2], got {self.image_scale}")
        for name in ("fpn_channels", "mask_channels"):
            if getattr(self, name) % self.norm_groups:
                raise ValueError(f"smrcnn.{name} = {getattr(self, name)} is not a multiple of norm_groups "
                                 f"= {self.norm_groups}")
        if not 0 <= self.rpn_bg_iou <= self.rpn_fg_iou <= 1 or not 0 < self.roi_fg_iou <= 1:
            raise ValueError("smrcnn IoU thresholds must satisfy 0 <= rpn_bg_iou <= rpn_fg_iou <= 1 and "
                             "0 < roi_fg_iou <= 1")

    @classmethod
    def from_dict(cls, raw: dict) -> "StereoMaskRCNNConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------------
# iDispNet
# ----------------------------------------------------------------------------------------------

#: Resolution of the features and of the cost volume relative to the input.
FEATURE_STRIDE = 4
#: The hourglass halves the quarter-resolution volume twice, so H/4, W/4 and D/4 must divide by 4.
HOURGLASS_STRIDE = 4
INPUT_MULTIPLE = FEATURE_STRIDE * HOURGLASS_STRIDE


@dataclass(frozen=True)
class IDispNetConfig:
    """Hyper-parameters of iDispNet, declared once.

    ``base_channels`` C sets every width as in PSMNet: residual stages C, 2C, 4C, 4C; pyramid branches
    C; fused features C; cost volume 2C; 3D aggregation C (2C inside the hourglasses).
    ``feature_blocks`` counts the residual blocks of the four 2D stages (1/2, 1/4, 1/4, 1/4 dilated).
    ``spp_levels`` are the pyramid's pooling levels relative to the feature map: level ``n`` pools
    with a square window of ``min(h, w) // n`` quarter-resolution pixels (PSMNet's 64, 32, 16, 8 on the
    64 x 128 features of a 256 x 512 input are levels 1, 2, 4, 8).
    ``min_disp``/``max_disp``: the candidate disparities ``[min_disp, max_disp)`` in pixels at the
    input (RoI) resolution, signed. ``loss_weights``: one weight per hourglass output, in order.
    ``roi_size``: the side of the square RoI crops the network is trained on.
    """

    base_channels: int = 32
    feature_blocks: tuple[int, int, int, int] = (3, 16, 3, 3)
    spp_levels: tuple[int, ...] = (1, 2, 4, 8)
    hourglasses: int = 3
    min_disp: int = -48
    max_disp: int = 48
    loss_weights: tuple[float, ...] = (0.5, 0.7, 1.0)
    roi_size: int = 224

    def __post_init__(self) -> None:
        if self.base_channels < 1:
            raise ValueError(f"base_channels must be positive, got {self.base_channels}")
        if len(self.feature_blocks) != 4 or min(self.feature_blocks) < 1:
            raise ValueError(f"feature_blocks needs four counts >= 1, got {self.feature_blocks}")
        if not self.spp_levels or min(self.spp_levels) < 1:
            raise ValueError(f"spp_levels needs levels >= 1, got {self.spp_levels}")
        if self.hourglasses < 1:
            raise ValueError(f"hourglasses must be >= 1, got {self.hourglasses}")
        if len(self.loss_weights) != self.hourglasses:
            raise ValueError(
                f"{len(self.loss_weights)} loss_weights for {self.hourglasses} hourglasses"
            )
        check_disparity_range(self.min_disp, self.max_disp)
        if self.roi_size % INPUT_MULTIPLE:
            raise ValueError(f"roi_size must be a multiple of {INPUT_MULTIPLE}, got {self.roi_size}")

    @property
    def num_disparities(self) -> int:
        """D, the number of candidate disparities at input resolution."""
        return self.max_disp - self.min_disp

    @classmethod
    def paper(cls) -> IDispNetConfig:
        """PSMNet's size (stacked hourglass, ~5.2 M parameters), 224 px RoIs, disparities -48..48."""
        return cls()

    @classmethod
    def demo(cls) -> IDispNetConfig:
        """A much smaller network for a CPU demo: 8 channels, one block per stage, 112 px RoIs.

        The range -16..16 (32 bins): with render-pseudo-gt's unclipped RoI pairs, 99.9 % of the demo
        pseudo-GT's instance disparities at 112 px lie within -9..+12 (the paper's -48..48 at
        224 px is a wider margin, three times the cost volume)."""
        return cls(
            base_channels=8,
            feature_blocks=(1, 1, 1, 1),
            min_disp=-16,
            max_disp=16,
            roi_size=112,
        )

    @classmethod
    def tiny(cls) -> IDispNetConfig:
        """The smallest useful network, for tests: 4 channels, two hourglasses, 32 px RoIs."""
        return cls(
            base_channels=4,
            feature_blocks=(1, 1, 1, 1),
            spp_levels=(1, 2),
            hourglasses=2,
            min_disp=-8,
            max_disp=8,
            loss_weights=(0.7, 1.0),
            roi_size=32,
        )


def check_disparity_range(min_disp: int, max_disp: int) -> None:
    if min_disp >= max_disp:
        raise ValueError(f"empty disparity range [{min_disp}, {max_disp})")
    if min_disp % FEATURE_STRIDE:
        raise ValueError(f"min_disp must be a multiple of {FEATURE_STRIDE}, got {min_disp}")
    if (max_disp - min_disp) % INPUT_MULTIPLE:
        raise ValueError(
            f"max_disp - min_disp must be a multiple of {INPUT_MULTIPLE}, got {max_disp - min_disp}"
        )


# ----------------------------------------------------------------------------------------------
# The 3D detector
# ----------------------------------------------------------------------------------------------

# KITTI's mean Car size (h, w, l) over the train split, the class mean F-PointNet regresses against.
MEAN_CAR_HWL = (1.52, 1.63, 3.88)


@dataclass(frozen=True)
class Box3DConfig:
    """The detector's architecture (profile section ``[box3d]``); part of the version id."""

    num_points: int = 512  # points sampled per instance (with replacement where it has fewer)
    heading_bins: int = 12
    width: float = 0.5  # channel multiplier of F-PointNet v1's layer widths
    norm_groups: int = 8
    refine: bool = True  # the canonical second stage
    mean_size: tuple[float, float, float] = MEAN_CAR_HWL
    # loss weights: residuals are normalised (F-PointNet weighs them 20 x), corners in metres
    residual_weight: float = 10.0
    corner_weight: float = 1.0
    depth_scale: float = 40.0  # the centroid's depth enters the heads as depth / depth_scale

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_size", tuple(float(v) for v in self.mean_size))
        if self.num_points < 8 or self.heading_bins < 2 or self.norm_groups < 1:
            raise ValueError("num_points >= 8, heading_bins >= 2 and norm_groups >= 1 are required")
        if not 0 < self.width <= 4:
            raise ValueError(f"width must be in (0, 4], got {self.width}")
        if len(self.mean_size) != 3 or min(self.mean_size) <= 0:
            raise ValueError(f"mean_size must be three positive sizes (h, w, l), got {self.mean_size}")
        if self.residual_weight < 0 or self.corner_weight < 0 or self.depth_scale <= 0:
            raise ValueError("loss weights must be >= 0 and depth_scale > 0")

    def channels(self, n: int) -> int:
        """F-PointNet's width ``n`` scaled, rounded to a multiple of the GroupNorm groups."""
        g = self.norm_groups
        return max(g, int(round(n * self.width / g)) * g)


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainSchedule:
    """What to train and how often to log, validate and checkpoint (all counts are optimiser steps).

    ``batch_size`` is the *global* batch, split evenly over the ranks of a distributed run.
    ``warmup_steps`` must be smaller than ``steps`` (the peak rate is reached at step
    ``warmup_steps``). ``val_every = 0`` validates only after the last step; the last step always
    logs, validates and checkpoints.
    """

    steps: int
    batch_size: int
    lr: float
    warmup_steps: int
    weight_decay: float
    min_lr_ratio: float
    checkpoint_every: int
    log_every: int
    val_every: int
    keep_checkpoints: int = 2
    grad_clip: float = 0.0
    seed: int = 0
    optimizer: str = "adamw"  # "adamw", or "sgd" with momentum 0.9 (the detectors' papers)

    def __post_init__(self) -> None:
        def integer(name: str, minimum: int) -> int:
            value = getattr(self, name)
            # bool is an int subclass; True steps is a config bug, not 1.
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"TrainSchedule.{name} must be an int, got {value!r}")
            if value < minimum:
                raise ValueError(f"TrainSchedule.{name} must be >= {minimum}, got {value}")
            return value

        def real(name: str, lo: float, hi: float = math.inf, lo_open: bool = False) -> None:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"TrainSchedule.{name} must be a finite number, got {value!r}")
            if value < lo or (lo_open and value == lo) or value > hi:
                bound = f"> {lo}" if lo_open else f">= {lo}"
                bound += f" and <= {hi}" if hi != math.inf else ""
                raise ValueError(f"TrainSchedule.{name} must be {bound}, got {value}")

        steps = integer("steps", 1)
        integer("batch_size", 1)
        real("lr", 0.0, lo_open=True)
        if integer("warmup_steps", 0) >= steps:
            raise ValueError(f"TrainSchedule.warmup_steps must be < steps ({steps}), got {self.warmup_steps}: "
                             "the peak learning rate would never be reached")
        real("weight_decay", 0.0)
        real("min_lr_ratio", 0.0, 1.0)
        integer("checkpoint_every", 1)
        integer("log_every", 1)
        integer("val_every", 0)
        integer("keep_checkpoints", 1)
        real("grad_clip", 0.0)
        if self.optimizer not in ("adamw", "sgd"):
            raise ValueError(f"TrainSchedule.optimizer must be 'adamw' or 'sgd', got {self.optimizer!r}")
        integer("seed", 0)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message always names the file."""
