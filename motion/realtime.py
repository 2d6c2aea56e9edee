"""Real-time scheduling for the servoJ streaming thread.

A 2 ms servoJ stream must not wait behind a browser or a compiler for a core. ur-rtde's own
real-time setup (its servoj example: receive 90, control 85, the application's loop 80) promotes
only the thread that constructs an interface, and only on a real-time kernel
(/sys/kernel/realtime); our loop is a thread of its own, so it asks for SCHED_FIFO itself, on any
kernel. Linux grants SCHED_FIFO to root or to a user whose RLIMIT_RTPRIO allows it (`@robot -
rtprio 99` in /etc/security/limits.conf, then log in again); without it the loop keeps its normal
priority and the driver says so once, with that fix.
"""
from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

STREAM_PRIORITY = 80    # ur-rtde's example gives the application's control loop 80

_warned = threading.Event()


def make_current_thread_realtime(priority: int, what: str = "the servoJ streaming thread") -> bool:
    """Put the calling thread under SCHED_FIFO at `priority` (1..99; 0: leave it as it is); the
    threads it starts later inherit it. `what` names the thread in the warning.

    Returns whether it now runs real-time. A refusal (no permission, no such policy on this OS)
    is logged once per process with the fix, and the thread goes on at its normal priority."""
    if priority <= 0:
        return False
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority {priority}: SCHED_FIFO takes 1..99 (0 switches it off)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))   # 0: the calling thread
        return True
    except (AttributeError, OSError) as err:   # OSError: PermissionError (EPERM) among them
        if not _warned.is_set():
            _warned.set()
            log.warning("%s runs at normal priority (SCHED_FIFO %d refused: %s): a busy host can then delay "
                        "it; allow real-time scheduling for this user (`@robot - rtprio 99` in "
                        "/etc/security/limits.conf, then log in again)", what, priority, err)
        return False
