"""Issue 14 from the command line: messages that say what is wrong and the next step (item 4);
`recognize` goes on past a bad image and scores against the ground truth a `scene` folder
carries, and that folder feeds `enroll` (item 5); `sim --record` says it is slower, shows
progress and where the video went (item 6); the tables number scenes and cycles from 1 and
split simulated motion from wall-clock compute; the run report's part counts add up (item 8)."""
import contextlib
import io
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from cell.cli import main
from cell.commands.sim import merge_summaries
from cell.config import CellConfig
from cell.cycle import CellRunner
from cell.records import RunRecorder, new_run_dir
from cell.sim_cell import build_sim_scene, sim_devices
from perception.recognizer import DEFAULT_INVENTORY, Recognizer
from sim.d455 import TRUE_T_FLANGE_CAM


@pytest.fixture
def inventory(tmp_path):
    """A copy of the shipped inventory (tests may corrupt or extend it)."""
    return shutil.copytree(DEFAULT_INVENTORY, tmp_path / "inventory")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """What `caliper-cell scene --parts nut_a,screw_h --resolution 640x360` writes."""
    out = tmp_path_factory.mktemp("scene") / "scene"
    assert main(["scene", "--parts", "nut_a,screw_h", "--resolution", "640x360", "--out", str(out)]) == 0
    return out


# ---------------------------------------------------------------- item 4: messages
def test_messages_say_what_is_wrong_and_the_next_step(tmp_path, inventory, capsys):
    assert main(["recognize", "/no/such/dir"]) == 2
    err = capsys.readouterr().err
    assert "no such file or directory: /no/such/dir" in err and "no PNG images" not in err

    assert main(["enroll", "--inventory", str(inventory), "--name", "nut_z", "--coarse", "nut",
                 "--images", "/no/such/folder"]) == 2
    err = capsys.readouterr().err
    assert "--images /no/such/folder: no such folder" in err and "caliper-cell tiers" not in err

    # a missing inventory names the command that creates one, and that command does
    new = tmp_path / "new_inventory"
    assert main(["enroll", "--inventory", str(new), "--list"]) == 2
    err = capsys.readouterr().err
    assert f"create one with `caliper-cell enroll --inventory {new} --sim CLASS,CLASS`" in err
    assert main(["enroll", "--inventory", str(new), "--sim", "nut_a", "--views", "2"]) == 0
    assert main(["enroll", "--inventory", str(new), "--list"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].split() == ["nut_a", "nut"]

    # a malformed manifest field is named
    manifest = json.loads((inventory / "manifest.json").read_text())
    for field, damage in (("fusion", lambda m: m.update(fusion="x")),
                          ("backbone.dim", lambda m: m["backbone"].pop("dim")),
                          ("embedding_dim", lambda m: m.update(embedding_dim="wide"))):
        broken = json.loads(json.dumps(manifest))
        damage(broken)
        (inventory / "manifest.json").write_text(json.dumps(broken))
        assert main(["enroll", "--inventory", str(inventory), "--list"]) == 2
        assert f"field {field!r} is malformed or missing" in capsys.readouterr().err


# ---------------------------------------------------------------- item 5: recognize and the scene folder
def test_recognize_reports_each_image_goes_on_and_scores_against_the_scene_truth(tmp_path, scene_dir, capsys):
    folder = shutil.copytree(scene_dir, tmp_path / "scene")
    shutil.copy(folder / "rgb" / "seed0000.png", folder / "rgb" / "a_no_depth.png")    # sorts first
    report = tmp_path / "report.json"
    assert main(["recognize", str(folder), "--out", str(tmp_path / "out"), "--report", str(report)]) == 1
    out, err = capsys.readouterr()
    assert "[1/2] a_no_depth.png: skipped: no depth image for" in err
    assert "[2/2] seed0000.png: screw_h, nut_a?" in out                 # the next image still recognised
    summary = json.loads(report.read_text())
    assert summary["images"] == 1
    assert [f["image"] for f in summary["failed"]] == [str(folder / "rgb" / "a_no_depth.png")]
    truth = summary["truth"]
    assert truth["confusion"] == {"nut_a": {"nut_a?": 1}, "screw_h": {"screw_h": 1}}
    assert [(r["class"], r["n"], r["correct"], r["not_sure"], r["wrong"], r["missed"], r["accuracy"])
            for r in truth["per_class"]] == [("nut_a", 1, 0, 1, 0, 0, 0.0), ("screw_h", 1, 1, 0, 0, 0, 1.0)]
    assert re.search(r"^screw_h\s+1\s+1\s+0\s+0\s+0\s+1\.00$", out, flags=re.M)
    assert "  nut_a        -> nut_a?: 1" in out
    assert f"1 of 2 images recognised, 1 skipped; annotated PNGs and JSON in {tmp_path / 'out'}/" in out


def test_a_scene_folder_feeds_enroll_and_recognize(tmp_path, inventory, capsys):
    """scene -> enroll --images -> recognize: screw_i taken out of the inventory, enrolled again
    from the one view a `scene` folder holds, then recognised and scored in that folder."""
    folder = tmp_path / "screw_i"
    assert main(["scene", "--parts", "screw_i", "--seed", "3", "--resolution", "640x360", "--out", str(folder)]) == 0
    coco = json.loads((folder / "annotations.json").read_text())
    [image] = coco["images"]
    assert (image["file_name"], image["depth_file"]) == ("rgb/seed0003.png", "depth/seed0003.png")
    assert [(c["name"], c["supercategory"], c["role"]) for c in coco["categories"]] == [("screw_i", "screw", "probe")]
    assert [a["attributes"]["instance"] for a in coco["annotations"]] == [0]
    assert main(["enroll", "--inventory", str(inventory), "--remove", "--name", "screw_i"]) == 0
    assert main(["enroll", "--inventory", str(inventory), "--name", "screw_i", "--coarse", "screw",
                 "--images", str(folder)]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("enrolled screw_i: 1 views")
    report = tmp_path / "report.json"
    assert main(["recognize", str(folder), "--inventory", str(inventory), "--out", str(tmp_path / "out"),
                 "--report", str(report)]) == 0
    assert json.loads(report.read_text())["truth"]["confusion"] == {"screw_i": {"screw_i": 1}}


# ---------------------------------------------------------------- item 6 and the tables: one sim run
class FakeVideo:
    """SceneRecorder's interface without rendering (the real one is cell/video.py's)."""

    def __init__(self, path):
        self.path, self.fps, self.frames = path, 15.0, 0

    def attach(self, world, runner, arm):
        self.frames += 10

    def close(self):
        self.path.write_bytes(b"")


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """The printed output and summary of `caliper-cell sim --parts nut_a --record V --report R`."""
    tmp = tmp_path_factory.mktemp("sim")
    video, report = tmp / "run.mp4", tmp / "summary.json"
    buffer = io.StringIO()                   # capsys is per test: one run serves two tests
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("cell.video.SceneRecorder", FakeVideo)
        with contextlib.redirect_stdout(buffer):
            rc = main(["sim", "--parts", "nut_a", "--record", str(video), "--report", str(report),
                       "--runs-dir", str(tmp / "runs")])
    return rc, buffer.getvalue(), json.loads(report.read_text()), video


def test_record_says_it_is_slower_shows_progress_and_where_the_video_went(recorded_run):
    rc, out, summary, video = recorded_run
    lines = out.splitlines()
    assert rc == 0
    assert lines[0].startswith("arm ur5e serial 20235500001; calibration ")
    assert lines[1] == (f"recording {video}: rendering the scene camera every 1/15 s of simulated motion makes the "
                        "run about 3x slower (a progress line follows each scene)")
    assert lines[2] == "scene 1/1 (seed 0): nut_a"
    [done] = [line for line in lines if line.startswith("scene 1/1 done in ")]
    assert done.endswith("(wall): identified 1/1, wrong 0, not sure 0, missed 0; 10 video frames so far")
    assert lines[-3:] == [f"run directory: {summary['run_dir']}", f"video: {video} (10 frames at 15 fps)",
                          f"report: {video.parent / 'summary.json'}"]


def test_tables_number_from_one_and_label_sim_and_wall_time(recorded_run):
    _, out, summary, _ = recorded_run
    lines = out.splitlines()
    header = next(k for k, line in enumerate(lines) if line.startswith("scene cycle"))
    assert lines[header].split()[-6:] == ["motion", "s", "(sim)", "compute", "s", "(wall)"]
    rows = [line.split() for line in lines[header + 1:header + 3]]
    assert [r[:2] for r in rows] == [["1", "1"], ["1", "2"]]                   # scene 1 of "scene 1/1"
    assert rows[0][2:5] == ["nut_a", "nut_a", "identified"] and rows[1][2] == "-"
    cycles = [json.loads(line) for line in (Path(summary["run_dir"]) / "cycles.jsonl").read_text().splitlines()]
    assert [(c["scene"], c["cycle"]) for c in cycles] == [(1, 1), (1, 2)]
    assert float(rows[0][-2]) == pytest.approx(cycles[0]["motion_time_s"], abs=0.005)
    assert float(rows[0][-1]) == pytest.approx(cycles[0]["compute_time_s"], abs=0.005)
    assert "cycle 1: identified nut_a" in out


# ---------------------------------------------------------------- item 8: the counts add up
class Doubled:
    """A recognizer that reports every part twice (a part split in two segments)."""

    def __init__(self, recognizer):
        self._recognizer = recognizer

    def recognize(self, frame):
        found = self._recognizer.recognize(frame)
        return found + found

    def __getattr__(self, name):
        return getattr(self._recognizer, name)


def test_a_part_seen_twice_not_sure_is_one_part_and_the_counts_add_up(tmp_path):
    """Two not-sure recognitions of the one part on the table were counted as two not-sure
    parts (not_sure 2 of parts_total 1: the merged report's `missed: -1`)."""
    config = replace(CellConfig(), min_posterior=1.0, second_look=False)       # nothing is ever sure
    scene = build_sim_scene(("nut_a",), 0, config)
    recognizer = Doubled(Recognizer.load(DEFAULT_INVENTORY))
    devices, _, _ = sim_devices(scene, config, recognizer, TRUE_T_FLANGE_CAM)
    summary = CellRunner(devices, config, RunRecorder(new_run_dir(tmp_path, "t")), log=lambda _m: None).run()
    assert [d["true_instance"] for d in summary["not_sure_parts"]] == [0, 0]      # two recognitions ...
    assert (summary["parts_total"], summary["identified"], summary["wrong"], summary["not_sure"],
            summary["missed"]) == (1, 0, 0, 1, 0)                                   # ... of one part
    merged = merge_summaries([summary, summary], tmp_path)
    assert (merged["parts_total"], merged["not_sure"], merged["missed"]) == (2, 2, 0)
    with pytest.raises(RuntimeError, match="part counts do not add up"):
        merge_summaries([dict(summary, not_sure=2)], tmp_path)
