"""Tiny training tasks for tests/networks/test_training.py (and a tiny iDispNet task for the launch
tests), importable and runnable as a script.

``python train_task_fixture.py OUT_DIR [--steps N ...]`` trains :class:`RegressionTask` (an MLP) into
OUT_DIR -- the kill -9 and torchrun tests run it in subprocesses. ``TRAIN_FIXTURE_SLEEP`` (seconds)
slows every loss call so a test can kill the run between checkpoints. The script writes each rank's
sample indices and generator seeds to ``OUT_DIR/indices_rank{r}.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from networks.training import TrainSchedule

# Data of the regression: y = X w* + b* + noise, fixed by its own seed (not by the training seed).
NUM_SAMPLES = 48
DIM = 4
NOISE = 0.01


def regression_data(num_samples: int = NUM_SAMPLES, dim: int = DIM, noise: float = NOISE
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(1234)
    x = torch.randn(num_samples, dim, generator=generator)
    w = torch.randn(dim, 1, generator=generator)
    y = x @ w + 0.5 + noise * torch.randn(num_samples, 1, generator=generator)
    return x, y


class RegressionTask:
    """Mean squared error of ``y = X w* + b*`` for a linear model (``hidden=0``) or a tanh MLP.

    Records what the trainer hands it: the indices and generator seed of every loss call, whether
    the model was in train mode, and the mode/grad state of every validation.
    """

    def __init__(self, hidden: int = 0, sleep: float = 0.0, nan_at_call: int | None = None) -> None:
        self.x, self.y = regression_data()
        self.hidden = hidden
        self.sleep = sleep
        self.nan_at_call = nan_at_call
        self.indices: list[list[int]] = []
        self.seeds: list[int] = []
        self.train_modes: list[bool] = []
        self.validations: list[tuple[bool, bool]] = []

    def build_model(self) -> nn.Module:
        if self.hidden:
            return nn.Sequential(nn.Linear(DIM, self.hidden), nn.Tanh(), nn.Linear(self.hidden, 1))
        return nn.Linear(DIM, 1)

    def num_samples(self) -> int:
        return len(self.x)

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        call = len(self.indices)
        self.indices.append(indices.tolist())
        self.seeds.append(generator.initial_seed())
        self.train_modes.append(model.training)
        if self.sleep:
            time.sleep(self.sleep)
        loss = torch.mean((model(self.x[indices]) - self.y[indices]) ** 2)
        if call == self.nan_at_call:
            loss = loss * math.nan
        return loss

    def validate(self, model: nn.Module) -> dict[str, float]:
        self.validations.append((model.training, torch.is_grad_enabled()))
        return {"mse": float(torch.mean((model(self.x) - self.y) ** 2)), "count": float(len(self.validations))}


class LrProbeTask:
    """One float64 weight ``p`` with loss ``p``: its gradient is always 1, so AdamW's update is
    ``p <- p (1 - lr wd) - lr g' / (g' + eps)`` exactly (``g'`` the clipped gradient) and the recorded
    weights reveal the learning rate the optimiser really used at every step."""

    def __init__(self) -> None:
        self.weights: list[float] = []

    def build_model(self) -> nn.Module:
        model = nn.Linear(1, 1, bias=False).double()
        with torch.no_grad():
            model.weight.fill_(3.0)
        return model

    def num_samples(self) -> int:
        return 4

    def loss(self, model: nn.Module, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        self.weights.append(model.weight.item())
        return model(torch.ones(1, 1, dtype=torch.float64)).sum()

    def validate(self, model: nn.Module) -> dict[str, float]:
        return {}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--checkpoint-every", type=int, default=5)
    parser.add_argument("--hidden", type=int, default=8)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # two ranks, or a test beside us, share a small machine

    from networks.training import distributed_env, train

    task = RegressionTask(hidden=args.hidden, sleep=float(os.environ.get("TRAIN_FIXTURE_SLEEP", "0")))
    result = train(task, fixture_schedule(args.steps, args.batch_size, args.checkpoint_every), args.out_dir,
                   progress=False)
    rank = distributed_env()[0]
    (args.out_dir / f"indices_rank{rank}.json").write_text(json.dumps({"indices": task.indices, "seeds": task.seeds}))
    print(json.dumps({"rank": rank, "steps": result.steps, "resumed_from": result.resumed_from}))


def tiny_roi_task(seed: int):
    """A networks.tasks.RoITask of twelve random RoIs of the tiny iDispNet: the smallest task the
    launcher can hand to a child process (its payload kinds are the project's tasks)."""
    from networks.idispnet import IDispNetConfig
    from networks.instance_data import RoISet
    from networks.tasks import RoITask

    config = IDispNetConfig.tiny()
    n, size = 12, config.roi_size
    gen = torch.Generator().manual_seed(seed)
    rois = RoISet(torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen),
                  torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen),
                  torch.rand((n, size, size), generator=gen) * 4, torch.rand((n, size, size), generator=gen) > 0.3,
                  torch.ones(n, dtype=torch.float64), [{}] * n)
    return RoITask(config, rois, RoISet.empty(size), 0.1)


def roi_schedule(steps: int, checkpoint_every: int = 100) -> TrainSchedule:
    """tiny_roi_task's schedule: batches of 4, no validation."""
    from networks.training import TrainSchedule

    return TrainSchedule(steps=steps, batch_size=4, lr=1e-3, warmup_steps=2, weight_decay=0.0, min_lr_ratio=0.5,
                         checkpoint_every=checkpoint_every, log_every=1, val_every=0)


def fixture_schedule(steps: int, batch_size: int, checkpoint_every: int) -> TrainSchedule:
    """The subprocess runs' schedule; tests rebuild it to train the same run in-process."""
    from networks.training import TrainSchedule

    return TrainSchedule(steps=steps, batch_size=batch_size, lr=0.02, warmup_steps=2, weight_decay=0.01,
                         min_lr_ratio=0.1, checkpoint_every=checkpoint_every, log_every=1, val_every=10,
                         keep_checkpoints=3, seed=5)


if __name__ == "__main__":
    sys.exit(main())
