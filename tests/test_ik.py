"""Closed-form UR IK: round trips, branch choice near q_near, and the Unreachable reasons."""
import dataclasses

import numpy as np
import pytest

from motion import ArmModel, Unreachable
from motion.arm_spec import available_arms
from motion.transforms import make_T, rot_y, rotation_angle_between


def _reachable_poses(model, rng, n):
    """Flange poses from random in-limit q away from the (refused) wrist singularity."""
    s = model.spec
    qs = rng.uniform(s.q_min, s.q_max, size=(4 * n, 6))
    qs = qs[np.abs(np.sin(qs[:, 4])) >= model.wrist_singularity_tol][:n]
    return qs, [model.fk(q) for q in qs]


def test_ik_round_trip_2000_random_poses():
    model = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0.0, 0.0, 0.12]))
    rng = np.random.default_rng(4)
    s = model.spec
    qs, _ = _reachable_poses(model, rng, 2000)
    solved = 0
    for q in qs:
        T_base_tcp = model.fk_tcp(q)
        q_near = rng.uniform(s.q_min, s.q_max)
        try:
            q_sol = model.ik_tcp(T_base_tcp, q_near)
        except Unreachable:
            continue
        T = model.fk_tcp(q_sol)
        assert np.linalg.norm(T[:3, 3] - T_base_tcp[:3, 3]) <= 0.05e-3
        assert np.degrees(rotation_angle_between(T[:3, :3], T_base_tcp[:3, :3])) <= 0.005
        assert s.within_limits(q_sol)
        solved += 1
    assert solved >= 0.999 * len(qs)


@pytest.mark.parametrize("name", available_arms())
def test_ik_all_branches_reproduce_the_pose(name):
    model = ArmModel.from_name(name)
    rng = np.random.default_rng(5)
    qs, poses = _reachable_poses(model, rng, 100)
    for q, T in zip(qs, poses):
        branches = model.ik_all(T)
        assert 1 <= len(branches) <= 8
        wrapped = -((-q + np.pi) % (2 * np.pi) - np.pi)
        # The generating joint vector is one of the branches (up to 2 pi).
        assert min(np.abs(np.angle(np.exp(1j * (b.q - wrapped)))).max() for b in branches) < 1e-6
        for b in branches:
            np.testing.assert_allclose(model.fk(b.q), T, atol=1e-9)


def test_ik_returns_the_branch_closest_to_q_near():
    model = ArmModel.from_name("ur5e")
    q = np.array([0.3, -1.4, 1.6, -1.8, -1.57, 0.2])
    T = model.fk(q)
    np.testing.assert_allclose(model.ik(T, q + 0.05), q, atol=1e-9)
    # Near a 2 pi-shifted copy of joint 1 and joint 6, the shifted copy comes back.
    q_shift = q + np.array([-2 * np.pi, 0, 0, 0, 0, -2 * np.pi])
    np.testing.assert_allclose(model.ik(T, q_shift), q_shift, atol=1e-9)
    # Every branch that the limits admit costs at least as much as the answer.
    q_near = np.array([0.0, -2.0, -1.0, 0.5, 1.5, 0.0])
    q_sol = model.ik(T, q_near)
    for b in model.ik_all(T):
        assert np.sum((q_sol - q_near) ** 2) <= np.sum((b.q - q_near) ** 2) + 1e-9


def test_unreachable_out_of_reach():
    model = ArmModel.from_name("ur5e")
    with pytest.raises(Unreachable) as err:
        model.ik(make_T(p=[1.5, 0.0, 0.3]), np.zeros(6))
    assert err.value.reason == "out of reach"
    # Inside the cylinder around the base axis that the shoulder offset d4 cannot reach.
    with pytest.raises(Unreachable) as err:
        model.ik(make_T(p=[0.0, 0.0, 0.5]), np.zeros(6))
    assert err.value.reason == "out of reach"


def test_unreachable_wrist_singularity():
    base = ArmModel.from_name("ur5e")
    q = np.array([0.2, -1.2, 1.0, -0.5, 0.0, 0.3])  # q5 = 0: axes 4 and 6 aligned
    T = base.fk(q)
    # With full limits the other shoulder branch reaches the pose away from the singularity.
    assert not np.isclose(np.sin(base.ik(T, q)[4]), 0.0, atol=1e-3)
    # Limit joint 1 so that only the singular shoulder branch is admissible.
    q_min, q_max = base.spec.q_min.copy(), base.spec.q_max.copy()
    q_min[0], q_max[0] = q[0] - 0.3, q[0] + 0.3
    model = ArmModel(dataclasses.replace(base.spec, q_min=q_min, q_max=q_max))
    assert any(b.singular for b in model.ik_all(T))
    with pytest.raises(Unreachable) as err:
        model.ik(T, q)
    assert err.value.reason == "wrist singularity"
    # Just outside the tolerance it solves, on the near branch.
    q[4] = 1e-2
    np.testing.assert_allclose(model.ik(model.fk(q), q), q, atol=1e-8)


def test_unreachable_joint_limits():
    base = ArmModel.from_name("ur5e")
    spec = dataclasses.replace(base.spec, q_min=np.full(6, -0.5), q_max=np.full(6, 0.5))
    narrow = ArmModel(spec)
    q = np.array([2.0, -1.2, 1.0, -1.5, -1.5, 0.3])  # far outside +-0.5 rad, reachable otherwise
    T = base.fk(q)
    with pytest.raises(Unreachable) as err:
        narrow.ik(T, np.zeros(6))
    assert err.value.reason == "joint limits"
    assert "joint limits" in str(err.value)


def test_ik_refuses_malformed_poses():
    model = ArmModel.from_name("ur5e")
    with pytest.raises(ValueError, match="4x4"):
        model.ik(np.eye(3), np.zeros(6))
    with pytest.raises(ValueError, match="orthonormal"):
        model.ik(make_T(rot_y(0.2) * 1.1, [0.4, 0.1, 0.3]), np.zeros(6))



def test_ik_on_a_factory_calibrated_row():
    """A real robot's row is off the published one by ~0.4 mm / 0.4 mrad (theta offsets too);
    the closed form runs on the nominal structure and Newton steps land on the exact model."""
    nominal = ArmModel.from_name("ur5e").spec
    rng = np.random.default_rng(8)
    spec = dataclasses.replace(
        nominal,
        d=nominal.d + np.where(nominal.d != 0, rng.normal(0, 4e-4, 6), 0.0),
        a=nominal.a + np.where(nominal.a != 0, rng.normal(0, 4e-4, 6), 0.0),
        alpha=nominal.alpha + rng.normal(0, 4e-4, 6),
        theta_offset=rng.normal(0, 4e-4, 6))
    model = ArmModel(spec)
    qs, poses = _reachable_poses(model, rng, 300)
    solved = 0
    for q, T in zip(qs, poses):
        try:
            q_sol = model.ik(T, q + 0.01)
        except Unreachable:
            continue
        np.testing.assert_allclose(model.fk(q_sol), T, atol=1e-9)
        np.testing.assert_allclose(q_sol, q, atol=1e-6)  # the branch near q_near
        solved += 1
    assert solved >= 0.99 * len(qs)


def test_non_ur_structure_is_refused():
    spec = dataclasses.replace(ArmModel.from_name("ur5e").spec,
                               alpha=np.radians([90.0, 0, 90, 90, -90, 0]))
    with pytest.raises(ValueError, match="UR DH structure"):
        ArmModel(spec)
