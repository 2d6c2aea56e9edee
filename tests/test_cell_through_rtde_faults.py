"""Issue 13 acceptance, end to end: the unchanged `CellRunner` driving `UrRtdeArm` through the real
ur-rtde client against the loopback controller (cell/rtde_cell.py), with what a person at the
cell does injected mid-motion through the controller's `sim ...` dashboard commands:

- the program stopped from the pendant during a hover: the execute raises, the cycle records a
  fault (not a pointing), recovery re-uploads the script, and the part is pointed later;
- an emergency stop during a hover, then the operator's recovery steps (release the button, power
  on, brake release on the pendant, confirm): the cycle resumes, every part is pointed within
  3 mm, nothing is recorded as done that was not, and the re-uploaded script got our TCP back.

Fixed ports (30004/29999/30003): never run beside another controller test session. Guarded by
faulthandler; the controller is stopped in `finally`.
"""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from cell.config import CellConfig  # noqa: E402
from cell.cycle import CellRunner  # noqa: E402
from cell.records import RunRecorder, new_run_dir  # noqa: E402
from cell.rtde_cell import HOST, launch_cell_controller, rtde_devices  # noqa: E402
from cell.sim_cell import build_sim_scene  # noqa: E402
from cell.sim_enroll import enroll_from_simulation  # noqa: E402
from motion import load_arm_spec  # noqa: E402
from motion.transforms import pose_vector_from_T  # noqa: E402
from motion.ur_rtde_arm import MAX_SETPOINT_GAP_RAD, SERVO_PERIODS  # noqa: E402
from sim.d455 import TRUE_T_FLANGE_CAM  # noqa: E402
import loopback_helpers as loopback  # noqa: E402
from loopback_helpers import hang_guard  # noqa: E402

ENROLLED = ("nut_f", "nut_g", "screw_e", "screw_f", "screw_g", "screw_h")
CLASSES = ("nut_g", "screw_f")
SEED = 7
CONFIG = CellConfig(min_posterior=0.5)        # as tests/test_cell_through_rtde.py (4-view inventory)
MODEL_SPEC = load_arm_spec(CONFIG.robot_model)
TEST_TIMEOUT_S = 150.0


def dashboard(*cmds: str) -> list[str]:
    return loopback.dashboard(HOST, *cmds)


@pytest.fixture(scope="module")
def recognizer(tmp_path_factory):
    with hang_guard(TEST_TIMEOUT_S):
        return enroll_from_simulation(tmp_path_factory.mktemp("inv") / "inventory", ENROLLED, views=4, seed=3)


def inject_during_first_hover(arm, commands: list[tuple[float, str]]) -> dict:
    """Wrap arm.execute: each (after_s, command) goes to the dashboard after_s into the first
    executed plan (the first cycle's hover: the arm starts at home, so no home move is streamed
    before it)."""
    seen = {"executes": 0, "faulted": None}
    execute = arm.execute

    def wrapped(plan):
        seen["executes"] += 1
        if seen["executes"] == 1:
            for after_s, command in commands:
                threading.Timer(after_s, lambda cmd=command: dashboard(cmd)).start()
        try:
            return execute(plan)
        except Exception as err:
            seen["faulted"] = seen["faulted"] or err
            raise

    arm.execute = wrapped
    return seen


def run_cell(recognizer, tmp_path, command: str | list[tuple[float, str]], operator=None):
    proc = launch_cell_controller(CONFIG, idle_timeout_s=60.0)
    try:
        scene = build_sim_scene(CLASSES, SEED, CONFIG)
        devices, arm, _ = rtde_devices(scene, CONFIG, recognizer, TRUE_T_FLANGE_CAM, seed=SEED,
                                       arm_kwargs={"operator": operator} if operator else None)
        seen = inject_during_first_hover(arm, [(0.4, command)] if isinstance(command, str) else command)
        arm.connect()
        assert dashboard("sim servo gap reset") == ["Servo gap reset"]
        tcp_after_recovery = []
        recover = getattr(arm, "recover", None)

        def recording_recover():
            recover()
            tcp_after_recovery.append(list(arm._control.getTCPOffset()))   # before anything repairs it

        if recover is not None:
            arm.recover = recording_recover
        summary = CellRunner(devices, CONFIG, RunRecorder(new_run_dir(tmp_path, "rtde")), log=lambda _m: None).run()
        gap, count = dashboard("sim servo gap")[0].split()
        seen["servo_gap"], seen["setpoints"] = float(gap), int(count)
    finally:
        proc.stop()
    with open(f"{summary['run_dir']}/cycles.jsonl") as fh:
        cycles = [json.loads(line) for line in fh]
    return summary, cycles, seen, tcp_after_recovery, devices.model


def check_outcome(summary, cycles, seen, tcp_after_recovery, model, fault_type: str) -> None:
    assert seen["faulted"] is not None and type(seen["faulted"]).__name__ == fault_type
    assert len(summary["faults"]) == 1 and fault_type in summary["faults"][0]["why"]
    first = cycles[0]
    assert first["outcome"] == "fault"                       # the interrupted cycle is not a pointing
    assert first["pointing_error_mm"] is None and first["true_class"] is None
    pointed = [c for c in cycles if c["outcome"] in ("identified", "wrong", "pointed")]
    assert summary["final_state"] == "DONE"
    assert summary["identified"] == len(CLASSES) and summary["wrong"] == 0
    assert sorted(c["true_class"] for c in pointed) == sorted(CLASSES)   # each part pointed once
    assert all(c["pointing_error_mm"] < 3.0 for c in pointed)
    assert tcp_after_recovery and np.allclose(tcp_after_recovery[0], pose_vector_from_T(model.tcp), atol=1e-9)
    print(f"\n{fault_type}: cycles {[c['outcome'] for c in cycles]}, pointing errors "
          f"{[round(c['pointing_error_mm'], 2) for c in pointed]} mm")


def test_program_stopped_mid_hover_is_a_fault_not_a_pointing(recognizer, tmp_path):
    with hang_guard(TEST_TIMEOUT_S):
        out = run_cell(recognizer, tmp_path, "sim pendant stop")
    check_outcome(*out, fault_type="ProgramStopped")


def test_emergency_stop_mid_hover_then_operator_recovery_points_every_part(recognizer, tmp_path):
    prompts = []

    def operator(prompt: str) -> bool:
        """The person at the cell: releases the button, powers on, releases the brakes."""
        prompts.append(prompt)
        assert dashboard("sim emergency stop release") == ["Emergency stop released"]
        deadline = time.monotonic() + 5.0                  # power on once the pendant offers it
        while dashboard("power on") != ["Powering on"]:
            assert time.monotonic() < deadline, "power on was refused for 5 s after the e-stop"
            time.sleep(0.05)
        return dashboard("brake release") == ["Brake releasing"]

    with hang_guard(TEST_TIMEOUT_S):
        out = run_cell(recognizer, tmp_path, "sim emergency stop pressed during the hover", operator)
    check_outcome(*out, fault_type="EmergencyStop")
    assert len(prompts) == 1 and "release the brakes" in prompts[0]


def test_pause_held_2s_mid_hover_then_play_completes_the_cycle(recognizer, tmp_path):
    """A pendant pause held 2 s in the middle of the first hover, then play: the hover completes,
    no fault, every part pointed within 3 mm, and over the whole run no servoJ setpoint reached the
    controller more than 0.05 rad (plus its own step, a servoJ span of the cell's speed) from the
    measured joints (recorded on the controller side)."""
    with hang_guard(TEST_TIMEOUT_S):
        summary, cycles, seen, _, _ = run_cell(recognizer, tmp_path, [(0.4, "sim pendant pause"),
                                                                     (2.4, "sim pendant play")])
    print(f"\npause 2 s mid-hover: cycles {[c['outcome'] for c in cycles]}; {seen['setpoints']} setpoints, "
          f"max |setpoint - actual q| {seen['servo_gap']:.4f} rad")
    assert seen["faulted"] is None and summary["faults"] == []
    step = float(MODEL_SPEC.qd_max.max()) * CONFIG.speed_fraction * SERVO_PERIODS * 0.002
    assert seen["setpoints"] > 1000 / SERVO_PERIODS and seen["servo_gap"] <= MAX_SETPOINT_GAP_RAD + step
    assert summary["final_state"] == "DONE" and summary["identified"] == len(CLASSES) and summary["wrong"] == 0
    assert cycles[0]["outcome"] == "identified"             # the paused hover itself completed
    assert max(c["pointing_error_mm"] for c in cycles if c["outcome"] == "identified") < 3.0
