"""A simulated cell run steered by the browser console, for the console's tests and bench."""
from __future__ import annotations

import gc
import threading
import time
from dataclasses import dataclass, field, replace

from cell.artifacts import load_recognizer
from cell.config import CellConfig
from cell.console.server import Console
from cell.cycle import CellRunner
from cell.records import RunRecorder, new_run_dir
from cell.sim_cell import build_sim_scene, sim_devices
from sim.d455 import TRUE_T_FLANGE_CAM

CONFIG = CellConfig()


@dataclass
class ConsoleRun:
    """A runner on its own thread with a console attached; `result["summary"]` once it ends."""

    runner: CellRunner
    arm: object
    console: Console
    thread: threading.Thread
    result: dict = field(default_factory=dict)

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} "
                                     f"(state {self.runner.state.value})")
            if not self.thread.is_alive() and not predicate():
                raise AssertionError(f"the run ended ({self.runner.state.value}) before {what}")
            time.sleep(0.02)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the run if it is still going (a failed test left it paused or waiting: its daemon
        thread would outlive the test with its GL contexts and crash the interpreter at exit, as
        CI saw once), wait for it to end, then close the console."""
        if self.thread.is_alive():
            self.console.controls.request("stop")
            self.thread.join(timeout_s)
        self.console.close()

    def finish(self, timeout_s: float = 90.0) -> dict:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"the run did not end within {timeout_s:g} s ({self.runner.state.value})"
        return self.result["summary"]


def start_console_run(tmp_path, parts=("nut_g",), seed=7, host="127.0.0.1", realtime=True, live=True,
                      simulated=True, **device_kwargs) -> ConsoleRun:
    """A simulated cell (the shipped inventory) with a console on `host`, port 0; its runner
    waits in INIT for the console's Start. `simulated=False`: FAULT asks the console's
    "recovery done", as on hardware."""
    recognizer = load_recognizer(CONFIG.inventory_dir)
    scene = build_sim_scene(list(parts), seed, CONFIG)
    devices, arm, _ = sim_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=seed, **device_kwargs)
    arm.realtime = realtime
    console = Console(host=host, port=0).start()
    if not simulated:
        devices = replace(devices, simulated=False, confirm=console.controls.confirm_recovery)
    runner = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path, "console")), log=lambda _m: None)
    console.attach(runner)
    if live:
        console.show_live(scene.world)
    run = ConsoleRun(runner, arm, console, threading.Thread(target=lambda: None))

    def cell() -> None:
        try:
            run.result["summary"] = runner.run()
        finally:
            scene.world.close()     # its renderers' GL contexts are current on this thread: free them here
            gc.collect()

    run.thread = threading.Thread(target=cell, daemon=True)
    run.thread.start()
    return run
