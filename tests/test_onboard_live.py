"""`caliper-cell onboard --live` (cell/onboard_live.py): an inventory from nothing, taught on the
simulated cell, head trained on those captures and rendered views, fusion on held-out views only.
Two classes and tiny view sets keep it to seconds."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cell.commands.teach import teach_in_sim
from cell.onboard_live import LiveClass, LiveOnboardParams, onboard_live, read_class_views
from cell.teach import TeachParams
from cell.selection import POSTERIOR_TAU
from perception import Recognizer
from perception.errors import InventoryError
from perception.fusion import appearance_scores, calibrate, size_log_posteriors
from perception.geometry import measure

CLASSES = (LiveClass("nut_a", "nut", "nut_a"), LiveClass("screw_h", "screw", "screw_h"))
PARAMS = LiveOnboardParams(teach=TeachParams(azimuths=4, elevations_deg=(80.0,), min_views_per_face=3, min_views=3,
                                             max_faces=1),
                           holdout_every=3, k=3, rendered_elevations_deg=(45.0,), rendered_azimuths=4,
                           rendered_size_px=64, rendered_per_class=4, episodes=20)


def sim_teach(calls: list):
    def teach(cls, recognizer, captures):
        calls.append(cls.name)
        return teach_in_sim(cls.model, cls.name, cls.coarse, recognizer, captures, PARAMS.teach, on_view=lambda c: None)
    return teach


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    calls: list = []
    inv, summary = onboard_live(CLASSES, root / "inventory", root / "work", sim_teach(calls), PARAMS,
                                log=lambda m: None, progress=False)
    return root, inv, summary, calls


def test_onboard_live_builds_an_inventory_from_nothing(built):
    root, inv, summary, calls = built
    assert calls == ["nut_a", "screw_h"]
    assert inv.class_names == ["nut_a", "screw_h"] and inv.manifest["head"] is not None
    for name in inv.class_names:
        sources = set(inv.bank(name).sources)
        assert sources == {"rendered", "real"}                       # model views and captured views
        assert inv.size_profile(name) is not None
    # the teach stage's raw inventory (no head) stays in the work folder
    raw = json.loads((root / "work" / "raw_inventory" / "manifest.json").read_text())
    assert raw["head"] is None and [c["name"] for c in raw["classes"]] == ["nut_a", "screw_h"]
    rec = Recognizer.load(root / "inventory")
    assert rec.fusion.theta == summary["fusion"]["theta"]
    assert summary["fusion"]["n_held_out"] == sum(c["n_held_out"] for c in summary["classes"].values())


def test_fusion_is_calibrated_on_views_no_support_pool_holds(built):
    root, inv, summary, _ = built
    rec = Recognizer.load(root / "inventory")
    held_all, sizes, labels = [], [], []
    for k, cls in enumerate(CLASSES):
        views = read_class_views(root / "work" / "captures" / cls.name, cls, PARAMS.holdout_every)
        assert len(views.support) >= 2 and len(views.held_out) >= 2      # home view + every 3rd view
        bank = inv.bank(cls.name).embeddings[inv.bank(cls.name).sources == "real"]
        held = np.concatenate([rec.embedder.embed_masks(f.rgb, [m]) for f, m in views.held_out])
        support = np.concatenate([rec.embedder.embed_masks(f.rgb, [m]) for f, m in views.support])
        # each support view is in the bank; no held-out view is
        assert np.all((support @ bank.T).max(axis=1) > 0.9999)
        assert np.all((held @ bank.T).max(axis=1) < 0.9999)
        assert summary["classes"][cls.name]["n_held_out"] == len(views.held_out)
        held_all.append(held)
        sizes += [(ms.major_m or np.nan, ms.minor_m or np.nan, float(ms.reliable))
                  for ms in (measure(f.depth, m, f.intrinsics) for f, m in views.held_out)]
        labels += [k] * len(views.held_out)
    # the fusion is the one whose posterior (the cell's sure gate) fits these views best, not argmax accuracy
    cal = calibrate(appearance_scores(np.concatenate(held_all), rec.pools), size_log_posteriors(np.array(sizes), rec.profiles),
                    np.array(labels), objective="log_posterior", tau=POSTERIOR_TAU)
    assert (rec.fusion.theta, rec.fusion.lam) == (cal.params.theta, cal.params.lam)
    assert summary["fusion"]["objective"].startswith("mean log posterior")


def test_a_second_run_goes_on_from_the_classes_already_taught(built, tmp_path):
    root, _, _, _ = built
    calls: list = []
    inv, summary = onboard_live(CLASSES, tmp_path / "again", root / "work", sim_teach(calls), PARAMS,
                                log=lambda m: None, progress=False)
    assert calls == [] and inv.class_names == ["nut_a", "screw_h"]
    assert summary["classes"]["nut_a"]["teach"] == "earlier run"
    with pytest.raises(InventoryError, match="not empty"):
        onboard_live(CLASSES, tmp_path / "again", root / "work", sim_teach(calls), PARAMS, log=lambda m: None,
                     progress=False)
