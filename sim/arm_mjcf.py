"""MJCF of a UR arm generated from the shared `ArmSpec` (motion/data/arms.toml).

Body `link{i}` carries joint `joint{i}`; its frame is DH frame i-1 rotated by q_i about z, and
each child is placed by the constant part Tz(d_i) Tx(a_i) Rx(alpha_i) of the DH transform, so the
MuJoCo chain equals the DH chain exactly. Site `flange` is DH frame 6 (UR tool0), site `tcp` is
the flange offset by T_flange_tcp. Link geometry: capsules of `link_radius` along each DH
segment plus a joint housing; link masses split over a link's geoms (MuJoCo derives inertias
from the shapes). Control: each joint has one PD servo, torque = kp (u - q) - kv qd, clipped to the joint's torque
limit. Streaming u = q_ref + (kv / kp) qd_ref (see `servo_ctrl`) makes it the PD law
kp (q_ref - q) + kv (qd_ref - qd), which tracks a moving setpoint without lag. Gravity is
compensated (`gravcomp`), as the UR controller does with its dynamic model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motion.arm_spec import ArmSpec
from sim.mjcf import num, pose_attrs, vec

ARM_COLLISION = 'contype="2" conaffinity="1"'   # arm links touch the world, never each other

# UR e-Series joint sizes: base/shoulder/elbow are size 3 (150 N m), the wrists size 1 (28 N m)
# (UR5e; scaled for the other rows by payload).
_TORQUE_LIMIT_UR5E = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])


@dataclass(frozen=True)
class ServoGains:
    """Joint servo gains: kp (N m / rad), kv (N m s / rad), armature (kg m^2, reflected rotor inertia)."""

    kp: tuple[float, ...] = (12000.0, 12000.0, 8000.0, 1500.0, 1500.0, 1000.0)
    kv: tuple[float, ...] = (400.0, 400.0, 250.0, 40.0, 40.0, 25.0)
    armature: tuple[float, ...] = (0.6, 0.6, 0.4, 0.08, 0.08, 0.06)
    damping: tuple[float, ...] = (2.0, 2.0, 1.5, 0.4, 0.4, 0.3)


@dataclass(frozen=True)
class ArmMJCF:
    """The arm's XML pieces: `body` goes in <worldbody>, `actuators` in <actuator>."""

    body: str
    actuators: str
    joint_names: tuple[str, ...]
    actuator_names: tuple[str, ...]
    kp: np.ndarray
    kv: np.ndarray


def _link_geoms(spec: ArmSpec, i: int) -> str:
    """Geoms of link i in its body frame (DH frame i-1 after the joint rotation).

    Capsules of `link_radius` along the DH segments (d along z, then a along x) and a joint
    housing cylinder about the joint axis. Link 1 stands on the base, so it is a cylinder that
    starts at the mounting face instead of a capsule reaching below it.
    """
    r = spec.link_radius[i]
    d, a = spec.d[i], spec.a[i]
    if i == 0:
        parts = [f'<geom name="link1_column" type="cylinder" fromto="0 0 0.061 0 0 {num(d)}" size="{num(r)}" '
                 f'material="ur_metal" {ARM_COLLISION}/>']
    else:
        parts = [f'<geom name="link{i + 1}_housing" type="cylinder" size="{num(r * 1.05)} {num(r * 1.1)}" '
                 f'material="ur_metal" {ARM_COLLISION}/>']
        if abs(d) > 1e-9:
            parts.append(f'<geom name="link{i + 1}_seg_d" type="capsule" fromto="0 0 0 0 0 {num(d)}" '
                         f'size="{num(r)}" material="ur_blue" {ARM_COLLISION}/>')
    if abs(a) > 1e-9:
        parts.append(f'<geom name="link{i + 1}_seg_a" type="capsule" fromto="0 0 {num(d)} {num(a)} 0 {num(d)}" '
                     f'size="{num(0.85 * r)}" material="ur_blue" {ARM_COLLISION}/>')
    mass = spec.link_mass[i] / len(parts)
    return "\n".join(p.replace("/>", f' mass="{num(mass)}"/>') for p in parts)


def _pointer_geom(T_flange_tcp: np.ndarray) -> str:
    """The pointing tool: a thin rod from the flange face to the TCP (none for a zero offset)."""
    tip = T_flange_tcp[:3, 3]
    if np.linalg.norm(tip) < 1e-4:
        return ""
    return (f'<geom name="pointer" type="capsule" fromto="0 0 0 {vec(tip)}" size="0.006" '
            f'rgba="0.55 0.56 0.58 1" mass="0.05" {ARM_COLLISION}/>')


def arm_mjcf(spec: ArmSpec, T_world_base: np.ndarray, T_flange_tcp: np.ndarray,
             flange_children: str = "", gains: ServoGains = ServoGains()) -> ArmMJCF:
    """MJCF for `spec` mounted at T_world_base; `flange_children` is XML placed in the flange body
    (e.g. the wrist camera), in flange coordinates."""
    torque = _TORQUE_LIMIT_UR5E * (spec.payload_kg / 5.0) ** 0.5
    names = tuple(f"joint{i + 1}" for i in range(6))
    inner = (f'<body name="flange" {pose_attrs(spec.fixed_link_transform(5))} gravcomp="1">\n'
             f'<site name="flange" size="0.005" rgba="1 0 0 1" group="5"/>\n'
             f'<site name="tcp" {pose_attrs(T_flange_tcp)} size="0.004" rgba="0 1 0 1" group="5"/>\n'
             f'<geom name="flange_plate" type="cylinder" size="0.032 0.004" pos="0 0 -0.004" '
             f'material="ur_metal" mass="0.05" {ARM_COLLISION}/>\n'
             f'{_pointer_geom(T_flange_tcp)}\n'
             f'{flange_children}\n</body>')
    for i in reversed(range(6)):
        place = np.eye(4) if i == 0 else spec.fixed_link_transform(i - 1)
        lo, hi = spec.q_min[i], spec.q_max[i]
        inner = (f'<body name="link{i + 1}" {pose_attrs(place)} gravcomp="1">\n'
                 f'<joint name="{names[i]}" type="hinge" axis="0 0 1" range="{num(lo)} {num(hi)}" limited="true" '
                 f'damping="{num(gains.damping[i])}" armature="{num(gains.armature[i])}"/>\n'
                 f'{_link_geoms(spec, i)}\n{inner}\n</body>')
    base = (f'<body name="base" {pose_attrs(T_world_base)}>\n'
            f'<geom name="base_mount" type="cylinder" size="0.075 0.03" pos="0 0 0.03" material="ur_metal" '
            f'mass="2.0" contype="0" conaffinity="0"/>\n{inner}\n</body>')
    act_names, lines = [], []
    for i, j in enumerate(names):
        act_names.append(f"servo{i + 1}")
        lines.append(f'<position name="servo{i + 1}" joint="{j}" kp="{num(gains.kp[i])}" kv="{num(gains.kv[i])}" '
                     f'ctrllimited="false" forcelimited="true" forcerange="{num(-torque[i])} {num(torque[i])}"/>')
    return ArmMJCF(body=base, actuators="\n".join(lines), joint_names=names, actuator_names=tuple(act_names),
                   kp=np.asarray(gains.kp), kv=np.asarray(gains.kv))


def servo_ctrl(arm: ArmMJCF, q_ref: np.ndarray, qd_ref: np.ndarray) -> np.ndarray:
    """Actuator controls that make the PD servos track (q_ref rad, qd_ref rad/s)."""
    return np.asarray(q_ref, dtype=float) + (arm.kv / arm.kp) * np.asarray(qd_ref, dtype=float)


ARM_MATERIALS = """
<material name="ur_blue" rgba="0.36 0.55 0.73 1" specular="0.4" shininess="0.5"/>
<material name="ur_metal" rgba="0.72 0.74 0.76 1" specular="0.6" shininess="0.7"/>
"""
