"""The live camera of a simulated cell for the console, rendered in a process of its own.

Rendering 1280 x 720 with MuJoCo's software GL as the camera does (4x multisampling, 4096 px
shadow maps) costs about 0.36 s of CPU a frame on the development machine; in the cell's process
it would take turns with the streaming thread for the interpreter and the cores. So the live view
is a preview render (no multisampling, shadows or reflections: about 0.05 s a frame; the cell's
decisions are made, and drawn, on the camera's own full render) made in a child process at a
lower scheduling priority (`RENDER_NICE`), with its own copy of the world (rebuilt from the
world's WorldSpec):
a thread of the console copies the world's joint positions (`qpos`, one read of the arrays the
runner steps, never a call into the runner's MjData) into shared memory `fps` times a second and
asks for a frame; the child runs the kinematics on them, renders the wrist D455 (or any named
camera), draws the caption (the cell's state) and sends back the JPEG, which the thread publishes
on the hub's "live" channel; while no page is open it renders nothing. A torn copy (read while a physics step writes) can only misplace one
frame by one step; a frame the child has not finished is simply not waited for.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from multiprocessing import shared_memory
from typing import Callable

import numpy as np

from sim.world import WRIST_CAMERA, SimWorld

LIVE_FPS = 4.0
RENDER_NICE = 10           # the render process yields the cores to the cell's (Linux nice increment)
CHILD_START_TIMEOUT_S = 30.0


class SimLiveView:
    """Publishes `world`'s `camera` to `hub` (ConsoleHub.publish_jpeg, channel "live") at up to
    `fps` frames per wall-clock second at the camera's resolution; `caption()` gives the line
    drawn on each frame (e.g. the state). `frames`: how many were published."""

    def __init__(self, world: SimWorld, hub, camera: str = WRIST_CAMERA, fps: float = LIVE_FPS,
                 caption: Callable[[], str] = lambda: ""):
        if fps <= 0:
            raise ValueError(f"the live view's fps must be positive, got {fps}")
        self.world, self.hub, self.camera, self.fps, self.caption = world, hub, camera, float(fps), caption
        self.frames = 0
        self.error: str = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console:live", daemon=True)

    def start(self) -> "SimLiveView":
        self._thread.start()
        return self

    def _run(self) -> None:
        qpos = self.world.data.qpos
        shm = shared_memory.SharedMemory(create=True, size=qpos.nbytes)
        shared = np.ndarray(qpos.shape, dtype=qpos.dtype, buffer=shm.buf)
        ctx = mp.get_context("spawn")
        ours, theirs = ctx.Pipe()
        child = ctx.Process(target=_render_process, args=(self.world.spec, self.camera, shm.name, theirs, RENDER_NICE),
                            name="console-live-render", daemon=True)
        try:
            child.start()
            if not ours.poll(CHILD_START_TIMEOUT_S):
                raise RuntimeError(f"the live view's render process did not start within {CHILD_START_TIMEOUT_S:g} s")
            width, height = ours.recv()
            period = 1.0 / self.fps
            next_t = time.monotonic()
            while not self._stop.is_set():
                if not self.hub.watchers:                 # no page open: render nothing
                    self._stop.wait(period)
                    continue
                shared[:] = qpos                          # one copy of the runner's joints
                t_seen = time.time()
                ours.send(self.caption())
                while not ours.poll(0.1):                 # a frame in progress: wait for it, not for the cell
                    if self._stop.is_set() or not child.is_alive():
                        return
                jpeg = ours.recv_bytes()
                self.hub.publish_jpeg("live", jpeg, t_seen, width, height)
                self.frames += 1
                next_t = max(next_t + period, time.monotonic())
                self._stop.wait(max(0.0, next_t - time.monotonic()))
        except (OSError, EOFError, RuntimeError) as err:   # reported on the page's info, never raised into the cell
            self.error = f"live view stopped: {err}"
        finally:
            try:
                ours.send(None)
            except (OSError, BrokenPipeError):
                pass
            child.join(timeout=5.0)
            if child.is_alive():
                child.terminate()
            ours.close()
            del shared
            shm.close()
            shm.unlink()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


def _render_process(spec, camera: str, shm_name: str, conn, nice: int) -> None:
    """The child, at `nice` (a Linux nice increment): its own SimWorld from `spec`; per request
    (the caption; None ends it) render the camera at the joints in shared memory and send back
    the JPEG."""
    import cv2
    import mujoco

    from cell.annotation import FONT, draw_text_block, text_style
    from cell.console.hub import encode_jpeg

    os.nice(nice)
    world = SimWorld(spec)
    world.model.vis.quality.offsamples = 0        # a preview: no multisampling (before the GL context)
    shm = shared_memory.SharedMemory(name=shm_name)
    qpos = np.ndarray(world.data.qpos.shape, dtype=world.data.qpos.dtype, buffer=shm.buf)
    intr = world.camera_intrinsics(camera)
    renderer = mujoco.Renderer(world.model, intr.height, intr.width)
    st = text_style(intr.height)
    conn.send((intr.width, intr.height))
    try:
        while True:
            caption = conn.recv()
            if caption is None:
                return
            world.data.qpos[:] = qpos
            mujoco.mj_kinematics(world.model, world.data)
            mujoco.mj_camlight(world.model, world.data)
            renderer.update_scene(world.data, camera=camera)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            bgr = cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2BGR)
            if caption:
                w = cv2.getTextSize(caption, FONT, st.scale, st.thickness)[0][0] + 2 * st.pad
                draw_text_block(bgr, (0, 0, w, st.line_px + st.pad), [caption], [(255, 255, 255)], st)
            conn.send_bytes(encode_jpeg(np.ascontiguousarray(bgr)))
    except (EOFError, OSError):
        return                                  # the console went away
    finally:
        renderer.close()
        del qpos
        shm.close()
