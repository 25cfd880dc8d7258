"""Training that keeps its pace on a busy machine: OpenMP's wait policy chosen by the load.

libgomp, the OpenMP runtime of torch's CPU wheels, reads ``OMP_WAIT_POLICY`` once, when the library
loads. By default a thread that finishes its share of a parallel region spins for a while before it
sleeps: on an idle machine that saves a wake-up in each of the thousands of regions of a training
step. With another busy process on the cores, the spinning threads take CPU time from the one
thread that still has work, and a step costs several times its idle time on a 2-core machine, far
less under ``PASSIVE`` (a waiting thread sleeps at once); ``disprcnn bench training-contention``
measures both. But ``PASSIVE`` costs the idle machine a wake-up per region (iDispNet's steps were
measured tens of percent slower idle when this was written), so it is not set for good.

So a training (``networks.tasks.launch``, one process) measures how many cores other processes use
(``/proc/stat`` less its own CPU time), starts under the policy the load asks for, and switches when
the load stays on the other side of a threshold for a while: it checkpoints the step it is at and
goes on in a fresh process under the other policy. Thread count and work split stay the same, so the
weights are the same bytes as an uninterrupted run's. A user who sets ``OMP_WAIT_POLICY`` or
``GOMP_SPINCOUNT`` keeps that choice, and ``DISPRCNN_ADAPTIVE_WAIT=0`` turns the switching off.
"""
from __future__ import annotations

import os
import time
from collections import deque
from pathlib import Path
from typing import Callable

__all__ = ["PASSIVE", "adaptive_wait_enabled", "other_cores_now", "LoadMonitor", "PolicySwitch", "cpu_seconds"]

PASSIVE = "PASSIVE"
ADAPTIVE_ENV = "DISPRCNN_ADAPTIVE_WAIT"
# Cores other processes use (averaged over the window) at which each policy is the wrong one.
BUSY_CORES = 0.5
IDLE_CORES = 0.25


def adaptive_wait_enabled(environ: dict[str, str] | None = None, proc_stat: Path = Path("/proc/stat")) -> bool:
    """Whether trainings pick their wait policy by the load: not where the user chose a policy or
    a spin count, or turned it off, or where ``/proc/stat`` cannot be read (not Linux)."""
    env = os.environ if environ is None else environ
    if "OMP_WAIT_POLICY" in env or "GOMP_SPINCOUNT" in env or env.get(ADAPTIVE_ENV, "1") == "0":
        return False
    return cpu_seconds(proc_stat) is not None


def cpu_seconds(proc_stat: Path = Path("/proc/stat")) -> tuple[float, float] | None:
    """(CPU seconds every core has spent busy since boot, this process's CPU seconds, all its
    threads), or None without ``/proc/stat``. Busy is user, nice, system, irq and softirq; idle,
    iowait and steal (time the hypervisor gave to another machine) are not."""
    try:
        first = proc_stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if first[0] != "cpu" or len(first) < 8:
        return None
    user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in first[1:8])
    ticks = os.sysconf("SC_CLK_TCK")
    own = os.times()
    return (user + nice + system + irq + softirq) / ticks, own.user + own.system


class LoadMonitor:
    """Cores used by other processes over the last ``window`` seconds, from samples taken when
    asked (after each training step)."""

    def __init__(self, window: float = 30.0, sampler: Callable[[], tuple[float, float] | None] = cpu_seconds,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.window, self.sampler, self.clock = window, sampler, clock
        self.samples: deque[tuple[float, float, float]] = deque()

    def other_cores(self) -> float | None:
        """The average since the oldest sample still in the window, or None until the samples
        span most of a window."""
        now, reading = self.clock(), self.sampler()
        if reading is None:
            return None
        self.samples.append((now, *reading))
        while len(self.samples) > 2 and now - self.samples[1][0] >= self.window:
            self.samples.popleft()
        t0, busy0, own0 = self.samples[0]
        span = now - t0
        if span < 0.8 * self.window:
            return None
        return max(0.0, ((reading[0] - busy0) - (reading[1] - own0)) / span)


def other_cores_now(seconds: float = 0.5) -> float | None:
    """Cores other processes use over the next ``seconds`` (this process idle meanwhile)."""
    first = cpu_seconds()
    if first is None:
        return None
    start = time.monotonic()
    time.sleep(seconds)
    second = cpu_seconds()
    if second is None:
        return None
    return max(0.0, ((second[0] - first[0]) - (second[1] - first[1])) / (time.monotonic() - start))


class PolicySwitch:
    """``train``'s ``should_stop``: True once the load, averaged over the monitor's window, says the
    policy this process runs under is the wrong one (``passive`` and others use at most
    ``IDLE_CORES``, or not and they use at least ``BUSY_CORES``), and the process has trained at
    least ``min_seconds`` (a switch costs a checkpoint and a process start)."""

    def __init__(self, passive: bool, monitor: LoadMonitor | None = None, min_seconds: float = 60.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.passive, self.monitor, self.min_seconds, self.clock = passive, monitor or LoadMonitor(), min_seconds, clock
        self.started = clock()
        self.other_cores: float | None = None

    def __call__(self, step: int) -> bool:
        self.other_cores = self.monitor.other_cores()
        if self.other_cores is None or self.clock() - self.started < self.min_seconds:
            return False
        return self.other_cores <= IDLE_CORES if self.passive else self.other_cores >= BUSY_CORES
