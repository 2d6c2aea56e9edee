"""`caliper-cell teach` (cell/teach.py) on the simulated cell: the views, the masks, the flips, the
enrollment and every way it refuses. Small view sets keep each run to a few seconds."""
from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cell.cli import main
from cell.commands.teach import teach_in_sim
from cell.config import CellConfig
from cell.sim_cell import build_sim_scene, sim_devices
from cell.teach import (APPEARANCE_S_MIN, TeachParams, TeachRoutine, area_outliers, separability_report, view_poses)
from motion.transforms import inv_T
from perception import Recognizer
from perception.benchmark.dataset import ImageTier
from perception.recognizer import DEFAULT_INVENTORY
from sim.d455 import TRUE_T_FLANGE_CAM

# four views at one elevation per face: enough to exercise every step, seconds per run
SMALL = TeachParams(azimuths=4, elevations_deg=(70.0,), min_views_per_face=3, min_views=3)
CENTRE = (0.0, -0.45)            # the default parts area's centre (base frame, m)
CORNER = (0.20, -0.58)           # in the home view, but most views around it are out of reach


def digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def inventory(tmp_path) -> Path:
    """A copy of the shipped inventory without screw_h."""
    inv = tmp_path / "inventory"
    shutil.copytree(DEFAULT_INVENTORY, inv)
    Recognizer.load(inv).remove("screw_h")
    return inv


def test_view_poses_look_at_the_part_from_the_distance_and_elevations_asked():
    p = np.array([0.05, -0.45, 0.01])
    params = TeachParams(azimuths=6, elevations_deg=(80.0, 50.0))
    T_home_cam = np.diag([1.0, -1.0, -1.0, 1.0])           # looking down, image x along base +x
    tcp = np.eye(4)
    tcp[2, 3] = 0.1
    views = view_poses(p, params, T_home_cam, TRUE_T_FLANGE_CAM, tcp)
    assert len(views) == 12
    for v in views:
        c, z, x = v.T_base_cam[:3, 3], v.T_base_cam[:3, 2], v.T_base_cam[:3, 0]
        assert np.linalg.norm(c - p) == pytest.approx(0.60)
        assert np.allclose(c + 0.60 * z, p)                  # the optical axis goes through the part
        assert np.degrees(np.arcsin((c[2] - p[2]) / 0.60)) == pytest.approx(v.elevation_deg)
        assert abs(x @ z) < 1e-9 and x[0] > 0               # image x stays along +x as far as the tilt allows
        assert np.allclose(v.T_base_tcp, v.T_base_cam @ inv_T(TRUE_T_FLANGE_CAM) @ tcp)
    # the second elevation runs back the other way: consecutive views stay neighbours
    assert [v.azimuth_deg for v in views[5:8]] == [300.0, 300.0, 240.0]
    with pytest.raises(ValueError, match="blind zone"):
        TeachParams(distance_m=0.53)


def test_area_outliers_name_the_odd_mask_only():
    assert area_outliers([1.0, 1.1, 0.95, 3.0, 1.05], 2.0) == [(3, pytest.approx(3.0 / 1.025))]
    assert area_outliers([1.0, 0.3, 1.0, 1.1], 2.0) == [(1, pytest.approx(0.3))]
    assert area_outliers([1.0, 5.0], 2.0) == []                 # no majority to compare with


def test_teach_sim_flips_the_part_enrolls_it_and_saves_what_enroll_images_reads(tmp_path):
    """gear_a has two stable faces: the simulated operator turns it over; both faces' views enroll
    the class; the other banks are byte-identical; the captures re-enroll the same support offline."""
    inv = tmp_path / "inventory"
    shutil.copytree(DEFAULT_INVENTORY, inv)
    Recognizer.load(inv).remove("gear_a")
    before = {k: v for k, v in digest(inv / "banks").items()}
    rec = Recognizer.load(inv)
    result = teach_in_sim("gear_a", "gear_taught", "gear", rec, tmp_path / "views", SMALL, on_view=lambda c: None)
    assert result.status == "enrolled", result.reason
    assert result.faces == 2 and {c.view.face for c in result.captures} == {0, 1}
    assert result.n_support == 3 * result.accepted and result.accepted >= 6 and result.n_reliable == result.accepted
    after = digest(inv / "banks")
    assert {k: after[k] for k in before} == before                  # other classes' banks untouched
    assert set(after) - set(before) == {"gear_taught.npz"}
    assert "gear_taught" in Recognizer.load(inv).class_names
    assert result.separability["coarse"] == "gear"
    assert [r["class"] for r in result.separability["classes"]] == ["gear_b"]

    # the captures: benchmark layout, one annotation per accepted view, each with its flange pose
    tier = ImageTier(tmp_path, "views")
    assert len(tier.records) == len(result.captures)
    annotated = [r for r in tier.records if tier.instances(r)]
    assert len(annotated) == result.accepted
    for rec_, cap in zip(tier.records, result.captures):
        T = np.array(rec_.info["T_base_flange"])
        assert np.allclose(T, cap.T_base_flange) and np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert rec_.info["face"] == cap.view.face and rec_.info["elevation_deg"] == 70.0
        # the camera of that flange pose stood the view distance from the part
        c = (T @ TRUE_T_FLANGE_CAM)[:3, 3]
        assert np.linalg.norm(c - cap.view.T_base_cam[:3, 3]) < 0.01
    sheet = cv2.imread(result.contact_sheet)
    assert sheet is not None and sheet.shape[1] == 6 * 240 and sheet.shape[0] == 2 * (240 + 22)

    # `enroll --images` on the captures gives the same support pool (RGB and masks are stored exactly)
    inv2 = tmp_path / "inventory2"
    shutil.copytree(DEFAULT_INVENTORY, inv2)
    Recognizer.load(inv2).remove("gear_a")
    assert main(["enroll", "--inventory", str(inv2), "--name", "gear_taught", "--coarse", "gear",
                 "--images", str(tmp_path / "views")]) == 0
    taught = Recognizer.load(inv).inventory.bank("gear_taught")
    assert sorted(set(taught.sources)) == ["teach", "teach-lamp"]             # each view also under 2 other lamps
    a = taught.embeddings[taught.sources == "teach"]
    b = Recognizer.load(inv2).inventory.bank("gear_taught").embeddings
    assert np.allclose(a, b, atol=1e-5)
    assert Recognizer.load(inv).inventory.size_profile("gear_taught").n == result.accepted   # sizes: the views only


def test_teach_cli_prints_separability_and_refuses_an_existing_name_unless_replace(inventory, tmp_path, capsys):
    base = ["teach", "--sim", "screw_h", "--inventory", str(inventory), "--azimuths", "6", "--elevations", "80",
            "--faces", "1"]
    rec = Recognizer.load(inventory)
    rec.enroll("screw_h", "screw", *_one_view_of("screw_h"))            # a poor class of that name exists
    manifest = (inventory / "manifest.json").read_bytes()
    assert main(base + ["--captures", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "already in the inventory" in err and "--replace" in err
    assert (inventory / "manifest.json").read_bytes() == manifest
    assert not (tmp_path / "a" / "rgb").exists()                        # refused before anything moved
    others = {k: v for k, v in digest(inventory / "banks").items() if k != "screw_h.npz"}
    report = tmp_path / "teach.json"
    # more views asked for than one face of 6 gives
    assert main(base + ["--replace", "--min-views", "7", "--captures", str(tmp_path / "b")]) == 2
    assert re.search(r"only \d views of screw_h were usable \(need 7\)", capsys.readouterr().err)
    assert (inventory / "manifest.json").read_bytes() == manifest        # a refusal changes nothing
    assert main(base + ["--replace", "--min-views", "3", "--captures", str(tmp_path / "c"),
                        "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert "enrolled screw_h" in out and "closest by appearance" in out and "closest by size" in out
    summary = json.loads(report.read_text())
    assert summary["status"] == "enrolled" and summary["n_support"] == 3 * summary["views_accepted"] >= 9
    assert {k: v for k, v in digest(inventory / "banks").items() if k != "screw_h.npz"} == others
    assert Recognizer.load(inventory).inventory.bank("screw_h").sources[0] == "teach"


def _one_view_of(cls: str):
    """(frames, masks) of one simulated capture of `cls` with its ground-truth mask."""
    from cell.sim_enroll import capture_views

    frames, ids = capture_views([cls], 1, seed=5, resolution=(640, 360))
    return frames, [ids[0] == 0]


@pytest.mark.parametrize("placement, why", [((), "no part"), ((("nut_a", 0.08, -0.45, 0.0),), "2 parts")])
def test_teach_refuses_an_empty_table_or_two_parts(inventory, tmp_path, placement, why):
    manifest = (inventory / "manifest.json").read_bytes()
    rec = Recognizer.load(inventory)
    if placement:
        result = teach_in_sim("screw_h", "screw_h", "screw", rec, tmp_path / "v", SMALL, extra_parts=placement,
                              on_view=lambda c: None)
    else:
        config = CellConfig()
        scene = build_sim_scene([], 0, config)
        devices, _, _ = sim_devices(scene, config, rec, TRUE_T_FLANGE_CAM)
        result = TeachRoutine(devices, config, "screw_h", "screw", tmp_path / "v", SMALL, log=lambda m: None).run()
        scene.world.close()
    assert result.status == "refused" and f"sees {why} from home" in result.reason
    assert result.captures == [] and (inventory / "manifest.json").read_bytes() == manifest


def test_a_part_near_the_workspace_edge_skips_views_and_too_few_refuse(inventory, tmp_path):
    rec = Recognizer.load(inventory)
    params = TeachParams(azimuths=6, elevations_deg=(65.0,), min_views_per_face=4, min_views=3)
    near = teach_in_sim("screw_h", "screw_h", "screw", rec, tmp_path / "a", params, xy_m=(0.0, -0.60),
                        on_view=lambda c: None)
    assert near.status == "enrolled"
    assert len(near.views_skipped) == 6 - len(near.captures) > 0       # skipped and counted, the rest taken
    assert all(s["why"] for s in near.views_skipped)
    manifest = (inventory / "manifest.json").read_bytes()
    rec = Recognizer.load(inventory)
    rec.remove("screw_h")
    manifest = (inventory / "manifest.json").read_bytes()
    corner = teach_in_sim("screw_h", "screw_h", "screw", rec, tmp_path / "b", params, xy_m=CORNER,
                          on_view=lambda c: None)
    assert corner.status == "refused" and "nearer the middle of the table" in corner.reason
    assert len(corner.views_skipped) > 6 - 4 and corner.captures == []
    assert (inventory / "manifest.json").read_bytes() == manifest


def test_a_camera_that_stops_mid_way_faults_keeps_the_views_and_leaves_the_inventory(inventory, tmp_path):
    manifest = (inventory / "manifest.json").read_bytes()
    result = teach_in_sim("screw_h", "screw_h", "screw", Recognizer.load(inventory), tmp_path / "v", SMALL,
                          device_kwargs={"camera_stall_after": 3}, on_view=lambda c: None)
    assert result.status == "fault" and "no usable frame" in result.reason
    assert 1 <= len(result.captures) < 4
    coco = json.loads((tmp_path / "v" / "annotations.json").read_text())
    assert len(coco["images"]) == len(result.captures)                 # what was taken is on disk
    assert all((tmp_path / "v" / im["file_name"]).is_file() for im in coco["images"])
    assert (inventory / "manifest.json").read_bytes() == manifest
    assert (tmp_path / "v" / "contact_sheet.png").is_file()


def test_ctrl_c_mid_move_stops_the_arm_keeps_the_views_and_leaves_the_inventory(inventory, tmp_path):
    """Ctrl-C arrives while the arm moves to the third view."""
    manifest = (inventory / "manifest.json").read_bytes()
    config = CellConfig()
    from cell.sim_cell import build_placed_scene

    scene = build_placed_scene([("screw_h", *CENTRE, 0.3)], config)
    taken = []
    state = {"armed": False}

    def observer(_t: float) -> None:
        if state["armed"]:
            state["armed"] = False
            raise KeyboardInterrupt

    def on_view(capture) -> None:
        taken.append(capture)
        if len(taken) == 2:
            state["armed"] = True            # the next physics step of the next move

    devices, arm, _ = sim_devices(scene, config, Recognizer.load(inventory), TRUE_T_FLANGE_CAM, observer=observer)
    result = TeachRoutine(devices, config, "screw_h", "screw", tmp_path / "v", SMALL, log=lambda m: None,
                          on_view=on_view).run()
    assert result.status == "interrupted" and "Ctrl-C" in result.reason
    assert len(result.captures) == 2 and not state["armed"]
    assert np.abs(scene.world.arm_qd()).max() < 0.05                   # the arm was stopped, not left moving
    coco = json.loads((tmp_path / "v" / "annotations.json").read_text())
    assert len(coco["images"]) == 2 and len(coco["annotations"]) == 2
    assert (inventory / "manifest.json").read_bytes() == manifest
    scene.world.close()


def test_separability_warns_for_a_class_that_duplicates_another():
    rec = Recognizer.default()
    rep = separability_report(rec, "screw_h")
    assert rep["closest_appearance"]["class"] == "screw_i"               # the paper's look-alike pair
    assert rep["closest_appearance"]["appearance_s"] < APPEARANCE_S_MIN
    assert "screw_i" not in rep["indistinguishable"]                     # ... told apart by size
    assert all(r["class"].startswith("screw_") for r in rep["classes"]) and len(rep["classes"]) == 8


def test_separability_flags_a_copy(tmp_path):
    inv = tmp_path / "inventory"
    shutil.copytree(DEFAULT_INVENTORY, inv)
    rec = Recognizer.load(inv)
    inventory = rec.inventory
    inventory.add_class("nut_a_again", "nut", inventory.bank("nut_a"), inventory.size_profile("nut_a"))
    rec.refresh()
    rep = separability_report(rec, "nut_a_again")
    assert rep["indistinguishable"] == ["nut_a"]
    assert rep["closest_size"]["class"] == "nut_a" and rep["closest_size"]["size_z"] == 0.0


@pytest.mark.skipif(sys.platform != "linux", reason="the loopback controller runs on Linux")
def test_teach_through_rtde_runs_the_same_routine_through_the_driver(inventory, tmp_path):
    pytest.importorskip("rtde_control")
    from loopback_helpers import hang_guard
    from motion.ur_rtde_arm import UrRtdeArm

    seen = []
    with hang_guard(90.0):
        result = teach_in_sim("screw_h", "screw_h", "screw", Recognizer.load(inventory), tmp_path / "v",
                              TeachParams(azimuths=3, elevations_deg=(70.0,), min_views_per_face=3, min_views=3,
                                          max_faces=1),
                              through_rtde=True, on_view=seen.append)
    assert result.status == "enrolled", result.reason
    assert result.accepted == 3 and len(seen) == 3
    assert "screw_h" in Recognizer.load(inventory).class_names
    assert result.arm == UrRtdeArm.__name__


def test_teach_into_a_new_inventory_creates_it_like_the_shipped_one(tmp_path, capsys):
    inv = tmp_path / "my_parts"
    assert main(["teach", "--sim", "nut_a", "--inventory", str(inv), "--azimuths", "6", "--elevations", "80",
                 "--min-views", "3", "--captures", str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    assert "created" in out and "nut_a is the only nut in the inventory" in out
    manifest = json.loads((inv / "manifest.json").read_text())
    shipped = json.loads((DEFAULT_INVENTORY / "manifest.json").read_text())
    assert [c["name"] for c in manifest["classes"]] == ["nut_a"]
    for key in ("head", "fusion", "segmenter", "support", "embedding_dim"):
        assert manifest[key] == shipped[key]
    assert main(["teach", "--sim", "nut_a", "--inventory", str(tmp_path / "v")]) == 2   # a folder, not an inventory
    assert "holds no inventory" in capsys.readouterr().err


def test_the_teach_acceptance_seeds_are_held_out_from_every_other_set():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import seeds

    ours = [seeds.TEACH_DEPLOY_SEEDS, seeds.SPENT_TEACH_DEPLOY_SEEDS, seeds.ONBOARD_LIVE_DEPLOY_SEEDS,
            seeds.SPENT_ONBOARD_LIVE_DEPLOY_SEEDS]
    others = set(seeds.TUNE_DEPLOY_SEEDS + seeds.REPORT_DEPLOY_SEEDS + seeds.SPENT_DEPLOY_SEEDS + seeds.ARMS_DEPLOY_SEEDS
                 + seeds.THROUGHPUT_DEPLOY_SEEDS + seeds.SPENT_THROUGHPUT_DEPLOY_SEEDS + seeds.TUNE_LONE_PART_SEEDS)
    for k, a in enumerate(ours):
        assert len(a) >= 10 and not set(a) & others
        for b in ours[k + 1:]:
            assert not set(a) & set(b)
