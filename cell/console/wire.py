"""Frames over the OS pipes between the cell's process and the console's (cell/console/link.py is
the cell's end, client.py the console's): a 4-byte big-endian length, then the payload.

Three pipes, three rules:
- *events*, cell -> console: each one frame of at most `MAX_EVENT_BYTES`, written by `try_send`
  in one non-blocking os.write. A write of at most PIPE_BUF bytes to a pipe is atomic (all of it,
  or EAGAIN and nothing), so the runner's thread never waits for the console and never leaves
  half a frame behind;
- *requests*, console -> cell, and the cell's *replies*: `send` (blocking) and `recv`; the
  threads that use them spend their waits in os.read / os.write, the interpreter lock released.

Payloads: events and replies are pickled (the console's process trusts the cell's); requests
are JSON, so the cell never unpickles anything from the process that faces the network.
"""
from __future__ import annotations

import os
import select
import struct

HEADER = struct.Struct("!I")
MAX_EVENT_BYTES = select.PIPE_BUF - HEADER.size
BIG_PIPE_BYTES = 1 << 20          # the replies' pipe (a decision's capture is 2.7 MB): fewer, larger writes


def try_send(fd: int, payload: bytes) -> bool:
    """Write one event frame without waiting: True when written, False when the pipe is full (the
    reader is behind). Raises BrokenPipeError when the reader has gone, ValueError for a payload
    over MAX_EVENT_BYTES (it could not be written atomically)."""
    if len(payload) > MAX_EVENT_BYTES:
        raise ValueError(f"an event frame holds at most {MAX_EVENT_BYTES} bytes, got {len(payload)}")
    try:
        os.write(fd, HEADER.pack(len(payload)) + payload)
    except BlockingIOError:
        return False
    return True


def send(fd: int, payload: bytes) -> None:
    """Write one frame of any size, waiting while the pipe is full."""
    header = HEADER.pack(len(payload))
    if len(payload) < 65536:
        _write_all(fd, memoryview(header + payload))
    else:                                   # no copy of a large payload to prepend 4 bytes
        _write_all(fd, memoryview(header))
        _write_all(fd, memoryview(payload))


def _write_all(fd: int, view: memoryview) -> None:
    while view:
        view = view[os.write(fd, view):]


def recv(fd: int) -> bytes | None:
    """Read one frame, waiting for it; None at the end of the stream (the writer has gone)."""
    header = _read_exactly(fd, HEADER.size)
    if header is None:
        return None
    (n,) = HEADER.unpack(header)
    return _read_exactly(fd, n) if n else b""


def readable(fd: int, timeout_s: float) -> bool:
    """Whether a frame (or the end of the stream) can be read from `fd` within `timeout_s` (s)."""
    return bool(select.select([fd], [], [], max(0.0, timeout_s))[0])


def _read_exactly(fd: int, n: int) -> bytes | None:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = os.readv(fd, [view[got:]])
        if k == 0:
            return None
        got += k
    return bytes(buf)


def enlarge(fd: int, size: int = BIG_PIPE_BYTES) -> None:
    """Ask the kernel for a pipe buffer of `size` bytes (Linux; where refused, the default stays)."""
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError):
        pass
