"""`RealSenseCamera`: the wrist D455 through pyrealsense2, behind the `Camera` protocol.

Colour 1280 x 720 RGB8 at 30 fps and depth Z16 at the same resolution, depth aligned to colour
(rs.align), intrinsics read from the colour stream profile, depth scaled by the device's depth
unit to metres (0 stays invalid). After start, `warmup_frames` frames are dropped so auto
exposure settles. A capture that times out restarts the pipeline up to `reconnect_attempts`
times before raising CameraTimeout. pyrealsense2 is imported only here and only on start(),
so simulation and tests never need it (it needs the system's libusb).
"""
from __future__ import annotations

import time

import numpy as np

from perception.frames import CameraTimeout, Intrinsics, RGBDFrame


class CameraError(RuntimeError):
    """The RealSense camera cannot be opened (SDK missing, no device, wrong serial, busy)."""


def _import_rs():
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        hint = ("install the system's libusb (Debian/Ubuntu: apt-get install libusb-1.0-0)"
                if "libusb" in str(err) else "install it with `pip install pyrealsense2`")
        raise CameraError(f"pyrealsense2 cannot be loaded ({err}); {hint}") from err
    return rs


class RealSenseCamera:
    """A D4xx camera (default: the first one found, or `serial`). Units: metres, pixels."""

    def __init__(self, serial: str = "", width: int = 1280, height: int = 720, fps: int = 30,
                 warmup_frames: int = 30, reconnect_attempts: int = 2):
        if width <= 0 or height <= 0 or fps <= 0:
            raise ValueError(f"resolution and fps must be positive, got {width} x {height} @ {fps}")
        self.serial, self.width, self.height, self.fps = serial, int(width), int(height), int(fps)
        self.warmup_frames = int(warmup_frames)
        self.reconnect_attempts = int(reconnect_attempts)
        self._rs = None
        self._pipeline = None
        self._align = None
        self._depth_scale = 0.001
        self._intrinsics: Intrinsics | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise CameraError("the camera is not started; call start() first")
        return self._intrinsics

    def start(self) -> None:
        if self._pipeline is not None:
            return
        rs = self._rs = _import_rs()
        devices = rs.context().query_devices()
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not serials:
            raise CameraError("no RealSense device found: is it plugged into a USB 3 port, and is no other "
                              "program (realsense-viewer, another cell) holding it?")
        if self.serial and self.serial not in serials:
            raise CameraError(f"no RealSense with serial {self.serial}; connected: {', '.join(serials)}")
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as err:
            raise CameraError(f"cannot start colour + depth at {self.width} x {self.height} @ {self.fps} fps: {err}; "
                              "check the mode is supported (D455: 1280x720 @ 30) and the port is USB 3") from err
        self._pipeline = pipeline
        self._depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = Intrinsics(fx=colour.fx, fy=colour.fy, cx=colour.ppx, cy=colour.ppy,
                                      width=colour.width, height=colour.height, dist=tuple(colour.coeffs))
        for _ in range(self.warmup_frames):
            self._wait(5.0)

    def _wait(self, timeout_s: float):
        try:
            return self._pipeline.wait_for_frames(int(timeout_s * 1000))
        except RuntimeError as err:
            raise CameraTimeout(f"no frame from the RealSense within {timeout_s:.1f} s ({err})") from err

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        """The next aligned frame (rgb uint8, depth float32 m, 0 = invalid)."""
        if self._pipeline is None:
            raise CameraError("the camera is not started; call start() first")
        last: CameraTimeout | None = None
        for attempt in range(self.reconnect_attempts + 1):
            try:
                frames = self._align.process(self._wait(timeout_s))
                colour, depth = frames.get_color_frame(), frames.get_depth_frame()
                if not colour or not depth:
                    raise CameraTimeout("the RealSense delivered a frame set without colour or depth")
                rgb = np.asanyarray(colour.get_data()).copy()
                z = np.asanyarray(depth.get_data()).astype(np.float32) * self._depth_scale
                return RGBDFrame(rgb=rgb, depth=z, intrinsics=self._intrinsics,
                                 timestamp=float(colour.get_timestamp()) / 1000.0)
            except CameraTimeout as err:
                last = err
                if attempt < self.reconnect_attempts:
                    self.stop()
                    time.sleep(0.5)
                    self.start()
        raise CameraTimeout(f"{last}; gave up after {self.reconnect_attempts} reconnects: check the USB cable")

    def stop(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None
