"""End-to-end recognition scoring (perception.benchmark.endtoend) on the tiny rendered tier and on
hand-built cases: matching by mask IoU, missed = wrong, false detections do not count."""
import json

import numpy as np
import pytest

from perception.benchmark import layout as L
from perception.benchmark.dataset import BenchmarkDataset, ImageTier
from perception.benchmark.endtoend import (InstanceRecord, match_by_iou, open_test_tier, score_endtoend,
                                           summarise)
from perception.benchmark.metrics import mask_iou_matrix
from perception.benchmark.pipeline import Pipeline, PipelineConfig
from perception.frames import Detection, Intrinsics
from perception.recognizer import Recognizer


class MaskSegmenter:
    """A segmenter that returns given masks per image id (frame.meta["image_id"])."""

    name = "given-masks"

    def __init__(self, masks_by_image: dict[int, list[np.ndarray]]) -> None:
        self.masks_by_image = masks_by_image

    def segment(self, frame):
        out = []
        for m in self.masks_by_image.get(frame.meta["image_id"], []):
            ys, xs = np.nonzero(m)
            out.append(Detection(np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float), m, "screw", 0.9))
        return out


def rect(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


@pytest.fixture(scope="module")
def test_tier(tiny_tiers):
    return BenchmarkDataset(tiny_tiers[0]).tier("Test")


def gt_masks(tier: ImageTier) -> dict[int, list[np.ndarray]]:
    return {rec.image_id: [i.mask for i in tier.instances(rec)] for rec in tier.records}


@pytest.fixture(scope="module")
def on_gt(test_tier, tiny_inventory):
    """The tiny inventory scored with a segmenter that returns the ground-truth masks."""
    rec = Recognizer.load(tiny_inventory.root, segmenter=MaskSegmenter(gt_masks(test_tier)))
    return score_endtoend(rec, test_tier, progress=False)


# ---------------------------------------------------------------- matching and scoring, by hand
def test_match_by_iou_is_one_to_one_greedy_by_iou_with_an_inclusive_threshold():
    ious = np.array([[0.50, 0.80, 0.00],     # instance 0: best is recognition 1
                     [0.00, 0.90, 0.49],     # instance 1: takes recognition 1 first (0.90 > 0.80); 0.49 < thr
                     [0.00, 0.00, 0.00]])    # instance 2: nothing overlaps
    assert match_by_iou(ious) == {1: (1, 0.90), 0: (0, 0.50)}
    assert match_by_iou(ious, thr=0.51) == {1: (1, 0.90)}
    assert match_by_iou(np.zeros((2, 0))) == {}
    with pytest.raises(ValueError, match="2-D"):
        match_by_iou(np.zeros(3))


def test_touching_masks_match_the_instance_each_recognition_covers():
    h, w = 60, 120
    left, right = rect(h, w, 10, 50, 10, 60), rect(h, w, 10, 50, 60, 110)     # share the column edge x = 60
    over_left = rect(h, w, 10, 50, 10, 66)      # all of left + 6 columns of right
    rest_right = rect(h, w, 10, 50, 66, 110)    # the rest of right
    ious = mask_iou_matrix([rest_right, over_left], [left, right]).T
    assert match_by_iou(ious) == {0: (1, pytest.approx(50 / 56)), 1: (0, pytest.approx(44 / 50))}


def test_summary_equals_a_hand_computed_case():
    def r(img, cls, pred, gt_pred):
        return InstanceRecord(img, f"{img:06d}.png", len(recs), cls, pred, 0.0 if pred is None else 0.8,
                              None if pred is None else True, None if pred is None else 0.1, None, None, gt_pred)
    recs: list[InstanceRecord] = []
    for args in ((0, "gear_a", "gear_a", "gear_a"), (0, "screw_h", "screw_i", "screw_h"), (0, "screw_i", None, "screw_i"),
                 (1, "gear_a", "gear_a", "gear_a"), (1, "gear_a", None, "gear_a"), (1, "screw_h", "screw_h", "screw_i")):
        recs.append(r(*args))
    s = summarise(recs, probes=("screw_h", "screw_i"))
    assert (s["n_instances"], s["n_matched"]) == (6, 4)
    assert s["overall"] == pytest.approx(3 / 6) and s["gt_mask_overall"] == pytest.approx(5 / 6)
    assert s["localisation_recall"] == pytest.approx(4 / 6)
    assert [(row["class"], row["n"], row["accuracy"], row["gt_mask_accuracy"], row["missed"], row["top_confusion"])
            for row in s["per_class"]] == [("screw_i", 1, 0.0, 1.0, 1, ["missed", 1]),
                                           ("screw_h", 2, 0.5, 0.5, 0, ["screw_i", 1]),
                                           ("gear_a", 3, pytest.approx(2 / 3), 1.0, 1, ["missed", 1])]
    assert s["confusion"] == {"gear_a": {"gear_a": 2, "missed": 1}, "screw_h": {"screw_h": 1, "screw_i": 1},
                              "screw_i": {"missed": 1}}
    u2 = s["unseen2"]
    assert (u2["n"], u2["accuracy"], u2["gt_mask_accuracy"], u2["localisation_recall"]) == (
        3, pytest.approx(1 / 3), pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert u2["confusion"] == {"screw_h": {"screw_h": 1, "screw_i": 1}, "screw_i": {"missed": 1}}


# ---------------------------------------------------------------- a hand-built tier with touching parts
def write_touching_tier(root):
    """One 120 x 200 image: two touching boxes (gear_a left, screw_a right) on a table at 0.5 m."""
    h, w = 120, 200
    rgb = np.full((h, w, 3), 200, np.uint8)
    depth = np.full((h, w), 0.5, np.float32)
    left, right = rect(h, w, 30, 90, 40, 100), rect(h, w, 30, 90, 100, 160)
    rgb[left], rgb[right] = (200, 60, 40), (60, 60, 200)
    depth[left | right] = 0.47
    tier = root / "Test"
    L.write_rgb(tier / "rgb" / "000000.png", rgb)
    L.write_depth(tier / "depth" / "000000.png", depth)
    L.write_intrinsics(tier / "intrinsics.json", Intrinsics(180.0, 180.0, w / 2, h / 2, w, h))
    L.write_json(tier / "annotations.json", {
        "images": [{"id": 7, "file_name": "rgb/000000.png", "depth_file": "depth/000000.png", "width": w, "height": h}],
        "annotations": [L.coco_annotation(1, 7, 1, left), L.coco_annotation(2, 7, 2, right)],
        "categories": [{"id": 1, "name": "gear_a", "supercategory": "gear", "role": "training"},
                       {"id": 2, "name": "screw_a", "supercategory": "screw", "role": "probe"}]})
    return left, right


def test_touching_parts_each_take_their_own_recognition(tmp_path, tiny_inventory):
    left, right = write_touching_tier(tmp_path)
    over_left = rect(*left.shape, 30, 90, 40, 106)       # left + 6 columns of right
    rest_right = rect(*left.shape, 30, 90, 106, 160)
    rec = Recognizer.load(tiny_inventory.root, segmenter=MaskSegmenter({7: [rest_right, over_left]}))
    res = score_endtoend(rec, tmp_path, progress=False)     # the root: Test/ is found below it
    by_ann = {r.ann_id: r for r in res.records}
    assert by_ann[1].iou == pytest.approx(60 / 66) and by_ann[2].iou == pytest.approx(54 / 60)
    tier = open_test_tier(tmp_path / "Test")                 # or the Test folder itself
    out = rec.recognize(tier.frame(tier.records[0]))
    assert by_ann[1].predicted == out[1].fine_class and by_ann[2].predicted == out[0].fine_class
    assert res.probes == ("screw_a",) and res.summary()["unseen2"]["n"] == 1
    assert res.n_unmatched == 0 and res.summary()["localisation_recall"] == 1.0


def test_a_folder_without_a_test_tier_is_refused_with_the_fix(tmp_path):
    (tmp_path / "Test" / "rgb").mkdir(parents=True)
    with pytest.raises(L.LayoutError, match="unfinished.*caliper-cell tiers"):
        open_test_tier(tmp_path)


# ---------------------------------------------------------------- the rendered tiny tier
def test_given_ground_truth_masks_end_to_end_equals_gt_mask_accuracy(on_gt, tiny_tier_config):
    res = on_gt
    s = res.summary()
    assert s["n_instances"] == tiny_tier_config.n_test_instances and s["localisation_recall"] == 1.0
    assert all(r.iou == 1.0 and r.predicted == r.gt_predicted for r in res.records)
    assert s["overall"] == s["gt_mask_overall"]
    assert res.probes == ("screw_h", "screw_i")


def test_missed_instances_count_wrong_and_false_detections_do_not_count(test_tier, tiny_inventory, on_gt):
    reference = {r.ann_id: r for r in on_gt.records}
    kept, spurious = {}, rect(*test_tier.records[0].intrinsics.shape, 0, 24, 0, 24)
    for rec in test_tier.records:
        inst = test_tier.instances(rec)
        assert not any((i.mask & spurious).any() for i in inst)     # the corner square overlaps no part
        kept[rec.image_id] = [i.mask for i in inst[::2]] + [spurious]
    res = score_endtoend(Recognizer.load(tiny_inventory.root, segmenter=MaskSegmenter(kept)), test_tier,
                         progress=False)
    n_dropped = sum(len(test_tier.instances(r)[1::2]) for r in test_tier.records)
    assert n_dropped > 0 and res.n_unmatched == len(test_tier)
    assert sum(r.predicted is None for r in res.records) == n_dropped
    n_right = sum(reference[r.ann_id].correct for r in res.records if r.predicted is not None)
    s = res.summary()
    assert s["overall"] == pytest.approx(n_right / len(res.records))
    assert s["localisation_recall"] == pytest.approx(1 - n_dropped / len(res.records))
    assert sum(row["missed"] for row in s["per_class"]) == n_dropped


def test_a_segmenter_that_finds_nothing_scores_zero(test_tier, tiny_inventory, on_gt):
    rec = Recognizer.load(tiny_inventory.root, segmenter=MaskSegmenter({}))
    s = score_endtoend(rec, test_tier, progress=False).summary()
    assert s["overall"] == 0.0 and s["localisation_recall"] == 0.0 and s["n_recognitions"] == 0
    assert s["unseen2"]["accuracy"] == 0.0
    assert s["gt_mask_overall"] == on_gt.summary()["gt_mask_overall"]     # the GT-mask pass does not segment
    assert all(row["top_confusion"] == ["missed", row["n"]] for row in s["per_class"])


def test_depth_segmenter_recall_agrees_with_the_benchmark_detection_stage(tiny_tiers, test_tier, tiny_inventory,
                                                                          tmp_path):
    s = score_endtoend(Recognizer.load(tiny_inventory.root), test_tier, progress=False).summary()
    det = Pipeline(BenchmarkDataset(tiny_tiers[0]), tmp_path, PipelineConfig(), progress=False).detections()
    assert s["n_matched"] == det["n_matched"] and s["n_instances"] == det["n_gt"]
    assert s["n_recognitions"] == det["n_det"]


def test_cli_scores_an_inventory_end_to_end_and_writes_the_report(tiny_tiers, tiny_inventory, tmp_path, capsys):
    from cell.cli import main

    report = tmp_path / "e2e.json"
    assert main(["eval", "--endtoend-only", "--tiers", str(tiny_tiers[0]), "--inventory", str(tiny_inventory.root),
                 "--report", str(report), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    js = json.loads(report.read_text())
    worst = js["endtoend"]["per_class"][0]
    assert js["summary"]["endtoend_min_class_name_k10"] == worst["class"]
    assert js["summary"]["endtoend_support_k"] == 3 and len(js["records"]) == js["endtoend"]["n_instances"]
    assert f"| {worst['class']} | {worst['n']} |" in capsys.readouterr().out
    assert (tmp_path / "out" / "endtoend.md").read_text().count("\n|") == len(js["endtoend"]["per_class"]) + 2
    with pytest.raises(SystemExit, match="is not a Test tier"):
        main(["eval", "--endtoend-only", "--tiers", str(tmp_path), "--no-progress"])
    with pytest.raises(SystemExit, match="--inventory goes with --endtoend-only"):
        main(["eval", "--inventory", str(tiny_inventory.root), "--tiers", str(tiny_tiers[0])])
