"""A loopback Universal Robots controller backed by the MuJoCo arm, for the real ur-rtde client.

Run it as a separate process (`python -m sim.ur_controller`, or `launch()` from Python): the
ur-rtde constructors hold the GIL while they wait for the controller.
"""
from sim.ur_controller.launcher import ControllerProcess, ControllerStartError, launch
from sim.ur_controller.net import NotLoopback, require_loopback

__all__ = ["ControllerProcess", "ControllerStartError", "NotLoopback", "launch", "require_loopback"]
