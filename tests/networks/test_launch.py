"""A one-process training in a fresh child process (networks.tasks.launch, the default outside the
tests): a ``kill -9`` of the parent ends the child too, the rerun resumes to the weights of a
training in the calling process and leaves no hand-over file, and the child's errors are raised
in the parent.

Run as a script (``python test_launch.py OUT STEPS``) it is the parent the kill test kills."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # run as a script
    sys.path.insert(0, str(REPO))

from networks.tasks import PAYLOAD, RESULT, SPEC, fresh_process_enabled, launch  # noqa: E402
from networks.training import CheckpointError, TrainSchedule, latest_checkpoint, load_checkpoint  # noqa: E402
from train_task_fixture import roi_schedule, tiny_roi_task  # noqa: E402


def _task():
    return tiny_roi_task(seed=5)


def _schedule(steps: int = 8, checkpoint_every: int = 100) -> TrainSchedule:
    return roi_schedule(steps, checkpoint_every)


def _weights(out: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(latest_checkpoint(out))["model"]


@pytest.fixture
def child_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    monkeypatch.delenv("DISPRCNN_TRAIN_PROCESS", raising=False)
    return monkeypatch


def test_the_setting_defaults_to_a_fresh_process_and_rejects_other_values() -> None:
    assert fresh_process_enabled({}) and not fresh_process_enabled({"DISPRCNN_TRAIN_PROCESS": "same"})
    with pytest.raises(ValueError, match="DISPRCNN_TRAIN_PROCESS"):
        fresh_process_enabled({"DISPRCNN_TRAIN_PROCESS": "child"})


def test_a_bad_checkpoint_raises_the_childs_error_here(tmp_path: Path, child_env: pytest.MonkeyPatch) -> None:
    child_env.setenv("DISPRCNN_ADAPTIVE_WAIT", "0")  # the child of a fixed wait policy (below: by load)
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step_0000004.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="step_0000004.pt"):
        launch(_task(), _schedule(), out, progress=False, threads=1)
    assert not any((out / name).exists() for name in (PAYLOAD, SPEC, RESULT, "error.json"))


def _training_children(spec: Path) -> list[int]:
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if str(spec).encode() in (proc / "cmdline").read_bytes():
                    found.append(int(proc.name))
            except OSError:  # it ended while we looked
                pass
    return found


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the child's parent-death signal is Linux's")
def test_kill_9_of_the_parent_ends_the_child_and_the_rerun_resumes_to_the_same_weights(
        tmp_path: Path, child_env: pytest.MonkeyPatch) -> None:
    """The killed parent trains in a child under the wait policy the load picks; the rerun and the
    reference train in this process. The first checkpoints are the child's, so equal weights say a
    child trains what this process would."""
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    steps = 60
    parent = subprocess.Popen([sys.executable, __file__, str(killed), str(steps)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while latest_checkpoint(killed) is None:
            assert parent.poll() is None, parent.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.01)
        children = _training_children(killed / SPEC)
        assert len(children) == 1, children  # the training runs in a child, not in the parent
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    assert parent.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 30
    while _training_children(killed / SPEC) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _training_children(killed / SPEC), "the training child outlived its killed parent"
    reached = load_checkpoint(latest_checkpoint(killed))["step"]
    assert reached < steps
    time.sleep(0.5)
    assert load_checkpoint(latest_checkpoint(killed))["step"] == reached  # nobody trains on

    before = torch.get_num_threads()
    try:
        resumed = launch(_task(), _schedule(steps, 10), killed, progress=False, threads=1, fresh_process=False)
        whole = launch(_task(), _schedule(steps, 10), reference, progress=False, threads=1, fresh_process=False)
    finally:
        torch.set_num_threads(before)
    assert resumed["resumed_from"] == reached and resumed["steps"] == whole["steps"] == steps
    a, b = _weights(killed), _weights(reference)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    # the killed child's hand-over files, removed by the rerun's launch
    assert not any((killed / name).exists() for name in (PAYLOAD, SPEC, RESULT, "error.json"))


if __name__ == "__main__":
    out_dir, total = Path(sys.argv[1]), int(sys.argv[2])
    os.environ.pop("DISPRCNN_TRAIN_PROCESS", None)
    launch(_task(), _schedule(total, 10), out_dir, progress=False, threads=1)
