"""Appearance scoring, size-likelihood normalisation and margin-conditioned fusion (Sec. 4.3-4.5).

    s_c(d)     = max_{p in P_c} <e_d, p>                       (e, p L2-normalised)
    m_d        = s_(1) - s_(2)                                 (two largest class scores)
    L_c(d)     = ell_c(d) - log sum_{c' in C} exp ell_{c'}(d)  (0 for all c when unreliable)
    score_c(d) = s_c(d) + lambda * [m_d < theta] * L_c(d)

Decisive size (ours, off in the paper's formula): with `rule_out_z` set and a reliable
measurement, a class whose profile puts either measured log-extent more than `rule_out_z`
standard deviations away is ruled out, whatever its appearance score or the margin, and the
decision is the best fused score among the classes left. The paper's small lambda lets an
appearance gap of 0.9 overrule a size that is 5 sigma off (lambda * L ~ 0.3); a part of a
size the class never has is not that class. When every class is ruled out (a part the
inventory does not hold, or a bad mask) none is: the decision falls back to the paper's and
the cell's size check refuses it.

Shapes: Q queries, C deployed classes, D embedding dimension.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.special import logsumexp

from perception.geometry import Measurement
from perception.size_profile import SizeProfile

THETA_DEFAULT = 0.12
LAMBDA_DEFAULT = 0.0173
# The decisive-size threshold the inventories we build carry (sigma of the class profile),
# chosen on the tune seeds of bench/seeds.py (3, 4 and 5 tied there within 0.7 pp; 4 is the more
# conservative against a biased mask), not on a report seed; results in bench/reports/heldout.md.
RULE_OUT_Z_DEFAULT = 4.0


@dataclass(frozen=True)
class FusionParams:
    """theta: margin below which size evidence is added; lam: its weight (paper defaults);
    rule_out_z: size |z| (sigma of the class profile) beyond which a class is ruled out,
    None for the paper's formula alone (see the module docstring)."""

    theta: float = THETA_DEFAULT
    lam: float = LAMBDA_DEFAULT
    rule_out_z: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.theta) and np.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"fusion needs finite theta and lambda >= 0, got theta={self.theta}, lambda={self.lam}")
        if self.rule_out_z is not None and not (np.isfinite(self.rule_out_z) and self.rule_out_z > 0):
            raise ValueError(f"fusion rule_out_z must be a positive number of sigma or None, got {self.rule_out_z}")

    def to_dict(self) -> dict:
        """The inventory manifest's `fusion` field."""
        return {"theta": self.theta, "lambda": self.lam, "rule_out_z": self.rule_out_z}

    @classmethod
    def from_dict(cls, d: dict) -> "FusionParams":
        """Inverse of to_dict; `rule_out_z` may be absent (inventories written before it: paper formula)."""
        z = d.get("rule_out_z")
        return cls(float(d["theta"]), float(d["lambda"]), None if z is None else float(z))


def appearance_scores(queries: np.ndarray, pools: Sequence[np.ndarray]) -> np.ndarray:
    """(Q, C) max-over-support cosine scores; queries (Q, D) or (D,), pools[c] (K_c, D), all
    rows L2-normalised (not re-normalised here: the head's outputs and the banks already are)."""
    q = np.atleast_2d(np.asarray(queries, dtype=np.float32))
    if not pools:
        raise ValueError("no classes deployed: enroll at least one class before scoring")
    out = np.empty((q.shape[0], len(pools)), dtype=np.float32)
    for c, pool in enumerate(pools):
        p = np.asarray(pool, dtype=np.float32)
        if p.ndim != 2 or p.shape[0] == 0 or p.shape[1] != q.shape[1]:
            raise ValueError(f"support pool {c} has shape {p.shape}; expected (K >= 1, {q.shape[1]})")
        out[:, c] = (q @ p.T).max(axis=1)
    return out


def appearance_margin(scores: np.ndarray) -> np.ndarray:
    """(Q,) gap between the two largest class scores of each row of (Q, C) scores (inf if C = 1)."""
    s = np.atleast_2d(np.asarray(scores, dtype=np.float64))
    if s.shape[1] < 2:
        return np.full(s.shape[0], np.inf)
    top2 = np.partition(s, s.shape[1] - 2, axis=1)[:, -2:]
    return np.abs(top2[:, 1] - top2[:, 0])


def size_log_likelihoods(profiles: Sequence[SizeProfile], measurement: Measurement) -> np.ndarray | None:
    """(C,) ell_c of one measurement under each class profile, or None when it is unreliable."""
    if not measurement.reliable:
        return None
    return np.array([p.log_likelihood(measurement.major_m, measurement.minor_m) for p in profiles])


def size_z_scores(profiles: Sequence[SizeProfile], measurement: Measurement) -> np.ndarray | None:
    """(C,) largest |z| of the measured (major, minor) log-extents under each class profile,
    or None when the measurement is unreliable."""
    if not measurement.reliable:
        return None
    return np.array([p.z_score(measurement.major_m, measurement.minor_m) for p in profiles])


def size_ruled_out(z: np.ndarray | None, rule_out_z: float | None) -> np.ndarray | None:
    """(C,) bool: classes the size rules out (z > rule_out_z), or None when nothing is ruled
    out (rule off, no reliable size, or every class would be: see the module docstring)."""
    if rule_out_z is None or z is None:
        return None
    out = np.asarray(z) > rule_out_z
    return out if out.any() and not out.all() else None


def normalise_log_likelihoods(ell: np.ndarray | None, n_classes: int) -> np.ndarray:
    """(C,) L_c = ell_c - logsumexp(ell) over the deployed classes (the class log-posterior
    under a uniform prior); a constant vector (zeros) when ell is None (unreliable measurement)."""
    if ell is None:
        return np.zeros(n_classes)
    ell = np.asarray(ell, dtype=np.float64)
    if ell.shape != (n_classes,):
        raise ValueError(f"expected {n_classes} log-likelihoods, got shape {ell.shape}")
    return ell - logsumexp(ell)


def size_log_posteriors(meas: np.ndarray, profiles: Sequence[SizeProfile]) -> np.ndarray:
    """(Q, C) L of many detections at once: normalised size log-likelihoods from (Q, 3) rows of
    [major m, minor m, reliable (0/1)] under each class profile; zero rows where unreliable or
    not finite (as normalise_log_likelihoods for one measurement)."""
    meas = np.atleast_2d(np.asarray(meas, dtype=np.float64))
    L = np.zeros((len(meas), len(profiles)))
    ok = (meas[:, 2] > 0.5) & np.isfinite(meas[:, 0]) & np.isfinite(meas[:, 1])
    for c, p in enumerate(profiles):
        za = (np.log(meas[ok, 0]) - p.mu_a) / p.sigma_a
        zb = (np.log(meas[ok, 1]) - p.mu_b) / p.sigma_b
        L[ok, c] = -0.5 * za ** 2 - np.log(p.sigma_a) - 0.5 * zb ** 2 - np.log(p.sigma_b)
    L[ok] -= logsumexp(L[ok], axis=1, keepdims=True)
    return L


def fuse(scores: np.ndarray, L: np.ndarray, params: FusionParams = FusionParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fused scores (Q, C), margins (Q,) and fired flags (Q,) for appearance scores (Q, C) and
    normalised size log-likelihoods L (Q, C): score = s + lam * [m < theta] * L."""
    s = np.atleast_2d(np.asarray(scores, dtype=np.float64))
    L = np.atleast_2d(np.asarray(L, dtype=np.float64))
    if L.shape != s.shape:
        raise ValueError(f"scores {s.shape} and size log-likelihoods {L.shape} differ in shape")
    m = appearance_margin(s)
    fired = m < params.theta
    return s + params.lam * fired[:, None] * L, m, fired


def restricted_argmax(fused: np.ndarray, ruled_out: np.ndarray | None) -> np.ndarray:
    """(Q,) argmax of (Q, C) fused scores over the classes not ruled out ((Q, C) bool or None)."""
    f = np.atleast_2d(np.asarray(fused, dtype=np.float64))
    if ruled_out is None:
        return np.argmax(f, axis=1)
    return np.argmax(np.where(np.atleast_2d(ruled_out), -np.inf, f), axis=1)


@dataclass(frozen=True)
class Decision:
    """One fused decision: class index, fused (C,) scores, appearance (C,) scores, margin,
    fired, and the (C,) bool classes the size ruled out (all False when none was)."""

    index: int
    fused_scores: np.ndarray
    appearance: np.ndarray
    margin: float
    fused: bool
    ruled_out: np.ndarray


def decide(appearance: np.ndarray, profiles: Sequence[SizeProfile | None], measurement: Measurement,
           params: FusionParams = FusionParams()) -> Decision:
    """Decision for one detection from its (C,) appearance scores and its measurement.

    A class without a size profile (enrolled without depth) makes the size evidence unusable
    for every class (the normalisation needs all of them). Ties in the fused score go to the
    lower class index (np.argmax)."""
    s = np.asarray(appearance, dtype=np.float64).reshape(-1)
    if len(profiles) != len(s):
        raise ValueError(f"{len(s)} appearance scores but {len(profiles)} size profiles")
    usable = all(p is not None for p in profiles)
    L = normalise_log_likelihoods(size_log_likelihoods(profiles, measurement) if usable else None, len(s))
    fused, m, fired = fuse(s[None], L[None], params)
    out = size_ruled_out(size_z_scores(profiles, measurement) if usable else None, params.rule_out_z)
    ruled_out = np.zeros(len(s), bool) if out is None else out
    return Decision(int(restricted_argmax(fused, ruled_out)[0]), fused[0], s, float(m[0]), bool(fired[0]), ruled_out)


@dataclass(frozen=True)
class Calibration:
    """Result of `calibrate`: chosen params, their accuracy, the full (theta x lambda) accuracy
    grid, and the objective maximised with its grid."""

    params: FusionParams
    accuracy: float
    thetas: np.ndarray
    lambdas: np.ndarray
    grid_accuracy: np.ndarray
    objective: str = "accuracy"
    grid_objective: np.ndarray | None = None   # the maximised objective over the grid (= grid_accuracy for "accuracy")


CALIBRATION_OBJECTIVES = ("accuracy", "log_posterior")


def true_class_log_posterior(fused: np.ndarray, labels: np.ndarray, tau: float) -> np.ndarray:
    """(Q,) log softmax(fused / tau) of each row's true class: the class posterior a cell gates
    its sure decisions on (cell.selection.posterior), for (Q, C) fused scores."""
    z = np.atleast_2d(np.asarray(fused, dtype=np.float64)) / tau
    y = np.asarray(labels).reshape(-1)
    return z[np.arange(len(y)), y] - logsumexp(z, axis=1)


def calibrate(scores: np.ndarray, L: np.ndarray, labels: np.ndarray,
              thetas: np.ndarray | None = None, lambdas: np.ndarray | None = None,
              prior: FusionParams = FusionParams(), objective: str = "accuracy",
              tau: float = 0.1) -> Calibration:
    """Grid search of (theta, lambda) maximising `objective` on labelled detections.

    objective "accuracy": the share of rows whose fused argmax is the label (the paper's).
    "log_posterior": the mean log posterior softmax(fused / tau) of the label, a proper score
    that rewards a right decision by how sure it is and punishes a sure wrong one: what a cell
    that acts only on sure decisions (posterior above a floor) needs. On held-out data that is
    mostly right anyway, accuracy is set by one or two rows and many settings tie, so it can
    choose a weight under which the size evidence never makes a look-alike pair sure (issue 15:
    onboard --live chose lambda 0.002 because one bad-mask view was right only there).

    scores, L: (Q, C) appearance scores and normalised size log-likelihoods; labels: (Q,) true
    class indices; tau: the posterior's temperature ("log_posterior" only). Calibration.accuracy
    is the chosen point's accuracy whatever the objective. Tie-break among grid points of equal
    (maximal) objective: the one closest to
    `prior` (the paper's theta = 0.12, lambda = 0.0173), in grid-normalised units (theta over
    the grid's span, log lambda over its span). Labelled data that cannot tell settings apart
    (e.g. RLI12, which holds no scale-degenerate pair) thus keep the paper's values instead of
    switching fusion off; data that can, move them.

    The default theta grid spans 0..1 in steps of 0.02: the margins of a unit-norm cosine head
    reach 0.7 (our K = 10 head: median 0.39 on RLI12), and a grid that stops short of them can
    only keep fusion off for a head's confident mistakes, whatever the labels say.
    """
    s = np.atleast_2d(np.asarray(scores, dtype=np.float64))
    Lm = np.atleast_2d(np.asarray(L, dtype=np.float64))
    y = np.asarray(labels).reshape(-1)
    if len(y) == 0 or len(y) != len(s):
        raise ValueError(f"calibration needs one label per detection, got {len(y)} labels for {len(s)} rows")
    thetas = np.linspace(0.0, 1.0, 51) if thetas is None else np.sort(np.asarray(thetas, dtype=np.float64))
    lambdas = np.geomspace(1e-3, 1.0, 31) if lambdas is None else np.sort(np.asarray(lambdas, dtype=np.float64))
    if objective not in CALIBRATION_OBJECTIVES:
        raise ValueError(f"calibration objective {objective!r}: use one of {', '.join(CALIBRATION_OBJECTIVES)}")
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"calibration tau must be a positive temperature, got {tau}")
    m = appearance_margin(s)
    acc = np.empty((len(thetas), len(lambdas)))
    obj = acc if objective == "accuracy" else np.empty_like(acc)
    for i, th in enumerate(thetas):
        fired = (m < th)[:, None]
        for j, lam in enumerate(lambdas):
            fused = s + lam * fired * Lm
            acc[i, j] = np.mean(np.argmax(fused, axis=1) == y)
            if objective == "log_posterior":
                obj[i, j] = np.mean(true_class_log_posterior(fused, y, tau))
    best = obj.max()
    ties = np.argwhere(obj == best)
    t_span = max(float(thetas[-1] - thetas[0]), 1e-12)
    l_span = max(float(np.log(lambdas[-1] / lambdas[0])), 1e-12)
    dist = (((thetas[ties[:, 0]] - prior.theta) / t_span) ** 2
            + (np.log(lambdas[ties[:, 1]] / prior.lam) / l_span) ** 2)
    i, j = ties[int(np.argmin(dist))]   # first of equals in row-major order: smaller theta, then lambda
    return Calibration(FusionParams(float(thetas[i]), float(lambdas[j])), float(acc[i, j]), thetas, lambdas, acc,
                       objective, obj)


def capture_set(existing_scores: np.ndarray, new_scores: np.ndarray) -> np.ndarray:
    """(Q,) bool: detections of existing classes captured by a newly enrolled class, i.e.
    max_n s_n > max_e s_e (Proposition 1); existing (Q, E), new (Q, N) appearance scores."""
    e = np.atleast_2d(np.asarray(existing_scores))
    n = np.atleast_2d(np.asarray(new_scores))
    return n.max(axis=1) > e.max(axis=1)
