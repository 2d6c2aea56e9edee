"""The shared kinematic description of a UR arm, loaded from `motion/data/arms.toml`.

Both the Pinocchio model (motion/) and the MuJoCo arm (sim/) are generated from an
`ArmSpec`, so the two cannot disagree. Units inside: metres, radians, seconds, kg.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources

import numpy as np

N_JOINTS = 6


class UnknownArm(KeyError):
    """The arm name is not a row of arms.toml."""


@dataclass(frozen=True)
class ArmSpec:
    """Standard-DH description of a 6-DoF UR arm.

    `T_{i-1,i} = Rz(q_i) Tz(d[i]) Tx(a[i]) Rx(alpha[i])`; frame 0 = UR `base`, frame 6 = flange.
    Arrays have shape (6,): d, a (m), alpha (rad), q_min/q_max (rad), qd_max (rad/s),
    qdd_max (rad/s^2), qddd_max (rad/s^3), link_mass (kg), link_radius (m).
    """

    name: str
    d: np.ndarray
    a: np.ndarray
    alpha: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray
    link_mass: np.ndarray
    link_radius: np.ndarray
    payload_kg: float
    reach_m: float
    theta_offset: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))

    def fixed_link_transform(self, i: int) -> np.ndarray:
        """The constant part Rz(theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i) of link i (what
        follows the joint rotation). theta_offset is zero in the published rows; a robot's
        factory calibration (sim/factory_calibration.py) makes it a fraction of a milliradian."""
        ct, st = np.cos(self.theta_offset[i]), np.sin(self.theta_offset[i])
        ca, sa = np.cos(self.alpha[i]), np.sin(self.alpha[i])
        return np.array([
            [ct, -st * ca, st * sa, self.a[i] * ct],
            [st, ct * ca, -ct * sa, self.a[i] * st],
            [0.0, sa, ca, self.d[i]],
            [0.0, 0.0, 0.0, 1.0],
        ])

    def dh_transform(self, i: int, q_i: float) -> np.ndarray:
        """4x4 T_{i-1,i} = Rz(q_i) * fixed_link_transform(i) of joint i (0-based) at angle q_i (rad)."""
        c, s = np.cos(q_i), np.sin(q_i)
        Rz = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        return Rz @ self.fixed_link_transform(i)

    def within_limits(self, q: np.ndarray, tol: float = 0.0) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))


def _row_array(row: dict, key: str, name: str, scale: float = 1.0) -> np.ndarray:
    try:
        values = np.asarray(row[key], dtype=np.float64) * scale
    except KeyError as err:
        raise ValueError(f"arms.toml [{name}] lacks `{key}`") from err
    if values.shape != (N_JOINTS,):
        raise ValueError(f"arms.toml [{name}] `{key}` must list {N_JOINTS} values, got {values.shape}")
    return values


@lru_cache(maxsize=None)
def _table() -> dict:
    text = resources.files("motion").joinpath("data/arms.toml").read_text()
    return tomllib.loads(text)


def available_arms() -> list[str]:
    return sorted(_table())


def load_arm_spec(name: str = "ur5e") -> ArmSpec:
    """The ArmSpec of a row of arms.toml (`ur3e`, `ur5e`, `ur10e`)."""
    table = _table()
    if name not in table:
        raise UnknownArm(f"unknown arm {name!r}; known arms: {', '.join(available_arms())}")
    row = table[name]
    deg = np.pi / 180.0
    spec = ArmSpec(
        name=name,
        d=_row_array(row, "d_m", name),
        a=_row_array(row, "a_m", name),
        alpha=_row_array(row, "alpha_deg", name, deg),
        q_min=_row_array(row, "q_min_deg", name, deg),
        q_max=_row_array(row, "q_max_deg", name, deg),
        qd_max=_row_array(row, "qd_max_deg_s", name, deg),
        qdd_max=_row_array(row, "qdd_max_deg_s2", name, deg),
        qddd_max=_row_array(row, "qddd_max_deg_s3", name, deg),
        link_mass=_row_array(row, "link_mass", name),
        link_radius=_row_array(row, "link_radius", name),
        payload_kg=float(row["payload_kg"]),
        reach_m=float(row["reach_m"]),
    )
    if np.any(spec.q_min >= spec.q_max):
        raise ValueError(f"arms.toml [{name}]: every q_min must be below q_max")
    return spec
