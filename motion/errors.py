"""Typed refusal of a plan; raised by the trajectory builder and the pre-motion checks."""
from __future__ import annotations


class PlanRejected(Exception):
    """A plan (or a segment being built) violates a limit or collides; nothing may be sent.

    Attributes: `reason` (short phrase, e.g. "joint velocity", "collision", "workspace"),
    `time_s` (sample time in the plan, s, or None), `joint` (1-based joint number or None),
    `link` (name of the body involved or None), `segment` (segment label or None).
    """

    def __init__(self, reason: str, detail: str, *, time_s: float | None = None,
                 joint: int | None = None, link: str | None = None,
                 segment: str | None = None) -> None:
        where = []
        if time_s is not None:
            where.append(f"t={time_s:.3f} s")
        if segment is not None:
            where.append(f"segment {segment!r}")
        if joint is not None:
            where.append(f"joint {joint}")
        if link is not None:
            where.append(f"body {link!r}")
        prefix = f"plan rejected ({', '.join(where)})" if where else "plan rejected"
        super().__init__(f"{prefix}: {reason}: {detail}")
        self.reason = reason
        self.time_s = time_s
        self.joint = joint
        self.link = link
        self.segment = segment
