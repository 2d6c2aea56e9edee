"""The lone-part benchmark (bench/bench_lone_parts.py): outcomes, its small-scale mode, and the
tune scene whose screw_i the touching-part split used to cut in two."""
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import bench_lone_parts  # noqa: E402
import seeds  # noqa: E402


def test_outcome_names_what_happened_to_the_one_part():
    assert bench_lone_parts.outcome("screw_i", ["screw_i"]) == "whole"
    assert bench_lone_parts.outcome("screw_i", ["screw_c"]) == "wrong class"
    assert bench_lone_parts.outcome("screw_i", ["screw_c", "screw_f"]) == "split"
    assert bench_lone_parts.outcome("screw_i", ["screw_i", "screw_i"]) == "split"
    assert bench_lone_parts.outcome("screw_i", []) == "missed"


def test_lone_part_seeds_are_in_no_other_set():
    others = set()
    for name in dir(seeds):
        if name.endswith("_SEEDS") and name != "TUNE_LONE_PART_SEEDS" and "TEST_TIER" not in name:
            others |= set(getattr(seeds, name))
    assert len(seeds.TUNE_LONE_PART_SEEDS) >= 40 and not set(seeds.TUNE_LONE_PART_SEEDS) & others


def test_quick_run_scores_every_scene(tmp_path, capsys):
    out = tmp_path / "lone.json"
    assert bench_lone_parts.main(["--quick", "--no-progress", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert len(d["scenes"]) == 4 and {s["seed"] for s in d["scenes"]} == set(seeds.TUNE_LONE_PART_SEEDS[:2])
    assert all(s["outcome"] in bench_lone_parts.OUTCOMES for s in d["scenes"])
    assert "| all | 4 |" in capsys.readouterr().out


def test_a_screw_cracked_by_its_heads_shadow_is_one_part():
    # tune seed 1118: the head's stereo shadow crossed the shaft, and the neck erosion cut the
    # screw into a "screw_c" and a "screw_f" (perception/split_touching.py, _shadow_cracks)
    from cell.artifacts import load_recognizer
    from cell.config import CellConfig

    config = CellConfig()
    scene = bench_lone_parts.lone_part_scene("screw_i", 1118, config, load_recognizer(config.inventory_dir), "stable")
    assert scene["outcome"] == "whole", scene["recognitions"]


def test_unknown_class_is_refused_with_the_inventory_s_classes(capsys):
    with pytest.raises(SystemExit) as e:
        bench_lone_parts.main(["--classes", "screw_z", "--no-progress"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "screw_z not in the inventory" in err and "screw_i" in err
