"""A dry run refuses damaged or mismatched saved files before anything moves, naming the file."""
from pathlib import Path

import pytest

from cell.cli import main
from cell.sim_enroll import enroll_from_simulation


@pytest.fixture(scope="module")
def inventory(tmp_path_factory):
    path = tmp_path_factory.mktemp("inv") / "inventory"
    enroll_from_simulation(path, ["nut_g", "screw_e"], views=2, seed=1)
    return path


def run_sim(tmp_path, *extra):
    return main(["sim", "--parts", "nut_g", "--runs-dir", str(tmp_path / "runs"), *extra])


def test_corrupted_calibration_is_refused(tmp_path, inventory, capsys):
    bad = tmp_path / "calibration.json"
    bad.write_text('{"format": "caliper-handeye", "format_version": 1, "T_flange_cam": [[1, 0')
    assert run_sim(tmp_path, "--inventory", str(inventory), "--calibration", str(bad)) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and ("corrupted" in err or "JSON" in err)
    assert not (tmp_path / "runs").exists()               # refused before any run started


def test_missing_calibration_says_how_to_make_one(tmp_path, inventory, capsys):
    missing = tmp_path / "nope.json"
    assert run_sim(tmp_path, "--inventory", str(inventory), "--calibration", str(missing)) == 2
    assert "caliper-cell calibrate" in capsys.readouterr().err


def test_corrupted_inventory_is_refused(tmp_path, inventory, capsys):
    import shutil

    broken = tmp_path / "broken_inventory"
    shutil.copytree(inventory, broken)
    bank = next((broken / "banks").glob("*.npz"))
    bank.write_bytes(bank.read_bytes()[:100])             # truncated
    assert run_sim(tmp_path, "--inventory", str(broken)) == 2
    err = capsys.readouterr().err
    assert str(broken) in err and ("sha256" in err or "truncated" in err)
    assert not (tmp_path / "runs").exists()


def test_sim_command_writes_the_report_keys(tmp_path, inventory):
    import json

    report = tmp_path / "report.json"
    assert run_sim(tmp_path, "--inventory", str(inventory), "--report", str(report)) == 0
    summary = json.loads(report.read_text())
    for key in ("parts_total", "identified", "not_sure", "wrong", "pointing_error_mm_max", "pointing_error_mm_median",
                "limit_violations", "cycle_time_s_median", "faults", "run_dir"):
        assert key in summary
    assert summary["parts_total"] == 1 and summary["identified"] == 1 and summary["limit_violations"] == 0
    assert summary["pointing_error_mm_max"] < 3.0              # through the shipped (calibrated) hand-eye
    run_dir = Path(summary["run_dir"])
    assert (run_dir / "cycles.jsonl").is_file() and list((run_dir / "captures").glob("*.png"))


def test_shipped_inventory_and_calibration_load():
    """The artifacts the README's first command runs on ship with the package and load."""
    from cell.artifacts import load_cell_calibration
    from perception import Recognizer
    from sim.d455 import d455_intrinsics
    from sim.parts import part_names

    rec = Recognizer.default()
    assert sorted(rec.class_names) == sorted(part_names())
    assert rec.fusion.theta > 0                          # fusion is on in the shipped inventory
    calib = load_cell_calibration("", d455_intrinsics(1280, 720))
    assert calib.T_flange_cam.shape == (4, 4)
