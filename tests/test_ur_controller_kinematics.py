"""The controller's per-cycle kinematics (sim/ur_controller/fastkin.py): the pose vectors it
publishes must be the ones scipy gives, above all near a half turn (a tool pointing down)."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from sim.ur_controller.fastkin import rotvec

unit_axes = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3)


def same_rotation_vector(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal, or the two vectors of an exact half turn (n pi and -n pi are one rotation)."""
    return np.allclose(a, b, atol=1e-9) or (abs(np.linalg.norm(b) - np.pi) < 1e-9 and np.allclose(a, -b, atol=1e-9))


@settings(max_examples=400, deadline=None)
@given(axis=unit_axes, angle=st.floats(0.0, np.pi))
def test_rotvec_matches_scipy_at_any_angle(axis, angle):
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    assert same_rotation_vector(np.array(rotvec(R)), Rotation.from_matrix(R).as_rotvec())


@settings(max_examples=400, deadline=None)
@given(axis=unit_axes, exponent=st.floats(-12.0, -1.0))
def test_rotvec_matches_scipy_just_short_of_a_half_turn(axis, exponent):
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * (np.pi - 10.0 ** exponent)).as_matrix()
    assert same_rotation_vector(np.array(rotvec(R)), Rotation.from_matrix(R).as_rotvec())


def test_rotvec_of_exact_half_turns_and_identity():
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)):
        assert np.allclose(rotvec(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-12)
