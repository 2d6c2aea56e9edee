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
(both at rest, so their order does not matter), `FlangeSampling.samples` times one controller
period apart and averaged. The encoder jitter of a single read (1e-5 rad per joint, about 5 um
at the flange) moves the board in the image about as much as the corner noise of a whole view
does; in simulation, single reads instead of the true flange poses took the refined rotation
error from 0.0031 to 0.0081 deg (seed 0). A view whose reads spread more than the limits (the
arm was still moving) is refused.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from calib.capture_store import CaptureView, save_capture, with_capture_refusal
from calib.consistency import mean_pose
from calib.errors import CaptureAborted
from calib.handeye import HandEyeResult, SolveOptions, solve_hand_eye
from calib.poses import PoseSet
from calib.target import BoardDetector, BoardSpec, BoardView
from motion.transforms import rotation_angle_between
from perception.frames import Intrinsics, RGBDFrame


@runtime_checkable
class CalibrationCamera(Protocol):
    def capture(self) -> RGBDFrame: ...


@runtime_checkable
class CalibrationArm(Protocol):
    def move_to(self, q: np.ndarray) -> None: ...

    def read_q(self) -> np.ndarray: ...

    def read_flange_pose(self) -> np.ndarray: ...


@dataclass(frozen=True)
class FlangeSampling:
    """How a view's flange pose is read at rest: `samples` reads `period_s` apart (one RTDE
    period: 0.002 s on e-Series, 0.008 s on CB3), averaged (chordal mean). The view is refused
    when a read lies more than max_spread_mm / max_spread_deg from that mean."""

    samples: int = 50
    period_s: float = 0.002
    max_spread_mm: float = 0.5
    max_spread_deg: float = 0.1


def read_flange_pose_at_rest(arm: CalibrationArm, sampling: FlangeSampling,
                             sleep: Callable[[float], None]) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(mean T_base_flange (4x4, m), mean q (6,) rad, spread mm, spread deg) over sampling.samples
    reads; the spreads are the largest distance of a read from the mean. When any read is not
    finite (NaN/inf) the pose and spreads come back NaN, for the caller to refuse the view."""
    poses, qs = [], []
    for k in range(max(1, sampling.samples)):
        if k:
            sleep(sampling.period_s)
        poses.append(np.asarray(arm.read_flange_pose(), np.float64))
        qs.append(np.asarray(arm.read_q(), np.float64))
    poses_arr = np.array(poses)
    if not np.all(np.isfinite(poses_arr)):
        return np.full((4, 4), np.nan), np.mean(qs, axis=0), float("nan"), float("nan")
    mean = mean_pose(poses_arr)
    spread_mm = 1000.0 * float(np.max(np.linalg.norm(poses_arr[:, :3, 3] - mean[:3, 3], axis=1)))
    spread_deg = float(np.rad2deg(max(rotation_angle_between(T[:3, :3], mean[:3, :3]) for T in poses_arr)))
    return mean, np.mean(qs, axis=0), spread_mm, spread_deg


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


def _flange_refusal(T_base_flange: np.ndarray, spread_mm: float, spread_deg: float,
                    sampling: FlangeSampling) -> tuple[str, str] | None:
    """(reason, detail) when the flange reads rule the view out, else None."""
    if not np.all(np.isfinite(T_base_flange)):
        return ("invalid_flange_pose", "the controller reported a non-finite flange pose (NaN/inf) for this view; "
                                       "check the robot connection, the view is left out")
    if spread_mm > sampling.max_spread_mm or spread_deg > sampling.max_spread_deg:
        return ("arm_moving", f"the flange pose changed by up to {spread_mm:.3f} mm / {spread_deg:.3f} deg over "
                              f"{sampling.samples} reads (limits {sampling.max_spread_mm:g} mm / "
                              f"{sampling.max_spread_deg:g} deg): the arm was not at rest; lengthen the settle time")
    return None


def _take(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector, sampling: FlangeSampling,
          sleep: Callable[[float], None]) -> CaptureRecord:
    frame = camera.capture()
    T_base_flange, q_mean, spread_mm, spread_deg = read_flange_pose_at_rest(arm, sampling, sleep)
    q = q_mean if frame.q is None else frame.q
    capture = CaptureView(frame.rgb, q, T_base_flange, frame.timestamp,
                          _flange_refusal(T_base_flange, spread_mm, spread_deg, sampling))
    view = with_capture_refusal(detector.detect(frame.rgb, frame.intrinsics), capture)
    return CaptureRecord(capture, view, frame.intrinsics)


def capture_pose_set(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector, pose_set: PoseSet, *,
                     settle_s: float = 0.5, sampling: FlangeSampling = FlangeSampling(),
                     sleep: Callable[[float], None] = time.sleep,
                     log: Callable[[str], None] = print) -> list[CaptureRecord]:
    """Visit every pose of pose_set in order, wait settle_s, capture, read the flange pose at rest
    (`sampling`) and detect."""
    records = []
    for k, q in enumerate(pose_set.q):
        arm.move_to(q)
        sleep(settle_s)
        rec = _take(arm, camera, detector, sampling, sleep)
        records.append(rec)
        v = rec.board_view
        log(f"pose {k + 1}/{len(pose_set.q)}: " + (f"{v.n_corners} corners, {v.rms_px:.2f} px" if v.accepted
                                                   else f"rejected ({v.reason}: {v.detail})"))
    return records


def capture_manual(arm: CalibrationArm, camera: CalibrationCamera, detector: BoardDetector, *, n_views: int = 15,
                   min_views: int = 3, sampling: FlangeSampling = FlangeSampling(),
                   sleep: Callable[[float], None] = time.sleep, input_fn: Callable[[str], str] = input,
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
            rec = _take(arm, camera, detector, sampling, sleep)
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
                    settle_s: float = 0.5, sampling: FlangeSampling = FlangeSampling(),
                    sleep: Callable[[float], None] = time.sleep,
                    input_fn: Callable[[str], str] = input, log: Callable[[str], None] = print) -> RoutineResult:
    """Capture (automatic with pose_set, manual freedrive when pose_set is None), save the
    captures to capture_dir when given, and solve. Saving the calibration file is the caller's
    (calib.calibration_file.save_calibration), after it has shown the report."""
    detector = detector or BoardDetector(board)
    if pose_set is not None:
        records = capture_pose_set(arm, camera, detector, pose_set, settle_s=settle_s, sampling=sampling, sleep=sleep,
                                   log=log)
    else:
        records = capture_manual(arm, camera, detector, sampling=sampling, sleep=sleep, input_fn=input_fn, log=log)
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
