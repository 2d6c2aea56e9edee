"""Dashboard server (TCP 29999): the line protocol PolyScope answers, backed by the controller.

One command per line; every reply is one line ending with a bare newline, worded as PolyScope 5
words it (ur_rtde parses several replies, e.g. `PolyscopeVersion`).

Simulation-only extensions (a real controller answers "could not understand"), for fault
injection in tests and dry runs: `sim protective stop [reason]`, `sim fault` (the last fault text).
"""
from __future__ import annotations

import logging
import socket

from sim.ur_controller.net import CoreServer, iter_lines
from sim.ur_controller.states import ROBOT_MODE_NAMES, RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES

log = logging.getLogger(__name__)

WELCOME = "Connected: Universal Robots Dashboard Server"
POLYSCOPE_VERSION = "URSoftware 5.11.1.108318 (Nov 04 2021)"
SERIAL_NUMBER = "20235500001"
ROBOT_MODEL = "UR5"
PROGRAM_NAME = "<unnamed>"


class DashboardServer(CoreServer):
    """Answers dashboard commands for `core` (a `Controller`)."""

    def __init__(self, core, host: str, port: int = 29999) -> None:
        super().__init__(core, host, port, "dashboard")

    def _serve(self, sock: socket.socket, peer: str) -> None:
        sock.sendall((WELCOME + "\n").encode())
        for line in iter_lines(sock, lambda: self._tcp.running):
            self.core.touch()
            cmd = line.strip()
            if not cmd:
                continue
            reply = self.answer(cmd)
            log.debug("dashboard %s: %r -> %r", peer, cmd, reply)
            sock.sendall((reply + "\n").encode())
            if cmd.lower() == "quit":
                return

    def answer(self, cmd: str) -> str:
        """The reply line (without newline) to one dashboard command."""
        c = self.core
        low = cmd.lower()
        if low == "polyscopeversion":
            return POLYSCOPE_VERSION
        if low == "version":
            return "Version information: " + POLYSCOPE_VERSION.split()[1]
        if low == "get serial number":
            return SERIAL_NUMBER
        if low == "get robot model":
            return ROBOT_MODEL
        if low == "robotmode":
            return "Robotmode: " + ROBOT_MODE_NAMES[c.robot_mode]
        if low == "safetymode":
            return "Safetymode: " + SAFETY_MODE_NAMES[c.safety_mode]
        if low == "safetystatus":
            return "Safetystatus: " + SAFETY_MODE_NAMES[c.safety_mode]
        if low == "programstate":
            return f"{RUNTIME_STATE_NAMES[c.runtime_state]} {PROGRAM_NAME}"
        if low == "running":
            return f"Program running: {str(c.program_running).lower()}"
        if low == "get loaded program":
            return "No program loaded"
        if low == "isprogramsaved":
            return f"true {PROGRAM_NAME}"
        if low in ("is in remote control",):
            return "true"
        if low == "get operational mode":
            return "NONE"
        if low == "stop":
            return "Stopped" if c.stop_program("dashboard stop") else "Failed to execute: stop"
        if low == "pause":
            return "Pausing program" if c.pause_program() else "Failed to execute: pause"
        if low == "play":
            return "Starting program" if c.play_program() else "Failed to execute: play"
        if low == "power on":
            c.power_on()
            return "Powering on"
        if low == "power off":
            c.power_off()
            return "Powering off"
        if low == "brake release":
            c.brake_release()
            return "Brake releasing"
        if low == "unlock protective stop":
            ok, msg = c.unlock_protective_stop()
            return msg
        if low == "close safety popup":
            return "closing safety popup"
        if low == "close popup":
            return "closing popup"
        if low.startswith("popup "):
            log.info("popup: %s", cmd[6:])
            return "showing popup"
        if low == "restart safety":
            c.restart_safety()
            return "Restarting safety"
        if low == "shutdown":
            c.request_shutdown("dashboard shutdown")
            return "Shutting down"
        if low == "quit":
            return "Disconnected"
        if low.startswith("sim protective stop"):
            c.protective_stop(cmd[len("sim protective stop"):].strip() or "injected from the dashboard")
            return "Protective stop injected"
        if low == "sim fault":
            return c.fault_text or "none"
        if low.startswith("load "):
            return f"File not found: {cmd[5:]}"
        if low == "clear operational mode":
            return "No longer controlling the operational mode. Current operational mode: 'NONE'."
        return f"could not understand: '{cmd}'"
