"""bench/host_cpu.py: the busy / idle / stolen shares of the host's CPU time between readings."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from host_cpu import CpuTimes, cpu_shares  # noqa: E402


def write_stat(path: Path, user, nice, system, idle, iowait, irq, softirq, steal) -> str:
    path.write_text(f"cpu  {user} {nice} {system} {idle} {iowait} {irq} {softirq} {steal} 0 0\ncpu0 1 2 3\n")
    return str(path)


def test_shares_count_steal_apart_from_busy_and_idle(tmp_path):
    before = CpuTimes.read(write_stat(tmp_path / "a", 100, 0, 50, 800, 10, 0, 5, 35))
    after = CpuTimes.read(write_stat(tmp_path / "b", 160, 10, 70, 880, 20, 0, 10, 85))
    assert before == CpuTimes(busy=155, idle=810, steal=35)
    shares = cpu_shares(before, after)            # 95 busy, 90 idle, 50 stolen of 235 ticks
    assert shares == pytest.approx({"busy": 95 / 235, "idle": 90 / 235, "steal": 50 / 235})


def test_no_reading_no_shares(tmp_path):
    assert CpuTimes.read(str(tmp_path / "missing")) is None
    same = CpuTimes.read(write_stat(tmp_path / "a", 1, 0, 0, 1, 0, 0, 0, 0))
    assert cpu_shares(None, same) is None and cpu_shares(same, same) is None
    if Path("/proc/stat").exists():
        assert CpuTimes.read() is not None


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="no /proc (not Linux)")
def test_a_process_s_stat_fields_are_read_past_a_name_with_spaces_and_parentheses(tmp_path):
    import os
    import shutil
    import subprocess

    from host_cpu import process_stat

    odd = tmp_path / "sl) (ee p"                     # the kernel keeps it whole as the command name
    shutil.copy(shutil.which("sleep"), odd)
    child = subprocess.Popen([str(odd), "30"])
    try:
        fields = process_stat(child.pid)
        assert fields[0] in {"R", "S"} and int(fields[1]) == os.getpid()
        assert int(fields[11]) >= 0 and int(fields[12]) >= 0
    finally:
        child.kill()
        child.wait()
    with pytest.raises(OSError):
        process_stat(child.pid)                      # reaped: no such process
