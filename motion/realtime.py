"""Real-time scheduling for the servoJ streaming thread and the ur-rtde threads it relies on.

A 2 ms servoJ stream must not wait behind a browser or a compiler for a core. ur-rtde's own
real-time setup (its servoj example: receive 90, control 85, the application's loop 80) promotes
only the thread that constructs an interface, and only on a real-time kernel
(/sys/kernel/realtime); the interface's receive thread, started in the constructor, inherits it.
Our loop is a thread of its own, so it asks for SCHED_FIFO itself, on any kernel, and the
interfaces are constructed on threads promoted above it (`interface_priorities`): ur-rtde's
command calls busy-wait, without sleeping, for the "ready" state that the interface's receive
thread reads, so a FIFO loop above a normal receive thread starves the very thread it waits for
(0.3-0.7 s calls on this 2-core host, long enough for the 2 Hz RTDE watchdog to stop the
program). Linux grants SCHED_FIFO to root or to a user whose RLIMIT_RTPRIO allows it (`@robot -
rtprio 99` in /etc/security/limits.conf, then log in again); without it the loop keeps its normal
priority and the driver says so once, with that fix.
"""
from __future__ import annotations

import contextlib
import gc
import logging
import os
import re
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")

STREAM_PRIORITY = 80    # ur-rtde's example gives the application's control loop 80
STREAM_GIL_SWITCH_S = 0.0005
"""Python's GIL switch interval while a stream runs (s; the default is 5 ms). Every ur-rtde call
releases the GIL and must take it back, and the loop makes about a dozen a period: behind
another thread busy in Python (the console's link pickling a capture, a user's own thread) each
could wait up to the switch interval. Measured once each way (bench/reports/throughput.md, round
3): 104 setpoint intervals over 16 ms (12 ms spans) before, 14 after, a difference partly noise."""
RECEIVE_ABOVE_STREAM = 10   # ... the receive interface's thread 90
CONTROL_ABOVE_STREAM = 5    # ... and the control interface's (its own receive thread) 85

REALTIME_FLAG = "/sys/kernel/realtime"              # "1" on a PREEMPT_RT kernel (ur-rtde reads it too)
PREEMPT_MODE = "/sys/kernel/debug/sched/preempt"    # a PREEMPT_DYNAMIC kernel's modes, the one in force in
                                                    # parentheses ("none voluntary (full)"); root and debugfs only

_warned = threading.Event()
_kernel_checked = threading.Event()


def kernel_preemption(realtime_flag: str = REALTIME_FLAG, preempt_mode: str = PREEMPT_MODE) -> str:
    """How far this kernel interrupts itself for a waking real-time thread: "rt" (PREEMPT_RT),
    else the PREEMPT_DYNAMIC mode where it can be read ("full", "lazy", "voluntary", "none"),
    else "unknown" (most kernels, to a user without debugfs)."""
    try:
        if Path(realtime_flag).read_text().strip() == "1":
            return "rt"
    except OSError:
        pass
    try:
        found = re.search(r"\((\w+)\)", Path(preempt_mode).read_text())
    except OSError:
        found = None
    return found.group(1) if found else "unknown"


def warn_unless_realtime_kernel(what: str = "the servoJ streaming thread") -> None:
    """Log once per process, for a SCHED_FIFO `what`, when the kernel is not known to preempt
    itself fully: a lower-priority process inside a system call or a page fault then keeps its
    core until it leaves the kernel, however urgent the thread that wakes. (The development VM runs
    preemption "none"; the rise in one motion's jitter with a browser there, once suspected of this,
    was a garbage collection: `no_garbage_collection`, bench/reports/console.md.)"""
    if _kernel_checked.is_set():                  # the kernel does not change: read it once per process
        return
    _kernel_checked.set()
    mode = kernel_preemption()
    if mode in ("rt", "full", "lazy"):            # lazy: a woken FIFO thread preempts at once
        return
    log.warning("%s runs SCHED_FIFO on a kernel that is not real-time (%s is not 1; preemption %s): other work on "
                "this PC (a browser showing the console, a build) can delay its setpoints by milliseconds; boot a "
                "PREEMPT_RT kernel (as UR's ROS driver and ur-rtde's real-time setup guides do) for a real arm",
                what, REALTIME_FLAG, mode if mode != "unknown" else f"unknown: {PREEMPT_MODE} unreadable")


def interface_priorities(stream_priority: int) -> tuple[int, int]:
    """SCHED_FIFO priorities (receive, control) for constructing ur-rtde's interfaces under a
    stream at `stream_priority`: ur-rtde's example spacing above it, at most 99; (0, 0) when the
    stream is not real-time."""
    if stream_priority <= 0:
        return 0, 0
    return min(99, stream_priority + RECEIVE_ABOVE_STREAM), min(99, stream_priority + CONTROL_ABOVE_STREAM)


def realtime_call(priority: int, what: str, fn: Callable[..., T]) -> Callable[..., T]:
    """`fn`, called inside `realtime_section(priority, what)`: the threads it starts (a ur-rtde
    interface's receive thread) inherit the priority."""
    def call(*args: Any, **kwargs: Any) -> T:
        with realtime_section(priority, what):
            return fn(*args, **kwargs)
    return call


@contextlib.contextmanager
def gil_switch_interval(seconds: float) -> Iterator[None]:
    """Run the block with Python's GIL switch interval (`sys.setswitchinterval`, process-wide) at
    `seconds`, or lower if it already is; then restore it."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(min(before, seconds))
    try:
        yield
    finally:
        sys.setswitchinterval(before)


_collector_lock = threading.Lock()
_collector_holders = 0             # blocks inside no_garbage_collection now, over all threads
_collector_was_enabled = False     # the collector's state when the first of them began


@contextlib.contextmanager
def no_garbage_collection() -> Iterator[None]:
    """Run the block with Python's cyclic garbage collector off, process-wide; then put it back
    as it was before the first of the blocks open at once (any thread's) began. Reference
    counting still frees everything that is not part of a cycle; the cycles made meanwhile wait
    for the next collection after the block. A collection runs on whichever thread's allocation
    crosses the threshold and holds the GIL until it ends, so during a stream it stopped the
    streaming thread for its whole length: once a cycle through the loopback controller on this
    2-core VM (on the stream's own thread, or the console's link), 3.1-5.9 ms without the console
    and 5.4-18.2 ms with it and a browser (bench/reports/console.md)."""
    global _collector_holders, _collector_was_enabled
    with _collector_lock:
        if _collector_holders == 0:
            _collector_was_enabled = gc.isenabled()
            gc.disable()
        _collector_holders += 1
    try:
        yield
    finally:
        with _collector_lock:
            _collector_holders -= 1
            if _collector_holders == 0 and _collector_was_enabled:
                gc.enable()


@contextlib.contextmanager
def realtime_section(priority: int, what: str = "the servoJ streaming thread") -> Iterator[bool]:
    """Run the block with the calling thread under SCHED_FIFO at `priority` (see
    `make_current_thread_realtime`; yields whether it is), then give the thread back the policy
    and priority it had. A thread that outlives the section (a CLI's main thread that served the
    loopback controller in-process) must not stay real-time: every thread and process it starts
    later would inherit FIFO and preempt the one real-time loop that needs the core."""
    try:
        before = (os.sched_getscheduler(0), os.sched_getparam(0))
    except (AttributeError, OSError):          # no such call on this OS: nothing to promote either
        before = None
    promoted = before is not None and make_current_thread_realtime(priority, what)
    try:
        yield promoted
    finally:
        if promoted:
            os.sched_setscheduler(0, *before)


def make_current_thread_realtime(priority: int, what: str = "the servoJ streaming thread") -> bool:
    """Put the calling thread under SCHED_FIFO at `priority` (1..99; 0: leave it as it is); the
    threads it starts later inherit it. `what` names the thread in the warning. A thread that goes
    on with other work afterwards takes `realtime_section` instead.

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
