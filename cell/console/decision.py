"""One decision as the console shows it: built in the cell's process when the console asks for it
(`decision_view`, on the link's thread), drawn and JPEG-encoded in the console's (`draw`).

What crosses the link is what the page needs and nothing the cell would have to compute twice:
the capture (RGB uint8, H x W x 3), the judgements without their masks (the drawing needs each
part's box, class, posterior, sure and fused; a mask is 0.9 MB at 1280 x 720), the highlighted
one with its role and mark, and the rows the page lists, whose true class (simulation) and
measured size against the class profile need the cell's SimTruth and recognizer.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cell.annotation import TargetMark, annotate, size_line


@dataclass(frozen=True)
class DecisionView:
    """A decision for the page: `rgb` the capture it was made on, `judgements` (cell.selection.
    Judgement, masks dropped), `highlight` (judgement index or None) drawn as `role` with
    `mark`, `rows` the recognitions as the page lists them, the cycle and state it came from,
    `at` the wall time (time.time(), s) the cell made it."""

    rgb: np.ndarray
    judgements: tuple
    highlight: int | None
    role: str
    mark: TargetMark | None
    rows: tuple[dict, ...]
    cycle: int
    state: str
    at: float


def decision_view(payload: dict, at: float, recognizer=None, truth=None) -> DecisionView | None:
    """The view of a runner's "decision" (cell.cycle.CellRunner._notify_decision's payload, made at
    wall time `at`, s); `recognizer` names the class profiles, `truth` (simulation:
    cell.cycle.SimTruth) the true class under each mask. None for a decision without a frame."""
    frame = payload["frame"]
    if frame is None:
        return None
    profiles = dict(zip(recognizer.class_names, recognizer.profiles)) if recognizer is not None else {}
    rows = []
    for j in payload["judgements"]:
        rec = j.recognition
        true = None
        if truth is not None:
            found = truth.identify(frame, rec.mask)
            true = found[1] if found is not None else "(no part)"
        rows.append({"index": j.index, "class": rec.fine_class, "posterior": float(j.posterior),
                     "margin": float(j.fused_margin) if np.isfinite(j.fused_margin) else None,
                     "sure": bool(j.sure), "why_not": j.why_not,
                     "size": size_line(rec, profiles.get(rec.fine_class)), "fused": bool(rec.fused),
                     "highlight": j.index == payload["highlight"], "role": payload["role"],
                     "true_class": true, "cycle": payload["cycle"], "state": payload["state"]})
    maskless = tuple(dataclasses.replace(j, recognition=dataclasses.replace(j.recognition, mask=None))
                     for j in payload["judgements"])
    return DecisionView(frame.rgb, maskless, payload["highlight"], payload["role"], payload["mark"], tuple(rows),
                        payload["cycle"], payload["state"], at)


def draw(view: DecisionView) -> np.ndarray:
    """The capture with every recognition drawn as the run's saved captures are (BGR uint8)."""
    return annotate(view.rgb, view.judgements, view.highlight, view.mark, role=view.role)
