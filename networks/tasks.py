"""What the networks train on, as ``networks.training.TrainTask`` objects, and the one launcher
that runs them in this process or under ``torchrun``.

* :class:`RoITask`: iDispNet on stereo RoI crops of the pseudo-GT (instance disparity on mask pixels).
* :class:`FullFrameTask`: the same architecture on random full-frame crops with sparse LiDAR targets
  (the paper's full-frame PSMNet row).
* :class:`StereoDetectionTask`: the stereo Mask R-CNN on whole frames.
* :class:`Box3DTask`: the 3D detector on instance point clouds.

:func:`launch` writes the task's payload and spec into the work directory and trains it in a fresh
child process, ``python -m networks.tasks SPEC`` (``nproc = 1``), or starts ``python -m
torch.distributed.run --standalone --nproc_per_node N -m networks.tasks SPEC``: every rank rebuilds
the same task from the payload and calls the same ``networks.training.train``, so one code path
serves both (gloo on CPU, NCCL on GPU). The one-process training runs in a child because the
3D detectors trained at about half their speed late in a long ``make all`` process, with the same
thread count and the same weights (docs/notebook.md, 2026-12-25); ``DISPRCNN_TRAIN_PROCESS=same``
trains in the calling process instead (a debugger, the tests).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from torch import nn

from fileio.atomic import atomic_write_text, atomic_write_with
from fileio.lifetime import die_with_parent, tied_command
from networks.box3d import BOX3D_LOSS_NAMES, Box3DConfig, Box3DNet, box3d_losses, mirrored_heading
from networks.cloud_data import CloudSet, canonical_iou, sample_points
from networks.configs import StereoMaskRCNNConfig
from networks.contention import ADAPTIVE_ENV, BUSY_CORES, PASSIVE, PolicySwitch, adaptive_wait_enabled, other_cores_now
from networks.idispnet import INPUT_MULTIPLE, IDispNet, IDispNetConfig, masked_smooth_l1
from networks.instance_data import (
    RoISet,
    normalise,
    pad_to_multiple,
    random_crop_origin,
)
from networks.roi_align import photometric_jitter
from networks.training import (
    CheckpointError,
    TrainResult,
    TrainSchedule,
    distributed_env,
    fixed_threads,
    train,
)

if TYPE_CHECKING:
    from networks.smrcnn_data import StereoFrameSet

# The stereo Mask R-CNN's modules (torchvision's detection parts) are imported where its task needs
# them, so that the ranks and children of the other trainings start without torchvision.

PAYLOAD = "payload.pt"
SPEC = "spec.json"
RESULT = "result.json"
ERROR = "error.json"  # a training child's error of a type in CHILD_ERRORS, for its parent to raise
# Set to a file path, a training of nproc > 1 prepares its payload, writes its spec's path there and
# waits for ranks started elsewhere (several nodes) instead of starting torchrun itself.
EXTERNAL_LAUNCH_ENV = "DISPRCNN_EXTERNAL_LAUNCH"
# "fresh" (default): a one-process training runs in a child process; "same": in the caller's.
TRAIN_PROCESS_ENV = "DISPRCNN_TRAIN_PROCESS"
# Set for a training child: the pid of the process that started it, so the child dies with it.
PARENT_PID_ENV = "DISPRCNN_TRAIN_PARENT"
CHILD_ERRORS: dict[str, type[Exception]] = {e.__name__: e for e in (CheckpointError, FloatingPointError, ValueError,
                                                                    TypeError)}


class RoITask:
    """iDispNet on RoI samples; validation reports EPE in image pixels (crop EPE times w / S)."""

    kind = "roi"

    def __init__(self, config: IDispNetConfig, train_set: RoISet, val_set: RoISet, jitter: float,
                 eval_batch: int = 16) -> None:
        if not len(train_set):
            raise ValueError("no training RoI: every instance was rejected (see rois.parquet)")
        self.config, self.train_set, self.val_set = config, train_set, val_set
        self.jitter, self.eval_batch = jitter, eval_batch

    def build_model(self) -> nn.Module:
        return IDispNet.from_config(self.config)

    def num_samples(self) -> int:
        return len(self.train_set)

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        device = next(model.parameters()).device
        s = self.train_set
        left, right = s.left[indices].to(torch.float32), s.right[indices].to(torch.float32)
        if self.jitter > 0:
            left, right = photometric_jitter(left, right, generator, brightness=self.jitter, contrast=self.jitter,
                                             value_range=(0.0, 255.0))
        out = model(normalise(left).to(device), normalise(right).to(device))
        return masked_smooth_l1(out, s.target[indices].to(device), s.valid[indices].to(device), self.config.loss_weights)

    def validate(self, model: nn.Module) -> dict[str, float]:
        if not len(self.val_set):
            return {}
        device = next(model.parameters()).device
        pixel_sum, pixels, per_roi = 0.0, 0, []
        s = self.val_set
        for start in range(0, len(s), self.eval_batch):
            sl = slice(start, start + self.eval_batch)
            pred = model(normalise(s.left[sl]).to(device), normalise(s.right[sl]).to(device)).disparity.cpu()
            err = (pred - s.target[sl]).abs().to(torch.float64) * s.scale[sl][:, None, None]
            for e, v in zip(err, s.valid[sl]):
                if v.any():
                    pixel_sum += float(e[v].sum())
                    pixels += int(v.sum())
                    per_roi.append(float(e[v].mean()))
        return {"pixel_epe": pixel_sum / max(pixels, 1), "object_epe": sum(per_roi) / max(len(per_roi), 1)}


@dataclass
class FullFrameSet:
    """Full-frame pairs with sparse disparity: images uint8 (N, 3, H, W); the targets as flat
    (frame, row, col, disparity) lists so that 300 KITTI frames stay small."""

    left: torch.Tensor
    right: torch.Tensor
    frame: torch.Tensor  # (M,) int64
    row: torch.Tensor  # (M,) int64
    col: torch.Tensor  # (M,) int64
    disparity: torch.Tensor  # (M,) float32

    def __len__(self) -> int:
        return int(self.left.shape[0])

    def dense(self, k: int) -> torch.Tensor:
        """Frame k's target, (H, W) float32, 0 = no measurement."""
        h, w = self.left.shape[-2:]
        out = torch.zeros((h, w))
        sel = self.frame == k
        out[self.row[sel], self.col[sel]] = self.disparity[sel]
        return out


class FullFrameTask:
    """The full-frame network on random ``crop`` windows (PSMNet trains on 256 x 512 crops);
    validation runs whole frames, padded to a multiple of 16, against their sparse targets."""

    kind = "full_frame"

    def __init__(self, config: IDispNetConfig, train_set: FullFrameSet, val_set: FullFrameSet,
                 crop: tuple[int, int], jitter: float) -> None:
        if not len(train_set):
            raise ValueError("no training frame for the full-frame network")
        if config.min_disp != 0:
            raise ValueError("the full-frame network's disparity range must start at 0")
        self.config, self.train_set, self.val_set = config, train_set, val_set
        self.crop, self.jitter = tuple(crop), jitter
        self._dense: dict[int, torch.Tensor] = {}

    def build_model(self) -> nn.Module:
        return IDispNet.from_config(self.config)

    def num_samples(self) -> int:
        return len(self.train_set)

    def _target(self, k: int) -> torch.Tensor:
        if k not in self._dense:
            self._dense[k] = self.train_set.dense(k)
        return self._dense[k]

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        device = next(model.parameters()).device
        h, w = self.train_set.left.shape[-2:]
        ch, cw = self.crop
        lefts, rights, targets = [], [], []
        for k in indices.tolist():
            top, x0 = random_crop_origin(h, w, self.crop, generator)
            lefts.append(self.train_set.left[k, :, top:top + ch, x0:x0 + cw])
            rights.append(self.train_set.right[k, :, top:top + ch, x0:x0 + cw])
            targets.append(self._target(k)[top:top + ch, x0:x0 + cw])
        left, right = torch.stack(lefts).to(torch.float32), torch.stack(rights).to(torch.float32)
        if self.jitter > 0:
            left, right = photometric_jitter(left, right, generator, brightness=self.jitter, contrast=self.jitter,
                                             value_range=(0.0, 255.0))
        target = torch.stack(targets)
        valid = (target > 0) & (target < self.config.max_disp - 1)
        out = model(normalise(left).to(device), normalise(right).to(device))
        return masked_smooth_l1(out, target.to(device), valid.to(device), self.config.loss_weights)

    def validate(self, model: nn.Module) -> dict[str, float]:
        if not len(self.val_set):
            return {}
        device = next(model.parameters()).device
        err_sum, n = 0.0, 0
        for k in range(len(self.val_set)):
            pred = predict_full_frame(model, self.val_set.left[k:k + 1], self.val_set.right[k:k + 1], device)[0]
            target = self.val_set.dense(k)
            v = target > 0
            err_sum += float((pred[v] - target[v]).abs().sum())
            n += int(v.sum())
        return {"pixel_epe": err_sum / max(n, 1)}


def predict_full_frame(model: nn.Module, left: torch.Tensor, right: torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """Disparity (B, H, W) of uint8 full frames (B, 3, H, W), padded to a multiple of 16 and cropped back."""
    lp, (h, w) = pad_to_multiple(normalise(left), INPUT_MULTIPLE)
    rp, _ = pad_to_multiple(normalise(right), INPUT_MULTIPLE)
    return model(lp.to(device), rp.to(device)).disparity[:, :h, :w].cpu()


def predict_full_frames(model: nn.Module, pairs: list[tuple[torch.Tensor, torch.Tensor]], batch: int,
                        device: torch.device | str) -> list[torch.Tensor]:
    """Each (left, right) uint8 (1, 3, H, W) pair's disparity (H, W), every forward pass holding
    exactly ``batch`` frames: frames of one size go together and a short pass is filled with copies
    of its last frame. A frame's bytes then depend on neither its neighbours nor the chunking (each
    sample's kernels are the same at one batch size), and batch 1, where oneDNN's rule for small
    inputs picks PyTorch's slow 3D convolutions, is avoided: about 1.4x the throughput at 2."""
    out: list = [None] * len(pairs)
    by_size: dict[tuple, list[int]] = {}
    for k, (left, _) in enumerate(pairs):
        by_size.setdefault(tuple(left.shape), []).append(k)
    for members in by_size.values():
        for first in range(0, len(members), batch):
            chosen = members[first:first + batch]
            filled = chosen + [chosen[-1]] * (batch - len(chosen))
            disp = predict_full_frame(model, torch.cat([pairs[k][0] for k in filled]),
                                      torch.cat([pairs[k][1] for k in filled]), device)
            for slot, k in enumerate(chosen):
                out[k] = disp[slot]
    return out


class StereoDetectionTask:
    """The stereo Mask R-CNN on whole frames at network scale: the sum of its five losses (each
    one logged as ``loss_<name>``), photometric jitter shared by both views (no flip: a flipped
    pair swaps the views, and the pseudo-GT masks exist for the left view only), bf16 autocast
    where ``bf16``."""

    kind = "smrcnn"
    # Every rank gets the step's rank-0 generator and takes its slice of the global batch's draws, so
    # N processes train as one does with the same global batch (see ``loss``).
    shares_step_generator = True

    def __init__(self, config: StereoMaskRCNNConfig, train_set: StereoFrameSet, jitter: float, bf16: bool) -> None:
        if not len(train_set):
            raise ValueError("no training frame for the stereo Mask R-CNN")
        self.config, self.train_set, self.jitter, self.bf16 = config, train_set, jitter, bf16
        self.loss_terms: dict[str, float] = {}

    def build_model(self) -> nn.Module:
        from networks.smrcnn import StereoMaskRCNN

        return StereoMaskRCNN(self.config)

    def num_samples(self) -> int:
        return len(self.train_set)

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        from networks.smrcnn import LOSS_NAMES
        from networks.smrcnn_data import batch_inputs

        device = next(model.parameters()).device
        s = self.train_set
        rank, world, _ = distributed_env()
        per = len(indices)
        # One seed per sample of the global batch; this rank's samples are positions rank * per ...
        seeds = torch.randint(0, 2**62, (per * world,), generator=generator)[rank * per:(rank + 1) * per]
        gens = [torch.Generator().manual_seed(int(x)) for x in seeds]
        left, right = s.left[indices].to(torch.float32), s.right[indices].to(torch.float32)
        if self.jitter > 0:
            pairs = [photometric_jitter(left[k:k + 1], right[k:k + 1], g, brightness=self.jitter, contrast=self.jitter,
                                        value_range=(0.0, 255.0)) for k, g in enumerate(gens)]
            left, right = torch.cat([a for a, _ in pairs]), torch.cat([b for _, b in pairs])
        lp, rp = batch_inputs(left, right)
        targets = [s.targets(int(k)) for k in indices]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.bf16):
            losses = model(lp.to(device), rp.to(device), targets, gens)
        self.loss_terms = {name: float(losses[name].detach()) for name in LOSS_NAMES}
        return sum(losses[name].float() for name in LOSS_NAMES)

    def validate(self, model: nn.Module) -> dict[str, float]:
        return {}


class Box3DTask:
    """The 3D detector on instance clouds: ``num_points`` drawn per instance and step, a mirror
    about the centroid ray's vertical plane with probability 1/2 where ``flip`` (x -> -x, the
    canonical heading ``ry -> pi - ry``: the mirrored scene is as valid as the real one), the sum
    of the losses of ``networks.box3d`` (each logged). The confidence's target is the 3D IoU of the
    refined box with its GT, computed by the devkit's overlap on the detached boxes. Validation:
    the mean 3D IoU of the val instances with a GT box and the share of them at >= 0.7."""

    kind = "box3d"

    def __init__(self, config: Box3DConfig, train_set: CloudSet, val_set: CloudSet, flip: bool) -> None:
        if not len(train_set):
            raise ValueError("no training instance for the 3D detector")
        self.config, self.train_set, self.val_set, self.flip = config, train_set, val_set, flip
        self.loss_terms: dict[str, float] = {}

    def build_model(self) -> nn.Module:
        return Box3DNet(self.config)

    def num_samples(self) -> int:
        return len(self.train_set)

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        device = next(model.parameters()).device
        s = self.train_set
        points = sample_points(s, indices, self.config.num_points, generator)
        target = s.target[indices].clone()
        if self.flip:
            mirror = torch.rand(len(indices), generator=generator) < 0.5
            points[mirror, :, 0] *= -1
            target[mirror, 0] *= -1
            target[mirror, 6] = mirrored_heading(target[mirror, 6])
        target, has = target.to(device), s.has_target[indices].to(device)
        out = model(points.to(device), s.depth[indices].to(device))
        iou = None
        if out.iou_logit is not None:
            iou = torch.from_numpy(canonical_iou(out.boxes.detach().cpu().numpy(), target.cpu().numpy()))
            iou = torch.where(has.cpu(), iou, torch.zeros_like(iou)).to(device)
        unwrapped = model.module if hasattr(model, "module") else model
        losses = box3d_losses(unwrapped, out, target, has, iou)
        self.loss_terms = {name: float(losses[name].detach()) for name in BOX3D_LOSS_NAMES}
        return sum(losses[name] for name in BOX3D_LOSS_NAMES)

    def validate(self, model: nn.Module) -> dict[str, float]:
        s = self.val_set
        keep = torch.nonzero(s.has_target).flatten() if len(s) else torch.zeros(0, dtype=torch.int64)
        if not len(keep):
            return {}
        device = next(model.parameters()).device
        generator = torch.Generator().manual_seed(0)
        ious = []
        for start in range(0, len(keep), 256):
            idx = keep[start:start + 256]
            out = model(sample_points(s, idx, self.config.num_points, generator).to(device), s.depth[idx].to(device))
            ious.append(canonical_iou(out.boxes.cpu().numpy(), s.target[idx].numpy()))
        iou = np.concatenate(ious)
        return {"iou_3d": float(iou.mean()), "share_iou_0_7": float((iou >= 0.7).mean())}


# ------------------------------------------------------------------------------------------------
# One launcher, one or N processes
# ------------------------------------------------------------------------------------------------


def _task_from_payload(payload: dict):
    if payload["kind"] == "box3d":
        return Box3DTask(Box3DConfig(**payload["config"]), CloudSet(**payload["train"]), CloudSet(**payload["val"]),
                         payload["flip"])
    if payload["kind"] == "smrcnn":
        from networks.smrcnn_data import StereoFrameSet

        return StereoDetectionTask(StereoMaskRCNNConfig.from_dict(payload["config"]),
                                   StereoFrameSet(**payload["train"]), payload["jitter"], payload["bf16"])
    config = IDispNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in payload["config"].items()})
    if payload["kind"] == "roi":
        return RoITask(config, RoISet(**payload["train"]), RoISet(**payload["val"]), payload["jitter"])
    return FullFrameTask(config, FullFrameSet(**payload["train"]), FullFrameSet(**payload["val"]),
                         tuple(payload["crop"]), payload["jitter"])


def _fields(data) -> dict:
    # Not dataclasses.asdict: that deep-copies every tensor of the sample set before saving it.
    return {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}


def _payload(task) -> dict:
    if task.kind == "box3d":
        return {"kind": task.kind, "config": dataclasses.asdict(task.config), "flip": task.flip,
                "train": _fields(task.train_set), "val": _fields(task.val_set)}
    if task.kind == "smrcnn":
        return {"kind": task.kind, "config": task.config.to_dict(), "jitter": task.jitter, "bf16": task.bf16,
                "train": _fields(task.train_set)}
    out = {"kind": task.kind, "config": dataclasses.asdict(task.config), "jitter": task.jitter,
           "train": _fields(task.train_set), "val": _fields(task.val_set)}
    if task.kind == "full_frame":
        out["crop"] = list(task.crop)
    return out


def fresh_process_enabled(environ: dict[str, str] | None = None) -> bool:
    """Whether a one-process training runs in a fresh child process (``DISPRCNN_TRAIN_PROCESS``:
    ``fresh``, the default, or ``same``)."""
    value = (os.environ if environ is None else environ).get(TRAIN_PROCESS_ENV, "fresh")
    if value not in ("fresh", "same"):
        raise ValueError(f"{TRAIN_PROCESS_ENV} must be 'fresh' or 'same', got {value!r}")
    return value == "fresh"


def launch(task, schedule: TrainSchedule, out_dir: Path, nproc: int = 1, progress: bool = True,
           description: str = "train", threads: int | None = None, fresh_process: bool | None = None) -> dict:
    """Train ``task`` into ``out_dir`` with ``nproc`` processes; returns the log's last row plus
    ``steps``, ``resumed_from`` and ``seconds``. The payload (the samples) is written once to
    ``out_dir/payload.pt`` for the child processes and removed when training ends. ``threads``:
    torch's intra-op threads per process (CPU kernels reduce in thread-dependent order, so the
    weights' bytes depend on it); None keeps torch's default. ``fresh_process`` (default: from
    ``DISPRCNN_TRAIN_PROCESS``): whether a one-process training runs in a child process."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if nproc < 1:
        raise ValueError(f"nproc must be >= 1, got {nproc}")
    if nproc == 1:
        fresh = fresh_process_enabled() if fresh_process is None else fresh_process
        _remove_hand_over_files(out_dir)  # of a launch that was killed: its payload is rewritten
        if adaptive_wait_enabled():
            return _launch_by_load(task, schedule, out_dir, progress, description, threads, fresh=fresh)
        if not fresh:
            with fixed_threads(threads):
                return _result_summary(train(task, schedule, out_dir, progress=progress, description=description))
        try:
            _write_payload(task, schedule, out_dir, progress, description)
            return _train_child(out_dir, threads, switch_from=None)
        finally:
            _remove_hand_over_files(out_dir)
    _write_payload(task, schedule, out_dir, progress, description, nproc=nproc)
    if os.environ.get(EXTERNAL_LAUNCH_ENV):
        return _await_external_ranks(out_dir, nproc, Path(os.environ[EXTERNAL_LAUNCH_ENV]))
    env = dict(os.environ)
    # The ranks share the machine's cores: by default an equal share each.
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", "networks.tasks", str(out_dir / SPEC)]
    done = subprocess.run(tied_command(cmd), env=env)  # a kill -9 of the stage ends torchrun and its ranks
    if done.returncode != 0:
        raise RuntimeError(f"torchrun with {nproc} processes failed (exit {done.returncode}): {' '.join(cmd)}")
    summary = json.loads((out_dir / RESULT).read_text())
    (out_dir / PAYLOAD).unlink()
    return summary


def _await_external_ranks(out_dir: Path, nproc: int, spec_pointer: Path, poll_seconds: float = 2.0) -> dict:
    """Several nodes: the ranks are started by someone else (``srun torchrun --nnodes ...``, see
    cluster/slurm/train_multinode.sbatch), this process only prepared the payload. Write the spec's
    path to ``spec_pointer`` for them and wait for rank 0's result (or a rank's error)."""
    for stale in (RESULT, ERROR):  # of an earlier coordinator of this version that was killed
        (out_dir / stale).unlink(missing_ok=True)
    spec_pointer.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(spec_pointer, str(out_dir / SPEC) + "\n")
    print(f"waiting for {nproc} ranks started elsewhere: torchrun ... -m networks.tasks {out_dir / SPEC}",
          file=sys.stderr, flush=True)
    while not (out_dir / RESULT).exists():
        if (out_dir / ERROR).exists():
            error = json.loads((out_dir / ERROR).read_text())
            raise CHILD_ERRORS[error["type"]](error["message"])
        time.sleep(poll_seconds)
    summary = json.loads((out_dir / RESULT).read_text())
    (out_dir / PAYLOAD).unlink(missing_ok=True)
    spec_pointer.unlink(missing_ok=True)
    return summary


def _write_payload(task, schedule: TrainSchedule, out_dir: Path, progress: bool, description: str,
                   **extra) -> None:
    atomic_write_with(out_dir / PAYLOAD, lambda handle: torch.save(_payload(task), handle))
    spec = {"schedule": dataclasses.asdict(schedule), "out_dir": str(out_dir), "progress": progress,
            "description": description, **extra}
    (out_dir / SPEC).write_text(json.dumps(spec, indent=1))


def _launch_by_load(task, schedule: TrainSchedule, out_dir: Path, progress: bool, description: str,
                    threads: int | None, passive: bool | None = None,
                    switch: Callable[[bool], Callable[[int], bool]] | None = None, fresh: bool = True) -> dict:
    """One training process at a time, each under the wait policy the machine's load asks for
    (``networks.contention``): libgomp's default or ``PASSIVE``, handing over to a fresh process
    under the other policy at a checkpoint whenever the load crosses a threshold for a while.
    ``fresh``: the default-policy parts run in a child process too (else in this one).
    ``passive``: the first policy (default: from half a second's sample of the load);
    ``switch(passive)``: the stop rule of a process under that policy in this process (default:
    ``PolicySwitch``), for the tests."""
    others = None
    if passive is None:
        others = other_cores_now()
        passive = others is not None and others >= BUSY_CORES
    start = {"wait_policy_at_start": PASSIVE if passive else "default",
             "other_cores_at_start": None if others is None else round(others, 3)}
    switch = switch or (lambda p: PolicySwitch(p))
    switches: list[dict] = []
    segments: list[dict] = []
    try:
        while True:
            if passive or fresh:
                if not (out_dir / PAYLOAD).exists():
                    _write_payload(task, schedule, out_dir, progress, description)
                summary = _train_child(out_dir, threads, switch_from=PASSIVE if passive else "default")
            else:
                rule = switch(False)
                with fixed_threads(threads):
                    summary = _result_summary(train(task, schedule, out_dir, progress=progress,
                                                    description=description, should_stop=rule))
                summary["other_cores"] = getattr(rule, "other_cores", None)
            segments.append(summary)
            if summary["steps"] >= schedule.steps:
                break
            passive = not passive
            cores = summary.get("other_cores")
            switches.append({"step": summary["steps"], "to": PASSIVE if passive else "default",
                             "other_cores": None if cores is None else round(float(cores), 3)})
    finally:
        _remove_hand_over_files(out_dir)
    summary = {k: v for k, v in segments[-1].items() if k != "other_cores"}
    summary.update(resumed_from=segments[0]["resumed_from"],
                   seconds=round(sum(float(seg["seconds"]) for seg in segments), 2), **start,
                   wait_policy_switches=switches)
    return summary


def _remove_hand_over_files(out_dir: Path) -> None:
    # They are the launch's, not the version's: a published training keeps none of them.
    for name in (PAYLOAD, SPEC, RESULT, ERROR):
        (out_dir / name).unlink(missing_ok=True)


def _train_child(out_dir: Path, threads: int | None, switch_from: str | None) -> dict:
    """Train (or go on training) in a fresh process from the payload and spec in ``out_dir``; its
    result summary. ``switch_from``: the wait policy it runs under, ``PASSIVE`` or ``"default"``,
    and it stops at a checkpoint when the load asks for the other one (``steps`` below the
    schedule's then); None: the environment's policy, no switching."""
    spec = json.loads((out_dir / SPEC).read_text())
    spec["switch_from"] = switch_from
    spec["threads"] = threads
    (out_dir / SPEC).write_text(json.dumps(spec, indent=1))
    env = {**os.environ, PARENT_PID_ENV: str(os.getpid())}
    if switch_from is not None:
        env.pop(ADAPTIVE_ENV, None)
        if switch_from == PASSIVE:
            env["OMP_WAIT_POLICY"] = PASSIVE
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    for stale in (RESULT, ERROR):
        (out_dir / stale).unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "networks.tasks", str(out_dir / SPEC)]
    done = subprocess.run(cmd, env=env)
    if (out_dir / ERROR).exists():  # the child's error, raised here as it would be in one process
        error = json.loads((out_dir / ERROR).read_text())
        raise CHILD_ERRORS[error["type"]](error["message"])
    if done.returncode != 0:
        policy = f" under OMP_WAIT_POLICY={PASSIVE}" if switch_from == PASSIVE else ""
        raise RuntimeError(f"the training process{policy} failed (exit {done.returncode}): {' '.join(cmd)}")
    return json.loads((out_dir / RESULT).read_text())


def _die_with_parent() -> None:
    """A training child started by ``_train_child`` ends when its parent does (a ``kill -9`` of the
    stage): else it would go on writing checkpoints beside the rerun that resumes them. A torchrun
    rank ends with its torchrun, which ``launch`` ties to the stage the same way."""
    parent = os.environ.pop(PARENT_PID_ENV, None)
    if parent is not None:
        die_with_parent(int(parent))
    elif os.environ.get("TORCHELASTIC_RUN_ID") is not None:  # torchrun's agent is the parent
        die_with_parent(os.getppid())


def _result_summary(result: TrainResult) -> dict:
    last = result.log[-1] if result.log else {}
    return {**{k: v for k, v in last.items() if k != "step"}, "steps": result.steps,
            "resumed_from": result.resumed_from, "seconds": round(result.seconds, 2),
            "checkpoint": result.checkpoint.name}


def _main(spec_path: str) -> None:
    _die_with_parent()
    spec = json.loads(Path(spec_path).read_text())
    out_dir = Path(spec["out_dir"])
    payload = torch.load(out_dir / PAYLOAD, weights_only=True)
    task = _task_from_payload(payload)
    # A process under one wait policy hands over when the load asks for the other (_launch_by_load).
    switch_from = spec.get("switch_from")
    rule = PolicySwitch(passive=switch_from == PASSIVE) if switch_from else None
    rank, world_size, _ = distributed_env()
    if spec.get("nproc") not in (None, world_size):
        # The global batch splits over the ranks and the version names their number.
        message = f"this training was prepared for {spec['nproc']} ranks, torchrun started {world_size}"
        if rank == 0:
            atomic_write_text(out_dir / ERROR, json.dumps({"type": "ValueError", "message": message}))
        raise ValueError(message)
    try:
        with fixed_threads(spec.get("threads")):
            result = train(task, TrainSchedule(**spec["schedule"]), out_dir, progress=spec["progress"],
                           description=spec["description"], should_stop=rule)
    except tuple(CHILD_ERRORS.values()) as err:
        if rank == 0:  # for a parent that waits on this training (a PASSIVE child, external ranks)
            atomic_write_text(out_dir / ERROR, json.dumps({"type": type(err).__name__, "message": str(err)}))
        raise
    if rank == 0:
        summary = _result_summary(result)
        if rule is not None:
            summary["other_cores"] = rule.other_cores
        atomic_write_text(out_dir / RESULT, json.dumps(summary))


if __name__ == "__main__":
    _main(sys.argv[1])
