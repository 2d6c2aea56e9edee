"""Shared test setup: headless MuJoCo rendering when no display is present."""
import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import pytest


@pytest.fixture(scope="session")
def tiny_tier_config():
    """A tiny benchmark: 3 training classes + the 2 probes, every tier, a few images each."""
    from sim.tiers.config import TierConfig

    return TierConfig.quick_config(seed=3).with_(
        training=("gear_a", "screw_a", "screw_c"), tv1_frames=8, render_elevations_deg=(40.0,), render_azimuths=6,
        render_size_px=64, rli_images=3, bv_videos=1, bv_frames_per_video=1, si_per_probe=3,
        test_composition=((1, 2), (3, 2)), test_per_probe=2)


@pytest.fixture(scope="session")
def tiny_tiers(tmp_path_factory, tiny_tier_config):
    """(root, manifest) of the tiny benchmark, rendered once per test session."""
    from sim.tiers.generate import generate_tiers

    root = tmp_path_factory.mktemp("bench") / "tiers"
    return root, generate_tiers(root, tiny_tier_config, progress=False)


@pytest.fixture(scope="session")
def tiny_inventory(tmp_path_factory, tiny_tiers):
    """An inventory (K=3, quick head) built from the tiny benchmark as `caliper-cell onboard` does."""
    from perception.benchmark.run import build_inventory

    work = tmp_path_factory.mktemp("tiny_inventory")
    return build_inventory(tiny_tiers[0], work / "work", work / "inventory", k=3, quick=True, progress=False)
