"""The simulated wrist D455: renders the MuJoCo world into `RGBDFrame`s with the noise model.

Implements the `perception.frames.Camera` protocol. Each frame carries the arm's joint vector at
capture (`frame.q`) and, sim only, ground truth in `frame.meta`: `instance_ids` (int16 H x W,
-1 = no part, k = part instance k), `classes` (class name per instance), `T_world_cam`,
`depth_clean` (noise-free depth, m).
"""
from __future__ import annotations

import numpy as np

from perception.frames import CameraTimeout, Intrinsics, RGBDFrame
from sim.d455 import DepthNoiseModel
from sim.world import WRIST_CAMERA, SimWorld


class SimCamera:
    """RGB-D camera `camera` of a SimWorld. `noise=None` gives clean renders.

    `stall_after` (test hook): after that many frames the camera stops delivering and
    `capture` raises CameraTimeout, as a stalled USB stream does.
    """

    def __init__(self, world: SimWorld, rng: np.random.Generator, camera: str = WRIST_CAMERA,
                 noise: DepthNoiseModel | None = DepthNoiseModel(), stall_after: int | None = None):
        self.world = world
        self.camera = camera
        self.noise = noise
        self.rng = rng
        self.stall_after = stall_after
        self.frames_delivered = 0
        self._started = False

    @property
    def intrinsics(self) -> Intrinsics:
        return self.world.camera_intrinsics(self.camera)

    def start(self) -> None:
        self._started = True

    def stop(self) -> None:
        self._started = False

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        """Render the current world state (m, rad; see module docstring for `meta`)."""
        if not self._started:
            raise CameraTimeout("the simulated camera is not started; call start() first")
        if self.stall_after is not None and self.frames_delivered >= self.stall_after:
            raise CameraTimeout(f"no frame from the simulated camera within {timeout_s:.1f} s "
                                f"(stall injected after {self.stall_after} frames)")
        rgb, depth_clean, ids = self.world.render(self.camera)
        if self.noise is not None:
            depth, rgb = self.noise.apply(depth_clean, rgb, self.rng)
        else:
            depth = depth_clean
        q = self.world.arm_q() if self.world.spec.with_arm else None
        self.frames_delivered += 1
        meta = {"instance_ids": ids, "classes": self.world.part_classes,
                "T_world_cam": self.world.camera_pose(self.camera), "depth_clean": depth_clean}
        return RGBDFrame(rgb=rgb, depth=depth, intrinsics=self.intrinsics,
                         timestamp=float(self.world.data.time), q=q, meta=meta)
