"""The machine record that manifests and benchmark results carry beside their seconds."""
from __future__ import annotations

import os
from pathlib import Path

from pipeline.machine import machine, machine_label, parse_cpuinfo

# Two processor blocks of a Linux /proc/cpuinfo (trimmed): only the first one is read.
EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx avx2 fma

processor\t: 1
model name\t: Another CPU
flags\t\t: avx512f amx_bf16
"""
XEON = """processor\t: 0
cpu family\t: 6
model name\t: Intel(R) Xeon(R) Platinum 8480C
flags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""
ARM = """processor\t: 0
BogoMIPS\t: 50.00
Features\t: fp asimd
CPU implementer\t: 0x41
"""


def test_cpuinfo_gives_the_first_blocks_model_family_and_speed_flags() -> None:
    assert parse_cpuinfo(EPYC) == {"cpu": "AMD EPYC", "cpu_family": 23, "cpu_flags": ["avx2"]}
    assert parse_cpuinfo(XEON) == {"cpu": "Intel(R) Xeon(R) Platinum 8480C", "cpu_family": 6,
                                   "cpu_flags": ["avx2", "avx512f", "avx512_bf16", "amx_bf16"]}
    assert parse_cpuinfo(ARM) == {"cpu": None, "cpu_family": None, "cpu_flags": []}


def test_machine_without_cpuinfo_still_names_the_cpus(tmp_path: Path) -> None:
    record = machine(tmp_path / "no-such-cpuinfo")
    assert record["cpu_family"] is None and record["cpu_flags"] == []
    assert record["cpus"] == os.cpu_count() and 1 <= record["usable_cpus"] <= record["cpus"]
    path = tmp_path / "cpuinfo"
    path.write_text(EPYC)
    assert machine(path)["cpu"] == "AMD EPYC" and machine(path)["cpu_family"] == 23


def test_labels() -> None:
    assert machine_label(None) == "not recorded" and machine_label({}) == "not recorded"
    base = {"cpu": "AMD EPYC", "cpu_family": 23, "cpu_flags": ["avx2"], "cpus": 2, "usable_cpus": 2}
    assert machine_label(base) == "AMD EPYC (family 23), 2 CPUs, avx2"
    assert machine_label({**base, "usable_cpus": 16, "cpus": 64}) == "AMD EPYC (family 23), 16 of 64 CPUs, avx2"
    assert machine_label({**base, "cpu": None, "cpu_family": None, "cpu_flags": []}) == "unknown CPU, 2 CPUs"
