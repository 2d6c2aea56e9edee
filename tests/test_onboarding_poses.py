"""Onboarding shows every stable pose: the TV1 turntable and the RENDER360 reconstruction views."""
import numpy as np
import pytest

from sim.parts import get_part, stable_poses
from sim.rigs import PLATFORM_CENTRE, PLATFORM_HEIGHT_M, build_turntable
from sim.tiers.views import reconstruction_views


@pytest.mark.parametrize("cls", ["gear_a", "nut_e", "screw_b"])
def test_turntable_splits_its_frames_evenly_over_the_stable_poses(cls):
    poses = stable_poses(get_part(cls))
    rig = build_turntable(cls, np.random.default_rng(0), resolution=(320, 180), noise=None)
    frames = list(rig.frames(n_frames=8, revolutions=2.0))
    per_pose = 8 // len(poses)
    assert [f.meta["stable_pose"] for f in frames] == [k // per_pose for k in range(8)]
    assert [f.meta["stable_pose_label"] for f in frames] == [poses[k // per_pose].label for k in range(8)]
    top = PLATFORM_CENTRE[2] + PLATFORM_HEIGHT_M
    for k, f in enumerate(frames):
        T = f.meta["T_world_part"]
        pose = poses[f.meta["stable_pose"]]
        # lying in that pose on the platform: the pose's rotation up to the platform's turn, at its height
        np.testing.assert_allclose(T[2, :3], pose.R_world_part[2], atol=1e-9)
        assert T[2, 3] - top == pytest.approx(pose.height, abs=1e-9)
        assert np.isclose(f.meta["turntable_angle_rad"], 2 * np.pi * 2.0 * k / 8)   # the platform turns on
        assert (f.meta["instance_ids"] == 0).sum() > 20
    if len(poses) == 2:   # the part is turned over halfway: its axis flips
        assert frames[0].meta["T_world_part"][2, 2] > 0.99 and frames[-1].meta["T_world_part"][2, 2] < -0.99
        assert not np.array_equal(frames[0].rgb, frames[per_pose].rgb)


def test_turntable_refuses_a_pose_it_does_not_have():
    rig = build_turntable("screw_a", np.random.default_rng(0), resolution=(320, 180), noise=None)
    with pytest.raises(ValueError, match=r"pose must be in \[0, 1\)"):
        rig.set_angle(0.0, pose=1)


def test_reconstruction_views_cover_each_stable_pose():
    views = list(reconstruction_views("gear_b", (40.0,), 3, 64))
    assert [v[0]["stable_pose"] for v in views] == [0, 0, 0, 1, 1, 1]
    assert [v[0]["stable_pose_label"] for v in views] == ["hub_up"] * 3 + ["hub_down"] * 3
    assert [v[0]["azimuth_deg"] for v in views] == pytest.approx([0.0, 120.0, 240.0] * 2)
    for info, rgb, mask in views:
        assert mask.sum() > 0.2 * mask.size                      # the part fills the view
    for k in range(3):                                           # same camera, the other face
        assert np.abs(views[k][1].astype(int) - views[k + 3][1].astype(int)).mean() > 1.0
