"""Eye-in-hand calibration: ChArUco target, pose sets, hand-eye solve and refinement, calibration file."""
from calib.board_print import render_board_pdf, render_board_png
from calib.calibration_file import Calibration, load_calibration, save_calibration
from calib.capture_store import CaptureView, load_capture, save_capture, solve_from_capture
from calib.errors import (BoardConfigError, CalibrationError, CalibrationFileError, CaptureAborted, DegenerateData,
                          IntrinsicsMismatch, PoseGenerationError)
from calib.handeye import (CLOSED_FORM_METHODS, HandEyeResult, SolveOptions, closed_form_hand_eye,
                           solve_hand_eye)
from calib.poses import PoseSet, ViewpointOptions, generate_calibration_poses
from calib.report import format_report, plot_report, report_dict
from calib.routine import CalibrationArm, CalibrationCamera, capture_manual, run_calibration
from calib.target import BoardDetector, BoardSpec, BoardView, ViewLimits, detect_board

__all__ = [
    "BoardConfigError", "BoardDetector", "BoardSpec", "BoardView", "CLOSED_FORM_METHODS", "Calibration",
    "CalibrationArm", "CalibrationCamera", "CalibrationError", "CalibrationFileError", "CaptureAborted",
    "CaptureView", "DegenerateData", "HandEyeResult", "IntrinsicsMismatch", "PoseGenerationError", "PoseSet",
    "SolveOptions", "ViewLimits", "ViewpointOptions", "capture_manual", "closed_form_hand_eye", "detect_board",
    "format_report", "generate_calibration_poses", "load_calibration", "load_capture", "plot_report",
    "render_board_pdf", "render_board_png", "report_dict", "run_calibration", "save_calibration", "save_capture",
    "solve_from_capture", "solve_hand_eye",
]
