"""A generic, resumable training loop: the same code path for one process and for ``torchrun``.

Conventions (the only ones used here):

* **Steps.** ``schedule.steps`` optimiser steps are planned. Inside the loop ``s`` is the 0-based
  index of the step being taken; everything written to disk -- log rows' ``"step"``, checkpoint
  names ``step_{n:07d}.pt``, their ``"step"`` field, ``TrainResult.resumed_from`` and the step named
  by a non-finite-loss error -- counts *steps done*, ``n = s + 1``.
* **Batches are a pure function of (seed, step).** The global sample stream is an endless run of
  epochs, each a fresh permutation of ``range(N)``; step ``s`` takes the ``batch_size`` stream
  positions ``[s * B, (s + 1) * B)`` and rank ``r`` of ``W`` the contiguous ``B / W`` of them
  (:func:`batch_indices`). A resumed run therefore sees the batches an uninterrupted run sees, and a
  run on ``W`` processes sees the batches of a one-process run, split.
* **Learning rate.** ``lr_at(schedule, s)`` is the rate optimiser step ``s`` uses: a linear warm-up
  ``lr * (s + 1) / (warmup_steps + 1)`` for ``s < warmup_steps``, then a half cosine from ``lr`` at
  ``s = warmup_steps`` to ``lr * min_lr_ratio`` at ``s = steps - 1``.
* **Distributed.** ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` come from ``torchrun``. With ``W > 1`` the
  model is wrapped in ``DistributedDataParallel`` (gradients are averaged over ranks, so a
  per-rank mean loss gives the gradient of the global-batch mean); only rank 0 validates, writes
  checkpoints, the parquet log and the progress bar, so ``out_dir`` must be one directory all ranks
  see (every rank reads the checkpoint it resumes from). Every rank returns the same log. A
  checkpoint may be resumed on a different number of ranks: the batches do not depend on it.
* **Checkpoints** are written atomically (temp file in the same directory, fsync, ``os.replace``),
  so a process killed at any moment leaves only complete ``step_*.pt`` files plus, possibly, a
  hidden ``.step_*.tmp`` that the next run removes. A checkpoint that cannot be read is an error,
  never skipped: silently resuming from an older one would hide data loss.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import pyarrow as pa
import pyarrow.parquet as pq
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from fileio.atomic import atomic_write_with
from networks.configs import CheckpointError, TrainSchedule

__all__ = [
    "CheckpointError",
    "TrainResult",
    "TrainSchedule",
    "TrainTask",
    "batch_indices",
    "cpu_has_native_bf16",
    "distributed_env",
    "latest_checkpoint",
    "load_checkpoint",
    "load_model_weights",
    "lr_at",
    "train",
]

FORMAT = "disprcnn-train-v1"
CHECKPOINT_DIR = "checkpoints"
LOG_FILE = "log.parquet"
_CHECKPOINT_RE = re.compile(r"^step_(\d{7,})\.pt$")
_TEMP_GLOB = ".step_*.tmp"
# Fields that change what the run computes: resuming across a change would splice two runs.
_RESUME_FIELDS = ("steps", "batch_size", "lr", "warmup_steps", "weight_decay", "min_lr_ratio", "seed", "optimizer")
_CHECKPOINT_KEYS = ("step", "model", "optimizer", "scheduler", "log", "schedule", "world_size", "seconds")
_BASE_LOG_KEYS = ("step", "loss", "lr", "seconds", "samples_per_second")


_SCHEDULE_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainSchedule)}


def lr_at(schedule: TrainSchedule, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based); steps past the end keep the final rate."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    lr, warmup = schedule.lr, schedule.warmup_steps
    if step < warmup:
        return lr * (step + 1) / (warmup + 1)
    decay_steps = schedule.steps - 1 - warmup
    if decay_steps <= 0:
        return lr
    t = min(1.0, (step - warmup) / decay_steps)
    return lr * (schedule.min_lr_ratio + (1.0 - schedule.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t)))


@lru_cache(maxsize=8)
def _epoch_permutation(num_samples: int, seed: int, epoch: int) -> torch.Tensor:
    # Cached because consecutive steps almost always fall in the same epoch; callers only index it.
    generator = torch.Generator().manual_seed((seed * 1_000_003 + epoch) % 2**63)
    return torch.randperm(num_samples, generator=generator)


def batch_indices(num_samples: int, schedule: TrainSchedule, step: int, rank: int = 0,
                  world_size: int = 1) -> torch.Tensor:
    """The int64 sample indices rank ``rank`` of ``world_size`` trains on at step ``step`` (0-based).

    Stream position ``k`` holds ``perm_e[k % N]`` with ``e = k // N`` and ``perm_e`` the
    ``torch.randperm(N)`` of a generator seeded ``seed * 1_000_003 + e``; step ``s`` is positions
    ``[s * B, (s + 1) * B)`` and rank ``r`` takes the ``r``-th of ``world_size`` equal, contiguous parts.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not a rank of world_size {world_size}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    batch = schedule.batch_size
    if batch % world_size:
        raise ValueError(f"batch_size {batch} does not divide by world_size {world_size}")
    per_rank = batch // world_size
    start = step * batch + rank * per_rank
    positions = torch.arange(start, start + per_rank, dtype=torch.int64)
    epochs = positions // num_samples
    out = torch.empty(per_rank, dtype=torch.int64)
    for epoch in torch.unique(epochs).tolist():
        sel = epochs == epoch
        out[sel] = _epoch_permutation(num_samples, schedule.seed, epoch)[positions[sel] % num_samples]
    return out


def _step_seed(seed: int, step: int, rank: int) -> int:
    # A fixed polynomial, not hash(): Python salts str hashes per process, and ranks must agree.
    return ((seed * 1_000_003 + step) * 65_537 + rank) % 2**63


class TrainTask(Protocol):
    """What :func:`train` trains: a model, a data set of ``num_samples`` samples, a loss, a validation."""

    def build_model(self) -> nn.Module:
        """A fresh model; ``train`` seeds torch first, so every rank builds the same weights."""
        ...

    def num_samples(self) -> int:
        """The size of the training set."""
        ...

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The scalar mean loss over this rank's samples ``indices`` (int64, CPU).

        ``model`` is the DDP-wrapped model in a distributed run (call it, so DDP's hooks run);
        ``generator`` is a CPU generator seeded from (seed, step, rank), for augmentation (from
        (seed, step) alone, the same on every rank, for a task whose ``shares_step_generator`` is
        true). After the call, an optional ``loss_terms`` dict (name -> float) of the task is
        logged as ``loss_<name>``, averaged over the log window (rank 0's values).
        """
        ...

    def validate(self, model: nn.Module) -> dict[str, float]:
        """Metrics of the unwrapped ``model`` (rank 0 only, in eval() mode, under no_grad)."""
        ...


@dataclass(frozen=True)
class TrainResult:
    """The outcome of one :func:`train` call (``log`` also lies in ``out_dir/log.parquet``)."""

    steps: int
    resumed_from: int
    checkpoint: Path
    log: list[dict]
    seconds: float


def distributed_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` (0, 1, 0)."""
    try:
        rank = int(os.environ.get("RANK", "0"))
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError as exc:
        raise ValueError(f"malformed torchrun environment: {exc}") from exc
    if world_size < 1 or not 0 <= rank < world_size or local_rank < 0:
        raise ValueError(f"inconsistent torchrun environment: RANK={rank} WORLD_SIZE={world_size} "
                         f"LOCAL_RANK={local_rank}")
    return rank, world_size, local_rank


def _checkpoint_step(path: Path) -> int | None:
    match = _CHECKPOINT_RE.match(path.name)
    return int(match.group(1)) if match else None


def _checkpoints(out_dir: Path) -> list[tuple[int, Path]]:
    return _checkpoints_in(Path(out_dir) / CHECKPOINT_DIR)


def _checkpoints_in(directory: Path) -> list[tuple[int, Path]]:
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [(step, p) for p in directory.iterdir() if (step := _checkpoint_step(p)) is not None and p.is_file()]
    return sorted(found)


@contextlib.contextmanager
def fixed_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to ``threads`` for the block (None: unchanged). CPU
    kernels split their reductions by thread, so the bytes of weights and predictions depend on
    it: a stage that fixes it makes the same bytes under any ``--workers``."""
    if threads is None:
        yield
        return
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def cpu_has_native_bf16(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool | None:
    """Whether the CPU computes bf16 matrix products natively (AMX or AVX512-BF16); None where the
    flags cannot be read. Without them torch emulates bf16, and autocast is far slower than
    float32 (a train-smrcnn step measured 9.5 s against 0.6 s on a CPU with AMX)."""
    try:
        flags = set(cpuinfo.read_text().split())
    except OSError:
        return None
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def latest_checkpoint(out_dir: Path) -> Path | None:
    """The checkpoint of the highest step in ``out_dir/checkpoints``, or None if there is none."""
    return latest_checkpoint_in(Path(out_dir) / CHECKPOINT_DIR)


def latest_checkpoint_in(directory: Path) -> Path | None:
    """The checkpoint of the highest step in a checkpoint folder, or None if there is none."""
    found = _checkpoints_in(directory)
    return found[-1][1] if found else None


def load_checkpoint(path: Path, map_location: Any = "cpu") -> dict:
    """A checkpoint written by :func:`train`; CheckpointError if missing, unreadable or foreign."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged zip or pickle
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc}); it is corrupt or not a checkpoint "
                              "of this trainer -- delete it to resume from an earlier one") from exc
    found = checkpoint.get("format") if isinstance(checkpoint, dict) else type(checkpoint).__name__
    if found != FORMAT:
        raise CheckpointError(f"{path}: not a checkpoint of this trainer (format {found!r}, expected {FORMAT!r})")
    missing = [key for key in _CHECKPOINT_KEYS if key not in checkpoint]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return checkpoint


def load_model_weights(model: nn.Module, path: Path) -> int:
    """Load the model weights of checkpoint ``path`` into ``model`` (strictly); return its step."""
    checkpoint = load_checkpoint(path)
    _load_weights(getattr(model, "module", model), checkpoint, Path(path))
    return int(checkpoint["step"])


def _load_weights(model: nn.Module, checkpoint: dict, path: Path) -> None:
    try:
        model.load_state_dict(checkpoint["model"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: model weights do not match this model ({exc})") from exc


def _check_resumable(checkpoint: dict, schedule: TrainSchedule, path: Path) -> None:
    saved = checkpoint["schedule"]
    current = dataclasses.asdict(schedule)
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path}: checkpoint schedule is not a dict")
    # A field added after a checkpoint was written has its default there.
    differing = [f"{key}={saved.get(key, _SCHEDULE_DEFAULTS[key])!r} in the checkpoint but {current[key]!r} now"
                 for key in _RESUME_FIELDS if saved.get(key, _SCHEDULE_DEFAULTS[key]) != current[key]]
    if differing:
        raise CheckpointError(f"{path}: written by a different schedule ({'; '.join(differing)}); "
                              "train into a fresh out_dir or delete its checkpoints")
    step = checkpoint["step"]
    if not isinstance(step, int) or not 1 <= step <= schedule.steps:
        raise CheckpointError(f"{path}: step {step!r} is outside 1..{schedule.steps}")


def _write_log(out_dir: Path, rows: list[dict]) -> None:
    table = pa.Table.from_pylist(rows)
    atomic_write_with(Path(out_dir) / LOG_FILE, lambda handle: pq.write_table(table, handle), fsync=True)


def _add_row(rows: list[dict], row: dict) -> None:
    """Append ``row`` keeping one schema: a metric first seen now is back-filled with NaN."""
    known = list(rows[0]) if rows else list(_BASE_LOG_KEYS)
    new = [key for key in row if key not in known]
    for old in rows:
        old.update({key: math.nan for key in new})
    keys = known + new
    rows.append({key: row.get(key, math.nan) for key in keys})


def _resolve_device(device: torch.device | str | None, local_rank: int) -> torch.device:
    if device is None:
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device(f"cuda:{local_rank}")
    return device


def train(task: TrainTask, schedule: TrainSchedule, out_dir: Path, *, device: torch.device | str | None = None,
          progress: bool = True, description: str = "train",
          should_stop: Callable[[int], bool] | None = None) -> TrainResult:
    """Train ``task`` to ``schedule.steps`` steps in ``out_dir``, resuming from its newest checkpoint.

    ``should_stop(steps_done)``, asked after each step (one process only), ends the call early with
    a checkpoint of that step: the result's ``steps`` is then below ``schedule.steps``, and a later
    call resumes there, to the same weights as a run that never stopped.

    Writes ``out_dir/checkpoints/step_*.pt`` and ``out_dir/log.parquet`` (rank 0). Raises
    CheckpointError for an unreadable checkpoint or one of a different schedule, FloatingPointError
    (before any update or checkpoint of that step) for a non-finite loss.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    rank, world_size, local_rank = distributed_env()
    if schedule.batch_size % world_size:
        raise ValueError(f"batch_size {schedule.batch_size} does not divide by world_size {world_size}")
    if should_stop is not None and world_size > 1:
        raise ValueError("should_stop needs one process: ranks would have to agree on when to stop")
    device = _resolve_device(device, local_rank)
    created_group = False
    if world_size > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        created_group = True
    try:
        return _train(task, schedule, out_dir, device, rank, world_size, progress, description, started,
                      should_stop)
    finally:
        if created_group:
            dist.destroy_process_group()


def _train(task: TrainTask, schedule: TrainSchedule, out_dir: Path, device: torch.device, rank: int,
           world_size: int, progress: bool, description: str, started: float,
           should_stop: Callable[[int], bool] | None = None) -> TrainResult:
    distributed = world_size > 1
    checkpoint_dir = out_dir / CHECKPOINT_DIR
    if rank == 0:
        checkpoint_dir.mkdir(parents=True, exist_ok=True)
        # Writes killed before their os.replace; never loaded, only in the way.
        for leftover in [*checkpoint_dir.glob(_TEMP_GLOB), *out_dir.glob(f".{LOG_FILE}.*.tmp")]:
            leftover.unlink(missing_ok=True)

    resume_path = latest_checkpoint(out_dir)
    checkpoint = None
    if resume_path is not None:
        checkpoint = load_checkpoint(resume_path)
        _check_resumable(checkpoint, schedule, resume_path)
    start = int(checkpoint["step"]) if checkpoint else 0
    rows: list[dict] = [dict(row) for row in checkpoint["log"]] if checkpoint else []
    prior_seconds = float(checkpoint["seconds"]) if checkpoint else 0.0

    if start == schedule.steps:
        if rank == 0 and not (out_dir / LOG_FILE).exists():
            _write_log(out_dir, rows)
        return TrainResult(schedule.steps, start, resume_path, rows, time.perf_counter() - started)

    torch.manual_seed(schedule.seed)
    model = task.build_model().to(device)
    trainable = [p for p in model.parameters() if p.requires_grad]
    if schedule.optimizer == "sgd":
        optimizer = torch.optim.SGD(trainable, lr=schedule.lr, momentum=0.9, weight_decay=schedule.weight_decay)
    else:
        optimizer = torch.optim.AdamW(trainable, lr=schedule.lr, weight_decay=schedule.weight_decay)
    # A plain function, not a callable object, so LambdaLR keeps it out of its state_dict.
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_at(schedule, s) / schedule.lr)
    if checkpoint:
        _load_weights(model, checkpoint, resume_path)
        try:
            optimizer.load_state_dict(checkpoint["optimizer"])
            scheduler.load_state_dict(checkpoint["scheduler"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise CheckpointError(f"{resume_path}: optimizer or scheduler state does not match ({exc})") from exc
        if scheduler.last_epoch != start:
            raise CheckpointError(f"{resume_path}: scheduler is at step {scheduler.last_epoch}, checkpoint at {start}")
    del checkpoint  # the optimizer holds its own copies; keep peak memory down

    wrapped: nn.Module = model
    if distributed:
        wrapped = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    model.train()

    bar = tqdm(total=schedule.steps, initial=start, desc=description, file=sys.stderr, dynamic_ncols=True,
               disable=not (progress and rank == 0))
    num_samples = task.num_samples()
    window_seconds, window_steps = 0.0, 0  # training time and steps since the last log row
    window_terms: dict[str, float] = {}  # a task's loss terms (``task.loss_terms``), summed over the window
    last_path = resume_path
    try:
        for s in range(start, schedule.steps):
            step_started = time.perf_counter()
            indices = batch_indices(num_samples, schedule, s, rank, world_size)
            # A task that splits the global batch's draws itself gets the same generator on every rank.
            shared = getattr(task, "shares_step_generator", False)
            generator = torch.Generator().manual_seed(_step_seed(schedule.seed, s, 0 if shared else rank))
            loss = task.loss(wrapped, indices, generator)
            if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
                raise TypeError(f"step {s + 1}: task.loss must return a scalar tensor, got {loss!r}")
            mean_loss = loss.detach().reshape(()).float().clone()
            if distributed:
                # Every step, not just logged ones: a NaN on any rank must stop all ranks together.
                dist.all_reduce(mean_loss)
                mean_loss /= world_size
            loss_value = float(mean_loss)
            if not math.isfinite(loss_value):
                raise FloatingPointError(f"step {s + 1}: loss is {loss_value} (mean over {world_size} rank(s)); "
                                         "no optimiser update or checkpoint was made for this step")
            used_lr = float(optimizer.param_groups[0]["lr"])
            optimizer.zero_grad(set_to_none=True)
            loss.reshape(()).backward()
            if schedule.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), schedule.grad_clip)
            optimizer.step()
            scheduler.step()
            window_seconds += time.perf_counter() - step_started
            window_steps += 1
            for name, value in (getattr(task, "loss_terms", None) or {}).items():
                window_terms[name] = window_terms.get(name, 0.0) + float(value)

            done = s + 1
            last = done == schedule.steps
            validate = last or (schedule.val_every > 0 and done % schedule.val_every == 0)
            if validate or last or done % schedule.log_every == 0:
                metrics: dict[str, float] = {}
                if validate:
                    metrics = _validate(task, model, rank, distributed)
                row = {"step": done, "loss": loss_value, "lr": used_lr,
                       "seconds": prior_seconds + time.perf_counter() - started,
                       "samples_per_second": window_steps * schedule.batch_size / max(window_seconds, 1e-12)}
                row.update({f"loss_{name}": value / window_steps for name, value in window_terms.items()})
                row.update({f"val_{name}": value for name, value in metrics.items()})
                _add_row(rows, row)
                window_seconds, window_steps, window_terms = 0.0, 0, {}
            stop = not last and should_stop is not None and should_stop(done)
            if last or stop or done % schedule.checkpoint_every == 0:
                last_path = checkpoint_dir / f"step_{done:07d}.pt"
                if rank == 0:
                    _save_checkpoint(last_path, done, model, optimizer, scheduler, rows, schedule, world_size,
                                     prior_seconds + time.perf_counter() - started)
                    _write_log(out_dir, rows)
                if distributed:
                    dist.barrier()  # nobody runs ahead while rank 0 may still be pruning
            bar.set_postfix(loss=f"{loss_value:.4g}", lr=f"{used_lr:.3g}", refresh=False)
            bar.update(1)
            if stop:
                return TrainResult(done, start, last_path, rows, time.perf_counter() - started)
    finally:
        bar.close()
    return TrainResult(schedule.steps, start, last_path, rows, time.perf_counter() - started)


def _validate(task: TrainTask, model: nn.Module, rank: int, distributed: bool) -> dict[str, float]:
    metrics: dict[str, float] = {}
    if rank == 0:
        model.eval()
        try:
            with torch.no_grad():
                metrics = {str(name): float(value) for name, value in task.validate(model).items()}
        finally:
            model.train()
    if distributed:
        # Doubles as the barrier, and gives every rank the same log.
        box = [metrics]
        dist.broadcast_object_list(box, src=0)
        metrics = box[0]
    return metrics


# Fields added to TrainSchedule after checkpoints were first written: saved only when they differ
# from their default, so an AdamW run writes the bytes it wrote before they existed (one version
# id, one content) and a resume reads a missing one as its default.
_LATER_FIELDS = ("optimizer",)


def _saved_schedule(schedule: TrainSchedule) -> dict:
    return {k: v for k, v in dataclasses.asdict(schedule).items()
            if k not in _LATER_FIELDS or v != _SCHEDULE_DEFAULTS[k]}


def _save_checkpoint(path: Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any,
                     rows: list[dict], schedule: TrainSchedule, world_size: int, seconds: float) -> None:
    state = {
        "format": FORMAT,
        "step": step,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "log": [dict(row) for row in rows],
        "schedule": _saved_schedule(schedule),
        "world_size": world_size,
        "seconds": seconds,
    }
    atomic_write_with(path, lambda handle: torch.save(state, handle), fsync=True)
    found = _checkpoints_in(path.parent)
    for _, old in found[:-schedule.keep_checkpoints]:
        old.unlink(missing_ok=True)
