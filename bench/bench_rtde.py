"""Streaming through the real ur-rtde client against the loopback UR controller (sim/ur_controller).

Prints one table (median over runs): the achieved servoJ streaming rate and the jitter of the
client's loop period (initPeriod/waitPeriod) at 500 Hz and 125 Hz, the round trip of a blocking
command (getForwardKinematics: registers -> controller -> "done" -> clear), the latency from a
servoJ setpoint to the controller's published target_q, and the controller's CPU use.

A second table streams the same ruckig plan through `motion.ur_rtde_arm.UrRtdeArm.execute` (one
streaming loop thread, initPeriod/waitPeriod) and through the driver's former way, one thread per
servoJ call (`thread_per_call_stream`, kept here only as the baseline), alternating in one run:
the jitter of the period between servoJ calls and the share of calls that took longer than one
control period.

    python bench/bench_rtde.py [--runs 3] [--seconds 3] [--driver-only]
"""
from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

from host_cpu import process_stat

HOST = "127.0.0.1"


def _cpu_seconds(pid: int) -> float:
    fields = process_stat(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stream(rtde_control, r, rate_hz: float, seconds: float, pid: int) -> dict:
    """servoJ a small sinusoid for `seconds` at `rate_hz`; loop-period statistics and CPU."""
    c = rtde_control.RTDEControlInterface(HOST, frequency=rate_hz,
                                          flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
    try:
        q0 = np.array(r.getActualQ())
        dt = 1.0 / rate_hz
        n = int(seconds * rate_hz)
        starts = np.empty(n)
        cpu0, wall0 = _cpu_seconds(pid), time.monotonic()
        for k in range(n):
            t_cycle = c.initPeriod()
            starts[k] = time.perf_counter()
            q = q0 + 0.05 * np.sin(2 * np.pi * 0.5 * k * dt) * np.ones(6)
            c.servoJ(q.tolist(), 0.5, 0.5, dt, 0.05, 1000.0)
            c.waitPeriod(t_cycle)
        cpu = (_cpu_seconds(pid) - cpu0) / (time.monotonic() - wall0)
        c.servoStop(2.0)
        periods = np.diff(starts)
        err = np.abs(periods - dt) * 1e3
        return {"rate": (n - 1) / (starts[-1] - starts[0]), "p50": float(np.percentile(err, 50)),
                "p99": float(np.percentile(err, 99)), "max": float(err.max()), "cpu": 100 * cpu}
    finally:
        c.stopScript()
        c.disconnect()


def round_trips(rtde_control, r, count: int) -> dict:
    c = rtde_control.RTDEControlInterface(HOST, frequency=500.0,
                                          flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
    try:
        q = r.getActualQ()
        rtt = []
        for _ in range(count):
            t = time.perf_counter()
            c.getForwardKinematics(q)
            rtt.append(time.perf_counter() - t)
        # setpoint -> published target_q
        q0 = np.array(r.getActualQ())
        lat = []
        for k in range(count // 4):
            target = q0 + (1e-3 if k % 2 == 0 else 0.0)
            before = np.array(r.getTargetQ())
            t = time.perf_counter()
            c.servoJ(target.tolist(), 0.5, 0.5, 0.002, 0.03, 2000.0)
            while np.array_equal(np.array(r.getTargetQ()), before):
                if time.perf_counter() - t > 0.5:
                    break
                time.sleep(5e-5)
            lat.append(time.perf_counter() - t)
            time.sleep(0.02)
        c.servoStop(2.0)
        return {"rtt_p50": 1e3 * float(np.median(rtt)), "rtt_p99": 1e3 * float(np.percentile(rtt, 99)),
                "lat_p50": 1e3 * float(np.median(lat)), "lat_p99": 1e3 * float(np.percentile(lat, 99))}
    finally:
        c.stopScript()
        c.disconnect()


def _dashboard(cmd: str) -> str:
    import socket

    with socket.create_connection((HOST, 29999), timeout=5.0) as sock:
        f = sock.makefile("rw", newline="\n")
        f.readline()
        f.write(cmd + "\n")
        f.flush()
        return f.readline().strip()


class _Timed:
    """Forwards to a ur-rtde RTDEControlInterface; records (start, end) perf_counter s of servoJ
    in `calls` and, beside each, the thread that made it in `threads` (UrRtdeArm.execute streams
    each plan from a thread of its own, so a change of thread is a change of plan)."""

    def __init__(self, control) -> None:
        self._c = control
        self.calls: list[tuple[float, float]] = []
        self.threads: list[threading.Thread] = []

    def servoJ(self, *args):
        t = time.perf_counter()
        ok = self._c.servoJ(*args)
        self.calls.append((t, time.perf_counter()))
        self.threads.append(threading.current_thread())
        return ok

    def __getattr__(self, name):
        return getattr(self._c, name)


def thread_per_call_stream(arm, plan) -> list[tuple[float, float]]:
    """The baseline: the driver's loop before issue 13, every servoJ on a fresh worker thread
    (motion.ur_rtde_arm._Worker) with initPeriod/waitPeriod pacing on the caller's thread.
    Returns (start, end) perf_counter s of each servoJ call (end as the caller saw it)."""
    c = arm._control
    calls = []
    for q in plan.q[1:]:
        t_cycle = c.initPeriod()
        t = time.perf_counter()
        arm._worker.call(c.servoJ, list(q), 0.0, 0.0, arm.control_period_s, arm.lookahead_time_s, arm.gain,
                         timeout_s=arm.call_timeout_s, what="servoJ")
        calls.append((t, time.perf_counter()))
        c.waitPeriod(t_cycle)
    c.servoStop(10.0)
    return calls


def _call_stats(calls: list[tuple[float, float]], dt: float) -> dict:
    starts = np.array([a for a, _ in calls])
    took = np.array([b - a for a, b in calls])
    err = np.abs(np.diff(starts) - dt) * 1e3
    return {"rate": (len(starts) - 1) / (starts[-1] - starts[0]), "p50": float(np.percentile(err, 50)),
            "p99": float(np.percentile(err, 99)), "max": float(err.max()),
            "late": 100.0 * float(np.mean(took > dt)), "n": float(len(starts))}


def driver_jitter(runs: int) -> dict[str, dict]:
    """Alternate UrRtdeArm.execute (single loop thread) and thread_per_call_stream on the same
    back-and-forth plans against one controller; median of each statistic over runs."""
    from motion import ArmModel
    from motion.arm import ArmState
    from motion.trajectory import TrajectoryPlanner
    from motion.ur_rtde_arm import UrRtdeArm
    from sim.ur_controller import launch

    model = ArmModel.from_name("ur5e")
    rows: dict[str, dict[str, list[float]]] = {"single loop thread (UrRtdeArm.execute)": {},
                                               "thread per servoJ call (before issue 13)": {}}
    with launch(HOST, idle_timeout_s=60.0):
        arm = UrRtdeArm(HOST, model)
        arm.connect()
        try:
            planner = TrajectoryPlanner(model)
            q0 = arm.q()
            delta = np.array([0.6, -0.3, 0.4, 0.3, -0.3, 0.5])
            for _ in range(runs):
                for name in rows:
                    plan = planner.joint(arm.q(), q0 + delta, 0.3)
                    if name.startswith("single"):
                        timed = _Timed(arm._control)
                        arm._control = timed
                        try:
                            arm.execute(plan)
                        finally:
                            arm._control = timed._c
                        calls = timed.calls
                    else:
                        calls = thread_per_call_stream(arm, plan)
                    for key, val in _call_stats(calls, arm.control_period_s).items():
                        rows[name].setdefault(key, []).append(val)
                    if arm.status().state is not ArmState.OK:
                        raise RuntimeError(f"{name}: the arm is {arm.status()} after the stream "
                                           f"(controller: {_dashboard('sim fault')})")
                    arm.move_to(q0, speed_fraction=0.5)
        finally:
            arm.close()
    return {name: {k: float(np.median(v)) for k, v in r.items()} for name, r in rows.items()}


def print_driver_table(med: dict[str, dict], runs: int) -> None:
    print(f"\nUrRtdeArm servoJ streaming at 500 Hz, the same plan (~{next(iter(med.values()))['n'] / 500:.1f} s) "
          f"both ways, alternating (median of {runs} runs; host load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs)")
    print(f"{'metric':<44}" + "".join(f"{name.split(' (')[0]:>26}" for name in med))
    for key, label, fmt in (("rate", "achieved servoJ rate (Hz)", ".1f"),
                            ("p50", "|servoJ period error| p50 (ms)", ".3f"),
                            ("p99", "|servoJ period error| p99 (ms)", ".3f"),
                            ("max", "|servoJ period error| max (ms)", ".3f"),
                            ("late", "servoJ calls longer than 2 ms (%)", ".2f")):
        print(f"{label:<44}" + "".join(f"{m[key]:>26{fmt}}" for m in med.values()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0, help="streaming time per run and rate")
    ap.add_argument("--commands", type=int, default=200, help="blocking commands timed per run")
    ap.add_argument("--driver-only", action="store_true", help="only the UrRtdeArm streaming table")
    args = ap.parse_args()
    if args.driver_only:
        print_driver_table(driver_jitter(args.runs), args.runs)
        return

    import rtde_control
    import rtde_receive

    from sim.ur_controller import launch

    with launch(HOST, idle_timeout_s=60.0) as proc:
        r = rtde_receive.RTDEReceiveInterface(HOST)
        try:
            rows: dict[str, list[float]] = {}
            for _ in range(args.runs):
                for rate in (500.0, 125.0):
                    s = stream(rtde_control, r, rate, args.seconds, proc.pid)
                    for key, val in s.items():
                        rows.setdefault(f"{int(rate)}:{key}", []).append(val)
                for key, val in round_trips(rtde_control, r, args.commands).items():
                    rows.setdefault(key, []).append(val)
        finally:
            r.disconnect()
    med = {k: float(np.median(v)) for k, v in rows.items()}
    load = os.getloadavg()[0]
    print(f"\nRTDE streaming through ur-rtde {_version()} -> sim/ur_controller "
          f"(median of {args.runs} runs, {args.seconds:g} s each; host load average {load:.1f} "
          f"on {os.cpu_count()} CPUs)")
    print(f"{'metric':<46}{'500 Hz':>12}{'125 Hz':>12}")
    print(f"{'achieved streaming rate (Hz)':<46}{med['500:rate']:>12.1f}{med['125:rate']:>12.1f}")
    print(f"{'|period error| p50 (ms)':<46}{med['500:p50']:>12.3f}{med['125:p50']:>12.3f}")
    print(f"{'|period error| p99 (ms)':<46}{med['500:p99']:>12.3f}{med['125:p99']:>12.3f}")
    print(f"{'|period error| max (ms)':<46}{med['500:max']:>12.3f}{med['125:max']:>12.3f}")
    print(f"{'controller CPU while streaming (% of a core)':<46}{med['500:cpu']:>12.1f}{med['125:cpu']:>12.1f}")
    print(f"{'blocking command round trip p50 / p99 (ms)':<46}{med['rtt_p50']:>12.3f}{med['rtt_p99']:>12.3f}")
    print(f"{'servoJ -> published target_q p50 / p99 (ms)':<46}{med['lat_p50']:>12.3f}{med['lat_p99']:>12.3f}")
    print_driver_table(driver_jitter(args.runs), args.runs)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("ur_rtde")
    except Exception:   # noqa: BLE001 - only for the table's title
        return "?"


if __name__ == "__main__":
    main()
