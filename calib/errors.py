"""Typed errors of the calibration package. Every message names the problem and the fix."""
from __future__ import annotations


class CalibrationError(Exception):
    """Base class of every error raised by `calib`."""


class BoardConfigError(CalibrationError, ValueError):
    """The ChArUco board definition is invalid (sizes, dictionary, marker count)."""


class DegenerateData(CalibrationError):
    """The hand-eye data cannot determine T_flange_cam; refused instead of returning garbage.

    `problem` is a short machine-readable code: `too_few_views`, `invalid_pose`,
    `millimetres`, `rotation_spread`, `inverted_flange_poses`, `inverted_target_poses`,
    `inverted_both`, `flange_millimetres`, `target_millimetres`, `inconsistent`,
    `closed_form_failed`, `reprojection`.
    """

    def __init__(self, problem: str, message: str) -> None:
        super().__init__(message)
        self.problem = problem


class PoseGenerationError(CalibrationError):
    """Not enough reachable, collision-free calibration poses with a useful rotation spread."""


class CalibrationFileError(CalibrationError):
    """A saved calibration or capture directory is corrupted, of an unknown version or incomplete."""


class IntrinsicsMismatch(CalibrationFileError):
    """The calibration was made with other camera intrinsics or another resolution."""


class CaptureAborted(CalibrationError):
    """The operator ended a manual capture before enough usable views were taken."""
