"""`--record run.mp4`: a video of a dry run from the simulation's scene camera, annotated.

Frames are rendered every `every_s` of simulated arm motion (the arm's observer hook); each
frame carries the cell state, the cycle, the target and, as an inset, the last annotated
wrist-camera capture.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cell.records import annotate
from sim.world import SCENE_CAMERA, SimWorld


class SceneRecorder:
    """Writes an MP4 (mp4v) at `fps`, one frame per `1 / fps` s of simulated motion."""

    def __init__(self, path: str | Path, fps: float = 15.0, size: tuple[int, int] = (960, 540)):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.size = size
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not self._writer.isOpened():
            raise RuntimeError(f"cannot open {self.path} for writing an MP4; check the folder is writable")
        self._next_t = 0.0
        self.frames = 0

    def attach(self, world: SimWorld, runner, arm) -> None:
        """Render from `world` whenever `arm` streams (SimArm observer) while `runner` runs."""
        self._world, self._runner = world, runner
        self._next_t = world.data.time
        arm.observer = self._on_motion
        arm.observe_every = max(1, int(round(1.0 / (self.fps * arm.control_period_s))))

    def _on_motion(self, t_sim: float) -> None:
        if t_sim + 1e-9 < self._next_t:
            return
        self._next_t = t_sim + 1.0 / self.fps
        rgb, _, _ = self._world.render(SCENE_CAMERA, depth=False, segmentation=False)
        img = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), self.size)
        cycle = self._runner._cycle
        text = f"{self._runner.state.value}  cycle {cycle.index}"
        if cycle.target is not None:
            text += f"  target {cycle.target.recognition.fine_class} ({cycle.target.posterior:.2f})"
        cv2.putText(img, text, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        if cycle.frame is not None and cycle.judgements:
            inset = annotate(cycle.frame.rgb, cycle.judgements, cycle.target.index if cycle.target else None)
            w = self.size[0] // 3
            h = int(round(w * inset.shape[0] / inset.shape[1]))
            img[-h - 8:-8, -w - 8:-8] = cv2.resize(inset, (w, h))
        self._writer.write(np.ascontiguousarray(img))
        self.frames += 1

    def close(self) -> None:
        self._writer.release()
