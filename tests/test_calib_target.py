"""ChArUco board: definition checks, printing at true scale, detection on rendered views, view rejection."""
import re
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from calib.board_print import PT_PER_MM, board_image, render_board_pdf, render_board_png
from calib.errors import BoardConfigError
from calib.synthetic import motion_blur, project_points, reference_scene, render_board_image
from calib.target import BoardDetector, BoardSpec, ViewLimits
from motion.transforms import make_T, rotation_angle_between, transform_points
from perception.frames import Intrinsics

SCENE = reference_scene()
K = SCENE.intrinsics


def board_pose(spec, euler_deg, distance, offset=(0.0, 0.0)):
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    return make_T(R, np.array([offset[0], offset[1], distance]) - R @ spec.centre_target)


@pytest.mark.parametrize("kwargs, phrase", [
    (dict(square_m=0.03, marker_m=0.03), "must be smaller than square_m"),
    (dict(square_m=30.0, marker_m=22.0), "millimetres"),
    (dict(dictionary="DICT_9X9_1"), "unknown ArUco dictionary"),
    (dict(squares_x=12, squares_y=12, dictionary="DICT_4X4_50"), "needs 72 markers"),
    (dict(squares_x=2), "integer >= 3"),
])
def test_board_definition_is_validated(kwargs, phrase):
    with pytest.raises(BoardConfigError, match=phrase):
        BoardSpec(**kwargs)


def test_board_from_config_in_millimetres():
    spec = BoardSpec.from_dict({"squares_x": 9, "squares_y": 6, "square_mm": 40, "marker_mm": 30,
                                "dictionary": "DICT_5X5_100"})
    assert spec.square_m == pytest.approx(0.04) and spec.marker_m == pytest.approx(0.03)
    assert BoardSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(BoardConfigError, match="unknown board field"):
        BoardSpec.from_dict({"squares_x": 9, "squares_y": 6, "square_mm": 40, "marker_mm": 30, "colour": "red"})


def test_png_carries_its_dpi_and_true_size(tmp_path):
    spec = BoardSpec()
    path = render_board_png(spec, tmp_path / "board.png", dpi=300)
    img = Image.open(path)
    dpi = img.info["dpi"][0]
    px_per_square = round(spec.square_m * 1000 / 25.4 * 300)
    assert img.size[0] == spec.squares_x * px_per_square + 2 * round(0.5 * px_per_square)
    assert px_per_square / dpi * 25.4 == pytest.approx(spec.square_m * 1000, abs=0.01)   # mm per square


def test_pdf_places_board_at_true_scale_with_scale_bar(tmp_path):
    spec = BoardSpec()
    data = render_board_pdf(spec, tmp_path / "board.pdf").read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    # every xref offset points at its object
    xref_at = int(re.search(rb"startxref\n(\d+)", data).group(1))
    offsets = [int(m) for m in re.findall(rb"(\d{10}) 00000 n", data[xref_at:])]
    for i, off in enumerate(offsets, start=1):
        assert data[off:off + len(f"{i} 0 obj")] == f"{i} 0 obj".encode()
    content = re.search(rb"<< /Length \d+ >>\nstream\n(.*?)\nendstream", data, re.S).group(1).decode()
    w_pt, _, _, h_pt = map(float, re.search(r"q ([\d.]+) 0 0 ([\d.]+) [\d.]+ [\d.]+ cm /Im0 Do", content).groups()[:2] * 2)
    assert w_pt / PT_PER_MM == pytest.approx(spec.squares_x * spec.square_m * 1000, abs=0.01)
    assert h_pt / PT_PER_MM == pytest.approx(spec.squares_y * spec.square_m * 1000, abs=0.01)
    x0, y0, x1, y1 = map(float, re.search(r"([\d.]+) ([\d.]+) m ([\d.]+) ([\d.]+) l S", content).groups())
    assert (x1 - x0) / PT_PER_MM == pytest.approx(100.0, abs=0.01) and y0 == y1
    assert "Scale bar = 100 mm" in content
    stream = re.search(rb"/Filter /FlateDecode /Length (\d+) >>\nstream\n", data)
    pixels = zlib.decompress(data[stream.end():stream.end() + int(stream.group(1))])
    assert pixels == board_image(spec, 100, quiet_zone_squares=0.0).tobytes()


def test_pdf_refuses_a_board_too_large_for_the_paper(tmp_path):
    with pytest.raises(ValueError, match="does not fit on A4"):
        render_board_pdf(BoardSpec(9, 6, 0.04, 0.03), tmp_path / "b.pdf", paper="A4")


@pytest.mark.parametrize("euler, distance", [((0, 0, 0), 0.35), ((25, -15, 30), 0.4), ((-30, 20, -60), 0.3)])
def test_detection_on_rendered_view_recovers_pose(euler, distance):
    spec = SCENE.board
    T = board_pose(spec, euler, distance)
    img = render_board_image(spec, K, T, np.random.default_rng(1))
    view = BoardDetector(spec).detect(img, K)
    assert view.accepted, view.detail
    assert view.n_corners == spec.n_corners
    truth = project_points(transform_points(T, spec.corners_target()[view.ids]), K)
    assert np.sqrt(np.mean(np.sum((view.corners_px - truth) ** 2, axis=1))) < 0.15   # sub-pixel
    # a head-on view pins rotation least (0.1 deg here); tilted views do better
    assert np.rad2deg(rotation_angle_between(view.T_cam_target[:3, :3], T[:3, :3])) < 0.2
    assert np.linalg.norm(view.T_cam_target[:3, 3] - T[:3, 3]) < 1e-3
    assert view.rms_px < 0.3


def test_legacy_pattern_needs_the_legacy_flag():
    legacy = BoardSpec(6, 4, 0.04, 0.03, legacy=True)
    img = render_board_image(legacy, K, board_pose(legacy, (15, 10, 5), 0.4), np.random.default_rng(2))
    assert BoardDetector(legacy).detect(img, K).accepted
    modern = BoardSpec(6, 4, 0.04, 0.03, legacy=False)
    assert not BoardDetector(modern).detect(img, K).accepted


def test_weak_views_are_rejected_with_their_reason():
    spec = SCENE.board
    rng = np.random.default_rng(3)
    detector = BoardDetector(spec)
    img = render_board_image(spec, K, board_pose(spec, (20, -15, 10), 0.3), rng)
    assert detector.detect(img, K).accepted
    blurred = detector.detect(motion_blur(img, 9, 30.0), K)
    assert blurred.reason == "motion_blur" and "sharpness" in blurred.detail
    wrong_focal = Intrinsics(800.0, 640.0, K.cx, K.cy, K.width, K.height)
    assert detector.detect(img, wrong_focal).reason == "high_reprojection_error"
    blank = detector.detect(np.full((K.height, K.width, 3), 128, np.uint8), K)
    assert blank.reason == "no_board"
    partial = render_board_image(spec, K, board_pose(spec, (0, 0, 0), 0.3, offset=(0.33, 0.0)), rng)
    v = detector.detect(partial, K)
    assert v.reason == "too_few_corners" and 0 < v.n_corners < 8, (v.reason, v.n_corners)
    strict = BoardDetector(spec, ViewLimits(min_corners=25))
    assert strict.detect(img, K).reason == "too_few_corners"


def _shadowed(img: np.ndarray, through_px: np.ndarray, angle_deg: float, factor: float) -> np.ndarray:
    """img with a hard shadow (intensity x factor) on one side of a line through through_px."""
    n = np.array([np.sin(np.deg2rad(angle_deg)), -np.cos(np.deg2rad(angle_deg))])
    v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    shade = np.where((u - through_px[0]) * n[0] + (v - through_px[1]) * n[1] > 0, factor, 1.0).astype(np.float32)
    shade = cv2.GaussianBlur(shade, (0, 0), 0.7)
    return np.clip(img.astype(np.float32) * shade[..., None], 0, 255).astype(np.uint8)


def test_corner_biased_by_a_shadow_edge_is_dropped_and_the_pose_refitted():
    # the arm's shadow edge running past a corner pulls it by pixels in the simulated cell
    # (views at 1-2 px RMS beside views at 0.04 px); the view must survive without that corner
    spec = SCENE.board
    T = board_pose(spec, (20, -10, 25), 0.35)
    truth_all = project_points(transform_points(T, spec.corners_target()), K)
    img = _shadowed(render_board_image(spec, K, T, np.random.default_rng(1)), truth_all[9] + 1.0, 35.0, 0.3)
    before = BoardDetector(spec, ViewLimits(corner_outlier_sigmas=0.0)).detect(img, K)
    err_before = np.linalg.norm(before.corners_px - truth_all[before.ids], axis=1)
    assert err_before[before.ids == 9][0] > 0.3            # the shadow really biases corner 9
    view = BoardDetector(spec).detect(img, K)
    assert view.accepted, view.detail
    assert 9 in view.outlier_ids and 9 not in view.ids
    assert len(view.outlier_ids) <= 3
    err = np.linalg.norm(view.corners_px - truth_all[view.ids], axis=1)
    assert err.max() < 0.15
    assert view.rms_px < 0.5 * before.rms_px
    rot = lambda v: rotation_angle_between(v.T_cam_target[:3, :3], T[:3, :3])
    assert rot(view) < rot(before)


def test_clean_view_keeps_all_its_corners():
    spec = SCENE.board
    T = board_pose(spec, (25, -15, 30), 0.4)
    view = BoardDetector(spec).detect(render_board_image(spec, K, T, np.random.default_rng(2)), K)
    assert view.accepted and view.n_corners == spec.n_corners and len(view.outlier_ids) == 0
