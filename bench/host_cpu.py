"""The host's CPU time while a benchmark ran, from Linux's /proc/stat: the shares of all CPU time
that were busy, idle, and stolen. Steal is time the hypervisor gave this virtual machine's CPUs
to other guests; a real-time loop inside the VM is delayed by it whatever its priority, so a
benchmark of the loopback controller prints it beside its results. Also one process's own
/proc/PID/stat fields (`process_stat`)."""
from __future__ import annotations

from dataclasses import dataclass

PROC_STAT = "/proc/stat"


def process_stat(pid: int) -> list[str]:
    """The fields of /proc/`pid`/stat after the command name, so that [0] is the state (R, S, T,
    Z ...), [1] the parent's pid, [11] and [12] the user and system CPU time (clock ticks): proc(5)'s
    fields 3 onwards. The name, in parentheses, may itself hold spaces and parentheses. Raises
    OSError when there is no such process."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


@dataclass(frozen=True)
class CpuTimes:
    """Cumulative CPU time of every CPU since boot (clock ticks)."""

    busy: int
    idle: int
    steal: int

    @classmethod
    def read(cls, path: str = PROC_STAT) -> CpuTimes | None:
        """Now; None where there is no /proc/stat (not Linux)."""
        try:
            with open(path) as f:
                fields = [int(x) for x in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
        return cls(busy=user + nice + system + irq + softirq, idle=idle + iowait, steal=steal)


def cpu_shares(before: CpuTimes | None, after: CpuTimes | None) -> dict | None:
    """{"busy", "idle", "steal"}: each a fraction of all CPU time between two readings; None
    when either is missing or no time passed."""
    if before is None or after is None:
        return None
    spent = {k: getattr(after, k) - getattr(before, k) for k in ("busy", "idle", "steal")}
    total = sum(spent.values())
    return {k: v / total for k, v in spent.items()} if total > 0 else None
