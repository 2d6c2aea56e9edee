"""Per-cycle kinematics the controller publishes at 500 Hz, kept cheap: one Pinocchio pass gives
the flange pose and Jacobian; the TCP pose vector and twist follow in plain arithmetic."""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def rotvec(R: np.ndarray) -> tuple[float, float, float]:
    """Axis-angle vector (rad) of a rotation matrix, as UR pose vectors carry it (the same vector
    scipy's `Rotation.as_rotvec` gives, in plain arithmetic: it runs twice per 2 ms cycle, and a
    tool pointing down is a half turn; this takes about 7 us there, scipy about 75 us)."""
    c = max(-1.0, min(1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5))
    w = (R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    s2 = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])     # 2 sin(angle)
    angle = math.atan2(0.5 * s2, c)
    if angle < 1e-7:
        return (0.5 * w[0], 0.5 * w[1], 0.5 * w[2])
    if c > -0.5:                                # angle below 120 deg: the antisymmetric part is exact
        k = angle / s2
        return (k * w[0], k * w[1], k * w[2])
    # towards a half turn the antisymmetric part vanishes: the axis from R + R^T = 2 n n^T (1 - c)
    # + 2 c I, its largest component first, its sign that of the antisymmetric part (positive at
    # exactly a half turn, where both signs are the same rotation)
    i = max(range(3), key=lambda j: R[j, j])
    n = [0.0, 0.0, 0.0]
    n[i] = math.sqrt(max(0.0, (R[i, i] - c) / (1.0 - c)))
    for j in range(3):
        if j != i:
            n[j] = (R[i, j] + R[j, i]) / (2.0 * (1.0 - c) * n[i])
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    sign = -1.0 if n[0] * w[0] + n[1] * w[1] + n[2] * w[2] < 0.0 else 1.0
    k = sign * angle / norm
    return (k * n[0], k * n[1], k * n[2])


class TcpKinematics:
    """TCP pose vector and twist of an `ArmModel` at (q, qd), in the base frame."""

    def __init__(self, arm_model) -> None:
        self.arm = arm_model
        self.set_tcp(arm_model.tcp)

    def set_tcp(self, T_flange_tcp: np.ndarray) -> None:
        self.p_tcp = np.asarray(T_flange_tcp, dtype=float)[:3, 3].copy()
        self.R_tcp = np.asarray(T_flange_tcp, dtype=float)[:3, :3].copy()

    def state(self, q: np.ndarray, qd: np.ndarray) -> tuple[tuple, tuple, np.ndarray, np.ndarray]:
        """(pose vector (6,), twist [v; w] (6,) m/s and rad/s, R_base_tcp (3, 3), elbow joint
        position (3,) m), all in the base frame."""
        a = self.arm
        J = pin.computeFrameJacobian(a.model, a.data, q, a.flange_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        M = a.data.oMf[a.flange_frame_id]
        R_f, p_f = M.rotation, M.translation
        R = R_f @ self.R_tcp
        r = R_f @ self.p_tcp
        twist = J @ qd
        v, w = twist[:3], twist[3:]
        v_tcp = (v[0] + w[1] * r[2] - w[2] * r[1], v[1] + w[2] * r[0] - w[0] * r[2],
                 v[2] + w[0] * r[1] - w[1] * r[0])
        p = p_f + r
        pose = (float(p[0]), float(p[1]), float(p[2])) + rotvec(R)
        elbow = a.data.oMi[3].translation.copy()     # Pinocchio joint 3 = the elbow axis
        return pose, v_tcp + (float(w[0]), float(w[1]), float(w[2])), R, elbow
