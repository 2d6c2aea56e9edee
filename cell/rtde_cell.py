"""The simulated cell through the loopback UR controller: the real driver moves the arm.

`caliper-cell sim --through-rtde` runs the unchanged `CellRunner` with `UrRtdeArm` talking
through the real ur-rtde client to `sim.ur_controller` (a separate process that owns the arm's
physics, built from the same factory calibration as the scene's robot). The camera stays in
this process: before every capture the local MuJoCo world's arm is placed at the joints the
controller reports, so the wrist camera sees from where the controller's arm is; the ground
truth's TCP is the controller's reported TCP pose (its calibrated kinematics). Parts, lighting
and scoring stay in the local world, as in the plain dry run.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from cell.config import CellConfig
from cell.cycle import CellDevices
from cell.sim_cell import GroundTruth, sim_devices
from motion.arm import Arm
from perception.frames import Intrinsics, RGBDFrame, TimestampDomain
from perception.recognizer import Recognizer
from sim.scenes import Scene
from sim.sim_camera import SimCamera

HOST = "127.0.0.1"


def controller_args(config: CellConfig) -> list[str]:
    """Controller options matching the scene's simulated robot: arm row, factory calibration
    (`sim.factory_calibration.default_true_arm`), starting at the cell's home pose (deg)."""
    return ["--arm", config.robot_model, "--factory-calibration",
            "--initial-q-deg", *(f"{v:.9f}" for v in np.rad2deg(np.asarray(config.home_q, dtype=float)))]


def launch_cell_controller(config: CellConfig, host: str = HOST, idle_timeout_s: float = 120.0,
                           extra_args: list[str] | None = None):
    """Start the loopback controller for this cell (`controller_args`); returns the
    `sim.ur_controller.ControllerProcess` — stop it in a `finally` (it also exits when this
    process does). Raises ControllerStartError with the controller's log if it does not start."""
    from sim.ur_controller import launch

    return launch(host, idle_timeout_s=idle_timeout_s, extra_args=controller_args(config) + list(extra_args or []))


class ControllerSyncedCamera:
    """A SimCamera whose world's arm follows `arm`: `capture` first sets the local world's arm to
    `arm.q()` (rad, the controller's measured joints), then renders (perception.frames.Camera).

    The local world's simulation clock stands still here (the controller owns the arm's
    physics), so frames are stamped on the host's clock instead, at the render, and `clock()`
    reads that clock: the cycle's frame-after-rest check compares one clock with itself. The
    camera's USB events (unplug, reconnect) are the SimCamera's."""

    def __init__(self, camera: SimCamera, arm: Arm) -> None:
        self.camera = camera
        self.arm = arm

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    def start(self) -> None:
        self.camera.start()

    def stop(self) -> None:
        self.camera.stop()

    @property
    def events(self) -> list[dict]:
        return self.camera.events

    @property
    def render_wall_s(self) -> float:
        """The simulated camera's render wall time so far (s; SimCamera)."""
        return self.camera.render_wall_s

    @property
    def latency_s(self) -> float:
        """The D455's latency for the frames delivered so far (s; SimCamera)."""
        return self.camera.latency_s

    def clock(self) -> tuple[float, TimestampDomain]:
        """Now on the host's system clock (s since the epoch), which frames are stamped with."""
        return time.time(), TimestampDomain.SYSTEM_TIME

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        self.camera.world.set_arm_q(self.arm.q())
        t_render = time.time()
        frame = self.camera.capture(timeout_s)
        return replace(frame, timestamp=t_render, exposure_start=t_render, timestamp_domain=TimestampDomain.SYSTEM_TIME)


@dataclass
class ControllerGroundTruth(GroundTruth):
    """GroundTruth whose true TCP is the controller's: `arm.tcp_pose()` (T_base_tcp, m)."""

    arm: Arm | None = None

    def true_tcp(self) -> np.ndarray:
        if self.arm is None:
            raise ValueError("ControllerGroundTruth needs the arm whose controller reports the TCP")
        return self.arm.tcp_pose()


def rtde_devices(scene: Scene, config: CellConfig, recognizer: Recognizer, T_flange_cam: np.ndarray,
                 seed: int = 0, host: str = HOST, camera_noise: bool = True,
                 arm_kwargs: dict | None = None) -> tuple[CellDevices, Arm, SimCamera]:
    """`sim_devices` with the arm replaced by `UrRtdeArm(host, model, checker=...)` (the real
    driver, with the cell's pre-motion checks as on hardware), the camera synced to it and the
    ground truth's TCP read from its controller. The controller must be running on `host`."""
    from motion.ur_rtde_arm import UrRtdeArm

    devices, _, camera = sim_devices(scene, config, recognizer, T_flange_cam, seed=seed, camera_noise=camera_noise)
    series = "e-series" if config.control_frequency_hz == 500 else "cb3"
    arm = UrRtdeArm(host, devices.model, series=series, checker=devices.checker, **(arm_kwargs or {}))
    devices = replace(devices, arm=arm, camera=ControllerSyncedCamera(camera, arm),
                      truth=ControllerGroundTruth(scene, arm))
    return devices, arm, camera
