"""The pick-and-point state machine: one loop over the transition table of cell/states.py.

Each state has one handler that does the state's work and returns an event; `next_state`
maps (state, event) to the next state, so the whole flow is the table. Failures of the
hardware (typed exceptions of the arm and camera drivers, refused plans) become the "fault"
event; the FAULT handler stops the arm, records why and recovers (automatically in
simulation, after an operator's confirmation on hardware). Ctrl-C becomes "stop": the arm
decelerates, the driver's script stops, the camera closes and the records are flushed.

An operator console (cell/console/) watches through `observers` (told of every transition, decision,
cycle record and fault on this thread; they only queue) and steers through `controls`, whose every
request the transition table allowed (cell.states.operator_refusal): INIT waits for "start", a
pause holds the cell between states (and the arm, which the console pauses, along its path), a
stop ends it; time spent waiting for the operator is not counted against a state's timeout.

Every motion is planned and checked before the first setpoint leaves (PLAN plans and checks
the hover, drop and return moves together; LOOK_AGAIN the move to a second view and back; in the
throughput cycle PLAN the move to above the target, the approach and the retreat together, and
EXIT its one move home before it starts).

Two cycles (`[cycle] mode`, cell/states.py draws both): stop_and_go captures at home, points at
one part, moves to the drop pose and returns home for each part; throughput points at every sure
part of one capture in turn, straight from one to the next at the approach height, re-checking
before each approach that the part is still where its capture saw it (cell/recheck.py: a moved
part sends the cell back to capture and classify again), and returns home (the capture pose,
also the exit pose) only to capture again. A part's cycle record then holds the states from the
SELECT that chose it to its RETREAT (the EXIT, capture and classification that preceded it
included), so a run's time is the sum of its cycles' times.

A part the cell is not sure of gets one second look per run (cell/second_look.py): a view
centred over it, captured from above, and a decision over both views. The arm captures there
and returns home at once (CAPTURE_AGAIN), so every plan starts from home as the hover's does;
a part that is sure after its second look is pointed at from the second view's mask (whole
and centred there). A part still not sure is remembered by its home-view point and never looked
at again; the run goes on with the others and ends when every part left is not sure and has
had its second look (or the table is clear).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable, Protocol

import numpy as np

from cell.annotation import LOOKED_AT, TARGET, cycle_target_mark
from cell.backproject import (compensate_goal, fold_yaw, hover_pose, major_axis_yaw_in_base, part_point_in_base,
                              tool_yaw)
from cell.config import CellConfig
from cell.policies import selection_policy
from cell.recheck import RecheckResult, recheck, sample as recheck_sample
from cell.safety import cell_planner
from cell.records import RunRecorder, summary_table
from cell.second_look import SAME_PART_M, fuse_views, match_part, out_of_view, touches_border, view_pose, view_summary
from cell.selection import Judgement, judge, select_target
from cell.states import COMPUTING, MOVING, TERMINAL, State, next_state
from motion.arm import Arm, ArmDisconnected, ArmError, ArmState, ExecutionReport
from motion.checks import PlanChecker
from motion.errors import PlanRejected
from motion.executed import KINDS, MeasuredMotion, executed_violations
from motion.kinematics import ArmModel, Unreachable
from motion.trajectory import JointGoal, LinearGoal, Plan, PoseGoal
from perception.errors import PerceptionError
from perception.frames import Camera, CameraError, CameraTimeout, ClockDomainError, RGBDFrame
from perception.recognizer import Recognizer

MAX_FAULTS_PER_RUN = 3
RECOVERY_SPEED_FRACTION = 0.1
# Frames in a row a capture may drop for having been exposed before the arm came to rest (a
# pipeline's queued frame set, exposed while the arm moved) before it faults.
MAX_STALE_FRAMES = 5
# The throughput cycle: a part whose re-check fails where a fresh capture saw it again, as the
# first part of that capture (no later than the stop-and-go cycle would point at it), is pointed
# at on that capture (the check cannot confirm this part from there); a part whose re-check failed
# this many times all the same is left on the table (the cycle's `skipped`), so re-captures end.
MAX_RECHECK_FAILURES = 3
# The throughput cycle turns the wrist the short way from one part to the next, but no further
# than this from its yaw at home (rad), so that the way home (EXIT) never unwinds a long drift.
MAX_YAW_FROM_HOME_RAD = 0.75 * np.pi


class CellFault(RuntimeError):
    """A fault of the cell itself (a state timed out, the camera gave up, bad state)."""


class OperatorStop(Exception):
    """The operator asked the cell to stop (the console's Stop, between states)."""


class OperatorControls(Protocol):
    """The operator's requests as the runner reads them (cell/console/controls.py), thread-safe.
    Every wait returns on a stop request."""

    def hold(self, state: State) -> bool:
        """Wait while the operator holds the cell paused; True when a stop was asked for."""
        ...

    def wait_start(self) -> str:
        """Wait in INIT for the operator's "start" (returned), or "stop"."""
        ...

    def stop_requested(self) -> bool:
        ...

    def waited_s(self) -> float:
        """Seconds the cell has waited for the operator so far (paused, before start): not a hung state."""
        ...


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


@dataclass(eq=False)          # compared by identity: one object per look
class _Look:
    """One second look at a not-sure part (see cell/second_look.py). Base frame, m."""

    cycle: int
    home: Judgement                      # the home view's (not sure) judgement of the part
    p_base: np.ndarray                   # the home view's point of the part: the view's centre
    status: str = "planned"              # -> "skipped" | "resolved" | "not_sure" | "interrupted"
    reason: str = ""
    T_base_cam: np.ndarray | None = None  # the planned view's camera pose
    plans: dict = field(default_factory=dict)
    executions: dict = field(default_factory=dict)
    frame: RGBDFrame | None = None
    T_base_flange: np.ndarray | None = None   # the flange pose the robot reported at that capture
    judgements: list = field(default_factory=list)   # the second view's, every part in it
    matched: int | None = None            # which of them is this part
    match_distance_m: float | None = None
    decision: Judgement | None = None     # over both views

    def record(self) -> dict:
        second = self.judgements[self.matched] if self.matched is not None else None
        return {
            "part": self.home.index, "home_class": self.home.recognition.fine_class,
            "point_base_m": self.p_base.tolist(), "status": self.status, "reason": self.reason,
            "view_camera_base_m": None if self.T_base_cam is None else self.T_base_cam[:3, 3].tolist(),
            "plan_checked": bool(self.plans),
            "plan_duration_s": {k: p.duration for k, p in self.plans.items()},
            "match_distance_m": self.match_distance_m,
            "views": {"home": view_summary(self.home), "second": view_summary(second),
                      "both": view_summary(self.decision)},
        }


@dataclass
class _Cycle:
    index: int
    states: list = field(default_factory=list)
    frame: RGBDFrame | None = None
    T_base_flange: np.ndarray | None = None   # at the capture of `frame`
    judgements: list = field(default_factory=list)
    points: dict = field(default_factory=dict)   # judgement index -> its point in base (m) or None
    target: Judgement | None = None
    target_frame: RGBDFrame | None = None        # the frame the target's mask is in (home or second view)
    target_T_base_flange: np.ndarray | None = None
    look: _Look | None = None                    # the second look in progress
    looks: list = field(default_factory=list)    # every second look of this cycle
    tried: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    p_base: np.ndarray | None = None
    yaw: float | None = None
    capture_cycle: int | None = None             # the cycle whose capture `frame` is (throughput: an earlier one)
    rechecks: list = field(default_factory=list)  # RecheckResult.record() of each re-check (throughput)
    plans: dict = field(default_factory=dict)
    executions: dict = field(default_factory=dict)
    truth: tuple | None = None
    timing: dict = field(default_factory=dict)     # the recognizer's segment / embed / score+fuse seconds
    pointing_error_mm: float | None = None
    frames_dropped: list = field(default_factory=list)   # why each frame not used for a decision was dropped
    rest_check: str = ""                         # how the last used frame was checked against the arm's rest
    outcome: str = "in progress"
    ended: bool = False           # set by a handler; the loop then writes the cycle's record


class CellRunner:
    """Runs cycles until the selection policy is satisfied (DONE) or the run is stopped."""

    def __init__(self, devices: CellDevices, config: CellConfig, recorder: RunRecorder,
                 max_cycles: int = 50, log: Callable[[str], None] = print, identity: dict | None = None):
        """`identity`: what the run ran with (cell.artifacts.RunIdentity.to_dict(): arm model and
        serial, calibration file and whom it was made for), stated at the top of the summary."""
        self.dev = devices
        self.identity = dict(identity or {})
        self.cfg = config
        self.policy = selection_policy(config.selection_policy)   # ValueError for a name not in cell/policies.py
        self.rec = recorder
        self.max_cycles = max_cycles
        self.log = log
        # re-times segments so no tool point exceeds the checker's tool speed bound
        self.planner = cell_planner(config, devices.model, devices.checker)
        self.state = State.INIT
        self.faults: list[dict] = []
        self.limit_violations = 0                 # measured samples outside the limits (motion.executed) ...
        self.violations_by_kind = dict.fromkeys(KINDS, 0)   # ... per kind
        self.not_sure_final: list[dict] = []
        self._cycle = _Cycle(1)                   # cycles are numbered from 1 (records, logs, captures)
        self._pointed: set[int] = set()
        self._looked: list[_Look] = []          # second looks of this run (one per part at most)
        self._last_fault = ""
        self.throughput = config.cycle_mode == "throughput"
        self._finishing = False                   # throughput: the policy is satisfied, EXIT ends the run
        self._recheck_failures: list[np.ndarray] = []   # base points (m) of parts whose re-check failed
        self._rest: tuple | None = None           # (s, clock domain) on the camera's clock when the arm last came to rest
        self._camera_suspect = False              # the last fault came from the camera: restart it in FAULT
        self._camera_events_seen = 0
        self.observers: list[Callable[[str, dict], None]] = []   # told of every transition etc. (_notify)
        self.controls: OperatorControls | None = None             # the console's operator requests
        self._handlers = {
            State.INIT: self._init, State.HOME: self._home, State.CAPTURE: self._capture,
            State.CLASSIFY: self._classify, State.SELECT: self._select, State.BACKPROJECT: self._backproject,
            State.PLAN: self._plan, State.HOVER: self._hover, State.DROP: self._drop,
            State.RETURN_HOME: self._return_home, State.FAULT: self._fault,
            State.LOOK_AGAIN: self._look_again, State.CAPTURE_AGAIN: self._capture_again,
            State.CLASSIFY_AGAIN: self._classify_again,
            State.TRANSIT: self._transit, State.RECHECK: self._recheck, State.RETREAT: self._retreat,
            State.EXIT: self._exit,
        }

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        """Run to DONE or STOPPED; returns the summary (also written to the run directory)."""
        try:
            self._notify("state", state=self.state.value, previous=None, event=None)
            while self.state not in TERMINAL:
                previous, event = self.state, self._step(self.state)
                self.state = next_state(previous, event)
                self._notify("state", state=self.state.value, previous=previous.value, event=event)
        finally:
            self._shutdown()
        summary = self.summary()
        self.rec.write_summary(summary)
        return summary

    def _step(self, state: State) -> str:
        t0, sim0, camera_events0 = time.perf_counter(), self._sim_time(), len(self._camera_events())
        render0, latency0 = self._camera_costs()
        controls = self.controls
        waited0 = controls.waited_s() if controls is not None else 0.0
        try:
            if controls is not None and controls.hold(state):
                raise OperatorStop(f"before {state.value}")
            event = self._handlers[state]()
            # time spent waiting for the operator (paused, before start) is not a hung state
            elapsed = time.perf_counter() - t0 - ((controls.waited_s() - waited0) if controls is not None else 0.0)
            # a camera that was lost and came back spent its own bounded reconnect window (the
            # camera driver's); that wait is not a hung state
            reconnected = any(e["event"] == "reconnected" for e in self._camera_events()[camera_events0:])
            if elapsed > self.cfg.state_timeout_s and state is not State.FAULT and not reconnected:
                raise CellFault(f"state {state.value} took {elapsed:.1f} s (timeout {self.cfg.state_timeout_s:.1f} s)")
        except (KeyboardInterrupt, OperatorStop) as err:
            self._last_fault = f"operator stop ({'console' if isinstance(err, OperatorStop) else 'Ctrl-C'}) in {state.value}"
            event = "stop"
        except (ArmError, CameraTimeout, CameraError, CellFault, PerceptionError, PlanRejected, Unreachable) as err:
            if controls is not None and controls.stop_requested():    # the arm stopped on the operator's request
                self._last_fault = f"operator stop (console) in {state.value}: {err}"
                event = "stop"
            else:
                self._last_fault = f"{state.value}: {type(err).__name__}: {err}"
                self._camera_suspect |= isinstance(err, (CameraTimeout, CameraError))
                event = "fault"
        cycle = self._cycle
        render1, latency1 = self._camera_costs()
        cycle.states.append({"state": state.value, "event": event, "t_wall_s": time.perf_counter() - t0,
                             "t_sim_s": self._sim_time() - sim0, "t_render_s": render1 - render0,
                             "t_camera_s": latency1 - latency0, "at": time.time()})
        if state in (State.CLASSIFY, State.SELECT, State.BACKPROJECT, State.CLASSIFY_AGAIN) and event != "fault":
            self._notify_decision(state)
        if cycle.ended:
            self._finish_cycle()
        return event

    def _notify(self, kind: str, **payload) -> None:
        """Tell each observer (the console) what happened, on this thread: kind "state" (state,
        previous, event: names), "decision" (see _notify_decision), "cycle" (record: the cycle's
        record as written), "fault" (cycle, why). An observer must return at once (queue, never
        render or send here); one that raises is logged and the cell goes on."""
        for observe in self.observers:
            try:
                observe(kind, payload)
            except Exception as err:  # noqa: BLE001 - an observer never stops the cell
                self.log(f"observer {observe!r} failed on {kind!r}: {err}")

    def _notify_decision(self, state: State) -> None:
        """A "decision": the frame a decision was made on (RGBDFrame, not copied: frames are not
        changed after capture), its judgements, the highlighted one (index or None) as `role`
        (cell.annotation TARGET / LOOKED_AT) with its `mark` (cell.annotation.TargetMark or None),
        as the run's saved capture images draw them."""
        if not self.observers:
            return
        c = self._cycle
        if state is State.CLASSIFY_AGAIN:
            look = c.look
            frame, judgements, highlight, role, mark = look.frame, look.judgements, look.matched, LOOKED_AT, None
        else:
            frame, judgements, role = c.frame, c.judgements, TARGET
            highlight = c.target.index if c.target is not None else None
            mark = cycle_target_mark(c, self.dev.T_flange_cam, self.dev.recognizer)
        self._notify("decision", cycle=c.index, state=state.value, frame=frame, judgements=list(judgements),
                     highlight=highlight, role=role, mark=mark)

    def _camera_costs(self) -> tuple[float, float]:
        """A simulated camera's (render wall time, the D455's latency) so far (s; SimCamera's
        `render_wall_s`, `latency_s`); (0, 0) for a real camera, whose wall time is its own."""
        camera = self.dev.camera
        return float(getattr(camera, "render_wall_s", 0.0)), float(getattr(camera, "latency_s", 0.0))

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
        if self.controls is not None:
            return self.controls.wait_start()        # "start" (or "stop") from the operator
        return "ok"

    def _home(self) -> str:
        self._move_joint(self.cfg.home_q, "home", self.cfg.speed_fraction)
        return "ok"

    def _capture(self) -> str:
        c = self._cycle
        c.frame = self._grab()
        c.T_base_flange = self.dev.arm.flange_pose()
        # a new capture: what was decided on the last one (throughput: a re-check failed) no longer holds
        c.judgements, c.points, c.tried, c.capture_cycle = [], {}, [], c.index
        c.target = c.target_frame = c.target_T_base_flange = c.p_base = c.yaw = None
        c.plans = {}
        return "ok"

    def _grab(self, need_depth: bool = True) -> RGBDFrame:
        """A frame with valid depth (any depth: need_depth False, the re-check's colour frame nearer
        the table than the camera's Min-Z) whose whole exposure began after the arm last came to rest,
        after up to capture_retries tries (CellFault otherwise). A frame exposed earlier (the
        pipeline's queued frame set, exposed while the arm moved) or stamped on a clock the rest
        time cannot be compared with is dropped and recaptured, MAX_STALE_FRAMES times at most."""
        c = self._cycle
        last, attempt, stale = None, 0, 0
        while attempt < self.cfg.capture_retries:
            try:
                frame = self.dev.camera.capture(timeout_s=2.0)
                why = self._exposed_before_rest(frame)
                if why:
                    stale += 1
                    c.frames_dropped.append(why)
                    self.log(f"frame dropped: {why}")
                    if stale > MAX_STALE_FRAMES:
                        self._camera_suspect = True
                        raise CellFault(f"{stale} frames in a row not usable for a decision, the last {why}")
                    continue
                if need_depth and not np.any(frame.depth > 0):
                    raise CameraTimeout("frame has no valid depth at all (lens covered? emitter off?)")
                return frame
            except CameraTimeout as err:
                attempt += 1
                last = err
                self.log(f"capture attempt {attempt}/{self.cfg.capture_retries} failed: {err}")
        self._camera_suspect = True
        raise CellFault(f"no usable frame after {self.cfg.capture_retries} tries: {last}; "
                        "check the camera cable and that no other program holds the camera")

    def _exposed_before_rest(self, frame: RGBDFrame) -> str:
        """Why `frame` may not be used for a decision ('' when it may): exposed before the arm's
        last rest, or on a clock the rest time cannot be compared with."""
        if self._rest is None:
            self._cycle.rest_check = ("unchecked: the camera reports no clock" if self._camera_clock() is None
                                      else "unchecked: no rest time recorded (no motion yet)")
            return ""
        t_rest, domain = self._rest
        try:
            if frame.exposed_after(t_rest, domain):
                self._cycle.rest_check = (f"exposed {frame.exposure_start - t_rest:.3f} s after the arm came to rest "
                                          f"({frame.timestamp_domain.value})")
                return ""
        except ClockDomainError as err:
            return f"not comparable with the arm's rest: {err}"
        return (f"exposed {t_rest - frame.exposure_start:.3f} s before the arm came to rest "
                f"({frame.timestamp_domain.value})")

    def _camera_clock(self) -> tuple | None:
        """(s, TimestampDomain) now on the camera's clock; None for a camera that reports none."""
        clock = getattr(self.dev.camera, "clock", None)
        return None if clock is None else clock()

    def _mark_rest(self) -> None:
        """The arm is at rest now: frames for a decision must be exposed after this instant."""
        self._rest = self._camera_clock()

    def _classify(self) -> str:
        c = self._cycle
        recognitions = self.dev.recognizer.recognize(c.frame)
        c.judgements = self._judge(recognitions)
        c.timing = dict(self.dev.recognizer.last_timing)
        if not recognitions:
            c.outcome = "empty"
            return "empty"
        return "ok"

    def _select(self) -> str:
        c = self._cycle
        if self.throughput and self.policy.repeats:
            c.target = self._nearest_sure()
        else:
            c.target = select_target(c.judgements, self.cfg.selection_policy, self.cfg.requested_class, skip=c.tried)
        if c.target is not None:
            c.tried.append(c.target.index)
            c.target_frame, c.target_T_base_flange = c.frame, c.T_base_flange
            return "ok"
        if self.throughput and c.capture_cycle != c.index:
            return "recapture"        # parts of this capture were pointed at (and taken away): look again from home
        look = self._next_look()
        if look is not None:
            c.look = look
            c.looks.append(look)
            self._looked.append(look)
            return "look_again"
        self.not_sure_final = [d for d in (self._describe(j, c.frame) for j in c.judgements if not j.sure)
                               if d is not None]
        c.outcome = "not_sure" if self.not_sure_final else ("unreachable" if c.skipped else "nothing_to_do")
        return "none_sure"

    def _nearest_sure(self) -> Judgement | None:
        """Throughput, under a policy that points at every sure part: the sure part of this capture
        not yet tried that is quickest to reach (the same parts in a shorter order). The cost is the
        longer of the TCP's way across the table and the way the farthest tool point (the camera
        housing) swings when the wrist turns to the part's axis, both in m; a part without depth
        under its mask comes last (BACKPROJECT skips it)."""
        c = self._cycle
        sure = [j for j in c.judgements if j.sure and j.index not in c.tried]
        if not sure:
            return None
        failed = [j for j in sure if self._point(j) is not None and self._recheck_failed_at(self._point(j))]
        if failed:          # a part whose re-check failed goes first after the re-capture (see _recheck)
            return failed[0]
        q = self.dev.arm.q()
        T_tcp = self.dev.model.fk_tcp(q)
        points = self.dev.checker.tool_point_positions(q[None])[0] - T_tcp[:3, 3]
        radius = float(np.linalg.norm(points - np.outer(points @ T_tcp[:3, 2], T_tcp[:3, 2]), axis=1).max())
        T_base_cam = c.T_base_flange @ self.dev.T_flange_cam

        def cost(j: Judgement) -> float:
            p = self._point(j)
            if p is None:
                return float("inf")
            axes = j.recognition.measurement.axes_cam if self.cfg.align_yaw else None
            yaw = major_axis_yaw_in_base(axes, T_base_cam)
            turn = 0.0 if yaw is None else abs(fold_yaw(yaw, tool_yaw(T_tcp)) - tool_yaw(T_tcp))
            return max(float(np.linalg.norm(p[:2] - T_tcp[:2, 3])), radius * turn)
        return min(sure, key=cost)

    def _look_again(self) -> str:
        """Plan and check the move to a view centred over the part and back home."""
        c = self._cycle
        look, model, f = c.look, self.dev.model, self.cfg.speed_fraction
        try:
            T_view, look.T_base_cam = view_pose(look.p_base, self.cfg.second_look_distance_m,
                                                c.T_base_flange @ self.dev.T_flange_cam, self.dev.T_flange_cam,
                                                model.tcp)
            to_view = self.planner.plan(self.cfg.home_q, [PoseGoal(T_view, "second view")], f)
            to_home = self.planner.plan(to_view.q[-1], [JointGoal(self.cfg.home_q, "home")], f)
            for plan in (to_view, to_home):
                self.dev.checker.check(plan)
        except (PlanRejected, Unreachable, ValueError) as err:
            look.status, look.reason = "skipped", f"second view unreachable or unsafe: {err}"
            self.log(f"cycle {c.index}: second look at {look.home.recognition.fine_class} skipped: {err}")
            return "skip"
        look.plans = {"view": to_view, "home": to_home}
        return "ok"

    def _capture_again(self) -> str:
        """Move to the second view, capture, return home."""
        look = self._cycle.look
        look.executions["view"] = self._execute(look.plans["view"])
        look.frame = self._grab()
        look.T_base_flange = self.dev.arm.flange_pose()
        look.executions["home"] = self._execute(look.plans["home"])
        return "ok"

    def _classify_again(self) -> str:
        """Recognise the second frame, find the part in it and decide over both views."""
        c = self._cycle
        look = c.look
        recognitions = self.dev.recognizer.recognize(look.frame)
        look.judgements = self._judge(recognitions)
        tol = self.cfg.second_look_match_m
        k, dist = match_part(look.p_base, look.frame, recognitions, look.T_base_flange @ self.dev.T_flange_cam, tol)
        look.matched, look.match_distance_m = k, dist
        home = look.home.recognition
        if k is None:
            nearest = "" if dist is None else f" (nearest {dist * 1000:.0f} mm)"
            look.status = "not_sure"
            look.reason = f"the second view shows no part within {tol * 1000:.0f} mm of the home view's point{nearest}"
        else:
            fused = fuse_views(home, recognitions[k], self.dev.recognizer, home_whole=not touches_border(home.mask))
            look.decision = replace(self._judge([fused])[0], index=look.home.index)
            if look.decision.sure:
                look.status = "resolved"
                self.log(f"cycle {c.index}: second look: {home.fine_class} (not sure) -> "
                         f"{fused.fine_class}, sure (posterior {look.decision.posterior:.2f})")
                if self.policy.choose([look.decision], self.cfg.requested_class) is None:
                    return "skip"                # sure now, and not one the policy points at (another class)
                c.target, c.target_frame, c.target_T_base_flange = look.decision, look.frame, look.T_base_flange
                return "ok"
            look.status, look.reason = "not_sure", look.decision.why_not
        self.log(f"cycle {c.index}: {home.fine_class} still not sure after a second look: {look.reason}")
        return "still_not_sure"

    def _backproject(self) -> str:
        c = self._cycle
        rec = c.target.recognition
        T_base_flange = c.target_T_base_flange
        try:
            c.p_base = part_point_in_base(c.target_frame, rec.mask, T_base_flange, self.dev.T_flange_cam)
        except PerceptionError as err:
            c.skipped.append({"index": c.target.index, "reason": f"no 3-D point: {err}"})
            return "skip"
        axes = rec.measurement.axes_cam if self.cfg.align_yaw else None
        c.yaw = major_axis_yaw_in_base(axes, T_base_flange @ self.dev.T_flange_cam)
        failed = self._recheck_failed_at(c.p_base)
        if failed >= MAX_RECHECK_FAILURES:
            c.skipped.append({"index": c.target.index, "class": rec.fine_class,
                              "reason": f"its re-check failed {failed} times where fresh captures saw it: the check "
                                        "cannot confirm it, so it is not pointed at"})
            return "skip"
        return "ok"

    def _plan(self) -> str:
        """Plan and check every move to the target and away before the first one starts: stop_and_go
        from home (hover, drop, home); throughput from where the arm rests (transit to above the
        target, approach, retreat), the wrist turning the short way from its present yaw."""
        c = self._cycle
        model, f = self.dev.model, self.cfg.speed_fraction
        q0 = self.dev.arm.q() if self.throughput else self.cfg.home_q
        reference = model.fk_tcp(q0)          # the wrist turns the short way from here ...
        if c.yaw is not None and self.throughput:
            home_yaw = tool_yaw(model.fk_tcp(self.cfg.home_q))
            turned = fold_yaw(c.yaw, tool_yaw(reference)) - home_yaw
            if abs(np.angle(np.exp(1j * turned))) > MAX_YAW_FROM_HOME_RAD:
                reference = model.fk_tcp(self.cfg.home_q)     # ... but not too far from home
        T_hover = hover_pose(c.p_base, self.cfg.hover_height_m, reference, c.yaw)
        try:
            T_hover = compensate_goal(T_hover, model, self.dev.arm, q0)
            T_above = T_hover.copy()
            T_above[:3, 3] += (0.0, 0.0, self.cfg.approach_m)
            if self.throughput:
                plans = {"transit": self.planner.plan(q0, [PoseGoal(T_above, "above")], f)}
                plans["hover"] = self.planner.plan(plans["transit"].q[-1], [LinearGoal(T_hover, "approach")], f)
                plans["retreat"] = self.planner.plan(plans["hover"].q[-1], [LinearGoal(T_above, "retreat")], f)
            else:
                plans = {"hover": self.planner.plan(q0, [PoseGoal(T_above, "above"),
                                                         LinearGoal(T_hover, "approach")], f)}
                plans["drop"] = self.planner.plan(plans["hover"].q[-1], [LinearGoal(T_above, "retreat"),
                                                                          JointGoal(self.cfg.drop_q, "drop")], f)
                plans["home"] = self.planner.plan(plans["drop"].q[-1], [JointGoal(self.cfg.home_q, "home")], f)
            for plan in plans.values():
                self.dev.checker.check(plan)
        except (PlanRejected, Unreachable, ValueError) as err:
            c.skipped.append({"index": c.target.index, "class": c.target.recognition.fine_class,
                              "reason": f"unreachable or unsafe: {err}"})
            self.log(f"cycle {c.index}: {c.target.recognition.fine_class} skipped: {err}")
            return "skip"
        c.plans = plans
        return "transit" if self.throughput else "ok"

    def _transit(self) -> str:
        """Throughput: move to above the target (the first of PLAN's checked moves)."""
        self._keep("transit", self._execute(self._cycle.plans["transit"]))
        return "ok"

    def _recheck(self) -> str:
        """Throughput: at rest above the target, a fresh frame compared with the capture around the
        target (cell/recheck.py); a target that is not where the capture saw it sends the cell back
        to capture and classify again."""
        c = self._cycle
        frame = self._grab(need_depth=False)
        if c.target_frame is c.frame:
            neighbours = [j for j in c.judgements if j.index != c.target.index]
        else:                                 # pointed at from its second view
            neighbours = [j for n, j in enumerate(c.look.judgements) if n != c.look.matched]
        others = np.zeros_like(c.target.recognition.mask)
        for j in neighbours:
            others |= j.recognition.mask
        T_base_cam0 = c.target_T_base_flange @ self.dev.T_flange_cam
        result: RecheckResult = recheck(recheck_sample(c.target_frame, c.target.recognition.mask, others, T_base_cam0),
                                        frame, self.dev.arm.flange_pose() @ self.dev.T_flange_cam)
        record = {"target": c.target.index, **result.record()}
        c.rechecks.append(record)
        if result.unchanged:
            return "ok"
        fresh = c.capture_cycle == c.index          # captured in this cycle: no part pointed at since
        if fresh and self._recheck_failed_at(c.p_base):
            record["pointed_anyway"] = ("its re-check failed where this capture saw it again; pointed at on this "
                                        "capture, taken just before the move (as the stop-and-go cycle would)")
            self.log(f"cycle {c.index}: {c.target.recognition.fine_class}: {record['pointed_anyway']}")
            self._recheck_failures.append(c.p_base.copy())
            return "ok"
        self._recheck_failures.append(c.p_base.copy())
        self.log(f"cycle {c.index}: {c.target.recognition.fine_class} not pointed at: {result.why}; capturing again")
        return "changed"

    def _recheck_failed_at(self, p_base: np.ndarray) -> int:
        """How many re-checks this run failed on a part within SAME_PART_M of p_base (base, m)."""
        return sum(float(np.linalg.norm(p[:2] - p_base[:2])) <= SAME_PART_M for p in self._recheck_failures)

    def _hover(self) -> str:
        c = self._cycle
        self._keep("hover", self._execute(c.plans["hover"]))
        if self.dev.truth is not None:
            c.truth = self.dev.truth.identify(c.target_frame, c.target.recognition.mask)
            if c.truth is not None:
                tcp = self.dev.truth.true_tcp()[:3, 3]
                c.pointing_error_mm = float(1000 * np.linalg.norm(tcp[:2] - c.truth[2][:2]))
        return "retreat" if self.throughput else "ok"

    def _retreat(self) -> str:
        """Throughput: back up to above the pointed part; its cycle ends, the next part of the same
        capture follows (SELECT), or EXIT when the policy is satisfied."""
        self._keep("retreat", self._execute(self._cycle.plans["retreat"]))
        return self._pointed_at()

    def _exit(self) -> str:
        """Throughput: one checked move home (the capture and exit pose), to capture again or end."""
        c = self._cycle
        report = self._move_joint(self.cfg.home_q, "exit", self.cfg.speed_fraction)
        if report is not None:
            self._keep("exit", report)
        if self._finishing:
            c.outcome, c.ended = "exit", True
            return "finished"
        return "ok"

    def _keep(self, name: str, report: ExecutionReport) -> None:
        """Keep an executed move in this cycle's record under `name` (a move repeated in the cycle, as
        after a failed re-check, under name#2, ...), so the cycle's motion time counts every one."""
        executions, key, n = self._cycle.executions, name, 1
        while key in executions:
            n += 1
            key = f"{name}#{n}"
        executions[key] = report

    def _pointed_at(self) -> str:
        """Score the pointing just ended (simulation: identified / wrong, and the operator takes the
        part away), end the part's cycle; "finished" when the policy is satisfied."""
        c = self._cycle
        c.outcome = "pointed"
        if self.dev.truth is not None and c.truth is not None:
            c.outcome = "identified" if c.truth[1] == c.target.recognition.fine_class else "wrong"
            self._pointed.add(c.truth[0])
            self.dev.truth.take_away(c.truth[0])
        c.ended = True
        if not self.policy.repeats or c.index >= self.max_cycles:
            self._finishing = True
            return "finished"
        return "ok"

    def _drop(self) -> str:
        self._cycle.executions["drop"] = self._execute(self._cycle.plans["drop"])
        return "ok"

    def _return_home(self) -> str:
        self._cycle.executions["home"] = self._execute(self._cycle.plans["home"])
        return self._pointed_at()

    def _fault(self) -> str:
        c = self._cycle
        why = self._last_fault
        self.log(f"FAULT: {why}")
        self.faults.append({"cycle": c.index, "why": why, "at": time.time()})
        self._notify("fault", cycle=c.index, why=why)
        c.outcome = "fault"
        c.ended = True
        self._safe_stop()
        if len(self.faults) > MAX_FAULTS_PER_RUN:
            self.log(f"{len(self.faults)} faults in this run: giving up")
            return "give_up"
        hint = " (the camera: check its USB cable and plug it back in; it is restarted)" if self._camera_suspect else ""
        if not self.dev.simulated and not self.dev.confirm(
                f"Fault: {why}\nClear the cause{hint}, then confirm to unlock and return home slowly"):
            return "stop"
        arm = self.dev.arm
        if arm.status().state is ArmState.DISCONNECTED:
            arm.connect()
        if arm.status().state not in (ArmState.OK, ArmState.DISCONNECTED):
            arm.unlock_protective_stop()       # the driver's recovery: protective or e-stop, stopped program
        self._move_joint(self.cfg.home_q, "recovery home", RECOVERY_SPEED_FRACTION)
        if self._camera_suspect:
            self._restart_camera()
        return "recovered"

    def _restart_camera(self) -> None:
        """Close and reopen the camera after a camera fault; the driver refuses another camera
        (serial, intrinsics) with CameraChanged, which, raised here, stops the run."""
        try:
            self.dev.camera.stop()
        except (CameraError, CameraTimeout) as err:
            self.log(f"stopping the camera failed: {err}")
        self.dev.camera.start()
        self._camera_suspect = False
        self.log("camera restarted")

    # ------------------------------------------------------------------ helpers
    def _move_joint(self, q_goal: np.ndarray, label: str, speed_fraction: float) -> ExecutionReport | None:
        q = self.dev.arm.q()
        if np.abs(q - q_goal).max() < 1e-4:
            if self._rest is None:        # already there, nothing commanded: it rests from now on
                self._mark_rest()
            return None
        plan = self.planner.plan(q, [JointGoal(np.asarray(q_goal), label)], speed_fraction)
        self.dev.checker.check(plan)
        return self._execute(plan)

    def _execute(self, plan: Plan) -> ExecutionReport:
        self._rest = None                 # moving: no frame is after a rest until this one ends
        try:
            report = self.dev.arm.execute(plan)
        except ArmError as err:           # a faulted move: what was measured up to the fault
            self._count_executed(err.measured)
            raise
        self._count_executed(report.measured)
        self._mark_rest()
        return report

    def _count_executed(self, measured: MeasuredMotion | None) -> None:
        """Add the limit and workspace violations of the motion the arm measured (none recorded:
        nothing to count) to the run's `limit_violations`; log the first of each kind."""
        if measured is None:
            return
        checker = self.dev.checker
        found = executed_violations(measured, checker.limits, workspace=checker.cell, model=checker.model)
        self.limit_violations += found.total
        for kind in KINDS:
            self.violations_by_kind[kind] += getattr(found, kind)
        for v in found.first:
            self.log(f"executed motion outside the limits ({found.total} samples): {v.describe()}")

    def _safe_stop(self) -> None:
        try:
            if self.dev.arm.status().state is not ArmState.DISCONNECTED:
                self.dev.arm.stop()
                self._mark_rest()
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

    def _judge(self, recognitions) -> list[Judgement]:
        """The cell's floors (cell.selection.judge), and not sure for a part cut by the image border."""
        r = self.dev.recognizer
        profiles = dict(zip(r.class_names, r.profiles))
        return out_of_view(judge(recognitions, self.cfg.min_margin, self.cfg.min_posterior, profiles,
                                 self.cfg.max_size_z, self.cfg.max_appearance_gap, self.cfg.max_size_joint_z))

    def _point(self, j: Judgement) -> np.ndarray | None:
        """The home-view point (base, m) of judgement j of this cycle's capture, None without depth."""
        c = self._cycle
        if j.index not in c.points:
            try:
                c.points[j.index] = part_point_in_base(c.frame, j.recognition.mask, c.T_base_flange,
                                                       self.dev.T_flange_cam)
            except PerceptionError:
                c.points[j.index] = None
        return c.points[j.index]

    def _looked_at(self, p_base: np.ndarray | None) -> _Look | None:
        """The second look this run already gave the part at p_base (home-view point), if any."""
        if p_base is None:
            return None
        near = [(float(np.linalg.norm(k.p_base[:2] - p_base[:2])), i) for i, k in enumerate(self._looked)]
        near = [(d, i) for d, i in near if d <= SAME_PART_M]
        return self._looked[min(near)[1]] if near else None

    def _next_look(self) -> _Look | None:
        """A second look for the most confident not-sure part of this capture that has not had
        one this run, or None. Under requested_class every not-sure part may be the class asked
        for (a part cut by the border may be anything), so each gets its look."""
        c = self._cycle
        if not self.cfg.second_look:
            return None
        for j in sorted((j for j in c.judgements if not j.sure and j.index not in c.tried),
                        key=lambda j: -j.posterior):
            p = self._point(j)
            if p is None or self._looked_at(p) is not None:
                continue
            c.tried.append(j.index)
            return _Look(c.index, j, p)
        return None

    def _describe(self, j: Judgement, frame: RGBDFrame) -> dict | None:
        """A not-sure part of the last capture (`frame`) as the summary reports it; None for a
        part that its second look made sure (it was then unreachable: the cycle's `skipped` says
        why). In simulation `true_instance` is the part under its mask (None: no part there)."""
        look = self._looked_at(self._point(j))
        if look is not None and look.status == "resolved":
            return None
        out = {"index": j.index, "class": j.recognition.fine_class, "why": j.why_not,
               "posterior": j.posterior, "margin": j.fused_margin, "second_look": None}
        if self.dev.truth is not None:
            truth = self.dev.truth.identify(frame, j.recognition.mask)
            out["true_instance"] = None if truth is None else truth[0]
        if look is not None:
            out["why"] = (f"after a second look: {look.reason}" if look.status == "not_sure"
                          else f"{j.why_not}; no second look: {look.reason}")
            out["second_look"] = {"cycle": look.cycle, "status": look.status,
                                  "class": look.decision.recognition.fine_class if look.decision else None}
        return out

    def _finish_cycle(self) -> None:
        c = self._cycle
        if c.frame is not None and c.judgements:
            self.rec.capture_image(c.index, c.frame.rgb, c.judgements, c.target.index if c.target else None,
                                   mark=cycle_target_mark(c, self.dev.T_flange_cam, self.dev.recognizer))
        for n, look in enumerate(c.looks):
            if look.status == "planned":         # a fault or stop cut it short: it may be tried again
                look.status = "interrupted"
                self._looked = [k for k in self._looked if k is not look]
            if look.frame is not None and look.judgements:
                self.rec.capture_image(c.index, look.frame.rgb, look.judgements, look.matched, suffix=f"_look{n}",
                                       role=LOOKED_AT)
        executions = list(c.executions.values()) + [e for k in c.looks for e in k.executions.values()]
        motion_s = sum(e.duration_s for e in executions)
        computing = [s for s in c.states if State(s["state"]) in COMPUTING]
        render_s = sum(s.get("t_render_s", 0.0) for s in computing)
        compute_s = sum(s["t_wall_s"] for s in computing) - render_s
        camera_s = sum(s.get("t_camera_s", 0.0) for s in computing)
        record = {
            "cycle": c.index, "outcome": c.outcome, "states": c.states,
            "recognitions": [dict(j.recognition.to_dict(), sure=j.sure, why_not=j.why_not, posterior=j.posterior)
                             for j in c.judgements],
            "target_class": c.target.recognition.fine_class if c.target else None,
            "target_point_base_m": None if c.p_base is None else c.p_base.tolist(),
            "skipped": c.skipped,
            "capture_cycle": c.capture_cycle, "rechecks": c.rechecks,
            "second_look": any(k.status in ("resolved", "not_sure") for k in c.looks),
            "second_looks": [k.record() for k in c.looks],
            "plan_duration_s": {k: p.duration for k, p in c.plans.items()},
            "tracking_error_rad_max": max((e.max_tracking_error_rad for e in executions), default=None),
            "true_class": c.truth[1] if c.truth else None,
            "pointing_error_mm": c.pointing_error_mm,
            "perception_timing_s": c.timing,
            "frames_dropped": c.frames_dropped, "frame_rest_check": c.rest_check,
            "camera_events": self._new_camera_events(),
            "cycle_time_s": motion_s + compute_s + camera_s, "motion_time_s": motion_s,
            "compute_time_s": compute_s, "camera_time_s": camera_s, "sim_render_s": render_s,
        }
        self.rec.write_cycle(record)
        self._notify("cycle", record=record)
        if c.outcome in ("identified", "wrong", "pointed"):
            self.log(f"cycle {c.index}: {c.outcome} {record['target_class']}"
                     + (f" (true {record['true_class']}, {c.pointing_error_mm:.2f} mm)" if c.truth else "")
                     + (" after a second look" if any(k.status == "resolved" for k in c.looks) else ""))
        self._cycle = _Cycle(c.index + 1)
        if self.throughput and c.outcome in ("identified", "wrong", "pointed"):
            # the next part comes from the same capture (what was tried there stays tried)
            n = self._cycle
            n.frame, n.T_base_flange, n.capture_cycle = c.frame, c.T_base_flange, c.capture_cycle
            n.judgements, n.points, n.tried = c.judgements, c.points, c.tried

    def _camera_events(self) -> list[dict]:
        return list(getattr(self.dev.camera, "events", []))

    def _new_camera_events(self) -> list[dict]:
        """The camera's losses / reconnects since the last cycle record."""
        events = self._camera_events()
        new, self._camera_events_seen = events[self._camera_events_seen:], len(events)
        return new

    def summary(self) -> dict:
        cycles = self.rec.cycles
        pointed = [c for c in cycles if c["outcome"] in ("identified", "wrong", "pointed")]
        errors = [c["pointing_error_mm"] for c in pointed if c["pointing_error_mm"] is not None]
        times = [c["cycle_time_s"] for c in pointed]
        looks = [k for c in cycles for k in c.get("second_looks", [])]
        run_time = float(sum(c["cycle_time_s"] for c in cycles))
        return {
            **self.identity,
            **self._part_counts(cycles),
            "pointed": len(pointed),
            "not_sure_parts": self.not_sure_final,
            "second_looks": sum(k["status"] in ("resolved", "not_sure") for k in looks),
            "second_look_resolved": sum(k["status"] == "resolved" for k in looks),
            "second_looks_skipped": sum(k["status"] == "skipped" for k in looks),
            "pointing_error_mm_max": max(errors) if errors else None,
            "pointing_error_mm_median": float(np.median(errors)) if errors else None,
            "limit_violations": self.limit_violations,
            "limit_violations_by_kind": dict(self.violations_by_kind),
            "cycle_time_s_median": float(np.median(times)) if times else None,
            # every cycle's time (the empty last capture's, the final EXIT's included) over the parts pointed at
            "run_time_s": run_time, "parts_per_hour": 3600.0 * len(pointed) / run_time if run_time > 0 else None,
            # run_time_s split: motion (simulated), the cell's computing (wall, a simulated camera's
            # renders taken out), the D455's latency (simulated); the renders' wall, not counted
            **{key: float(sum(c.get(key, 0.0) for c in cycles))
               for key in ("motion_time_s", "compute_time_s", "camera_time_s", "sim_render_s")},
            "faults": self.faults,
            "camera_events": self._camera_events(),
            "camera_reconnects": sum(e["event"] == "reconnected" for e in self._camera_events()),
            "final_state": self.state.value,
            "run_dir": str(self.rec.run_dir),
            "_pointing_errors_mm": errors,
            "_cycle_times_s": times,
            "_state_times_s": state_times(pointed),
        }

    def _part_counts(self, cycles: list[dict]) -> dict:
        """identified / wrong (pointed parts, by their true class), not_sure and, in simulation,
        parts_total and missed, each part counted once: a not-sure recognition counts as the
        part under it (ground truth) when that part was not pointed at, and not at all when no
        part is under it or the part is already counted (two recognitions of one part); missed =
        the parts neither pointed at nor reported not sure. Without ground truth (a real cell)
        not_sure counts the recognitions, and parts_total / missed are None."""
        identified = sum(c["outcome"] == "identified" for c in cycles)
        wrong = sum(c["outcome"] == "wrong" for c in cycles)
        truth = self.dev.truth
        if truth is None:
            return {"parts_total": None, "identified": identified, "wrong": wrong,
                    "not_sure": len(self.not_sure_final), "missed": None}
        total = truth.parts_total()
        not_sure = {d["true_instance"] for d in self.not_sure_final} - {None} - self._pointed
        missed = total - len(self._pointed | not_sure)
        counts = {"parts_total": total, "identified": identified, "wrong": wrong, "not_sure": len(not_sure),
                  "missed": missed}
        if identified + wrong + len(not_sure) + missed != total:
            raise RuntimeError(f"the run report's part counts do not add up: {counts}")
        return counts

    def table(self) -> str:
        return summary_table(self.rec.cycles)


def state_seconds(s: dict, moving_in_sim: bool = True) -> float:
    """One state record's time as the cell spends it (s): a moving state's simulated motion time
    (`moving_in_sim`; else its wall time, the arm moving in a controller's real time), a
    computing state's wall time less a simulated camera's render time plus the D455's latency
    (`t_render_s`, `t_camera_s`)."""
    if State(s["state"]) in MOVING:
        return s["t_sim_s"] if moving_in_sim else s["t_wall_s"]
    return s["t_wall_s"] - s.get("t_render_s", 0.0) + s.get("t_camera_s", 0.0)


def state_times(cycles: list[dict]) -> dict[str, list[float]]:
    """Per state: its time in each cycle (s), as `state_seconds` counts it."""
    out: dict[str, list[float]] = {}
    for c in cycles:
        for s in c["states"]:
            out.setdefault(s["state"], []).append(state_seconds(s))
    return out
