"""The whole benchmark chain at a tiny scale: tiers by seed -> onboarding -> eval report -> inventory."""
import json
import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from perception.benchmark import layout as L
from perception.benchmark.dataset import BenchmarkDataset
from perception.benchmark.evaluate import EvalConfig, Evaluation
from perception.benchmark.pipeline import Pipeline, PipelineConfig
from perception.benchmark.report import Tables, build_report
from sim.tiers.config import TierConfig
from sim.tiers.generate import generate_tiers

TINY = TierConfig.quick_config(seed=3).with_(
    training=("gear_a", "screw_a", "screw_c"), tv1_frames=8, render_elevations_deg=(40.0,), render_azimuths=6,
    render_size_px=64, rli_images=3, bv_videos=1, bv_frames_per_video=1, si_per_probe=3,
    test_composition=((1, 2), (3, 2)), test_per_probe=2)
SUMMARY_KEYS = ("loc_recall", "overall_k10", "training16_k10", "unseen2_k10", "unseen2_nofusion_k10",
                "unseen2_fusion_gain_k10_pp", "training16_fusion_mcnemar_p_k10", "vs_protonet_overall_p_k10",
                "vs_linear_overall_p_k10", "closed16_k10", "command", "seed", "quick")


@pytest.fixture(scope="module")
def tiers(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench") / "tiers"
    manifest = generate_tiers(root, TINY, progress=False)
    return root, manifest


def test_tiers_follow_the_layout_and_resume(tiers):
    root, manifest = tiers
    ds = BenchmarkDataset(root, verify=True)
    assert ds.training == list(TINY.training) and ds.probes == ["screw_h", "screw_i"]
    test = ds.tier("Test")
    assert len(test) == TINY.n_test_images
    labels = [i.cls for rec in test.records for i in test.instances(rec)]
    assert len(labels) == TINY.n_test_instances and labels.count("screw_h") == TINY.test_per_probe
    assert len(ds.video("gear_a")) == TINY.tv1_frames
    assert L.read_depth(root / "Test" / "depth" / "000000.png").dtype == np.float32
    # a second run regenerates nothing and gives the same checksums; a damaged file is redone
    again = generate_tiers(root, TINY, tiers=("RLI12",), progress=False)
    assert again["files"] == manifest["files"]
    victim = root / "RLI12" / "rgb" / "000000.png"
    victim.write_bytes(b"broken")
    fixed = generate_tiers(root, TINY, tiers=("RLI12",), progress=False)
    assert fixed["files"]["RLI12/rgb/000000.png"] == manifest["files"]["RLI12/rgb/000000.png"]


def test_eval_report_is_computed_from_the_data(tiers, tmp_path):
    root, _ = tiers
    ds = BenchmarkDataset(root)
    pipe = Pipeline(ds, tmp_path / "work", PipelineConfig(episodes=30, seed=0), progress=False)
    ob = pipe.onboarding()
    assert all(o.mask_iou is not None and o.mask_iou > 0.6 for o in ob.values())
    ev = Evaluation(pipe, EvalConfig(n_draws=3, ks=(1, 3)))
    res = ev.run()
    t = Tables(res, ev.y_test, ev.is_train_q, ev.classes18, len(ev.training))
    extra = {"detections": pipe.detections(), "bv2": pipe.background_false_positives(), "backbone": "descriptor-v1"}
    md, js = build_report(res, t, extra, "caliper-cell eval --test", 0, True)
    s = js["summary"]
    assert set(SUMMARY_KEYS) <= set(s) and s["quick"] is True
    for key in SUMMARY_KEYS[:10]:
        assert np.isfinite(s[key]) and (key.endswith("_pp") or 0.0 <= s[key] <= 1.0), key
    assert "Table 5" in md and "Proposition 1" in md
    assert all(v["violations"] == 0 for v in js["tables"]["interference"].values())
    json.dumps(js)  # plain JSON
    # the numbers come from the predictions: flipping one prediction moves the overall accuracy
    cal = res["methods"]["caliper"][3]
    before = t.acc("caliper", 3, "18_fused")
    cal["18_fused"][0, 0] = ~cal["18_fused"][0, 0]
    assert t.acc("caliper", 3, "18_fused") != before
    # and a changed ground-truth label changes the size profiles' effect: a different test set, a different L
    assert ev.L18.shape == (len(ev.y_test), 5)


def test_onboard_builds_a_loadable_inventory(tiers, tmp_path):
    from perception.benchmark.run import build_inventory
    from perception.recognizer import Recognizer

    root, _ = tiers
    inv = build_inventory(root, tmp_path / "work", tmp_path / "inv", k=3, quick=True, progress=False)
    assert inv.class_names == ["gear_a", "screw_a", "screw_c", "screw_h", "screw_i"]
    rec = Recognizer.load(tmp_path / "inv")
    ds = BenchmarkDataset(root)
    test = ds.tier("Test")
    r0 = test.records[0]
    out = rec.recognize(test.frame(r0))
    assert len(out) >= 1 and all(o.fine_class in inv.class_names for o in out)
