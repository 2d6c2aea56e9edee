"""Class size profiles in log space and their log-likelihood (Sec. 4.4 of the paper).

pi_c = (mu_a, sigma_a, mu_b, sigma_b): sample mean and standard deviation of log major and log
minor extent (extents in metres), each sigma floored at SIGMA_FLOOR.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from perception.geometry import Measurement

SIGMA_FLOOR = 0.06


@dataclass(frozen=True)
class SizeProfile:
    """Log-normal size profile of one class (mu: log metres, sigma: log units, floored).

    n: number of reliable measurements it was estimated from.
    """

    mu_a: float
    sigma_a: float
    mu_b: float
    sigma_b: float
    n: int

    @classmethod
    def from_extents(cls, extents_m: np.ndarray, sigma_floor: float = SIGMA_FLOOR) -> "SizeProfile":
        """Profile from an (N, 2) array of (major, minor) extents in metres, N >= 1.

        sigma is the sample standard deviation (ddof=1; 0 for N = 1) before the floor."""
        e = np.asarray(extents_m, dtype=np.float64).reshape(-1, 2)
        if len(e) == 0:
            raise ValueError("a size profile needs at least one reliable measurement; "
                             "capture views where the part's depth is valid")
        if not np.all(np.isfinite(e)) or np.any(e <= 0):
            raise ValueError("extents must be finite and positive metres")
        logs = np.log(e)
        mu = logs.mean(axis=0)
        sd = logs.std(axis=0, ddof=1) if len(e) > 1 else np.zeros(2)
        sd = np.maximum(sd, sigma_floor)
        return cls(float(mu[0]), float(sd[0]), float(mu[1]), float(sd[1]), int(len(e)))

    @classmethod
    def from_measurements(cls, measurements: Iterable[Measurement],
                          sigma_floor: float = SIGMA_FLOOR) -> "SizeProfile":
        """Profile from the reliable ones among `measurements` (unreliable ones are skipped)."""
        ext = [(m.major_m, m.minor_m) for m in measurements if m.reliable]
        if not ext:
            raise ValueError("none of the measurements is reliable, so no size profile can be made; "
                             "check the masks and that depth is valid on the part")
        return cls.from_extents(np.array(ext), sigma_floor)

    def _z(self, major_m: float, minor_m: float) -> tuple[float, float]:
        return ((np.log(major_m) - self.mu_a) / self.sigma_a, (np.log(minor_m) - self.mu_b) / self.sigma_b)

    def log_likelihood(self, major_m: float, minor_m: float) -> float:
        """ell_c: the paper's log-normal log-likelihood of the measured extents (metres)."""
        za, zb = self._z(major_m, minor_m)
        return float(-0.5 * za * za - np.log(self.sigma_a) - 0.5 * zb * zb - np.log(self.sigma_b))

    def z_score(self, major_m: float, minor_m: float) -> float:
        """Largest |z| (sigma) of the measured (major, minor) log-extents (metres) under this profile."""
        za, zb = self._z(major_m, minor_m)
        return float(max(abs(za), abs(zb)))

    def mahalanobis(self, major_m: float, minor_m: float) -> float:
        """sqrt(z_a^2 + z_b^2) (sigma): how far the measured extents (metres) lie from this
        profile over both log-extents together."""
        za, zb = self._z(major_m, minor_m)
        return float(np.hypot(za, zb))

    def to_dict(self) -> dict:
        return {"mu_a": self.mu_a, "sigma_a": self.sigma_a, "mu_b": self.mu_b,
                "sigma_b": self.sigma_b, "n": self.n}

    @classmethod
    def from_dict(cls, d: dict) -> "SizeProfile":
        try:
            p = cls(float(d["mu_a"]), float(d["sigma_a"]), float(d["mu_b"]), float(d["sigma_b"]), int(d["n"]))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"size profile {d!r} is malformed ({err}); expected mu_a, sigma_a, mu_b, sigma_b, n") from err
        if not (p.sigma_a > 0 and p.sigma_b > 0 and np.isfinite([p.mu_a, p.mu_b]).all()):
            raise ValueError(f"size profile {d!r} has non-positive sigma or non-finite mu")
        return p
