"""The simulated wrist D455: renders the MuJoCo world into `RGBDFrame`s with the noise model.

Implements the `perception.frames.Camera` protocol. Each frame carries the arm's joint vector at
capture (`frame.q`), its render time on the simulation clock (`timestamp`, SIM_TIME; a render is
an instantaneous exposure, so `exposure_start == timestamp`) and, sim only, ground truth in
`frame.meta`: `instance_ids` (int16 H x W, -1 = no part, k = part instance k), `classes` (class
name per instance), `T_world_cam`, `depth_clean` (noise-free depth, m).

It copies the hardware path's unpleasant parts:
- Streaming (`on_world_time`, wired as the arm's observer): while the world runs, the camera
  exposes a frame every 1/fps s and keeps the newest unread one, as librealsense's pipeline
  queue (one frame set) does (its world state is kept and rendered only if a capture reads it); `capture` returns that one first, however old. Unwired, every
  capture renders the world as it is now.
- Cost accounting: `render_wall_s` sums the wall time (s) its renders took (CPU rendering, a
  simulator cost the D455 does not have: it streams frames whatever the host does) and
  `latency_s` the D455's own latency (s) for the frames it delivered: a frame rendered for a
  capture (the world as it is now) counts `frame_latency_s`, by default two frame periods (the
  wait for the next exposure to start, then its exposure and transfer, each up to 1/fps); a
  frame the pipeline had already queued counts nothing (the host reads it at once).
- USB loss (`unplug`, `schedule_unplug`, `replug`, on the simulation clock): a capture while
  unplugged waits its timeout, then recovers as perception.realsense.RealSenseCamera does
  (perception.reconnect: the same window, polls and settle time), the world running on while
  the host waits; the device back within the window is restarted and checked (another serial
  is refused with CameraChanged), otherwise CameraDisconnected.
"""
from __future__ import annotations

import time

import mujoco
import numpy as np

from perception.frames import (CameraChanged, CameraDisconnected, CameraError, CameraTimeout, Intrinsics,
                               RGBDFrame, TimestampDomain)
from perception.reconnect import ReconnectPolicy, wait_for_device
from sim.d455 import DepthNoiseModel
from sim.world import PHYSICS_DT, WRIST_CAMERA, SimWorld

SIM_SERIAL = "sim-d455"
SIM_NAME = "Intel RealSense D455 (simulated)"   # as librealsense names the real one, marked


class SimCamera:
    """RGB-D camera `camera` of a SimWorld. `noise=None` gives clean renders.

    `stall_after` (test hook): after that many frames the camera stops delivering and
    `capture` raises CameraTimeout, as a stalled USB stream does. `events` lists every loss /
    reconnect / give-up (sim time `t`), for the run's records.
    """

    def __init__(self, world: SimWorld, rng: np.random.Generator, camera: str = WRIST_CAMERA,
                 noise: DepthNoiseModel | None = DepthNoiseModel(), stall_after: int | None = None,
                 fps: float = 30.0, reconnect: ReconnectPolicy = ReconnectPolicy(), warmup_frames: int = 30):
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.world = world
        self.camera = camera
        self.noise = noise
        self.rng = rng
        self.stall_after = stall_after
        self.fps = float(fps)
        self.reconnect = reconnect
        self.warmup_frames = int(warmup_frames)
        self.frames_delivered = 0
        self.frame_latency_s = 2.0 / self.fps
        self.render_wall_s = 0.0                 # wall time of every render so far (s)
        self.latency_s = 0.0                     # the D455's latency for the frames delivered (s)
        self.events: list[dict] = []
        self.serial = SIM_SERIAL
        self.name = SIM_NAME
        self._started = False
        self._pending: tuple[float, np.ndarray] | None = None   # the queue's frame set: (exposure time s, qpos)
        self._last_exposure = -np.inf
        self._unplugged: list[tuple[float, float, str]] = []   # (from, until, serial plugged back), sim s
        self._pinned: tuple[str, Intrinsics] | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.world.camera_intrinsics(self.camera)

    # ------------------------------------------------------------------ USB
    def _now(self) -> float:
        return float(self.world.data.time)

    def clock(self) -> tuple[float, TimestampDomain]:
        """Now on the simulation clock (s), which frames are stamped on."""
        return self._now(), TimestampDomain.SIM_TIME

    def schedule_unplug(self, at_s: float, for_s: float, replug_serial: str | None = None) -> None:
        """The cable is pulled at sim time at_s and pushed back for_s later (a camera with
        `replug_serial` comes back, default the same one)."""
        if for_s <= 0:
            raise ValueError(f"an unplug lasts a positive time, got {for_s} s")
        self._unplugged.append((float(at_s), float(at_s) + float(for_s), replug_serial or self.serial))

    def unplug(self, for_s: float = np.inf, replug_serial: str | None = None) -> None:
        """Pull the cable now (sim time), for for_s seconds (default: until `replug`)."""
        self.schedule_unplug(self._now(), for_s, replug_serial)

    def replug(self, serial: str | None = None) -> None:
        """Push the cable back now (a camera with `serial`, default the same one)."""
        now = self._now()
        self._unplugged = [(a, min(b, now), serial or s) if a <= now < b else (a, b, s)
                           for a, b, s in self._unplugged]

    def plugged(self) -> bool:
        """Whether a camera is on the bus at the current sim time; a re-plug brings its serial."""
        now = self._now()
        for a, b, s in self._unplugged:
            if a <= now < b:
                return False
            if now >= b:
                self.serial = s
        return True

    def _pass(self, seconds: float) -> None:
        """The host blocks for `seconds`; the world (arm held by its servos, parts) runs on."""
        if seconds > 0:                # whole physics steps, at least the time asked (and at least one)
            self.world.step(max(1, int(np.ceil(seconds / PHYSICS_DT - 1e-9))))

    # ------------------------------------------------------------------ protocol
    def start(self) -> None:
        """Open the stream: CameraError with no camera on the bus (a restart first waits the
        reconnect window for it, as the driver does), CameraChanged when the camera is not the one
        (serial, intrinsics) the first start found. Idempotent."""
        self._start(self.reconnect.window_s if self._pinned is not None else 0.0)

    def _start(self, wait_for_device_s: float) -> None:
        if self._started:
            return
        if wait_for_device_s > 0:            # a restart: the operator may have just plugged it back
            wait_for_device(self.plugged, self._pass, self._now, self._now() + wait_for_device_s, self.reconnect)
        if not self.plugged():
            raise CameraError("no RealSense device found (simulated camera unplugged): is it plugged into a "
                              "USB 3 port?")
        identity = (self.serial, self.intrinsics)
        if self._pinned is None:
            self._pinned = identity
        elif identity[0] != self._pinned[0] or not identity[1].matches(self._pinned[1]):
            raise CameraChanged(f"the camera now connected is {identity[0]}, but this run uses {self._pinned[0]} "
                                "(serial or intrinsics differ): plug the calibrated camera back in")
        self._started = True
        self._pending = None

    def stop(self) -> None:
        self._started = False
        self._pending = None

    def on_world_time(self, t_sim: float) -> None:
        """Arm observer hook: the world reached t_sim (s); while streaming, expose a frame each
        1/fps s and keep only the newest unread one."""
        if not self._started or not self.plugged():
            return
        if t_sim - self._last_exposure >= 1.0 / self.fps - 1e-9:
            # the world state of the exposure; rendered only if a capture reads it (renders are dear)
            self._pending = (float(self.world.data.time), self.world.data.qpos.copy())
            self._last_exposure = float(self.world.data.time)

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        """The pending frame if one waits, else a render of the world now (m, rad; see module
        docstring). Raises CameraTimeout (stall, or a restart that still gives nothing),
        CameraDisconnected (unplugged past the reconnect window), CameraChanged."""
        if not self._started:
            raise CameraTimeout("the simulated camera is not started; call start() first")
        if not self.plugged():
            self._pass(timeout_s)
            self._recover(f"Frame didn't arrive within {int(round(timeout_s * 1000))} (simulated camera unplugged)")
        if self.stall_after is not None and self.frames_delivered >= self.stall_after:
            raise CameraTimeout(f"no frame from the simulated camera within {timeout_s:.1f} s "
                                f"(stall injected after {self.stall_after} frames)")
        wall0 = time.perf_counter()
        if self._pending is not None:
            frame = self._render_then(*self._pending)
        else:
            frame = self._render()
            self.latency_s += self.frame_latency_s
        self.render_wall_s += time.perf_counter() - wall0
        self._pending = None
        self.frames_delivered += 1
        return frame

    def _recover(self, why: str) -> None:
        t0 = self._now()
        self.events.append({"event": "lost", "why": why, "serial": self.serial, "t": t0})
        self.stop()
        deadline = t0 + self.reconnect.window_s
        if not wait_for_device(self.plugged, self._pass, self._now, deadline, self.reconnect):
            self.events.append({"event": "gave_up", "after_s": self._now() - t0, "t": self._now()})
            raise CameraDisconnected(f"the simulated camera stopped delivering frames ({why}) and was not back "
                                     f"within {self.reconnect.window_s:.0f} s: check the USB cable, hub and port")
        try:
            self._start(0.0)
        except CameraChanged:
            self.events.append({"event": "refused", "why": "another camera", "t": self._now()})
            raise
        self._pass(self.warmup_frames / self.fps)          # warm-up frames dropped, as the driver does
        self.events.append({"event": "reconnected", "after_s": self._now() - t0, "t": self._now()})

    def _render_then(self, t: float, qpos: np.ndarray) -> RGBDFrame:
        """Render the world as it was at sim time t (its joint positions qpos), stamped t."""
        data, model = self.world.data, self.world.model
        now_qpos = data.qpos.copy()
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        try:
            return self._render(t)
        finally:
            data.qpos[:] = now_qpos
            mujoco.mj_forward(model, data)

    def _render(self, t: float | None = None) -> RGBDFrame:
        rgb, depth_clean, ids = self.world.render(self.camera)
        if self.noise is not None:
            depth, rgb = self.noise.apply(depth_clean, rgb, self.rng)
        else:
            depth = depth_clean
        q = self.world.arm_q() if self.world.spec.with_arm else None
        if t is None:
            t = self._last_exposure = self._now()
        meta = {"instance_ids": ids, "classes": self.world.part_classes, "serial": self.serial,
                "T_world_cam": self.world.camera_pose(self.camera), "depth_clean": depth_clean}
        return RGBDFrame(rgb=rgb, depth=depth, intrinsics=self.intrinsics, timestamp=t, q=q, meta=meta,
                         timestamp_domain=TimestampDomain.SIM_TIME)
