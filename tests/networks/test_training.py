"""The generic training loop (networks.training): schedule, sampling, convergence, resume, torchrun."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from train_task_fixture import NOISE, LrProbeTask, RegressionTask, fixture_schedule

from networks.training import (
    CheckpointError,
    TrainSchedule,
    batch_indices,
    cpu_has_native_bf16,
    distributed_env,
    latest_checkpoint,
    load_checkpoint,
    load_model_weights,
    lr_at,
    train,
)

FIXTURE = Path(__file__).resolve().parent / "train_task_fixture.py"
REPO = Path(__file__).resolve().parents[2]
DIST_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models; one thread avoids oversubscribing a shared machine and matches the subprocesses."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def single_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """In-process runs are one-process runs, whatever environment pytest was started in."""
    for name in DIST_VARS:
        monkeypatch.delenv(name, raising=False)


def schedule(**changes) -> TrainSchedule:
    base = dict(steps=12, batch_size=4, lr=0.1, warmup_steps=3, weight_decay=0.01, min_lr_ratio=0.2,
                checkpoint_every=100, log_every=1, val_every=0)
    return TrainSchedule(**{**base, **changes})


def subprocess_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in DIST_VARS}
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])))
    env.update(extra)
    return env


def final_weights(out_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(latest_checkpoint(out_dir))["model"]


def assert_weights_close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], atol: float) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=0, msg=key)


# ---- learning-rate schedule ----------------------------------------------------------------------


def test_lr_at_closed_forms() -> None:
    s = schedule(steps=12, lr=0.1, warmup_steps=3, min_lr_ratio=0.2)
    # Warm-up: lr * (s + 1) / (warmup + 1), reaching lr exactly at s = warmup.
    assert [lr_at(s, k) for k in range(4)] == pytest.approx([0.025, 0.05, 0.075, 0.1], rel=1e-12)
    # Cosine over s = 3 .. 11 (8 intervals): quarter, half, end.
    assert lr_at(s, 5) == pytest.approx(0.1 * (0.2 + 0.8 * 0.5 * (1 + math.cos(math.pi / 4))), rel=1e-12)
    assert lr_at(s, 7) == pytest.approx(0.1 * (0.2 + 0.8 * 0.5), rel=1e-12)
    assert lr_at(s, 11) == pytest.approx(0.02, rel=1e-12)
    assert lr_at(s, 12) == pytest.approx(0.02, rel=1e-12)  # LambdaLR asks once past the end
    decay = [lr_at(s, k) for k in range(3, 12)]
    assert all(a > b for a, b in zip(decay, decay[1:]))
    # Nothing left to decay over: the last step is the peak.
    short = schedule(steps=2, warmup_steps=1, lr=0.3)
    assert [lr_at(short, 0), lr_at(short, 1)] == pytest.approx([0.15, 0.3], rel=1e-12)
    assert lr_at(schedule(steps=1, warmup_steps=0, lr=0.3), 0) == 0.3
    with pytest.raises(ValueError, match="step"):
        lr_at(s, -1)


@pytest.mark.parametrize("grad_clip", [0.0, 1e-9])
def test_optimiser_uses_scheduled_lr_weight_decay_and_clipping(tmp_path: Path, grad_clip: float) -> None:
    """AdamW on a weight with gradient 1 moves by exactly lr_s * g'/(g' + eps) plus decay: the
    recorded weights give the learning rate really used at each step, independent of the log."""
    s = schedule(steps=12, lr=0.1, warmup_steps=3, weight_decay=0.01, min_lr_ratio=0.2, grad_clip=grad_clip)
    task = LrProbeTask()
    result = train(task, s, tmp_path, progress=False)
    weights = task.weights + [float(final_weights(tmp_path)["weight"])]
    assert len(weights) == s.steps + 1
    # clip_grad_norm_ scales by max_norm / (norm + 1e-6); Adam's eps is 1e-8.
    grad = min(1.0, grad_clip / (1.0 + 1e-6)) if grad_clip else 1.0
    for k in range(s.steps):
        lr = lr_at(s, k)
        expected = weights[k] * (1 - lr * s.weight_decay) - lr * grad / (grad + 1e-8)
        assert weights[k + 1] == pytest.approx(expected, rel=1e-9, abs=1e-12), k
    assert [row["lr"] for row in result.log] == pytest.approx([lr_at(s, k) for k in range(s.steps)], rel=1e-12)
    # AdamW, the default, is not written into the checkpoint: the bytes stay those of the runs
    # made before the optimiser could be chosen
    assert "optimizer" not in load_checkpoint(latest_checkpoint(tmp_path))["schedule"]


def test_sgd_with_momentum_follows_its_closed_form(tmp_path: Path) -> None:
    """SGD (momentum 0.9, L2 weight decay) on the weight of gradient 1: the gradient step is
    g_k = 1 + wd p_k, the buffer b_k = 0.9 b_(k-1) + g_k (b_0 = g_0), p_(k+1) = p_k - lr_k b_k."""
    s = schedule(steps=10, lr=0.05, warmup_steps=2, weight_decay=0.01, min_lr_ratio=0.2, optimizer="sgd")
    task = LrProbeTask()
    train(task, s, tmp_path, progress=False)
    weights = task.weights + [float(final_weights(tmp_path)["weight"])]
    buffer = None
    for k in range(s.steps):
        g = 1.0 + s.weight_decay * weights[k]
        buffer = g if buffer is None else 0.9 * buffer + g
        assert weights[k + 1] == pytest.approx(weights[k] - lr_at(s, k) * buffer, rel=1e-12, abs=1e-12), k
    assert load_checkpoint(latest_checkpoint(tmp_path))["schedule"]["optimizer"] == "sgd"
    with pytest.raises(ValueError, match="optimizer must be 'adamw' or 'sgd'"):
        schedule(optimizer="lion")
    # the SGD run's checkpoints are not resumed by an AdamW run
    with pytest.raises(CheckpointError, match="optimizer='sgd' in the checkpoint but 'adamw' now"):
        train(LrProbeTask(), dataclasses.replace(s, optimizer="adamw"), tmp_path, progress=False)


# ---- sampling ------------------------------------------------------------------------------------


def test_batch_indices_epochs_ranks_and_formula() -> None:
    n, s = 10, schedule(batch_size=4, seed=3)
    stream = torch.cat([batch_indices(n, s, k) for k in range(10)])  # 40 positions = 4 epochs
    epochs = stream.reshape(4, n)
    for epoch in epochs:
        assert sorted(epoch.tolist()) == list(range(n))
    assert len({tuple(e.tolist()) for e in epochs}) == 4  # each epoch is a fresh permutation
    # The documented formula, position by position.
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(3 * 1_000_003 + 2))
    assert torch.equal(stream[20:30], perm)
    # Rank slices concatenate to the one-process batch.
    for world in (2, 4):
        for k in range(6):
            parts = [batch_indices(n, s, k, rank, world) for rank in range(world)]
            assert all(len(p) == 4 // world for p in parts)
            assert torch.equal(torch.cat(parts), batch_indices(n, s, k))
    assert batch_indices(n, s, 5).dtype == torch.int64
    assert not torch.equal(stream, torch.cat([batch_indices(n, schedule(batch_size=4, seed=4), k) for k in range(10)]))


def test_batch_indices_rejects_bad_splits() -> None:
    with pytest.raises(ValueError, match="divide"):
        batch_indices(10, schedule(batch_size=6), 0, 0, 4)
    with pytest.raises(ValueError, match="rank"):
        batch_indices(10, schedule(batch_size=4), 0, 2, 2)
    with pytest.raises(ValueError, match="num_samples"):
        batch_indices(0, schedule(batch_size=4), 0)


def test_distributed_env(monkeypatch: pytest.MonkeyPatch) -> None:
    assert distributed_env() == (0, 1, 0)
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert distributed_env() == (3, 4, 1)
    monkeypatch.setenv("RANK", "4")
    with pytest.raises(ValueError, match="RANK=4"):
        distributed_env()


# ---- a real run ----------------------------------------------------------------------------------


def test_training_converges_and_logs_a_stable_schema(tmp_path: Path) -> None:
    s = schedule(steps=300, batch_size=16, lr=0.2, warmup_steps=5, weight_decay=0.01, min_lr_ratio=0.01,
                 checkpoint_every=100, log_every=7, val_every=20, keep_checkpoints=2)
    task = RegressionTask()
    torch.manual_seed(0)
    initial = task.validate(task.build_model().requires_grad_(False))["mse"]
    task.validations.clear()

    result = train(task, s, tmp_path, progress=False)

    final = result.log[-1]["val_mse"]
    assert final < initial / 1000 and final < 10 * NOISE**2, (initial, final)
    assert result.steps == 300 and result.resumed_from == 0
    assert result.checkpoint == tmp_path / "checkpoints" / "step_0000300.pt"
    # The task saw exactly the documented batches, always in train mode; validation in eval, no grad.
    assert task.indices == [batch_indices(task.num_samples(), s, k).tolist() for k in range(300)]
    assert all(task.train_modes)
    assert len(set(task.seeds)) == 300  # a fresh augmentation stream every step
    assert task.validations == [(False, False)] * 15

    logged = sorted({*range(7, 301, 7), *range(20, 301, 20), 300})
    validated = set(range(20, 301, 20))
    table = pq.read_table(tmp_path / "log.parquet")
    assert table.column_names == ["step", "loss", "lr", "seconds", "samples_per_second", "val_mse", "val_count"]
    rows = table.to_pylist()
    assert [r["step"] for r in rows] == logged
    for row, mem in zip(rows, result.log):
        assert row.keys() == mem.keys()
        assert all(row[k] == mem[k] or (math.isnan(row[k]) and math.isnan(mem[k])) for k in row)
        assert math.isnan(row["val_mse"]) == (row["step"] not in validated)
        assert row["lr"] == pytest.approx(lr_at(s, row["step"] - 1), rel=1e-12)
        assert row["samples_per_second"] > 0
    assert [r["val_count"] for r in rows if r["step"] in validated] == list(range(1, 16))
    seconds = [r["seconds"] for r in rows]
    assert seconds == sorted(seconds)

    # Only the newest keep_checkpoints survive; the final one's weights are the trained model.
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_0000200.pt", "step_0000300.pt"]
    model = task.build_model()
    assert load_model_weights(model, result.checkpoint) == 300
    with torch.no_grad():
        assert task.validate(model)["mse"] == pytest.approx(final, rel=1e-6)
    with pytest.raises(CheckpointError, match="step_0000300.pt"):
        load_model_weights(torch.nn.Linear(3, 1), result.checkpoint)

    # A finished run resumes to "done" without training; changing only how often it logs is allowed.
    again = RegressionTask()
    rerun = train(again, dataclasses.replace(s, log_every=3), tmp_path, progress=False)
    assert rerun.resumed_from == 300 and again.indices == [] and rerun.checkpoint == result.checkpoint
    assert [r["step"] for r in rerun.log] == logged


@pytest.mark.slow
def test_kill_9_and_resume_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    proc = subprocess.Popen([sys.executable, str(FIXTURE), str(killed), "--steps", "40", "--checkpoint-every", "5"],
                            env=subprocess_env(TRAIN_FIXTURE_SLEEP="0.1"), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while True:
            latest = latest_checkpoint(killed)
            if latest is not None and int(latest.stem[5:]) >= 10:
                break
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no checkpoint of step >= 10 in time"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL  # it was killed, it did not finish first
    present = sorted((killed / "checkpoints").glob("*.pt"))
    assert present and max(load_checkpoint(p)["step"] for p in present) < 40
    for path in present:  # os.replace leaves whole files or none
        assert load_checkpoint(path)["step"] == int(path.stem[5:])
    leftover = killed / "checkpoints" / ".step_0000045.pt.dead.tmp"  # what a kill mid-write leaves
    leftover.write_bytes(b"half a checkpoint")

    s = fixture_schedule(40, 8, 5)
    resumed_task = RegressionTask(hidden=8)
    resumed = train(resumed_task, s, killed, progress=False)
    reference_task = RegressionTask(hidden=8)
    uninterrupted = train(reference_task, s, reference, progress=False)

    assert resumed.resumed_from >= 10 and resumed.resumed_from % 5 == 0 and resumed.steps == 40
    assert not leftover.exists()
    assert resumed_task.indices == reference_task.indices[resumed.resumed_from:]
    assert resumed_task.seeds == reference_task.seeds[resumed.resumed_from:]
    assert_weights_close(final_weights(killed), final_weights(reference), atol=1e-6)
    assert [r["step"] for r in resumed.log] == list(range(1, 41))
    assert [r["step"] for r in pq.read_table(killed / "log.parquet").to_pylist()] == list(range(1, 41))
    assert [r["loss"] for r in resumed.log] == pytest.approx([r["loss"] for r in uninterrupted.log], abs=1e-6)
    # The resumed run's clock continues from the checkpoint's.
    assert resumed.log[-1]["seconds"] > resumed.log[resumed.resumed_from - 1]["seconds"] >= 0.1 * 10


# ---- refusing checkpoints ------------------------------------------------------------------------


def test_truncated_random_and_foreign_checkpoints_are_refused(tmp_path: Path) -> None:
    s = schedule(steps=4, checkpoint_every=2)
    train(LrProbeTask(), s, tmp_path / "run", progress=False)
    newest = latest_checkpoint(tmp_path / "run")
    assert newest.name == "step_0000004.pt"
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])
    for attempt in (lambda: train(LrProbeTask(), s, tmp_path / "run", progress=False), lambda: load_checkpoint(newest)):
        with pytest.raises(CheckpointError, match="corrupt") as info:
            attempt()
        assert str(newest) in str(info.value)

    noise = tmp_path / "noise" / "checkpoints" / "step_0000002.pt"
    noise.parent.mkdir(parents=True)
    noise.write_bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0),
                                    dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(CheckpointError) as info:
        train(LrProbeTask(), s, tmp_path / "noise", progress=False)
    assert str(noise) in str(info.value)

    foreign = tmp_path / "foreign" / "checkpoints" / "step_0000002.pt"
    foreign.parent.mkdir(parents=True)
    torch.save({"step": 2, "model": {}}, foreign)
    with pytest.raises(CheckpointError, match="format") as info:
        train(LrProbeTask(), s, tmp_path / "foreign", progress=False)
    assert str(foreign) in str(info.value)

    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_of_another_schedule_is_refused(tmp_path: Path) -> None:
    s = schedule(steps=4, checkpoint_every=2)
    train(LrProbeTask(), s, tmp_path, progress=False)
    with pytest.raises(CheckpointError) as info:
        train(LrProbeTask(), dataclasses.replace(s, lr=0.2), tmp_path, progress=False)
    message = str(info.value)
    assert str(tmp_path / "checkpoints" / "step_0000004.pt") in message
    assert "lr=0.1" in message and "0.2" in message
    assert "seed=" not in message and "steps=" not in message  # only what differs is named
    with pytest.raises(CheckpointError, match=r"steps=4 .*warmup_steps=3 "):
        train(LrProbeTask(), dataclasses.replace(s, steps=8, warmup_steps=4), tmp_path, progress=False)


def test_non_finite_loss_stops_before_update_and_checkpoint(tmp_path: Path) -> None:
    s = schedule(steps=10, checkpoint_every=1, keep_checkpoints=20)
    with pytest.raises(FloatingPointError, match=r"step 6: loss is nan"):
        train(RegressionTask(nan_at_call=5), s, tmp_path, progress=False)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == [f"step_{k:07d}.pt" for k in range(1, 6)]
    assert all(torch.isfinite(v).all() for v in final_weights(tmp_path).values())
    assert [r["step"] for r in pq.read_table(tmp_path / "log.parquet").to_pylist()] == [1, 2, 3, 4, 5]


# ---- torchrun ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_torchrun_two_processes_match_one_process(tmp_path: Path) -> None:
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(FIXTURE),
         str(ddp), "--steps", "6", "--batch-size", "8", "--checkpoint-every", "100"],
        env=subprocess_env(), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]

    assert sorted(p.name for p in (ddp / "checkpoints").iterdir()) == ["step_0000006.pt"]
    checkpoint = load_checkpoint(ddp / "checkpoints" / "step_0000006.pt")
    assert checkpoint["step"] == 6 and checkpoint["world_size"] == 2  # really one run on two ranks
    rows = pq.read_table(ddp / "log.parquet").to_pylist()
    assert [r["step"] for r in rows] == list(range(1, 7))
    assert [math.isnan(r["val_mse"]) for r in rows] == [True] * 5 + [False]

    s = fixture_schedule(6, 8, 100)
    task = RegressionTask(hidden=8)
    reference = train(task, s, single, progress=False)
    # Each rank trained on its half of every global batch, together the one-process batch.
    seen = [json.loads((ddp / f"indices_rank{r}.json").read_text()) for r in range(2)]
    halves = [r["indices"] for r in seen]
    assert all(len(h[k]) == 4 for h in halves for k in range(6))
    assert [a + b for a, b in zip(*halves)] == task.indices
    assert seen[0]["seeds"] == task.seeds and len({*seen[0]["seeds"], *seen[1]["seeds"]}) == 12
    assert_weights_close(checkpoint["model"], final_weights(single), atol=1e-5)
    assert [r["loss"] for r in rows] == pytest.approx([r["loss"] for r in reference.log], abs=1e-5)


# ---- bad schedules -------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("steps", 0), ("steps", 2.0), ("batch_size", 0), ("lr", 0.0), ("lr", math.nan), ("warmup_steps", -1),
    ("warmup_steps", 12), ("weight_decay", -0.01), ("min_lr_ratio", 1.5), ("checkpoint_every", 0),
    ("log_every", 0), ("val_every", -1), ("keep_checkpoints", 0), ("grad_clip", -1.0), ("seed", -1),
    ("steps", True),
])
def test_bad_schedule_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"TrainSchedule\.{field} "):
        schedule(**{field: value})


def test_cpu_bf16_flags_are_read_from_cpuinfo(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor : 0\nflags : fpu avx512f avx512bw\n")
    assert cpu_has_native_bf16(info) is False
    info.write_text("processor : 0\nflags : fpu avx512f amx_bf16 amx_tile\n")
    assert cpu_has_native_bf16(info) is True
    info.write_text("flags : avx512_bf16\n")
    assert cpu_has_native_bf16(info) is True
    assert cpu_has_native_bf16(tmp_path / "missing") is None
