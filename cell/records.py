"""Run records: a run directory with one JSONL line per cycle, annotated captures, a summary.

    <run_dir>/cycles.jsonl       one JSON object per cycle (states with timestamps, recognitions,
                                 target, base-frame point, plan duration, tracking error, outcome,
                                 `second_looks`: where each second look went and what each view decided)
    <run_dir>/captures/sK_cNNN.png  capture of scene K, cycle NNN with boxes, labels (orange = not sure)
    <run_dir>/captures/sK_cNNN_lookM.png  the cycle's M-th second look (the looked-at part highlighted)
    <run_dir>/summary.json       the run's summary (what `--report` also writes)
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from cell.report import to_plain
from cell.selection import Judgement

SURE_BGR = (60, 200, 60)
TARGET_BGR = (255, 200, 0)
NOT_SURE_BGR = (0, 140, 255)       # the paper's orange box for uncertain recognitions


def new_run_dir(root: str | Path = "runs", name: str = "run") -> Path:
    """A fresh directory runs/<name>-YYYYmmdd-HHMMSS[-k]."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{name}-{stamp}"
    path, k = base, 1
    while path.exists():
        path = Path(f"{base}-{k}")
        k += 1
    (path / "captures").mkdir(parents=True)
    return path


def annotate(rgb: np.ndarray, judgements: Sequence[Judgement], target_index: int | None) -> np.ndarray:
    """BGR image with each recognition's box, class and confidence; the target highlighted."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    scale = max(0.4, img.shape[1] / 1600)
    for j in judgements:
        r = j.recognition
        x0, y0, x1, y1 = (int(round(v)) for v in r.box)
        colour = TARGET_BGR if j.index == target_index else (SURE_BGR if j.sure else NOT_SURE_BGR)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 2 if j.index != target_index else 3)
        label = f"{r.fine_class} {j.posterior:.2f}" + ("" if j.sure else " ?") + (" +size" if r.fused else "")
        cv2.putText(img, label, (x0, max(12, y0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return img


class RunRecorder:
    """Appends cycle records and images to a run directory; every write is flushed at once."""

    def __init__(self, run_dir: Path, scene: int = 0):
        self.run_dir = Path(run_dir)
        self.scene = scene
        (self.run_dir / "captures").mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.run_dir / "cycles.jsonl", "a", buffering=1)
        self.cycles: list[dict] = []

    def capture_image(self, cycle: int, rgb: np.ndarray, judgements: Sequence[Judgement],
                      target_index: int | None, suffix: str = "") -> Path:
        path = self.run_dir / "captures" / f"s{self.scene}_c{cycle:03d}{suffix}.png"
        cv2.imwrite(str(path), annotate(rgb, judgements, target_index))
        return path

    def write_cycle(self, record: dict) -> None:
        record = {"scene": self.scene, **record}
        self.cycles.append(record)
        self._jsonl.write(json.dumps(to_plain(record)) + "\n")
        self._jsonl.flush()

    def write_summary(self, summary: dict) -> Path:
        path = self.run_dir / "summary.json"
        path.write_text(json.dumps(to_plain(summary), indent=2) + "\n")
        return path

    def close(self) -> None:
        if not self._jsonl.closed:
            self._jsonl.close()


def summary_table(cycles: Sequence[dict]) -> str:
    """One screen: a line per cycle (target, outcome, error, time); "+look" marks a cycle that
    pointed after a second look, "looked N" one whose N second looks left the parts not sure."""
    lines = [f"{'scene':>5} {'cycle':>5}  {'target':<10} {'true':<10} {'outcome':<24} {'point err':>9}  {'cycle s':>7}"]
    for c in cycles:
        err = c.get("pointing_error_mm")
        looks = [k["status"] for k in c.get("second_looks", []) if k["status"] in ("resolved", "not_sure")]
        outcome = c["outcome"] + (" +look" if "resolved" in looks else f" looked {len(looks)}" if looks else "")
        lines.append(f"{c.get('scene', 0):>5} {c['cycle']:>5}  {str(c.get('target_class') or '-'):<10} {str(c.get('true_class') or '-'):<10} "
                     f"{outcome:<24} {'-' if err is None else f'{err:.2f} mm':>9}  "
                     f"{c.get('cycle_time_s', 0.0):>7.2f}")
    return "\n".join(lines)
