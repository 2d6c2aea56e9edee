"""Calibration file round trip and refusals; saved captures re-solved offline."""
import json

import numpy as np
import pytest

from calib.calibration_file import FORMAT_VERSION, load_calibration, save_calibration, with_checksum
from calib.capture_store import CaptureView, load_capture, save_capture, solve_from_capture
from calib.errors import CalibrationFileError, IntrinsicsMismatch
from calib.handeye import solve_hand_eye
from calib.poses import sample_viewpoints
from calib.report import transform_error
from calib.synthetic import reference_scene, render_board_image, synthesize_dataset
from motion.transforms import inv_T
from perception.frames import Intrinsics

SCENE = reference_scene()


@pytest.fixture(scope="module")
def result():
    rng = np.random.default_rng(0)
    cams = sample_viewpoints(SCENE.board, SCENE.intrinsics, SCENE.T_base_target, 16, rng)
    ds = synthesize_dataset(SCENE.board, SCENE.intrinsics, cams, SCENE.T_flange_cam, SCENE.T_base_target, rng)
    return solve_hand_eye(ds.views, ds.T_base_flange, SCENE.intrinsics, outline_target=SCENE.board.outline_target())


def test_round_trip_keeps_transform_intrinsics_and_residuals(tmp_path, result):
    path = save_calibration(tmp_path / "cal.json", result, SCENE.intrinsics, robot_model="ur5e",
                            robot_serial="20235500123", board=SCENE.board)
    cal = load_calibration(path, expected_intrinsics=SCENE.intrinsics)
    assert np.array_equal(cal.T_flange_cam, result.T_flange_cam)
    assert cal.intrinsics == SCENE.intrinsics
    assert (cal.robot_model, cal.robot_serial) == ("ur5e", "20235500123")
    assert cal.info["uncertainty"]["rotation_std_deg"] == pytest.approx(result.rotation_std_deg)
    assert len(cal.info["residuals"]["per_view"]) == 16
    assert cal.info["format_version"] == FORMAT_VERSION and len(cal.info["sha256"]) == 64


def test_refuses_edited_truncated_and_unknown_version(tmp_path, result):
    path = save_calibration(tmp_path / "cal.json", result, SCENE.intrinsics, robot_model="ur5e")
    text = path.read_text()
    payload = json.loads(text)
    edited = json.loads(text)
    edited["T_flange_cam"][0][3] += 0.001                       # someone "fixed" 1 mm by hand
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(CalibrationFileError, match="checksum mismatch"):
        load_calibration(tmp_path / "edited.json")
    (tmp_path / "cut.json").write_text(text[: len(text) // 2])
    with pytest.raises(CalibrationFileError, match="not valid JSON at line"):
        load_calibration(tmp_path / "cut.json")
    future = with_checksum(dict(payload, format_version=FORMAT_VERSION + 1))
    (tmp_path / "future.json").write_text(json.dumps(future))
    with pytest.raises(CalibrationFileError, match="format version 2 is not supported"):
        load_calibration(tmp_path / "future.json")
    with pytest.raises(CalibrationFileError, match="run `caliper-cell calibrate` first"):
        load_calibration(tmp_path / "missing.json")


def test_refuses_other_resolution_or_intrinsics_saying_what_to_do(tmp_path, result):
    path = save_calibration(tmp_path / "cal.json", result, SCENE.intrinsics, robot_model="ur5e")
    half = Intrinsics(320.0, 320.0, 321.2, 178.2, 640, 360)
    with pytest.raises(IntrinsicsMismatch, match=r"made at 1280 x 720 px but the camera streams 640 x 360 px.*re-calibrate"):
        load_calibration(path, expected_intrinsics=half)
    other = Intrinsics(655.0, 655.0, SCENE.intrinsics.cx, SCENE.intrinsics.cy, 1280, 720)
    with pytest.raises(IntrinsicsMismatch, match="another camera or lens setting; re-calibrate"):
        load_calibration(path, expected_intrinsics=other)


def test_capture_saved_and_re_solved_offline_from_images(tmp_path):
    """Rendered images of the board + flange poses -> capture dir -> detect + solve again."""
    intr = Intrinsics(320.0, 320.0, 321.2, 178.2, 640, 360)       # 360p keeps rendering fast
    rng = np.random.default_rng(5)
    cams = sample_viewpoints(SCENE.board, intr, SCENE.T_base_target, 15, rng)
    views = []
    for k, T_base_cam in enumerate(cams):
        img = render_board_image(SCENE.board, intr, inv_T(T_base_cam) @ SCENE.T_base_target, rng,
                                 px_per_square=60, supersample=2)
        views.append(CaptureView(img, np.full(6, 0.1 * k), T_base_cam @ inv_T(SCENE.T_flange_cam), float(k)))
    save_capture(tmp_path / "cap", views, intr, SCENE.board, robot_model="ur5e")
    loaded = load_capture(tmp_path / "cap")
    assert len(loaded.views) == 15 and np.array_equal(loaded.views[3].rgb, views[3].rgb)
    assert np.allclose(loaded.views[3].q, views[3].q) and loaded.board == SCENE.board
    offline = solve_from_capture(tmp_path / "cap")
    assert len(offline.result.views_used) >= 14
    rot, trans = transform_error(offline.result.T_flange_cam, SCENE.T_flange_cam)
    assert rot < 0.1 and trans < 0.5, (rot, trans)
    # a replaced image is refused
    (tmp_path / "cap" / "view_004.png").write_bytes((tmp_path / "cap" / "view_005.png").read_bytes())
    with pytest.raises(CalibrationFileError, match="view_004.png does not match its checksum"):
        load_capture(tmp_path / "cap")
