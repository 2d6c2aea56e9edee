"""The arm's kinematic model: a Pinocchio model built from an `ArmSpec`, FK, Jacobians and IK.

Frames: `base` = DH frame 0 (UR `base`), `flange` = DH frame 6 (UR `tool0`), `tcp` = flange
composed with the configurable `T_flange_tcp`. Poses are 4x4 float64 `T_a_b`; joint vectors are
(6,) float64 in rad.

IK is the closed-form UR solution (derived below from the standard-DH geometry: d2 = d3 = 0,
a1 = a4 = a5 = a6 = 0, alpha = (90, 0, 0, 90, -90, 0) deg) polished by Newton steps on the
Pinocchio model; it returns the in-limits solution closest to a given joint vector.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from motion.arm_spec import N_JOINTS, ArmSpec, load_arm_spec
from motion.transforms import inv_T, rotation_angle_between

TWO_PI = 2.0 * np.pi

OUT_OF_REACH = "out of reach"
WRIST_SINGULARITY = "wrist singularity"
JOINT_LIMITS = "joint limits"
_SHIFTS = TWO_PI * np.arange(-2, 3)
_I3 = np.eye(3)


class Unreachable(Exception):
    """No in-limits, non-singular IK solution for a pose.

    `reason` is one of "out of reach", "wrist singularity", "joint limits".
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class IKSolution:
    """One analytic IK branch: q (6,) rad, wrapped to (-pi, pi]; `singular` when |sin q5| < tol."""

    q: np.ndarray
    singular: bool


def _wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return -((-np.asarray(angle, dtype=float) + np.pi) % TWO_PI - np.pi)


class ArmModel:
    """Kinematics of one UR arm (Pinocchio model generated from the DH rows of an `ArmSpec`).

    Pinocchio joint j (1..6) is DH joint j: a revolute joint about the z axis of DH frame j-1;
    its placement in the parent joint frame is the constant DH part `Tz(d) Tx(a) Rx(alpha)` of link
    j-2 (identity for j = 1). The `flange` frame sits on joint 6 at the constant part of link 6, so
    the model's FK equals the DH product exactly.
    """

    def __init__(self, spec: ArmSpec, T_flange_tcp: np.ndarray | None = None,
                 wrist_singularity_tol: float = 1e-4) -> None:
        self.spec = spec
        self.wrist_singularity_tol = float(wrist_singularity_tol)
        self._tcp = np.eye(4)
        self.model = self._build_model(spec)
        self.data = self.model.createData()
        self.flange_frame_id = self.model.getFrameId("flange")
        nominal = _closed_form_links(spec)
        self._inv_fixed = [inv_T(f) for f in nominal]
        # A calibrated row (theta offsets, perturbed alpha) needs Newton steps after the closed form.
        self._calibrated = any(np.abs(spec.fixed_link_transform(i) - nominal[i]).max() > 1e-12
                               for i in range(N_JOINTS))
        self.tcp = np.eye(4) if T_flange_tcp is None else T_flange_tcp

    @classmethod
    def from_name(cls, name: str = "ur5e", T_flange_tcp: np.ndarray | None = None) -> "ArmModel":
        """Model of an arm row of arms.toml (`ur3e`, `ur5e`, `ur10e`)."""
        return cls(load_arm_spec(name), T_flange_tcp=T_flange_tcp)

    # -- model ---------------------------------------------------------------------------
    @staticmethod
    def _build_model(spec: ArmSpec) -> pin.Model:
        model = pin.Model()
        model.name = spec.name
        parent = 0
        for j in range(N_JOINTS):
            placement = np.eye(4) if j == 0 else spec.fixed_link_transform(j - 1)
            parent = model.addJoint(
                parent, pin.JointModelRZ(), pin.SE3(placement), f"joint{j + 1}",
                max_effort=np.array([1e3]), max_velocity=np.array([spec.qd_max[j]]),
                min_config=np.array([spec.q_min[j]]), max_config=np.array([spec.q_max[j]]))
            # Point mass on the link axis: only kinematics is used here, but Pinocchio wants inertia.
            model.appendBodyToJoint(parent, pin.Inertia.FromSphere(float(spec.link_mass[j]), 0.05),
                                    pin.SE3.Identity())
            model.addFrame(pin.Frame(f"link{j + 1}", parent, pin.SE3.Identity(), pin.FrameType.BODY))
        model.addFrame(pin.Frame("flange", parent, pin.SE3(spec.fixed_link_transform(N_JOINTS - 1)),
                                 pin.FrameType.OP_FRAME))
        return model

    @property
    def tcp(self) -> np.ndarray:
        """T_flange_tcp (4x4)."""
        return self._tcp.copy()

    @tcp.setter
    def tcp(self, T_flange_tcp: np.ndarray) -> None:
        T = np.asarray(T_flange_tcp, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_flange_tcp must be a finite 4x4 transform, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("T_flange_tcp rotation is not orthonormal and right-handed")
        self._tcp = T.copy()
        self._tcp_inv = inv_T(T)

    @property
    def q_min(self) -> np.ndarray:
        return self.spec.q_min

    @property
    def q_max(self) -> np.ndarray:
        return self.spec.q_max

    # -- forward kinematics ----------------------------------------------------------------
    def _q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint vector must be 6 finite values (rad), got {q!r}")
        return q

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (4x4) at joint vector q (6,) rad."""
        q = self._q(q)
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.flange_frame_id).homogeneous

    def fk_many(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (N, 4, 4) at the N joint vectors q (N, 6) rad: `fk` of each, the input
        checked once (a plan's samples: the check cost as much as the kinematics)."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != N_JOINTS or not np.all(np.isfinite(q)):
            raise ValueError(f"joint vectors must be an (N, 6) array of finite values (rad), got shape {q.shape}")
        out = np.empty((len(q), 4, 4))
        for k in range(len(q)):
            pin.forwardKinematics(self.model, self.data, q[k])
            out[k] = pin.updateFramePlacement(self.model, self.data, self.flange_frame_id).homogeneous
        return out

    def fk_tcp(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp (4x4) = T_base_flange @ T_flange_tcp."""
        return self.fk(q) @ self._tcp

    def dh_frames(self, q: np.ndarray) -> np.ndarray:
        """(7, 4, 4) T_base_i of DH frames 0..6 (frame 6 = flange)."""
        q = self._q(q)
        pin.forwardKinematics(self.model, self.data, q)
        out = np.empty((N_JOINTS + 1, 4, 4))
        out[0] = np.eye(4)
        for i in range(1, N_JOINTS + 1):
            out[i] = self.data.oMi[i].homogeneous @ self.spec.fixed_link_transform(i - 1)
        return out

    def jacobian(self, q: np.ndarray, frame: str = "flange") -> np.ndarray:
        """6x6 geometric Jacobian of `frame` ("flange" or "tcp") at q.

        Rows are [v; w]: v (m/s) the velocity of the frame's origin and w (rad/s) its angular
        velocity, both expressed in the base frame (Pinocchio LOCAL_WORLD_ALIGNED); columns are
        joints (per rad/s).
        """
        q = self._q(q)
        J = pin.computeFrameJacobian(self.model, self.data, q, self.flange_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        if frame == "flange":
            return J.copy()
        if frame != "tcp":
            raise ValueError(f"frame must be 'flange' or 'tcp', got {frame!r}")
        # Shift the linear part from the flange origin to the TCP origin: v_tcp = v + w x r.
        T = self.data.oMf[self.flange_frame_id].homogeneous
        r_base = T[:3, :3] @ self._tcp[:3, 3]
        J_tcp = J.copy()
        J_tcp[:3] -= np.cross(r_base, J[3:].T).T
        return J_tcp

    # -- inverse kinematics ----------------------------------------------------------------
    def ik_all(self, T_base_flange: np.ndarray, q6_hint: float = 0.0) -> list[IKSolution]:
        """All analytic IK branches (up to 8) for a flange pose, wrapped to (-pi, pi].

        Limits are not applied. At a wrist singularity (|sin q5| < `wrist_singularity_tol`) q6
        is free; it is set to `q6_hint` and the branch is flagged `singular`.
        """
        T = _checked_pose(T_base_flange)
        branches = self._ik_branches(T, q6_hint)
        if not self._calibrated:
            return branches
        out = []
        for b in branches:
            q, ok = self._newton(b.q, T, iters=6, tol=1e-12)
            if ok:
                out.append(IKSolution(q=_wrap(q), singular=b.singular))
        return out

    def _ik_branches(self, T: np.ndarray, q6_hint: float) -> list[IKSolution]:
        s = self.spec
        d4, d6 = float(s.d[3]), float(s.d[5])
        a2, a3 = float(s.a[1]), float(s.a[2])
        R, p06 = T[:3, :3], T[:3, 3]
        p05 = p06 - d6 * R[:, 2]
        r = math.hypot(p05[0], p05[1])
        if r <= abs(d4):
            return []
        psi = math.atan2(p05[1], p05[0])
        asn = math.asin(d4 / r)
        out: list[IKSolution] = []
        for q1 in (psi + asn, psi + math.pi - asn):
            s1, c1 = math.sin(q1), math.cos(q1)
            c5 = (p06[0] * s1 - p06[1] * c1 - d4) / d6
            if abs(c5) > 1.0 + 1e-12:
                continue
            a5 = math.acos(min(1.0, max(-1.0, c5)))
            T10 = self._inv_dh(0, q1)
            for q5 in (a5, -a5):
                s5 = math.sin(q5)
                singular = abs(s5) < self.wrist_singularity_tol
                if singular:
                    q6 = q6_hint + float(s.theta_offset[5])
                else:
                    q6 = math.atan2((-R[0, 1] * s1 + R[1, 1] * c1) / s5,
                                    (R[0, 0] * s1 - R[1, 0] * c1) / s5)
                T14 = T10 @ T @ self._inv_dh(5, q6) @ self._inv_dh(4, q5)
                px, py = T14[0, 3], T14[1, 3]
                c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
                if abs(c3) > 1.0 + 1e-12:
                    continue
                a3_ang = math.acos(min(1.0, max(-1.0, c3)))
                phi = math.atan2(T14[1, 0], T14[0, 0])
                for q3 in (a3_ang, -a3_ang):
                    q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                    # Joint values are DH angles minus the (calibration) theta offsets.
                    q = _wrap(np.array([q1, q2, q3, phi - q2 - q3, q5, q6]) - s.theta_offset)
                    out.append(IKSolution(q=q, singular=singular))
        return out

    def _inv_dh(self, i: int, q_i: float) -> np.ndarray:
        """inv(T_{i-1,i}(q_i)) = inv(fixed part of link i) @ Rz(-q_i)."""
        c, sn = math.cos(q_i), math.sin(q_i)
        Rz_inv = np.array([[c, sn, 0.0, 0.0], [-sn, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])
        return self._inv_fixed[i] @ Rz_inv

    def ik(self, T_base_flange: np.ndarray, q_near: np.ndarray, *, pos_tol: float = 1e-7,
           rot_tol: float = 1e-7) -> np.ndarray:
        """In-limits joint vector (6,) rad reaching T_base_flange, closest (L2) to q_near.

        Every analytic branch is shifted by multiples of 2 pi into the limits (nearest to q_near
        per joint), polished by Newton steps and kept if it reaches the pose to `pos_tol` (m) and
        `rot_tol` (rad). Raises `Unreachable` ("out of reach", "wrist singularity",
        "joint limits") when none is left.
        """
        T = _checked_pose(T_base_flange)
        q_near = self._q(q_near)
        branches = self._ik_branches(T, float(q_near[5]))
        if not branches:
            raise Unreachable(OUT_OF_REACH, f"flange position {np.round(T[:3, 3], 4).tolist()} m is "
                              f"outside the {self.spec.name}'s workspace")
        Q = self._nearest_in_limits(np.array([b.q for b in branches]), q_near)
        in_limits = np.all(np.isfinite(Q), axis=1)
        singular = np.array([b.singular for b in branches])
        costs = np.sum((Q - q_near) ** 2, axis=1)
        # Closest first; the analytic solution is usually exact already, so polish only if needed.
        for i in np.argsort(np.where(in_limits & ~singular, costs, np.inf)):
            if not in_limits[i] or singular[i]:
                break
            q = Q[i]
            if not self._reaches(q, T, 1e-11, 1e-11):
                q = self._polish(q, T, iters=6 if self._calibrated else 3)
            if self.spec.within_limits(q) and self._reaches(q, T, pos_tol, rot_tol):
                return q
        if np.any(in_limits & singular):
            raise Unreachable(WRIST_SINGULARITY, "every in-limits solution has |sin q5| < "
                              f"{self.wrist_singularity_tol:g} (wrist axes 4 and 6 aligned, q6 "
                              "undetermined); tilt the tool orientation slightly")
        raise Unreachable(JOINT_LIMITS, f"{len(branches)} IK branch(es) reach the pose but none lies "
                          "within the joint limits of arms.toml")

    def _reaches(self, q: np.ndarray, T: np.ndarray, pos_tol: float, rot_tol: float) -> bool:
        T_got = self.fk(q)
        return bool(np.linalg.norm(T_got[:3, 3] - T[:3, 3]) <= pos_tol
                    and rotation_angle_between(T_got[:3, :3], T[:3, :3]) <= rot_tol)

    def ik_track(self, T_base_tcp: np.ndarray, q_seed: np.ndarray, *, tol: float = 1e-13) -> np.ndarray:
        """IK for a TCP pose close to FK(q_seed): Newton steps from q_seed (same branch), falling
        back to the analytic `ik_tcp` if they do not converge to `tol` (m and rad) within the
        limits. For densely sampled paths."""
        T = T_base_tcp @ self._tcp_inv
        q, converged = self._newton(np.asarray(q_seed, dtype=float), T, iters=4, tol=tol)
        if converged and np.all(q >= self.spec.q_min) and np.all(q <= self.spec.q_max):
            return q
        return self.ik(T, q_seed)

    def ik_tcp(self, T_base_tcp: np.ndarray, q_near: np.ndarray) -> np.ndarray:
        """`ik` for a TCP pose: solves for T_base_flange = T_base_tcp @ inv(T_flange_tcp)."""
        return self.ik(_checked_pose(T_base_tcp) @ self._tcp_inv, q_near)

    def _nearest_in_limits(self, Q_wrapped: np.ndarray, q_near: np.ndarray) -> np.ndarray:
        """(B, 6) branches shifted per joint by k * 2 pi (|k| <= 2) into the limits, nearest to
        q_near; a joint with no in-limits value is NaN."""
        cands = Q_wrapped[:, :, None] + _SHIFTS
        inside = (cands >= self.spec.q_min[:, None]) & (cands <= self.spec.q_max[:, None])
        dist = np.where(inside, np.abs(cands - q_near[:, None]), np.inf)
        pick = np.take_along_axis(cands, np.argmin(dist, axis=2)[:, :, None], axis=2)[:, :, 0]
        return np.where(inside.any(axis=2), pick, np.nan)

    def _polish(self, q: np.ndarray, T_target: np.ndarray, iters: int = 3) -> np.ndarray:
        """Newton steps on the flange pose error (Pinocchio log6 in the local frame)."""
        return self._newton(q, T_target, iters, 1e-14)[0]

    def _newton(self, q: np.ndarray, T_target: np.ndarray, iters: int,
                tol: float) -> tuple[np.ndarray, bool]:
        """Up to `iters` Newton steps towards T_target (flange); (q, |log6 error| < tol)."""
        M_target = pin.SE3(T_target)
        model, data, fid = self.model, self.data, self.flange_frame_id
        for _ in range(iters + 1):
            pin.forwardKinematics(model, data, q)
            err = pin.log6(pin.updateFramePlacement(model, data, fid).actInv(M_target)).vector
            if math.sqrt(float(err @ err)) < tol:
                return q, True
            J = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL)
            try:
                q = q + np.linalg.solve(J, err)
            except np.linalg.LinAlgError:
                q = q + np.linalg.lstsq(J, err, rcond=1e-10)[0]
        pin.forwardKinematics(model, data, q)
        err = pin.log6(pin.updateFramePlacement(model, data, fid).actInv(M_target)).vector
        return q, bool(math.sqrt(float(err @ err)) < tol)


def _closed_form_links(spec: ArmSpec) -> list[np.ndarray]:
    """Constant link parts Tz(d) Tx(a) Rx(alpha) of the UR structure the closed form assumes:
    alpha snapped to (90, 0, 0, 90, -90, 0) deg, a1 = a4 = a5 = a6 = d2 = d3 = 0, no theta
    offsets. A calibrated row differs by fractions of a millimetre/milliradian; Newton steps
    on the exact model absorb that. Raises ValueError for a non-UR structure."""
    snapped = np.round(spec.alpha / (np.pi / 2)) * (np.pi / 2)
    if (not np.allclose(snapped, np.radians([90, 0, 0, 90, -90, 0]))
            or np.abs(spec.alpha - snapped).max() > 0.01
            or np.abs(spec.a[[0, 3, 4, 5]]).max() > 0.01 or np.abs(spec.d[[1, 2]]).max() > 0.01):
        raise ValueError(f"arm {spec.name!r} does not have the UR DH structure the closed-form IK "
                         "needs (alpha = 90, 0, 0, 90, -90, 0 deg; a1 = a4..a6 = d2 = d3 = 0)")
    d = np.where(np.isin(np.arange(N_JOINTS), [1, 2]), 0.0, spec.d)
    a = np.where(np.isin(np.arange(N_JOINTS), [0, 3, 4, 5]), 0.0, spec.a)
    links = []
    for i in range(N_JOINTS):
        ca, sa = np.cos(snapped[i]), np.sin(snapped[i])
        links.append(np.array([[1.0, 0.0, 0.0, a[i]], [0.0, ca, -sa, 0.0], [0.0, sa, ca, d[i]],
                               [0.0, 0.0, 0.0, 1.0]]))
    return links


def _checked_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose must be a finite 4x4 transform, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - _I3).max() > 1e-6:
        raise ValueError("pose rotation is not orthonormal")
    return T
