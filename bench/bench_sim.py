"""Simulation throughput: ms per rendered RGB-D frame, physics steps per second, real-time factor.

Run: python bench/bench_sim.py [--repeats 20]
Prints medians over `repeats` runs. Rendering is CPU (Mesa llvmpipe via EGL) on machines
without a GPU, so frame times depend heavily on the machine.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from sim.d455 import DepthNoiseModel
from sim.layout import HOME_Q
from sim.scenes import generate_scene
from sim.sim_camera import SimCamera
from sim.world import PHYSICS_DT, WorldSpec, build_world

TEN_PARTS = ("gear_a", "gear_b", "nut_a", "nut_c", "nut_e", "screw_a", "screw_c", "screw_e", "screw_h", "screw_i")


def time_frames(resolution: tuple[int, int], repeats: int, noise: bool) -> float:
    scene = generate_scene(TEN_PARTS, np.random.default_rng(0), resolution=resolution, with_visibility=False)
    cam = SimCamera(scene.world, np.random.default_rng(1), noise=DepthNoiseModel() if noise else None)
    cam.start()
    cam.capture()                                  # warm-up: renderer and GL context creation
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cam.capture()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def time_physics(with_parts: bool, repeats: int, steps: int = 2000) -> float:
    if with_parts:
        world = generate_scene(TEN_PARTS, np.random.default_rng(0), resolution=(320, 180),
                               with_visibility=False).world
    else:
        world = build_world(WorldSpec(resolution=(320, 180)))
        world.set_arm_q(HOME_Q)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(steps):
            q = HOME_Q + 0.2 * np.sin(2 * np.pi * 0.5 * k * PHYSICS_DT)
            world.command_arm(q, np.zeros(6))
            world.step()
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    rows = []
    for res in [(1280, 720), (640, 360)]:
        for noise in (False, True):
            ms = time_frames(res, args.repeats, noise)
            rows.append((f"RGB-D frame {res[0]}x{res[1]} ({'noise on' if noise else 'clean'}), 10 parts", f"{ms:.1f} ms"))
    for with_parts in (False, True):
        sps = time_physics(with_parts, max(3, args.repeats // 4))
        label = "arm + 10 parts" if with_parts else "arm alone"
        rows.append((f"physics steps/s, {label}", f"{sps:,.0f}"))
        rows.append((f"real-time factor, {label} (2 ms step)", f"{sps * PHYSICS_DT:.1f}x"))
    width = max(len(r[0]) for r in rows)
    print(f"{'measure'.ljust(width)}  median (n={args.repeats})")
    for name, value in rows:
        print(f"{name.ljust(width)}  {value}")


if __name__ == "__main__":
    main()
