"""The calibration routine against stand-in arm and camera objects (the protocols the cell
implements for MuJoCo and hardware): automatic pose set, manual freedrive mode, report."""
import json

import numpy as np
import pytest

from calib.capture_store import solve_from_capture
from calib.errors import CaptureAborted
from calib.poses import PoseSet, generate_calibration_poses
from calib.report import format_report, plot_report, report_dict, transform_error
from calib.routine import (CalibrationArm, CalibrationCamera, FlangeSampling, capture_manual, capture_pose_set,
                           read_flange_pose_at_rest, run_calibration)
from calib.synthetic import perturb_pose, reference_scene, render_board_image
from motion.transforms import look_at
from calib.target import BoardDetector
from motion import ArmModel, Unreachable
from motion.transforms import inv_T, make_T, transform_points
from perception.frames import Intrinsics, RGBDFrame

SCENE = reference_scene()
INTR = Intrinsics(320.0, 320.0, 321.2, 178.2, 640, 360)


class StandInArm:
    """Joint moves are exact; the reported flange pose carries controller noise."""

    def __init__(self, model: ArmModel, q0: np.ndarray, rng: np.random.Generator) -> None:
        self.model, self.q, self.rng, self.freedrive_log = model, np.asarray(q0, float), rng, []

    def move_to(self, q):
        self.q = np.asarray(q, float)

    def read_q(self):
        return self.q.copy()

    def read_flange_pose(self):
        return perturb_pose(self.model.fk(self.q), self.rng, 0.01, 5e-5)

    def set_freedrive(self, enabled):
        self.freedrive_log.append(enabled)


class StandInCamera:
    def __init__(self, arm: StandInArm, rng: np.random.Generator) -> None:
        self.arm, self.rng = arm, rng

    def capture(self):
        T_cam_target = inv_T(self.arm.model.fk(self.arm.q) @ SCENE.T_flange_cam) @ SCENE.T_base_target
        rgb = render_board_image(SCENE.board, INTR, T_cam_target, self.rng, px_per_square=60, supersample=2)
        return RGBDFrame(rgb, np.zeros(INTR.shape, np.float32), INTR)


@pytest.fixture(scope="module")
def cell():
    model = ArmModel.from_name("ur5e")
    centre = transform_points(SCENE.T_base_target, SCENE.board.centre_target[None])[0]
    T_base_cam = look_at(centre + [0.0, 0.0, 0.35], centre, np.array([1.0, 0.0, 0.0]))
    q0 = model.ik(T_base_cam @ inv_T(SCENE.T_flange_cam), np.array([0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0]))
    rng = np.random.default_rng(11)
    arm = StandInArm(model, q0, rng)
    return model, arm, StandInCamera(arm, rng), q0


def test_automatic_routine_recovers_the_mount_from_a_cad_guess(tmp_path, cell):
    model, arm, camera, q0 = cell
    assert isinstance(arm, CalibrationArm) and isinstance(camera, CalibrationCamera)
    cad = perturb_pose(SCENE.T_flange_cam, np.random.default_rng(1), 0.7, 0.003)   # CAD mount, off by mm / deg
    pose_set = generate_calibration_poses(SCENE.board, INTR, SCENE.T_base_target, cad, ik=model.ik,
                                          is_collision_free=lambda q: True, q_start=q0,
                                          rng=np.random.default_rng(2), n_poses=16, unreachable=(Unreachable,))
    lines = []
    out = run_calibration(arm, camera, SCENE.board, pose_set, capture_dir=tmp_path / "cap", robot_model="ur5e",
                          settle_s=0.0, sleep=lambda s: None, log=lines.append)
    assert len(lines) == 16 and (tmp_path / "cap" / "capture.json").exists()
    rot, trans = transform_error(out.result.T_flange_cam, SCENE.T_flange_cam)
    assert rot < 0.1 and trans < 0.5, (rot, trans)
    rep = report_dict(out.result, SCENE.T_flange_cam, INTR)
    for key in ("views_used", "views_rejected", "rotation_error_deg", "translation_error_mm", "opencv_best_method",
                "opencv_best_rotation_error_deg", "opencv_best_translation_error_mm", "consistency_spread_mm"):
        assert key in rep
    json.dumps(rep)
    assert plot_report(out.result, tmp_path / "report.png").stat().st_size > 10_000
    assert "views used" in format_report(out.result)


def test_manual_mode_takes_a_view_per_enter_and_releases_freedrive(cell):
    model, arm, camera, q0 = cell
    pose_set = generate_calibration_poses(SCENE.board, INTR, SCENE.T_base_target, SCENE.T_flange_cam, ik=model.ik,
                                          is_collision_free=lambda q: True, q_start=q0,
                                          rng=np.random.default_rng(3), n_poses=15, unreachable=(Unreachable,))
    script = iter(list(pose_set.q[:5]) + ["q"])

    def operator(prompt):          # the operator moves the arm in freedrive, then presses Enter
        step = next(script)
        if isinstance(step, str):
            return step
        arm.move_to(step)
        return ""

    records = capture_manual(arm, camera, BoardDetector(SCENE.board), n_views=15, input_fn=operator, log=lambda s: None)
    assert len(records) == 5 and all(r.board_view.accepted for r in records)
    assert arm.freedrive_log[0] is True and arm.freedrive_log[-1] is False
    with pytest.raises(CaptureAborted, match="only 0 usable"):
        capture_manual(arm, camera, BoardDetector(SCENE.board), input_fn=lambda p: "q", log=lambda s: None)


def test_flange_pose_is_averaged_over_reads_at_rest(cell):
    model, arm, camera, q0 = cell
    arm.move_to(q0)
    truth = model.fk(q0)
    slept = []
    mean, q_mean, spread_mm, spread_deg = read_flange_pose_at_rest(arm, FlangeSampling(samples=50, period_s=0.008),
                                                                   slept.append)
    assert slept == [0.008] * 49          # one controller period between reads
    single = [transform_error(arm.read_flange_pose(), truth) for _ in range(50)]
    rot, trans = transform_error(mean, truth)
    assert trans < 0.3 * np.sqrt(np.mean([s[1] ** 2 for s in single]))      # 1/sqrt(50) = 0.14 expected
    assert rot < 0.3 * np.sqrt(np.mean([s[0] ** 2 for s in single]))
    assert np.allclose(q_mean, q0) and 0.05 < spread_mm < 0.5 and spread_deg < 0.1


class DriftingArm(StandInArm):
    """Still moving when the view is taken: every read of the flange is 0.04 mm further along x
    (20 mm/s at the 2 ms RTDE period)."""

    reads = 0

    def read_flange_pose(self):
        self.reads += 1
        return make_T(p=[4e-5 * self.reads, 0.0, 0.0]) @ self.model.fk(self.q)


def test_view_taken_while_the_arm_moves_is_refused_and_named(cell):
    model, _arm, _camera, q0 = cell
    arm = DriftingArm(model, q0, np.random.default_rng(0))
    camera = StandInCamera(arm, np.random.default_rng(1))
    T = model.fk(q0)
    pose_set = PoseSet(q=np.array([q0]), T_base_flange=np.array([T]), T_base_cam=np.array([T @ SCENE.T_flange_cam]),
                       rotation_spread_deg=np.zeros(3), travel_rad=0.0, n_candidates=1, n_unreachable=0,
                       n_in_collision=0)
    lines = []
    records = capture_pose_set(arm, camera, BoardDetector(SCENE.board), pose_set, settle_s=0.0, sleep=lambda s: None,
                               log=lines.append)
    view = records[0].board_view
    assert not view.accepted and view.reason == "arm_moving"
    assert "not at rest" in view.detail and "settle time" in view.detail
    assert "arm_moving" in lines[0]


class GlitchingArm(StandInArm):
    """The controller reports a NaN flange pose for the views taken at `bad_q` (a dropped
    RTDE packet decoded as NaN, say)."""

    def __init__(self, *args, bad_q: np.ndarray) -> None:
        super().__init__(*args)
        self.bad_q = bad_q

    def read_flange_pose(self):
        T = super().read_flange_pose()
        return np.full((4, 4), np.nan) if np.allclose(self.q, self.bad_q) else T


def test_non_finite_flange_pose_refuses_that_view_and_the_rest_calibrates(tmp_path, cell):
    model, _arm, _camera, q0 = cell
    pose_set = generate_calibration_poses(SCENE.board, INTR, SCENE.T_base_target, SCENE.T_flange_cam, ik=model.ik,
                                          is_collision_free=lambda q: True, q_start=q0,
                                          rng=np.random.default_rng(2), n_poses=16, unreachable=(Unreachable,))
    arm = GlitchingArm(model, q0, np.random.default_rng(4), bad_q=pose_set.q[3])
    camera = StandInCamera(arm, np.random.default_rng(5))
    out = run_calibration(arm, camera, SCENE.board, pose_set, capture_dir=tmp_path / "cap", settle_s=0.0,
                          sleep=lambda s: None, log=lambda s: None)
    assert out.records[3].board_view.reason == "invalid_flange_pose"
    assert out.result.views_rejected[3].startswith("invalid_flange_pose")
    assert 3 not in out.result.views_used and len(out.result.views_used) == 15
    rot, trans = transform_error(out.result.T_flange_cam, SCENE.T_flange_cam)
    assert rot < 0.1 and trans < 0.5, (rot, trans)
    # the refusal is saved with the capture: the offline re-solve leaves the same view out
    offline = solve_from_capture(tmp_path / "cap")
    assert offline.result.views_rejected[3].startswith("invalid_flange_pose")
    assert np.allclose(offline.result.T_flange_cam, out.result.T_flange_cam)
