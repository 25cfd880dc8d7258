"""The machine a stage or benchmark ran on, recorded beside the seconds it took.

The demo's wall times moved 2-3x between VMs sold under one name (docs/notebook.md: an AVX-512 Xeon,
a Zen 3 and a Zen 2 EPYC on three days), so a time is only comparable with another together with
its CPU. Nothing here enters a version id: the same params on another machine are the same version.
"""
from __future__ import annotations

import os
import platform
from functools import lru_cache
from pathlib import Path

#: CPU flags that decide the speed of this project's kernels: oneDNN's AVX2 or AVX-512 paths, and
#: whether bf16 autocast runs natively or is emulated (networks.training.cpu_has_native_bf16).
SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def parse_cpuinfo(text: str) -> dict:
    """The first processor block of a Linux ``/proc/cpuinfo``: its model name, family (None where
    the CPU reports none, as ARM does) and which of SPEED_FLAGS it has."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    family = fields.get("cpu family", "")
    flags = set(fields.get("flags", fields.get("Features", "")).split())
    return {"cpu": fields.get("model name") or None,
            "cpu_family": int(family) if family.isdigit() else None,
            "cpu_flags": [f for f in SPEED_FLAGS if f in flags]}


def _usable_cpus() -> int | None:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count()


def machine(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """What this process runs on: CPU model, family and speed flags (from ``cpuinfo`` where it can be
    read), logical CPUs of the machine and those this process may use, the OS and Python."""
    return dict(_machine(cpuinfo))


@lru_cache(maxsize=4)
def _machine(cpuinfo: Path) -> dict:
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""  # not Linux: no model, family or flags
    info = parse_cpuinfo(text)
    if info["cpu"] is None:
        info["cpu"] = platform.processor() or platform.machine() or None
    return {**info, "cpus": os.cpu_count(), "usable_cpus": _usable_cpus(),
            "system": f"{platform.system()} {platform.release()}".strip(), "python": platform.python_version()}


def machine_label(record: dict | None) -> str:
    """One line for a report: 'AMD EPYC (family 23), 2 CPUs, avx2' ('16 of 64 CPUs' where the
    process may use fewer than the machine has); 'not recorded' for a manifest written before
    machines were recorded."""
    if not record:
        return "not recorded"
    cpu = record.get("cpu") or "unknown CPU"
    if record.get("cpu_family") is not None:
        cpu += f" (family {record['cpu_family']})"
    usable, total = record.get("usable_cpus"), record.get("cpus")
    cpus = f"{usable} of {total} CPUs" if usable not in (None, total) else f"{total} CPUs"
    return ", ".join([cpu, cpus, *(record.get("cpu_flags") or [])])
