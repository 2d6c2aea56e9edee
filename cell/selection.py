"""Which recognised part the arm points at, and when it must refuse ("not sure").

A recognition is *sure* when its fused score margin (top1 - top2) is at least `min_margin`,
its class posterior softmax(scores / tau) is at least `min_posterior`, and, if size evidence
was part of the decision (fusion fired), its metric measurement is reliable. Anything else is
recorded as "not sure" and never pointed at.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from perception.recognizer import Recognition

POSTERIOR_TAU = 0.1   # the soft nearest-neighbour temperature the head is trained with (perception/head.py)


@dataclass(frozen=True)
class Judgement:
    """A recognition with the cell's verdict on it."""

    index: int
    recognition: Recognition
    fused_margin: float
    posterior: float
    sure: bool
    why_not: str = ""


def fused_margin(rec: Recognition) -> float:
    s = sorted(rec.scores.values(), reverse=True)
    return float(s[0] - s[1]) if len(s) > 1 else float("inf")


def posterior(rec: Recognition, tau: float = POSTERIOR_TAU) -> float:
    names = list(rec.scores)
    logits = np.array([rec.scores[n] for n in names]) / tau
    p = np.exp(logits - logits.max())
    p /= p.sum()
    return float(p[names.index(rec.fine_class)])


def judge(recognitions: Sequence[Recognition], min_margin: float, min_posterior: float) -> list[Judgement]:
    """Judge every recognition against the floors (see module docstring)."""
    out = []
    for i, rec in enumerate(recognitions):
        margin, post = fused_margin(rec), posterior(rec)
        why = ""
        if margin < min_margin:
            why = f"ambiguous: score margin {margin:.3f} < {min_margin:.3f}"
        elif post < min_posterior:
            why = f"ambiguous: posterior {post:.2f} < {min_posterior:.2f}"
        elif rec.fused and rec.unreliable_reason:
            why = f"size evidence needed but unreliable: {rec.unreliable_reason}"
        out.append(Judgement(i, rec, margin, post, sure=not why, why_not=why))
    return out


def select_target(judgements: Sequence[Judgement], policy: str, requested_class: str = "",
                  skip: Sequence[int] = ()) -> Judgement | None:
    """The judgement to point at under `policy`, or None when no sure candidate exists.

    most_confident: the sure part with the highest posterior; requested_class: the most
    confident sure part of that class; sweep: like most_confident (the cycle repeats until no
    sure part is left). `skip` lists recognition indices already tried this capture.
    """
    sure = [j for j in judgements if j.sure and j.index not in skip]
    if policy == "requested_class":
        sure = [j for j in sure if j.recognition.fine_class == requested_class]
    elif policy not in ("most_confident", "sweep"):
        raise ValueError(f"unknown selection policy {policy!r}")
    return max(sure, key=lambda j: j.posterior, default=None)
