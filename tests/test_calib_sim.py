"""`caliper-cell calibrate --sim`: the whole routine in MuJoCo (camera noise on, the robot with
its factory calibration) recovers the true mount, and the result points and back-projects."""
import json

import pytest

from calib.calibration_file import load_calibration
from cell.calibrate_sim import calibrate_in_simulation
from cell.cli import main
from sim.d455 import d455_intrinsics


@pytest.fixture(scope="module")
def sim_calibration(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "calibration.json"
    return calibrate_in_simulation(out, seed=1, n_poses=16, log=lambda _m: None)


def test_recovers_the_true_mount(sim_calibration):
    r = sim_calibration.report
    assert r["rotation_error_deg"] <= 0.05 and r["translation_error_mm"] <= 0.5
    assert r["views_used"] >= 12
    # refined vs the smallest error of any OpenCV closed form on the same views (measured on this
    # seed: 9.6x in rotation, 12.5x in translation; over 12 seeds of 20 poses the medians are
    # 4.3x / 4.4x and one seed in twelve misses 2x: bench/reports/handeye.md)
    assert r["rotation_improvement"] >= 2.0 and r["translation_improvement"] >= 2.0


def test_calibrated_mount_points_and_back_projects(sim_calibration):
    r = sim_calibration.report
    assert r["corner_pointing_error_mm_max"] <= 2.0
    assert r["backprojection_parts"] >= 5 and r["backprojection_error_mm_max"] <= 2.0


def test_file_round_trips_and_is_refused_at_another_resolution(sim_calibration):
    from calib.errors import IntrinsicsMismatch

    path = sim_calibration.calibration_file
    load_calibration(path, expected_intrinsics=d455_intrinsics(1280, 720))
    with pytest.raises(IntrinsicsMismatch, match="640 x 360"):
        load_calibration(path, expected_intrinsics=d455_intrinsics(640, 360))


def test_report_keys_from_the_cli(tmp_path):
    report = tmp_path / "r.json"
    rc = main(["calibrate", "--sim", "--poses", "15", "--seed", "2", "--out", str(tmp_path / "c.json"),
               "--report", str(report)])
    assert rc == 0
    keys = json.loads(report.read_text())
    for key in ("views_used", "views_rejected", "rotation_error_deg", "translation_error_mm", "opencv_best_method",
                "opencv_best_rotation_error_deg", "opencv_best_translation_error_mm", "consistency_spread_mm",
                "calibration_file"):
        assert key in keys
