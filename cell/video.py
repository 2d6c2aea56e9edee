"""`--record run.mp4`: a video of a dry run from the simulation's scene camera, annotated.

Frames are taken every `1 / fps` s of simulated arm motion (the arm's observer hook); each
frame carries the legend (top left), the cell state, the cycle and the target (bottom left) and,
as an inset of half the frame's width (bottom right), the parts' region of the last wrist-camera
capture (focus_region: not downscaled when the parts fit) annotated at the inset's own size
(cell/annotation.py), so its labels keep their legible height.

Off the control loop: the observer only copies the world's joint positions and the overlay (the
inset is annotated once per capture and target, not per frame); a worker thread renders them
with its own MjData and renderer, without shadows and reflections (a software renderer spends
most of a frame on them), and writes the file. The control loop waits only when the worker is
`QUEUE_FRAMES` frames behind. bench/bench_cell.py --record-cost measures what recording costs.
"""
from __future__ import annotations

import queue
import threading
from pathlib import Path

import cv2
import mujoco
import numpy as np

from cell.annotation import (FONT, annotate, cycle_target_mark, draw_legend, draw_text_block, focus_region,
                             text_style)
from sim.world import SCENE_CAMERA, SimWorld

QUEUE_FRAMES = 32


class SceneRecorder:
    """Writes an MP4 (mp4v) of `size` (w, h) px at `fps`, one frame per `1 / fps` s of simulated
    motion; 1280 x 720 by default, so the inset (a 640 x 360 capture) keeps legible labels."""

    def __init__(self, path: str | Path, fps: float = 10.0, size: tuple[int, int] = (1280, 720)):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.size = size
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not self._writer.isOpened():
            raise RuntimeError(f"cannot open {self.path} for writing an MP4; check the folder is writable")
        self._next_t = 0.0
        self.frames = 0
        self._inset_key: tuple | None = None
        self._inset: np.ndarray | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self._worker: threading.Thread | None = None
        self._error: BaseException | None = None

    def attach(self, world: SimWorld, runner, arm) -> None:
        """Record from `world` whenever `arm` streams (SimArm observer) while `runner` runs."""
        self._world, self._runner = world, runner
        intr = world.camera_intrinsics(SCENE_CAMERA)
        self._scene_wh = (intr.width, intr.height)
        self._next_t = world.data.time
        arm.observer = self._on_motion
        arm.observe_every = max(1, int(round(1.0 / (self.fps * arm.control_period_s))))
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="scene-recorder", daemon=True)
            self._worker.start()

    def _on_motion(self, t_sim: float) -> None:
        if t_sim + 1e-9 < self._next_t:
            return
        self._next_t = t_sim + 1.0 / self.fps
        if self._error is not None:
            raise RuntimeError(f"recording {self.path} failed: {self._error}") from self._error
        self._queue.put((self._world.model, self._scene_wh, self._world.data.qpos.copy(), *self._overlay()))

    def _overlay(self) -> tuple[str, np.ndarray | None]:
        """The state line and the inset (BGR, half the frame's size, or None before a capture) of
        the runner's present cycle; the inset is annotated again only when its capture or target changes."""
        cycle = self._runner._cycle
        text = f"{self._runner.state.value}  cycle {cycle.index}"
        if cycle.target is not None:
            text += f"  target {cycle.target.recognition.fine_class} ({cycle.target.posterior:.2f})"
        if cycle.frame is None or not cycle.judgements:
            return text, None
        key = (id(cycle.frame), len(cycle.judgements), cycle.target.index if cycle.target else None,
               None if getattr(cycle, "p_base", None) is None else tuple(cycle.p_base))
        if key != self._inset_key:
            dev = self._runner.dev
            w, h = self.size[0] // 2, self.size[1] // 2
            capture_wh = (cycle.frame.rgb.shape[1], cycle.frame.rgb.shape[0])
            self._inset = annotate(cycle.frame.rgb, cycle.judgements, cycle.target.index if cycle.target else None,
                                   cycle_target_mark(cycle, dev.T_flange_cam, dev.recognizer), size=(w, h),
                                   region=focus_region(cycle.judgements, capture_wh, (w, h)), legend=False)
            self._inset_key = key
        return text, self._inset

    def frame(self, scene_rgb: np.ndarray, text: str, inset: np.ndarray | None) -> np.ndarray:
        """One video frame (BGR, `size`) from a scene camera image (RGB) and the overlay."""
        img = cv2.resize(cv2.cvtColor(scene_rgb, cv2.COLOR_RGB2BGR), self.size)
        st = text_style(self.size[1])
        draw_legend(img, st)
        if inset is not None:
            h, w = inset.shape[:2]
            img[-h:, -w:] = inset
            cv2.rectangle(img, (self.size[0] - w - 1, self.size[1] - h - 1), self.size, (255, 255, 255), 1)
        tw = cv2.getTextSize(text, FONT, st.scale, st.thickness)[0][0] + 2 * st.pad
        draw_text_block(img, (0, self.size[1] - st.line_px - st.pad, tw, self.size[1]), [text], [(255, 255, 255)], st)
        return np.ascontiguousarray(img)

    def _work(self) -> None:
        """The worker: render each queued state with its own data and renderer (made on this
        thread, which owns its GL context), then write the frame; None ends it."""
        model = renderer = data = None
        try:
            while (item := self._queue.get()) is not None:
                item_model, (w, h), qpos, text, inset = item
                if item_model is not model:
                    if renderer is not None:
                        renderer.close()
                    model, data = item_model, mujoco.MjData(item_model)
                    renderer = mujoco.Renderer(model, height=h, width=w)
                data.qpos[:] = qpos
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=SCENE_CAMERA)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                self._writer.write(self.frame(renderer.render(), text, inset))
                self.frames += 1
        except BaseException as err:  # noqa: BLE001 - reported to the control thread, which raises it
            self._error = err
            while self._queue.get() is not None:   # let the control loop go on; close() raises
                pass
        finally:
            if renderer is not None:
                renderer.close()

    def close(self) -> None:
        """Render what is queued, close the file; raises what made the worker fail."""
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._worker = None
        self._writer.release()
        if self._error is not None:
            raise RuntimeError(f"recording {self.path} failed: {self._error}") from self._error
