"""The live camera of a simulated cell, in the console's process: a relay thread there and a render
process of its own.

Rendering 1280 x 720 with MuJoCo's software GL as the camera does (4x multisampling, 4096 px
shadow maps) costs about 0.36 s of CPU a frame on the development machine. So the live view is a
preview render (no multisampling, shadows or reflections: about 0.05 s a frame; the cell's
decisions are made, and drawn, on the camera's own full render) made in a child process
below every ordinary process (`lowest_priority`: the cell's threads always first), with its own
copy of the world, built from the WorldSpec of the scene the cell shows (cell.console.link.CellLink.show).
While a page is open, the relay asks the cell for the joint positions (`qpos`: a copy the cell's
link thread reads off the arrays the runner steps) `fps` times a second and sends them with the
caption (the cell's state) to the child, which runs the kinematics, renders the wrist D455 (or
the camera the cell named; joints that have not moved since the last frame, as between the
captures of a run through the loopback controller, are not rendered again), draws the caption
and sends back the JPEG; the relay publishes it
on the hub's "live" channel. A new scene rebuilds the child's world. While no page is open, or
no scene is shown (hardware), nothing is asked or rendered. A torn copy (read while a physics
step writes) can only misplace one frame by one step; a frame the child has not finished is
simply not waited for by anyone but the relay.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
import time

import numpy as np

from cell.console.client import CellClient, CellGone

LIVE_FPS = 4.0
CHILD_START_TIMEOUT_S = 30.0


class LiveView:
    """Publishes the cell's shown scene to `hub` (cell.console.hub.ConsoleHub, channel "live") at
    up to `fps` frames per wall-clock second at the camera's resolution, with `hub.caption()` on
    each. `frames`: how many were published."""

    def __init__(self, hub, client: CellClient, fps: float = LIVE_FPS):
        if fps <= 0:
            raise ValueError(f"the live view's fps must be positive, got {fps}")
        self.hub, self.client, self.fps = hub, client, float(fps)
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console:live", daemon=True)

    def start(self) -> "LiveView":
        self._thread.start()
        return self

    def _run(self) -> None:
        ctx = mp.get_context("spawn")
        ours = child = None                          # the render process, started for the first scene shown
        period, scene, size = 1.0 / self.fps, 0, (0, 0)
        try:
            next_t = time.monotonic()
            while not self._stop.is_set():
                if not self.hub.watchers or not self.hub.scene:     # no page open, or nothing to show
                    self._stop.wait(period)
                    continue
                joints = self.client.call("joints")
                t_seen = time.time()
                if joints["qpos"] is None:
                    self._stop.wait(period)
                    continue
                if joints["scene"] != scene:
                    shown = self.client.call("scene")
                    if shown["spec"] is None:
                        continue
                    if child is None:
                        ours, theirs = ctx.Pipe()
                        child = ctx.Process(target=_render_process, args=(theirs,),
                                            name="console-live-render", daemon=True)
                        child.start()
                        theirs.close()
                    ours.send(("scene", shown["spec"], shown["camera"]))
                    if not self._answer(ours, child, CHILD_START_TIMEOUT_S):
                        raise RuntimeError(f"the render process did not build the scene within "
                                           f"{CHILD_START_TIMEOUT_S:g} s")
                    scene, size = shown["scene"], ours.recv()
                    continue                          # the joints of the scene now shown, next time round
                ours.send(("frame", self.hub.caption(), joints["qpos"]))
                if not self._answer(ours, child):
                    return
                self.hub.publish_jpeg("live", ours.recv_bytes(), t_seen, *size)
                self.frames += 1
                next_t = max(next_t + period, time.monotonic())
                self._stop.wait(max(0.0, next_t - time.monotonic()))
        except CellGone:
            return                                    # the cell has gone: the process ends with its events
        except (OSError, EOFError, RuntimeError) as err:
            print(f"operator console: the live view stopped: {err}", file=sys.stderr)
        finally:
            if child is not None:
                try:
                    ours.send(None)
                except OSError:
                    pass
                child.join(timeout=5.0)
                if child.is_alive():
                    child.terminate()
                ours.close()

    def _answer(self, conn, child, timeout_s: float = float("inf")) -> bool:
        """Wait (up to timeout_s) for the child's answer; False when stopped or the child died."""
        deadline = time.monotonic() + timeout_s
        while not conn.poll(0.1):                    # a frame in progress: wait for it, not for the cell
            if self._stop.is_set() or not child.is_alive() or time.monotonic() > deadline:
                return False
        return True

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


def lowest_priority() -> None:
    """Run this process below every ordinary one: Linux's SCHED_IDLE, which gets the cores only
    when nothing else wants them, however niced the others are (a cell run under `nice -n 19`
    included); a nice of 19 where that policy is missing."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        os.nice(19)


def _render_process(conn) -> None:
    """The child, below every ordinary process (lowest_priority): per ("scene", spec, camera) its
    own SimWorld (answered with the camera's (width, height)), per ("frame", caption, qpos) the camera at those
    joints with the caption drawn (answered with the JPEG; joints equal to the last frame's are
    not rendered again, only captioned); None ends it, as does the relay's end closing."""
    os.environ["LP_NUM_THREADS"] = "1"         # Mesa's software GL on one core at a time, not every core in bursts
    import cv2
    import mujoco

    from cell.annotation import FONT, draw_text_block, text_style
    from cell.console.hub import encode_jpeg
    from sim.world import WRIST_CAMERA, SimWorld

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the cell's: this ends with the console
    lowest_priority()
    renderer = rendered = None                    # rendered: (qpos, BGR image) of the last render
    try:
        while True:
            message = conn.recv()
            if message is None:
                return
            if message[0] == "scene":
                if renderer is not None:
                    renderer.close()
                world, camera = SimWorld(message[1]), message[2] or WRIST_CAMERA
                world.model.vis.quality.offsamples = 0        # a preview: no multisampling (before the GL context)
                intr = world.camera_intrinsics(camera)
                renderer, rendered = mujoco.Renderer(world.model, intr.height, intr.width), None
                st = text_style(intr.height)
                conn.send((intr.width, intr.height))
                continue
            _, caption, qpos = message
            if rendered is None or not np.array_equal(rendered[0], qpos):
                world.data.qpos[:] = qpos
                mujoco.mj_kinematics(world.model, world.data)
                mujoco.mj_camlight(world.model, world.data)
                renderer.update_scene(world.data, camera=camera)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                rendered = (qpos, cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2BGR))
            bgr = rendered[1].copy()
            if caption:
                w = cv2.getTextSize(caption, FONT, st.scale, st.thickness)[0][0] + 2 * st.pad
                draw_text_block(bgr, (0, 0, w, st.line_px + st.pad), [caption], [(255, 255, 255)], st)
            conn.send_bytes(encode_jpeg(bgr))
    except (EOFError, OSError):
        return                                  # the console went away
    finally:
        if renderer is not None:
            renderer.close()
