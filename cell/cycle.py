"""The pick-and-point state machine: one loop over the transition table of cell/states.py.

Each state has one handler that does the state's work and returns an event; `next_state`
maps (state, event) to the next state, so the whole flow is the table. Failures of the
hardware (typed exceptions of the arm and camera drivers, refused plans) become the "fault"
event; the FAULT handler stops the arm, records why and recovers (automatically in
simulation, after an operator's confirmation on hardware). Ctrl-C becomes "stop": the arm
decelerates, the driver's script stops, the camera closes and the records are flushed.

Every motion is planned and checked before the first setpoint leaves (PLAN plans and checks
the hover, drop and return moves together).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from cell.backproject import compensate_goal, hover_pose, major_axis_yaw_in_base, part_point_in_base
from cell.config import CellConfig
from cell.records import RunRecorder, summary_table
from cell.selection import Judgement, judge, select_target
from cell.states import TERMINAL, State, next_state
from motion.arm import Arm, ArmDisconnected, ArmError, ArmState, ExecutionReport
from motion.checks import PlanChecker
from motion.errors import PlanRejected
from motion.kinematics import ArmModel, Unreachable
from motion.trajectory import JointGoal, LinearGoal, Plan, PoseGoal, TrajectoryPlanner
from perception.errors import PerceptionError
from perception.frames import Camera, CameraTimeout, RGBDFrame
from perception.realsense import CameraError
from perception.recognizer import Recognizer

MAX_FAULTS_PER_RUN = 3
RECOVERY_SPEED_FRACTION = 0.1


class CellFault(RuntimeError):
    """A fault of the cell itself (a state timed out, the camera gave up, bad state)."""


class SimTruth(Protocol):
    """What only a simulation knows; the runner records it, it never steers the cycle."""

    def parts_total(self) -> int: ...

    def identify(self, frame: RGBDFrame, mask: np.ndarray) -> tuple[int, str, np.ndarray] | None:
        """(instance index, true class, true visible-surface centroid in base, m) under mask."""
        ...

    def true_tcp(self) -> np.ndarray:
        """T_base_tcp of the simulated robot (its true pose)."""
        ...

    def take_away(self, instance: int) -> None:
        """The operator removes the part after it was pointed at."""
        ...


@dataclass
class CellDevices:
    """What the runner drives. `model` is the nominal kinematic model with the configured TCP."""

    arm: Arm
    camera: Camera
    recognizer: Recognizer
    T_flange_cam: np.ndarray
    model: ArmModel
    checker: PlanChecker
    confirm: Callable[[str], bool]       # operator confirmation; returns False to abort
    truth: SimTruth | None = None
    simulated: bool = False


@dataclass
class _Cycle:
    index: int
    states: list = field(default_factory=list)
    frame: RGBDFrame | None = None
    judgements: list = field(default_factory=list)
    target: Judgement | None = None
    tried: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    p_base: np.ndarray | None = None
    yaw: float | None = None
    plans: dict = field(default_factory=dict)
    executions: dict = field(default_factory=dict)
    truth: tuple | None = None
    timing: dict = field(default_factory=dict)     # the recognizer's segment / embed / score+fuse seconds
    pointing_error_mm: float | None = None
    outcome: str = "in progress"
    ended: bool = False           # set by a handler; the loop then writes the cycle's record


class CellRunner:
    """Runs cycles until the selection policy is satisfied (DONE) or the run is stopped."""

    def __init__(self, devices: CellDevices, config: CellConfig, recorder: RunRecorder,
                 max_cycles: int = 50, log: Callable[[str], None] = print):
        self.dev = devices
        self.cfg = config
        self.rec = recorder
        self.max_cycles = max_cycles
        self.log = log
        dt = 1.0 / config.control_frequency_hz
        self.planner = TrajectoryPlanner(devices.model, dt=dt)
        self.state = State.INIT
        self.faults: list[dict] = []
        self.limit_violations = 0
        self.not_sure_final: list[dict] = []
        self._cycle = _Cycle(0)
        self._pointed: set[int] = set()
        self._last_fault = ""
        self._handlers = {
            State.INIT: self._init, State.HOME: self._home, State.CAPTURE: self._capture,
            State.CLASSIFY: self._classify, State.SELECT: self._select, State.BACKPROJECT: self._backproject,
            State.PLAN: self._plan, State.HOVER: self._hover, State.DROP: self._drop,
            State.RETURN_HOME: self._return_home, State.FAULT: self._fault,
        }

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        """Run to DONE or STOPPED; returns the summary (also written to the run directory)."""
        try:
            while self.state not in TERMINAL:
                self.state = next_state(self.state, self._step(self.state))
        finally:
            self._shutdown()
        summary = self.summary()
        self.rec.write_summary(summary)
        return summary

    def _step(self, state: State) -> str:
        t0, sim0 = time.perf_counter(), self._sim_time()
        try:
            event = self._handlers[state]()
            elapsed = time.perf_counter() - t0
            if elapsed > self.cfg.state_timeout_s and state is not State.FAULT:
                raise CellFault(f"state {state.value} took {elapsed:.1f} s (timeout {self.cfg.state_timeout_s:.1f} s)")
        except KeyboardInterrupt:
            self._last_fault = f"operator stop (Ctrl-C) in {state.value}"
            event = "stop"
        except (ArmError, CameraTimeout, CameraError, CellFault, PerceptionError, PlanRejected, Unreachable) as err:
            self._last_fault = f"{state.value}: {type(err).__name__}: {err}"
            event = "fault"
        cycle = self._cycle
        cycle.states.append({"state": state.value, "event": event, "t_wall_s": time.perf_counter() - t0,
                             "t_sim_s": self._sim_time() - sim0, "at": time.time()})
        if cycle.ended:
            self._finish_cycle()
        return event

    def _sim_time(self) -> float:
        world = getattr(self.dev.arm, "world", None)
        return float(world.data.time) if world is not None else 0.0

    # ------------------------------------------------------------------ state handlers
    def _init(self) -> str:
        self.dev.arm.connect()
        self.dev.camera.start()
        status = self.dev.arm.status()
        if status.state is not ArmState.OK:
            raise CellFault(f"arm not ready: {status.state.value} {status.fault}")
        return "ok"

    def _home(self) -> str:
        self._move_joint(self.cfg.home_q, "home", self.cfg.speed_fraction)
        return "ok"

    def _capture(self) -> str:
        last = None
        for attempt in range(1, self.cfg.capture_retries + 1):
            try:
                self._cycle.frame = self.dev.camera.capture(timeout_s=2.0)
                if not np.any(self._cycle.frame.depth > 0):
                    raise CameraTimeout("frame has no valid depth at all (lens covered? emitter off?)")
                return "ok"
            except CameraTimeout as err:
                last = err
                self.log(f"capture attempt {attempt}/{self.cfg.capture_retries} failed: {err}")
        raise CellFault(f"no usable frame after {self.cfg.capture_retries} tries: {last}; "
                        "check the camera cable and that no other program holds the camera")

    def _classify(self) -> str:
        c = self._cycle
        recognitions = self.dev.recognizer.recognize(c.frame)
        r = self.dev.recognizer
        profiles = dict(zip(r.class_names, r.profiles))
        c.judgements = judge(recognitions, self.cfg.min_margin, self.cfg.min_posterior, profiles,
                             self.cfg.max_size_z)
        c.timing = dict(self.dev.recognizer.last_timing)
        if not recognitions:
            c.outcome = "empty"
            return "empty"
        return "ok"

    def _select(self) -> str:
        c = self._cycle
        c.target = select_target(c.judgements, self.cfg.selection_policy, self.cfg.requested_class, skip=c.tried)
        if c.target is None:
            self.not_sure_final = [self._describe(j) for j in c.judgements if not j.sure]
            c.outcome = "not_sure" if any(not j.sure for j in c.judgements) else "nothing_to_do"
            if c.skipped and not any(not j.sure for j in c.judgements):
                c.outcome = "unreachable"
            return "none_sure"
        c.tried.append(c.target.index)
        return "ok"

    def _backproject(self) -> str:
        c = self._cycle
        rec = c.target.recognition
        T_base_flange = self.dev.arm.flange_pose()
        try:
            c.p_base = part_point_in_base(c.frame, rec.mask, T_base_flange, self.dev.T_flange_cam)
        except PerceptionError as err:
            c.skipped.append({"index": c.target.index, "reason": f"no 3-D point: {err}"})
            return "skip"
        axes = rec.measurement.axes_cam if self.cfg.align_yaw else None
        c.yaw = major_axis_yaw_in_base(axes, T_base_flange @ self.dev.T_flange_cam)
        return "ok"

    def _plan(self) -> str:
        c = self._cycle
        model, f = self.dev.model, self.cfg.speed_fraction
        T_hover = hover_pose(c.p_base, self.cfg.hover_height_m, model.fk_tcp(self.cfg.home_q), c.yaw)
        try:
            T_hover = compensate_goal(T_hover, model, self.dev.arm, self.cfg.home_q)
            T_above = T_hover.copy()
            T_above[:3, 3] += (0.0, 0.0, self.cfg.approach_m)
            to_hover = self.planner.plan(self.cfg.home_q, [PoseGoal(T_above, "above"),
                                                           LinearGoal(T_hover, "approach")], f)
            to_drop = self.planner.plan(to_hover.q[-1], [LinearGoal(T_above, "retreat"),
                                                         JointGoal(self.cfg.drop_q, "drop")], f)
            to_home = self.planner.plan(to_drop.q[-1], [JointGoal(self.cfg.home_q, "home")], f)
            for plan in (to_hover, to_drop, to_home):
                self.dev.checker.check(plan)
        except (PlanRejected, Unreachable, ValueError) as err:
            c.skipped.append({"index": c.target.index, "class": c.target.recognition.fine_class,
                              "reason": f"unreachable or unsafe: {err}"})
            self.log(f"cycle {c.index}: {c.target.recognition.fine_class} skipped: {err}")
            return "skip"
        c.plans = {"hover": to_hover, "drop": to_drop, "home": to_home}
        return "ok"

    def _hover(self) -> str:
        c = self._cycle
        c.executions["hover"] = self._execute(c.plans["hover"])
        if self.dev.truth is not None:
            c.truth = self.dev.truth.identify(c.frame, c.target.recognition.mask)
            if c.truth is not None:
                tcp = self.dev.truth.true_tcp()[:3, 3]
                c.pointing_error_mm = float(1000 * np.linalg.norm(tcp[:2] - c.truth[2][:2]))
        return "ok"

    def _drop(self) -> str:
        self._cycle.executions["drop"] = self._execute(self._cycle.plans["drop"])
        return "ok"

    def _return_home(self) -> str:
        c = self._cycle
        c.executions["home"] = self._execute(c.plans["home"])
        c.outcome = "pointed"
        if self.dev.truth is not None and c.truth is not None:
            c.outcome = "identified" if c.truth[1] == c.target.recognition.fine_class else "wrong"
            self._pointed.add(c.truth[0])
            self.dev.truth.take_away(c.truth[0])
        c.ended = True
        if self.cfg.selection_policy == "requested_class" or c.index + 1 >= self.max_cycles:
            return "finished"
        return "ok"

    def _fault(self) -> str:
        c = self._cycle
        why = self._last_fault
        self.log(f"FAULT: {why}")
        self.faults.append({"cycle": c.index, "why": why, "at": time.time()})
        c.outcome = "fault"
        c.ended = True
        self._safe_stop()
        if len(self.faults) > MAX_FAULTS_PER_RUN:
            self.log(f"{len(self.faults)} faults in this run: giving up")
            return "give_up"
        if not self.dev.simulated and not self.dev.confirm(
                f"Fault: {why}\nClear the cause, then confirm to unlock and return home slowly"):
            return "stop"
        arm = self.dev.arm
        if arm.status().state is ArmState.DISCONNECTED:
            arm.connect()
        if arm.status().state is ArmState.PROTECTIVE_STOP:
            arm.unlock_protective_stop()
        self._move_joint(self.cfg.home_q, "recovery home", RECOVERY_SPEED_FRACTION)
        return "recovered"

    # ------------------------------------------------------------------ helpers
    def _move_joint(self, q_goal: np.ndarray, label: str, speed_fraction: float) -> ExecutionReport | None:
        q = self.dev.arm.q()
        if np.abs(q - q_goal).max() < 1e-4:
            return None
        plan = self.planner.plan(q, [JointGoal(np.asarray(q_goal), label)], speed_fraction)
        self.dev.checker.check(plan)
        return self._execute(plan)

    def _execute(self, plan: Plan) -> ExecutionReport:
        self.limit_violations += count_limit_violations(plan, self.dev.model)
        return self.dev.arm.execute(plan)

    def _safe_stop(self) -> None:
        try:
            if self.dev.arm.status().state is not ArmState.DISCONNECTED:
                self.dev.arm.stop()
        except ArmError as err:
            self.log(f"stopping the arm failed: {err}")

    def _shutdown(self) -> None:
        if self.state is State.STOPPED:
            self.faults.append({"cycle": self._cycle.index, "why": self._last_fault or "stopped", "at": time.time()})
            self._safe_stop()
            if self._cycle.outcome == "in progress":
                self._cycle.outcome = "stopped"
                self._finish_cycle()
        elif self._cycle.outcome != "in progress":     # DONE with an empty / not-sure capture
            self._finish_cycle()
        for close in (self.dev.camera.stop, self.dev.arm.close):
            try:
                close()
            except Exception as err:   # noqa: BLE001 - shutdown must reach every device
                self.log(f"shutdown: {close.__qualname__} failed: {err}")
        self.rec.close()

    def _describe(self, j: Judgement) -> dict:
        return {"index": j.index, "class": j.recognition.fine_class, "why": j.why_not,
                "posterior": j.posterior, "margin": j.fused_margin}

    def _finish_cycle(self) -> None:
        c = self._cycle
        if c.frame is not None and c.judgements:
            self.rec.capture_image(c.index, c.frame.rgb, c.judgements, c.target.index if c.target else None)
        motion_s = sum(e.duration_s for e in c.executions.values())
        compute_s = sum(s["t_wall_s"] for s in c.states if s["state"] in ("CAPTURE", "CLASSIFY", "SELECT",
                                                                             "BACKPROJECT", "PLAN"))
        record = {
            "cycle": c.index, "outcome": c.outcome, "states": c.states,
            "recognitions": [dict(j.recognition.to_dict(), sure=j.sure, why_not=j.why_not, posterior=j.posterior)
                             for j in c.judgements],
            "target_class": c.target.recognition.fine_class if c.target else None,
            "target_point_base_m": None if c.p_base is None else c.p_base.tolist(),
            "skipped": c.skipped,
            "plan_duration_s": {k: p.duration for k, p in c.plans.items()},
            "tracking_error_rad_max": max((e.max_tracking_error_rad for e in c.executions.values()), default=None),
            "true_class": c.truth[1] if c.truth else None,
            "pointing_error_mm": c.pointing_error_mm,
            "perception_timing_s": c.timing,
            "cycle_time_s": motion_s + compute_s, "motion_time_s": motion_s, "compute_time_s": compute_s,
        }
        self.rec.write_cycle(record)
        if c.outcome in ("identified", "wrong", "pointed"):
            self.log(f"cycle {c.index}: {c.outcome} {record['target_class']}"
                     + (f" (true {record['true_class']}, {c.pointing_error_mm:.2f} mm)" if c.truth else ""))
        self._cycle = _Cycle(c.index + 1)

    def summary(self) -> dict:
        cycles = self.rec.cycles
        pointed = [c for c in cycles if c["outcome"] in ("identified", "wrong", "pointed")]
        errors = [c["pointing_error_mm"] for c in pointed if c["pointing_error_mm"] is not None]
        times = [c["cycle_time_s"] for c in pointed]
        truth = self.dev.truth
        return {
            "parts_total": truth.parts_total() if truth else None,
            "pointed": len(pointed),
            "identified": sum(c["outcome"] == "identified" for c in cycles),
            "wrong": sum(c["outcome"] == "wrong" for c in cycles),
            "not_sure": len(self.not_sure_final),
            "not_sure_parts": self.not_sure_final,
            "pointing_error_mm_max": max(errors) if errors else None,
            "pointing_error_mm_median": float(np.median(errors)) if errors else None,
            "limit_violations": self.limit_violations,
            "cycle_time_s_median": float(np.median(times)) if times else None,
            "faults": self.faults,
            "final_state": self.state.value,
            "run_dir": str(self.rec.run_dir),
            "_pointing_errors_mm": errors,
            "_cycle_times_s": times,
            "_state_times_s": state_times(pointed),
        }

    def table(self) -> str:
        return summary_table(self.rec.cycles)


def state_times(cycles: list[dict]) -> dict[str, list[float]]:
    """Per state: its time in each cycle (s): simulated motion time for moving states, wall time
    for the computing ones."""
    out: dict[str, list[float]] = {}
    for c in cycles:
        for s in c["states"]:
            moving = s["state"] in ("HOME", "HOVER", "DROP", "RETURN_HOME")
            out.setdefault(s["state"], []).append(s["t_sim_s"] if moving else s["t_wall_s"])
    return out


def count_limit_violations(plan: Plan, model: ArmModel) -> int:
    """Samples of `plan` outside the arm's joint position/velocity/acceleration limits (an
    independent recount of what the planner and checker guarantee)."""
    spec = model.spec
    tol = 1e-6
    bad = ((plan.q < spec.q_min - tol) | (plan.q > spec.q_max + tol)
           | (np.abs(plan.qd) > spec.qd_max * (1 + tol)) | (np.abs(plan.qdd) > spec.qdd_max * (1 + tol)))
    return int(np.any(bad, axis=1).sum())
