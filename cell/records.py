"""Run records: a run directory with one JSONL line per cycle, annotated captures, a summary.

    <run_dir>/cycles.jsonl       one JSON object per cycle (states with timestamps, recognitions,
                                 target, base-frame point, plan duration, tracking error, outcome,
                                 `second_looks`: where each second look went and what each view decided)
    <run_dir>/captures/sK_cNNN.png  capture of scene K, cycle NNN with boxes, labels and a legend
                                 (cell/annotation.py); the target's point, size and pointing error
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

from cell.annotation import TARGET, TargetMark, annotate
from cell.report import to_plain
from cell.selection import Judgement


def new_run_dir(root: str | Path = "runs", name: str = "run") -> Path:
    """A fresh directory runs/<name>-YYYYmmdd-HHMMSS[-k], claimed by creating it: two runs started
    in the same second (two processes sharing a runs folder, as bench_deploy's parallel scenes do)
    get one each."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{name}-{stamp}"
    base.parent.mkdir(parents=True, exist_ok=True)
    path, k = base, 0
    while True:
        try:
            path.mkdir()
        except FileExistsError:
            k += 1
            path = Path(f"{base}-{k}")
            continue
        (path / "captures").mkdir()
        return path


class RunRecorder:
    """Appends cycle records and images to a run directory; every write is flushed at once."""

    def __init__(self, run_dir: Path, scene: int = 1):
        """`scene`: the scene's number in its run, from 1 (as the progress lines count them)."""
        self.run_dir = Path(run_dir)
        self.scene = scene
        (self.run_dir / "captures").mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.run_dir / "cycles.jsonl", "a", buffering=1)
        self.cycles: list[dict] = []

    def capture_image(self, cycle: int, rgb: np.ndarray, judgements: Sequence[Judgement],
                      target_index: int | None, suffix: str = "", mark: TargetMark | None = None,
                      role: str = TARGET) -> Path:
        """Write the annotated capture; `target_index` is drawn as `role` with `mark` (cell/annotation.py)."""
        path = self.run_dir / "captures" / f"s{self.scene}_c{cycle:03d}{suffix}.png"
        cv2.imwrite(str(path), annotate(rgb, judgements, target_index, mark, role))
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
    """One screen: a line per cycle (scene and cycle numbered from 1, as the progress lines;
    target, outcome, pointing error, and its time in two honest columns: the arm's motion in
    simulated seconds, the cell's computing in wall-clock seconds on this machine); "+look"
    marks a cycle that pointed after a second look, "looked N" one whose N second looks left
    the parts not sure."""
    lines = [f"{'scene':>5} {'cycle':>5}  {'target':<10} {'true':<10} {'outcome':<24} {'point err':>9}  "
             f"{'motion s (sim)':>14} {'compute s (wall)':>16}"]
    for c in cycles:
        err = c.get("pointing_error_mm")
        looks = [k["status"] for k in c.get("second_looks", []) if k["status"] in ("resolved", "not_sure")]
        outcome = c["outcome"] + (" +look" if "resolved" in looks else f" looked {len(looks)}" if looks else "")
        lines.append(f"{c.get('scene', 1):>5} {c['cycle']:>5}  {str(c.get('target_class') or '-'):<10} "
                     f"{str(c.get('true_class') or '-'):<10} {outcome:<24} "
                     f"{'-' if err is None else f'{err:.2f} mm':>9}  "
                     f"{c.get('motion_time_s', 0.0):>14.2f} {c.get('compute_time_s', 0.0):>16.2f}")
    return "\n".join(lines)
