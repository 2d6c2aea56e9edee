"""The live camera of a simulated cell for the console, rendered off the runner's thread.

`SimLiveView` renders the wrist D455 (or any named camera) of a SimWorld at `fps` on its own
thread, with its own MjData and renderer: each frame copies the world's joint positions (a
read of the arrays the runner steps, never a call into the runner's MjData), runs the kinematics
on the copy and renders it. The runner's physics, setpoints and captures are never waited on;
a torn copy (read while a physics step writes) can only misplace one frame by one step.
The frame carries the cell state and cycle (top left), so the page's still picture says what
the cell is doing; the recognitions are drawn on the decision channel (cell/console/hub.py).
"""
from __future__ import annotations

import gc
import threading
import time
from typing import Callable

import cv2
import mujoco
import numpy as np

from cell.annotation import FONT, draw_text_block, text_style
from sim.world import WRIST_CAMERA, SimWorld

LIVE_FPS = 4.0


class SimLiveView:
    """Publishes `world`'s `camera` to `hub` (ConsoleHub.publish, channel "live") at `fps`
    (frames per wall-clock second), at the camera's resolution; `caption()` gives the line drawn
    on each frame (e.g. the state)."""

    def __init__(self, world: SimWorld, hub, camera: str = WRIST_CAMERA, fps: float = LIVE_FPS,
                 caption: Callable[[], str] = lambda: ""):
        if fps <= 0:
            raise ValueError(f"the live view's fps must be positive, got {fps}")
        self.world, self.hub, self.camera, self.fps, self.caption = world, hub, camera, float(fps), caption
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console:live", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> "SimLiveView":
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            intr = self.world.camera_intrinsics(self.camera)
            model = self.world.model
            data = mujoco.MjData(model)
            renderer = mujoco.Renderer(model, intr.height, intr.width)
            st = text_style(intr.height)
            period = 1.0 / self.fps
            next_t = time.monotonic()
            try:
                while not self._stop.is_set():
                    data.qpos[:] = self.world.data.qpos       # one copy of the runner's joints
                    t_seen = time.time()
                    mujoco.mj_kinematics(model, data)
                    mujoco.mj_camlight(model, data)
                    renderer.update_scene(data, camera=self.camera)
                    bgr = cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2BGR)
                    text = self.caption()
                    if text:
                        w = cv2.getTextSize(text, FONT, st.scale, st.thickness)[0][0] + 2 * st.pad
                        draw_text_block(bgr, (0, 0, w, st.line_px + st.pad), [text], [(255, 255, 255)], st)
                    self.hub.publish("live", np.ascontiguousarray(bgr), t_seen)
                    self.frames += 1
                    next_t = max(next_t + period, time.monotonic())
                    self._stop.wait(max(0.0, next_t - time.monotonic()))
            finally:
                # free the GL context on the thread that made it current, and collect this thread's
                # garbage here: a renderer finalised later on another thread (during a parse) upset
                # CPython 3.11's AST recursion check ("AST constructor recursion depth mismatch")
                renderer.close()
                del renderer, data
                gc.collect()
        except BaseException as err:  # noqa: BLE001 - reported by the console, never raised into the cell
            self.error = err

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
