"""Evaluation statistics: McNemar's exact test, greedy class-agnostic IoU matching,
accuracy/confusion, the separability index S(A->B) and Proposition-1 interference."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.stats import binom


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: b, c discordant counts; p = min(1, 2 P[X <= min(b, c)]),
    X ~ Binomial(b + c, 1/2); p = 1 when b + c = 0."""
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    return float(min(1.0, 2.0 * binom.cdf(min(b, c), n, 0.5)))


def mcnemar(correct_a: np.ndarray, correct_b: np.ndarray) -> dict:
    """{"b": A right & B wrong, "c": A wrong & B right, "p"} on paired (Q,) bool correctness."""
    a, bb = np.asarray(correct_a, bool), np.asarray(correct_b, bool)
    if a.shape != bb.shape:
        raise ValueError(f"paired correctness arrays differ in shape: {a.shape} vs {bb.shape}")
    b = int(np.sum(a & ~bb))
    c = int(np.sum(~a & bb))
    return {"b": b, "c": c, "p": mcnemar_exact(b, c)}


def mask_iou_matrix(det_masks: Sequence[np.ndarray], gt_masks: Sequence[np.ndarray]) -> np.ndarray:
    """(D, G) IoU of bool masks."""
    out = np.zeros((len(det_masks), len(gt_masks)))
    if not len(det_masks) or not len(gt_masks):
        return out
    D = np.stack([np.asarray(m, bool).ravel() for m in det_masks]).astype(np.float32)
    G = np.stack([np.asarray(m, bool).ravel() for m in gt_masks]).astype(np.float32)
    inter = D @ G.T
    union = D.sum(1)[:, None] + G.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def greedy_match(ious: np.ndarray, scores: np.ndarray, thr: float = 0.5) -> list[tuple[int, int, float]]:
    """Detections in decreasing score order each take the unmatched ground truth of highest IoU
    if it is >= thr (class-agnostic). Returns [(det index, gt index, iou)]."""
    ious = np.asarray(ious, float)
    taken = np.zeros(ious.shape[1], bool)
    out = []
    for d in np.argsort(-np.asarray(scores, float), kind="stable"):
        if ious.shape[1] == 0:
            break
        cand = np.where(taken, -1.0, ious[d])
        g = int(np.argmax(cand))
        if cand[g] >= thr:
            taken[g] = True
            out.append((int(d), g, float(cand[g])))
    return out


def confusion(y_true: np.ndarray, y_pred: np.ndarray, n: int) -> np.ndarray:
    """(n, n) counts, rows = true class index, columns = predicted."""
    m = np.zeros((n, n), np.int64)
    np.add.at(m, (np.asarray(y_true, int), np.asarray(y_pred, int)), 1)
    return m


def separability(own: np.ndarray, other: np.ndarray) -> float:
    """S(A->B) = mean(m) / std(m), m = s_own - s_other over A's support crops (inf when std = 0
    and mean > 0)."""
    m = np.asarray(own, float) - np.asarray(other, float)
    sd = m.std(ddof=1) if len(m) > 1 else 0.0
    if sd <= 1e-12:
        return float("inf") if m.mean() > 0 else float("-inf") if m.mean() < 0 else 0.0
    return float(m.mean() / sd)


def separability_matrix(banks: Sequence[np.ndarray]) -> np.ndarray:
    """(C, C) S(A->B) of unit-row embedding banks (diagonal NaN): for each crop r of A,
    s_own = max similarity to A's other crops (leave-one-out), s_other = max similarity to B."""
    C = len(banks)
    S = np.full((C, C), np.nan)
    for a in range(C):
        A = np.asarray(banks[a], np.float32)
        if len(A) < 3:
            continue
        sim = A @ A.T
        np.fill_diagonal(sim, -np.inf)
        own = sim.max(axis=1)
        for b in range(C):
            if b != a:
                S[a, b] = separability(own, (A @ np.asarray(banks[b], np.float32).T).max(axis=1))
    return S


def interference(existing: np.ndarray, new: np.ndarray) -> np.ndarray:
    """(Q,) bool capture set of Proposition 1: max_n s_n > max_e s_e; existing (Q, E), new (Q, N)."""
    return np.asarray(new).max(axis=1) > np.asarray(existing).max(axis=1)
