"""The calibration routine: drive the arm through a pose set (or let an operator freedrive),
capture, detect, solve, save. Runs against simulation or hardware through two small protocols.

CalibrationCamera: `capture() -> perception.RGBDFrame` (colour + its intrinsics; depth unused).
CalibrationArm:    `move_to(q)` blocking joint move to q (6,) rad that returns when the arm is
                   at rest (planning, limits and collision checks are the arm's business);
                   `read_q() -> (6,) rad`;
                   `read_flange_pose() -> T_base_flange` (4x4, m) from the controller's own
                   calibrated kinematics with a zero TCP offset (ur_rtde: getActualTCPPose with
                   setTcp([0]*6), through motion.transforms.T_from_pose_vector), never nominal FK.
                   Optional: `set_freedrive(enabled: bool)` for the manual mode.
The capture is taken after `settle_s` at rest; the flange pose is read right after the image
(both at rest, so their order does not matter).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from calib.capture_store import CaptureView, save_capture
from calib.errors import CaptureAborted
from calib.handeye import HandEyeResult, SolveOptions, solve_hand_eye
from calib.poses import PoseSet
from calib.target import BoardDetector, BoardSpec, BoardView
from perception.frames import Intrinsics, RGBDFrame


@runtime_checkable
class CalibrationCamera(Protocol):
    def capture(self) -> RGBDFrame: ...


@runtime_checkable
class CalibrationArm(Protocol):
    def move_to(self, q: np.ndarray) -> None: ...

    def read_q(self) -> np.ndarray: ...

    def read_flange_pose(self) -> np.ndarray: ...


@dataclass
class CaptureRecord:
    """A captured view and its detection."""

    capture: CaptureView
    board_view: BoardView
    intrinsics: Intrinsics


@dataclass
class RoutineResult:
    result: HandEyeResult
    records: list[CaptureRecord]
    intrinsics: Intrinsics
    capture_dir: Path | None = None


def _take(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector) -> CaptureRecord:
    frame = camera.capture()
    T_base_flange = np.asarray(arm.read_flange_pose(), np.float64)
    q = np.asarray(arm.read_q(), np.float64) if frame.q is None else frame.q
    view = detector.detect(frame.rgb, frame.intrinsics)
    return CaptureRecord(CaptureView(frame.rgb, q, T_base_flange, frame.timestamp), view, frame.intrinsics)


def capture_pose_set(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector, pose_set: PoseSet, *,
                     settle_s: float = 0.5, sleep: Callable[[float], None] = time.sleep,
                     log: Callable[[str], None] = print) -> list[CaptureRecord]:
    """Visit every pose of pose_set in order, wait settle_s, capture and detect."""
    records = []
    for k, q in enumerate(pose_set.q):
        arm.move_to(q)
        sleep(settle_s)
        rec = _take(arm, camera, detector)
        records.append(rec)
        v = rec.board_view
        log(f"pose {k + 1}/{len(pose_set.q)}: " + (f"{v.n_corners} corners, {v.rms_px:.2f} px" if v.accepted
                                                   else f"rejected ({v.reason}: {v.detail})"))
    return records


def capture_manual(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector, *, n_views: int = 15,
                   min_views: int = 3, input_fn: Callable[[str], str] = input,
                   log: Callable[[str], None] = print) -> list[CaptureRecord]:
    """Operator mode: the arm is put in freedrive (when it supports it); each Enter captures a
    view, `q` + Enter finishes. Stops by itself after n_views usable views. Raises
    CaptureAborted when the operator finishes with fewer than min_views usable views."""
    freedrive = getattr(arm, "set_freedrive", None)
    records: list[CaptureRecord] = []
    if callable(freedrive):
        freedrive(True)
    try:
        while sum(r.board_view.accepted for r in records) < n_views:
            good = sum(r.board_view.accepted for r in records)
            answer = input_fn(f"[{good}/{n_views}] move the camera to a new view of the whole board (tilt it "
                              "20-35 deg, turn it), hold still, press Enter to capture, q + Enter to finish: ")
            if answer.strip().lower() in ("q", "quit", "done"):
                break
            rec = _take(arm, camera, detector)
            records.append(rec)
            v = rec.board_view
            log(f"captured: {v.n_corners} corners, {v.rms_px:.2f} px" if v.accepted
                else f"not usable ({v.reason}): {v.detail}")
    finally:
        if callable(freedrive):
            freedrive(False)
    good = sum(r.board_view.accepted for r in records)
    if good < min_views:
        raise CaptureAborted(f"only {good} usable view(s) captured, at least {min_views} are needed (15-25 "
                             "recommended); run the manual capture again")
    return records


def solve_records(records: list[CaptureRecord], intrinsics: Intrinsics, board: BoardSpec,
                  options: SolveOptions = SolveOptions()) -> HandEyeResult:
    """solve_hand_eye on captured records."""
    return solve_hand_eye([r.board_view for r in records], [r.capture.T_base_flange for r in records], intrinsics,
                          options, outline_target=board.outline_target())


def run_calibration(arm: CalibrationArm, camera: CalibrationCamera, board: BoardSpec, pose_set: PoseSet | None, *,
                    detector: BoardDetector | None = None, options: SolveOptions = SolveOptions(),
                    capture_dir: str | Path | None = None, robot_model: str = "", robot_serial: str = "",
                    settle_s: float = 0.5, sleep: Callable[[float], None] = time.sleep,
                    input_fn: Callable[[str], str] = input, log: Callable[[str], None] = print) -> RoutineResult:
    """Capture (automatic with pose_set, manual freedrive when pose_set is None), save the
    captures to capture_dir when given, and solve. Saving the calibration file is the caller's
    (calib.calibration_file.save_calibration), after it has shown the report."""
    detector = detector or BoardDetector(board)
    if pose_set is not None:
        records = capture_pose_set(arm, camera, detector, pose_set, settle_s=settle_s, sleep=sleep, log=log)
    else:
        records = capture_manual(arm, camera, detector, input_fn=input_fn, log=log)
    if not records:
        raise CaptureAborted("no view was captured; the pose set is empty")
    intrinsics = records[0].intrinsics
    if any(r.intrinsics != intrinsics for r in records):
        raise CaptureAborted("the camera intrinsics changed during the capture (resolution switched?); capture again")
    saved = None
    if capture_dir is not None:
        save_capture(capture_dir, [r.capture for r in records], intrinsics, board,
                     robot_model=robot_model, robot_serial=robot_serial)
        saved = Path(capture_dir)
    return RoutineResult(solve_records(records, intrinsics, board, options), records, intrinsics, saved)
