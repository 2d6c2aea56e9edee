"""Loading the saved artifacts a run needs (inventory, calibration), with errors that say what to do.

Empty paths in the configuration mean the artifacts shipped with the package: the default
inventory (perception/data/default_inventory, built by `caliper-cell onboard --sim`) and the
calibration of the simulated cell (calib/data/sim_calibration.json, made by
`caliper-cell calibrate --sim`). Shipped artifacts serve the simulation; a real cell must
calibrate its own camera mount.
"""
from __future__ import annotations

from pathlib import Path

from calib.calibration_file import Calibration, load_calibration
from calib.errors import CalibrationFileError
from perception.errors import InventoryError
from perception.frames import Intrinsics
from perception.recognizer import DEFAULT_INVENTORY, Recognizer

SHIPPED_SIM_CALIBRATION = Path(__file__).resolve().parent.parent / "calib" / "data" / "sim_calibration.json"


class ArtifactError(RuntimeError):
    """A saved artifact the run needs is missing, corrupted or does not match this cell."""


def load_recognizer(inventory_dir: str) -> Recognizer:
    path = Path(inventory_dir) if inventory_dir else DEFAULT_INVENTORY
    try:
        return Recognizer.load(path)
    except InventoryError as err:
        raise ArtifactError(f"cannot use the inventory at {path}: {err}") from err


def calibration_path(calibration_file: str) -> Path:
    """The configured calibration file, or the shipped one of the simulated cell when empty."""
    return Path(calibration_file) if calibration_file else SHIPPED_SIM_CALIBRATION


def load_cell_calibration(calibration_file: str, intrinsics: Intrinsics) -> Calibration:
    """The calibration for a camera streaming `intrinsics` (refused if made with other intrinsics)."""
    path = calibration_path(calibration_file)
    try:
        return load_calibration(path, expected_intrinsics=intrinsics)
    except CalibrationFileError as err:
        raise ArtifactError(f"cannot use the calibration {path}: {err}") from err
