"""FK and Jacobian of the Pinocchio arm model against an independent textbook DH product."""
import numpy as np
import pytest

import motion
from motion import ArmModel
from motion.arm_spec import available_arms, load_arm_spec
from motion.transforms import make_T, rot_x


def textbook_dh(d, a, alpha, q):
    """Standard DH written out independently: T_{i-1,i} = Rz(q) Tz(d) Tx(a) Rx(alpha)."""
    T = np.eye(4)
    for di, ai, al, qi in zip(d, a, alpha, q):
        ct, st, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        Rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        Tz = np.eye(4)
        Tz[2, 3] = di
        Tx = np.eye(4)
        Tx[0, 3] = ai
        Rx = np.array([[1.0, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        T = T @ Rz @ Tz @ Tx @ Rx
    return T


@pytest.mark.parametrize("name", available_arms())
def test_fk_matches_textbook_dh_at_1000_random_q(name):
    model = ArmModel.from_name(name)
    s = load_arm_spec(name)
    rng = np.random.default_rng(1)
    worst = 0.0
    for q in rng.uniform(s.q_min, s.q_max, size=(1000, 6)):
        worst = max(worst, np.abs(model.fk(q) - textbook_dh(s.d, s.a, s.alpha, q)).max())
    assert worst <= 1e-9


def test_fk_many_is_fk_of_each_row_and_refuses_a_bad_array():
    model = ArmModel.from_name("ur5e")
    s = load_arm_spec("ur5e")
    q = np.random.default_rng(2).uniform(s.q_min, s.q_max, size=(50, 6))
    np.testing.assert_array_equal(model.fk_many(q), np.array([model.fk(qk) for qk in q]))
    bad = q.copy()
    bad[7, 3] = np.nan
    for wrong in (bad, q[:, :5], q[0]):
        with pytest.raises(ValueError, match=r"\(N, 6\) array of finite values"):
            model.fk_many(wrong)


def test_fk_at_zero_is_the_ur_reference_pose():
    # At q = 0 a UR5e's flange sits at x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (UR's DH figure).
    T = ArmModel.from_name("ur5e").fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997],
                               atol=1e-12)


def test_dh_frames_end_at_the_flange():
    model = ArmModel.from_name("ur5e")
    q = np.random.default_rng(2).uniform(-3, 3, 6)
    frames = model.dh_frames(q)
    assert frames.shape == (7, 4, 4)
    np.testing.assert_allclose(frames[6], model.fk(q), atol=1e-12)
    s = model.spec
    np.testing.assert_allclose(frames[3], textbook_dh(s.d[:3], s.a[:3], s.alpha[:3], q[:3]), atol=1e-12)


def test_tcp_offset_is_composed_on_the_flange():
    T_flange_tcp = make_T(rot_x(0.3), [0.01, -0.02, 0.15])
    model = ArmModel.from_name("ur5e", T_flange_tcp=T_flange_tcp)
    q = np.array([0.1, -1.2, 1.3, -1.7, -1.5, 0.4])
    np.testing.assert_allclose(model.fk_tcp(q), model.fk(q) @ T_flange_tcp, atol=1e-12)
    with pytest.raises(ValueError, match="orthonormal"):
        model.tcp = np.diag([2.0, 1, 1, 1])


@pytest.mark.parametrize("frame", ["flange", "tcp"])
def test_jacobian_matches_finite_differences_in_base_frame(frame):
    model = ArmModel.from_name("ur5e", T_flange_tcp=make_T(p=[0.0, 0.05, 0.2]))
    rng = np.random.default_rng(3)
    fk = model.fk if frame == "flange" else model.fk_tcp
    for q in rng.uniform(-3, 3, size=(20, 6)):
        J = model.jacobian(q, frame=frame)
        h = 1e-6
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            Tp, Tm = fk(q + dq), fk(q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ fk(q)[:3, :3].T
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(J[:3, j], v, atol=1e-7)
            np.testing.assert_allclose(J[3:, j], w, atol=1e-7)


def test_bad_joint_vectors_are_refused():
    model = ArmModel.from_name("ur5e")
    with pytest.raises(ValueError, match="6 finite"):
        model.fk(np.zeros(5))
    with pytest.raises(ValueError, match="6 finite"):
        model.fk(np.array([0, 0, np.nan, 0, 0, 0]))


def test_public_names_exported():
    for name in ("ArmModel", "Unreachable", "ArmSpec", "load_arm_spec", "available_arms"):
        assert hasattr(motion, name)
