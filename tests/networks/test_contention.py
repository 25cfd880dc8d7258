"""Training under the wait policy the load asks for (networks.contention, tasks.launch): the load
measurement against a scripted clock, and a training handed from this process to a PASSIVE child
and back ending on the same weights as one that never switched."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from networks.contention import BUSY_CORES, IDLE_CORES, LoadMonitor, PolicySwitch, adaptive_wait_enabled, cpu_seconds
from networks.tasks import PAYLOAD, _launch_by_load, launch
from networks.training import CheckpointError, TrainSchedule, latest_checkpoint, load_checkpoint
from train_task_fixture import roi_schedule, tiny_roi_task

REPO = Path(__file__).resolve().parents[2]


class Script:
    """A clock and a /proc/stat reading that advance as the test says."""

    def __init__(self) -> None:
        self.now, self.busy, self.own = 0.0, 0.0, 0.0

    def advance(self, seconds: float, own_cores: float, other_cores: float) -> None:
        self.now += seconds
        self.own += own_cores * seconds
        self.busy += (own_cores + other_cores) * seconds

    def clock(self) -> float:
        return self.now

    def sample(self) -> tuple[float, float]:
        return self.busy, self.own


def test_the_monitor_reports_other_processes_cores_over_its_window() -> None:
    s = Script()
    monitor = LoadMonitor(window=10.0, sampler=s.sample, clock=s.clock)
    assert monitor.other_cores() is None  # one sample spans no time
    for _ in range(5):
        s.advance(1.0, own_cores=2.0, other_cores=0.0)  # our two threads, nobody else
        monitor.other_cores()
    assert monitor.other_cores() is None  # 5 s of a 10 s window
    for _ in range(5):
        s.advance(1.0, own_cores=1.3, other_cores=0.7)
    assert monitor.other_cores() == pytest.approx(0.35)  # half the window busy
    for _ in range(20):
        s.advance(1.0, own_cores=1.3, other_cores=0.7)
        value = monitor.other_cores()
    assert value == pytest.approx(0.7)  # the old samples left the window


@pytest.mark.parametrize("passive, others, stops", [(False, BUSY_CORES + 0.1, True), (False, IDLE_CORES, False),
                                                    (True, IDLE_CORES - 0.05, True), (True, BUSY_CORES, False)])
def test_the_switch_asks_for_the_other_policy_only_after_its_dwell(passive: bool, others: float, stops: bool) -> None:
    s = Script()
    rule = PolicySwitch(passive, LoadMonitor(window=10.0, sampler=s.sample, clock=s.clock), min_seconds=30.0,
                        clock=s.clock)
    answers = []
    for step in range(40):
        s.advance(1.0, own_cores=1.0, other_cores=others)
        answers.append(rule(step))
    assert not any(answers[:29])  # before min_seconds, whatever the load
    assert answers[30:] == [stops] * 10 and rule.other_cores == pytest.approx(others)


def test_a_user_choice_or_no_proc_turns_the_switching_off(tmp_path: Path) -> None:
    assert adaptive_wait_enabled({}) == (cpu_seconds() is not None)
    assert not adaptive_wait_enabled({"OMP_WAIT_POLICY": "ACTIVE"})
    assert not adaptive_wait_enabled({"GOMP_SPINCOUNT": "1000"})
    assert not adaptive_wait_enabled({"DISPRCNN_ADAPTIVE_WAIT": "0"})
    assert not adaptive_wait_enabled({}, proc_stat=tmp_path / "absent")
    busy, own = cpu_seconds()
    assert busy > 0 and 0 < own < busy + 1


def _task():
    return tiny_roi_task(seed=3)


def _schedule(steps: int = 9) -> TrainSchedule:
    return roi_schedule(steps)


class StopAt:
    """A default-policy process's stop rule that asks for PASSIVE after ``step`` steps."""

    def __init__(self, step: int) -> None:
        self.step, self.other_cores = step, 0.9

    def __call__(self, done: int) -> bool:
        return done == self.step


def test_a_training_handed_to_a_passive_child_ends_on_the_same_weights(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        plain = launch(_task(), _schedule(), tmp_path / "plain", progress=False, threads=1, fresh_process=False)
        switched = _launch_by_load(_task(), _schedule(), tmp_path / "switched", False, "t", threads=1,
                                   passive=False, switch=lambda passive: StopAt(4), fresh=False)
    finally:
        torch.set_num_threads(before)
    # This process trained 4 steps, the PASSIVE child the other 5 (its machine idle, but not for
    # the minute a switch back waits for).
    assert switched["wait_policy_switches"] == [{"step": 4, "to": "PASSIVE", "other_cores": 0.9}]
    assert switched["wait_policy_at_start"] == "default"
    assert switched["steps"] == plain["steps"] == 9 and plain.get("wait_policy_switches") in (None, [])
    a = load_checkpoint(latest_checkpoint(tmp_path / "plain"))
    b = load_checkpoint(latest_checkpoint(tmp_path / "switched"))
    assert a["step"] == b["step"] == 9
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert [r["step"] for r in b["log"]] == list(range(1, 10))
    assert not any((tmp_path / "switched" / name).exists() for name in (PAYLOAD, "spec.json", "result.json"))


def test_a_bad_checkpoint_raises_the_same_error_from_the_child(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step_0000003.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="step_0000003.pt"):
        _launch_by_load(_task(), _schedule(), out, False, "t", threads=1, passive=True)
    assert not (out / PAYLOAD).exists()
