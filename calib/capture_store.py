"""Saved calibration captures, so a calibration can be re-solved offline.

Layout of a capture directory:
    capture.json     format, version, intrinsics, board, robot, one entry per view
                     (image file, its sha256, q (rad), T_base_flange (4x4, m), timestamp,
                     and the capture's refusal when it ruled the view out),
                     and a sha256 over the manifest
    view_000.png     the colour images (RGB saved losslessly)
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from calib.calibration_file import verify_checksum, with_checksum
from calib.errors import CalibrationFileError
from calib.handeye import HandEyeResult, SolveOptions, solve_hand_eye
from calib.target import BoardDetector, BoardSpec, BoardView, ViewLimits
from perception.frames import Intrinsics

CAPTURE_FORMAT = "caliper-hand-eye-capture"
CAPTURE_VERSION = 1
MANIFEST = "capture.json"


@dataclass
class CaptureView:
    """One capture: rgb uint8 (H, W, 3); q (6,) rad; T_base_flange 4x4 (m) as the controller
    reported it; timestamp (s); refusal: (reason code, sentence) when the capture itself ruled
    the view out (the arm still moving, a non-finite flange pose), which only the reads at
    capture time can tell, so it is saved and applied again offline."""

    rgb: np.ndarray
    q: np.ndarray
    T_base_flange: np.ndarray
    timestamp: float = 0.0
    refusal: tuple[str, str] | None = None


def with_capture_refusal(view: BoardView, capture: CaptureView) -> BoardView:
    """The detected view, refused with the capture's reason when the capture ruled it out."""
    if capture.refusal is None or not view.accepted:
        return view
    reason, detail = capture.refusal
    return replace(view, accepted=False, reason=reason, detail=detail)


@dataclass
class CaptureSet:
    views: list[CaptureView]
    intrinsics: Intrinsics
    board: BoardSpec
    robot_model: str
    robot_serial: str


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save_capture(directory: str | Path, views: list[CaptureView], intrinsics: Intrinsics, board: BoardSpec, *,
                 robot_model: str = "", robot_serial: str = "") -> Path:
    """Write images (PNG) and the manifest to directory (created); returns the manifest path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, v in enumerate(views):
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.asarray(v.rgb, np.uint8), cv2.COLOR_RGB2BGR))
        if not ok:
            raise CalibrationFileError(f"could not encode capture image {i} as PNG (shape {np.shape(v.rgb)})")
        name = f"view_{i:03d}.png"
        (directory / name).write_bytes(png.tobytes())
        entry = {"image": name, "image_sha256": _sha256(png.tobytes()),
                 "q": np.asarray(v.q, float).tolist(), "T_base_flange": np.asarray(v.T_base_flange, float).tolist(),
                 "timestamp": float(v.timestamp)}
        if v.refusal is not None:
            entry["refusal"] = {"reason": v.refusal[0], "detail": v.refusal[1]}
        entries.append(entry)
    manifest = with_checksum({
        "format": CAPTURE_FORMAT, "format_version": CAPTURE_VERSION,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "intrinsics": intrinsics.to_dict(), "board": board.to_dict(),
        "robot": {"model": robot_model, "serial": robot_serial}, "views": entries})
    path = directory / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return path


def load_capture(directory: str | Path) -> CaptureSet:
    """Read a capture directory, checking the manifest checksum and every image's sha256."""
    directory = Path(directory)
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise CalibrationFileError(f"{directory}: no {MANIFEST}; is this a calibration capture directory?") from err
    except json.JSONDecodeError as err:
        raise CalibrationFileError(f"{path}: not valid JSON at line {err.lineno} (corrupted?)") from err
    if manifest.get("format") != CAPTURE_FORMAT or manifest.get("format_version") != CAPTURE_VERSION:
        raise CalibrationFileError(
            f"{path}: format {manifest.get('format')!r} version {manifest.get('format_version')!r} is not a "
            f"version-{CAPTURE_VERSION} {CAPTURE_FORMAT}; capture again with this software")
    verify_checksum(manifest, path)
    views = []
    for i, e in enumerate(manifest["views"]):
        data = (directory / e["image"]).read_bytes() if (directory / e["image"]).exists() else None
        if data is None:
            raise CalibrationFileError(f"{directory}: image {e['image']} of view {i} is missing")
        if _sha256(data) != e["image_sha256"]:
            raise CalibrationFileError(f"{directory}: image {e['image']} does not match its checksum (corrupted or replaced)")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        refusal = e.get("refusal")
        views.append(CaptureView(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.asarray(e["q"], float),
                                 np.asarray(e["T_base_flange"], float), float(e.get("timestamp", 0.0)),
                                 None if refusal is None else (str(refusal["reason"]), str(refusal["detail"]))))
    robot = manifest.get("robot", {})
    return CaptureSet(views, Intrinsics.from_dict(manifest["intrinsics"]), BoardSpec.from_dict(manifest["board"]),
                      str(robot.get("model", "")), str(robot.get("serial", "")))


@dataclass
class OfflineSolve:
    result: HandEyeResult
    board_views: list[BoardView]
    capture: CaptureSet


def solve_from_capture(directory: str | Path, limits: ViewLimits = ViewLimits(),
                       options: SolveOptions = SolveOptions()) -> OfflineSolve:
    """Detect the board in every saved image and solve hand-eye again (`calibrate --from-capture DIR`)."""
    capture = load_capture(directory)
    detector = BoardDetector(capture.board, limits)
    board_views = [with_capture_refusal(detector.detect(v.rgb, capture.intrinsics), v) for v in capture.views]
    result = solve_hand_eye(board_views, [v.T_base_flange for v in capture.views], capture.intrinsics, options,
                            outline_target=capture.board.outline_target())
    return OfflineSolve(result, board_views, capture)
