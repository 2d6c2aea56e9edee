"""Streaming through the real ur-rtde client against the loopback UR controller (sim/ur_controller).

Prints one table (median over runs): the achieved servoJ streaming rate and the jitter of the
client's loop period (initPeriod/waitPeriod) at 500 Hz and 125 Hz, the round trip of a blocking
command (getForwardKinematics: registers -> controller -> "done" -> clear), the latency from a
servoJ setpoint to the controller's published target_q, and the controller's CPU use.

    /tmp/venv/bin/python bench/bench_rtde.py [--runs 3] [--seconds 3]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

HOST = "127.0.0.1"


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0, help="streaming time per run and rate")
    ap.add_argument("--commands", type=int, default=200, help="blocking commands timed per run")
    args = ap.parse_args()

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


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("ur_rtde")
    except Exception:   # noqa: BLE001 - only for the table's title
        return "?"


if __name__ == "__main__":
    main()
