"""How punctually the loopback controller's 2 ms loop ran: a real controller has its own CPU and
never starts a cycle late; this one shares the host's, so each run says how far it fell short."""
from __future__ import annotations

from dataclasses import asdict, dataclass

VERY_LATE_PERIODS = 3    # a cycle this many periods late or more: the servo ran 3+ setpoints' worth blind


@dataclass
class LoopTiming:
    """Counts of the cycles that started after their due time (s, monotonic clock)."""

    period_s: float
    cycles: int = 0
    late: int = 0            # started more than one period after due
    very_late: int = 0       # ... more than VERY_LATE_PERIODS periods after due
    worst_s: float = 0.0     # the latest start (s after due)
    resyncs: int = 0         # the clock restarted instead of catching up (controller.pace_action)

    def record(self, lateness_s: float) -> None:
        """One cycle that started `lateness_s` after its due time (negative: early)."""
        self.cycles += 1
        if lateness_s > self.period_s:
            self.late += 1
            if lateness_s > VERY_LATE_PERIODS * self.period_s:
                self.very_late += 1
        self.worst_s = max(self.worst_s, lateness_s)

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        share = 100.0 * self.late / max(1, self.cycles)
        return (f"{self.late} of {self.cycles} control cycles ({share:.2f} %) started more than "
                f"{self.period_s * 1e3:g} ms late, {self.very_late} more than "
                f"{VERY_LATE_PERIODS * self.period_s * 1e3:g} ms, the latest {self.worst_s * 1e3:.1f} ms; "
                f"{self.resyncs} clock restarts")


def describe_timing(timing: dict | None) -> str:
    """`LoopTiming.describe()` of a timing read back from the controller's TIMING line
    (`ControllerProcess.timing()`); None: it did not exit in order."""
    return LoopTiming(**timing).describe() if timing else "no timing (it did not exit in order)"
