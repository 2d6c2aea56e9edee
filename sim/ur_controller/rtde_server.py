"""RTDE protocol v2 server (TCP 30004): version negotiation, recipe setup, start/pause, data packages.

Every message is a big-endian uint16 size (header included) + uint8 type + payload. Inputs the
client sends (`U` with an input recipe id) are written into the controller's registers; outputs
are packed from the latest `Snapshot` at each recipe's frequency by `publish`, which the real-time
loop calls every tick.
"""
from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from sim.ur_controller.net import CoreServer, close_socket, recv_exact
from sim.ur_controller.rtde_types import TYPE_WIDTH, input_types, output_types, recipe_struct

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
MSG_REQUEST_PROTOCOL_VERSION = ord("V")
MSG_GET_URCONTROL_VERSION = ord("v")
MSG_TEXT_MESSAGE = ord("M")
MSG_DATA_PACKAGE = ord("U")
MSG_SETUP_OUTPUTS = ord("O")
MSG_SETUP_INPUTS = ord("I")
MSG_START = ord("S")
MSG_PAUSE = ord("P")
MAX_FREQUENCY_HZ = 500.0


class RtdeProtocolError(ConnectionError):
    """The peer sent something that is not RTDE v2; the connection is dropped."""


@dataclass
class OutputRecipe:
    recipe_id: int
    names: list[str]
    packer: struct.Struct
    getters: list[Callable]
    flat: list[bool]            # whether each getter returns a vector to splice in
    period_s: float
    next_due: float = 0.0


@dataclass
class InputRecipe:
    recipe_id: int
    names: list[str]
    unpacker: struct.Struct
    widths: list[int]


@dataclass
class _Conn:
    sock: socket.socket
    peer: str
    conn_id: int
    outputs: list[OutputRecipe] = field(default_factory=list)
    inputs: dict[int, InputRecipe] = field(default_factory=dict)
    started: bool = False
    closed: bool = False
    send_lock: threading.Lock = field(default_factory=threading.Lock)


class RtdeServer(CoreServer):
    """Serves RTDE on (host, port). `core` provides `output_getter(name)`, `claim_inputs`,
    `release_inputs`, `write_inputs`, `controller_version` and `touch()` (activity)."""

    def __init__(self, core, host: str, port: int = 30004) -> None:
        super().__init__(core, host, port, "rtde")
        self._conns: list[_Conn] = []
        self._lock = threading.Lock()
        self._next_id = 1

    def _drop(self, conn: _Conn, why: str) -> None:
        with self._lock:
            if conn.closed:
                return
            conn.closed = True
            if conn in self._conns:
                self._conns.remove(conn)
        self.core.release_inputs(conn.conn_id)
        close_socket(conn.sock)
        log.info("RTDE client %s dropped: %s", conn.peer, why)

    # -- receiving ----------------------------------------------------------------------
    def _serve(self, sock: socket.socket, peer: str) -> None:
        with self._lock:
            conn = _Conn(sock=sock, peer=peer, conn_id=self._next_id)
            self._next_id += 1
            self._conns.append(conn)
        log.info("RTDE client %s connected (id %d)", peer, conn.conn_id)
        alive = lambda: self._tcp.running and not conn.closed  # noqa: E731
        try:
            while alive():
                size, mtype = HEADER.unpack(recv_exact(sock, HEADER.size, alive))
                if size < HEADER.size:
                    raise RtdeProtocolError(f"message size {size} is shorter than the header")
                payload = recv_exact(sock, size - HEADER.size, alive)
                self.core.touch()
                self._handle(conn, mtype, payload)
        except (OSError, RtdeProtocolError, struct.error) as err:
            self._drop(conn, str(err))
        finally:
            self._drop(conn, "connection ended")

    def _send(self, conn: _Conn, mtype: int, payload: bytes) -> None:
        msg = HEADER.pack(HEADER.size + len(payload), mtype) + payload
        with conn.send_lock:
            conn.sock.sendall(msg)

    def _handle(self, conn: _Conn, mtype: int, payload: bytes) -> None:
        if mtype == MSG_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            self._send(conn, mtype, struct.pack(">B", 1 if version in (1, PROTOCOL_VERSION) else 0))
        elif mtype == MSG_GET_URCONTROL_VERSION:
            self._send(conn, mtype, struct.pack(">IIII", *self.core.controller_version))
        elif mtype == MSG_SETUP_OUTPUTS:
            self._setup_outputs(conn, payload)
        elif mtype == MSG_SETUP_INPUTS:
            self._setup_inputs(conn, payload)
        elif mtype == MSG_START:
            conn.started = True
            now = time.monotonic()
            for r in conn.outputs:
                r.next_due = now
            self._send(conn, mtype, b"\x01")
        elif mtype == MSG_PAUSE:
            conn.started = False
            self._send(conn, mtype, b"\x01")
        elif mtype == MSG_DATA_PACKAGE:
            self._receive_inputs(conn, payload)
        elif mtype == MSG_TEXT_MESSAGE:
            log.info("RTDE text message from %s: %r", conn.peer, payload)
        else:
            raise RtdeProtocolError(f"unknown RTDE message type {mtype}")

    def _setup_outputs(self, conn: _Conn, payload: bytes) -> None:
        (frequency,) = struct.unpack(">d", payload[:8])
        names = [n for n in payload[8:].decode("ascii", "replace").split(",") if n]
        types = output_types(names)
        ok = 0.0 < frequency <= MAX_FREQUENCY_HZ and names and "NOT_FOUND" not in types
        if not ok:
            if "NOT_FOUND" in types:
                log.warning("RTDE outputs not found: %s",
                            [n for n, t in zip(names, types) if t == "NOT_FOUND"])
            self._send(conn, MSG_SETUP_OUTPUTS, b"\x00" + ",".join(types).encode())
            return
        recipe_id = len(conn.outputs) + 1
        getters = [self.core.output_getter(n) for n in names]
        conn.outputs.append(OutputRecipe(recipe_id, names, recipe_struct(types), getters,
                                         [t in TYPE_WIDTH for t in types], 1.0 / frequency))
        log.info("RTDE output recipe %d at %.0f Hz: %s", recipe_id, frequency, names)
        self._send(conn, MSG_SETUP_OUTPUTS, bytes([recipe_id]) + ",".join(types).encode())

    def _setup_inputs(self, conn: _Conn, payload: bytes) -> None:
        names = [n for n in payload.decode("ascii", "replace").split(",") if n]
        types = input_types(names)
        if "NOT_FOUND" in types or not names:
            self._send(conn, MSG_SETUP_INPUTS, b"\x00" + ",".join(types).encode())
            return
        busy = set(self.core.claim_inputs(conn.conn_id, names))
        if busy:
            types = ["IN_USE" if n in busy else t for n, t in zip(names, types)]
            self._send(conn, MSG_SETUP_INPUTS, b"\x00" + ",".join(types).encode())
            return
        recipe_id = len(conn.inputs) + 1
        conn.inputs[recipe_id] = InputRecipe(recipe_id, names, recipe_struct(types),
                                             [TYPE_WIDTH.get(t, 1) for t in types])
        self._send(conn, MSG_SETUP_INPUTS, bytes([recipe_id]) + ",".join(types).encode())

    def _receive_inputs(self, conn: _Conn, payload: bytes) -> None:
        if not payload:
            raise RtdeProtocolError("empty data package")
        recipe = conn.inputs.get(payload[0])
        if recipe is None:
            log.warning("RTDE data package for unknown input recipe %d from %s", payload[0], conn.peer)
            return
        if len(payload) != recipe.unpacker.size:
            raise RtdeProtocolError(f"input recipe {recipe.recipe_id} expects {recipe.unpacker.size} "
                                    f"bytes, got {len(payload)}")
        flat = recipe.unpacker.unpack(payload)[1:]
        values, k = {}, 0
        for name, w in zip(recipe.names, recipe.widths):
            values[name] = flat[k] if w == 1 else flat[k:k + w]
            k += w
        self.core.write_inputs(values)

    # -- publishing (called by the real-time loop) ----------------------------------------------
    def publish(self, snapshot, now: float) -> None:
        """Send every started output recipe that is due, packed from `snapshot`."""
        with self._lock:
            conns = [c for c in self._conns if c.started and c.outputs]
        for conn in conns:
            for r in conn.outputs:
                if now + 1e-4 < r.next_due:
                    continue
                r.next_due += r.period_s
                if r.next_due < now - r.period_s:     # fell behind: do not burst
                    r.next_due = now + r.period_s
                values = [r.recipe_id]
                for g, is_vec in zip(r.getters, r.flat):
                    if is_vec:
                        values.extend(g(snapshot))
                    else:
                        values.append(g(snapshot))
                try:
                    self._send(conn, MSG_DATA_PACKAGE, r.packer.pack(*values))
                except OSError as err:
                    self._drop(conn, f"send failed: {err}")
                    break
