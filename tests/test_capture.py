"""`caliper-cell capture` (cell/capture.py): live frames into the benchmark layout with proposed masks."""
from __future__ import annotations

import json

import numpy as np

from cell.cli import main
from perception.benchmark.dataset import ImageTier


def test_capture_sim_writes_frames_with_proposed_masks_and_appends(tmp_path, capsys):
    out = tmp_path / "captures"
    args = ["capture", "--sim", "--parts", "nut_a,screw_h", "--seed", "4", "--out", str(out), "--count", "2"]
    assert main(args + ["--report", str(tmp_path / "r.json")]) == 0
    assert "2 frame(s)" in capsys.readouterr().out
    tier = ImageTier(tmp_path, "captures")
    assert [r.rgb_path.name for r in tier.records] == ["cap0000.png", "cap0001.png"]
    for record in tier.records:
        frame = tier.frame(record)
        assert frame.rgb.shape == (720, 1280, 3) and frame.depth.dtype == np.float32 and frame.depth.max() > 0.5
        instances = tier.instances(record)
        # the two parts, each proposed once, named by the segmenter's coarse label for a person to rename
        assert sorted(i.cls for i in instances) == ["unlabelled_nut", "unlabelled_screw"]
        assert all(i.mask.sum() > 50 and i.attributes["proposed"] for i in instances)
        T = np.array(record.info["T_base_flange"])
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        assert record.info["at_home"] is True and len(record.info["q_rad"]) == 6
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["proposed_masks"] == 4
    # a second run appends, the first frames' files untouched
    first = (out / "rgb" / "cap0000.png").read_bytes()
    assert main(["capture", "--sim", "--parts", "nut_a", "--seed", "5", "--out", str(out)]) == 0
    tier = ImageTier(tmp_path, "captures")
    assert [r.rgb_path.name for r in tier.records] == ["cap0000.png", "cap0001.png", "cap0002.png"]
    assert [i.cls for i in tier.instances(tier.records[2])] == ["unlabelled_nut"]
    assert (out / "rgb" / "cap0000.png").read_bytes() == first
    assert not (out / "run").exists()


def test_capture_refuses_sim_options_without_sim(tmp_path, capsys):
    assert main(["capture", "--parts", "nut_a", "--out", str(tmp_path / "x")]) == 2
    assert "--parts and --seed go with --sim" in capsys.readouterr().err
    assert main(["capture", "--out", str(tmp_path / "x")]) == 2
    assert "needs --config" in capsys.readouterr().err
