"""Loopback TCP plumbing shared by the RTDE, dashboard and script servers."""
from __future__ import annotations

import ipaddress
import logging
import socket
import threading
from typing import Callable

log = logging.getLogger(__name__)
ACCEPT_POLL_S = 0.5
SOCKET_TIMEOUT_S = 1.0


class NotLoopback(ValueError):
    """The controller only ever listens on a loopback address."""


def require_loopback(host: str) -> str:
    """`host` if it is a loopback IPv4 address (127.0.0.0/8); raises NotLoopback otherwise."""
    try:
        addr = ipaddress.ip_address("127.0.0.1" if host == "localhost" else host)
    except ValueError as err:
        raise NotLoopback(f"{host!r} is not an IP address; the simulated controller binds only a "
                          "loopback address such as 127.0.0.1") from err
    if addr.version != 4 or not addr.is_loopback:
        raise NotLoopback(f"{host} is not an IPv4 loopback address; the simulated controller must "
                          "never be reachable from the network: use 127.0.0.1 (or 127.0.0.x)")
    return str(addr)


def listen(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((require_loopback(host), port))
    except OSError as err:
        s.close()
        raise OSError(err.errno, f"cannot listen on {host}:{port} ({err.strerror}); is another "
                      "controller (or URSim) already running? Check `pgrep -f ur_controller`") from err
    s.listen(8)
    s.settimeout(ACCEPT_POLL_S)   # so the accept loop notices shutdown
    return s


def close_socket(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


class TcpServer:
    """Accepts connections on (host, port) and runs `handler(sock, peer)` in a thread for each;
    `stop()` closes the listener and every open connection."""

    def __init__(self, host: str, port: int, name: str, handler: Callable[[socket.socket, str], None],
                 on_activity: Callable[[], None] | None = None) -> None:
        self.host, self.port, self.name = host, port, name
        self._handler = handler
        self._on_activity = on_activity or (lambda: None)
        self._socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self.running = False
        self._listener: socket.socket | None = None

    def start(self) -> None:
        self._listener = listen(self.host, self.port)
        self.running = True
        threading.Thread(target=self._accept_loop, name=f"{self.name}-accept", daemon=True).start()

    def stop(self) -> None:
        self.running = False
        if self._listener is not None:
            close_socket(self._listener)
        with self._lock:
            socks = list(self._socks)
        for s in socks:
            close_socket(s)

    def connection_count(self) -> int:
        with self._lock:
            return len(self._socks)

    def _accept_loop(self) -> None:
        while self.running:
            try:
                sock, addr = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(SOCKET_TIMEOUT_S)
            with self._lock:
                self._socks.add(sock)
            self._on_activity()
            peer = f"{addr[0]}:{addr[1]}"
            threading.Thread(target=self._run, args=(sock, peer), name=f"{self.name}-{peer}",
                             daemon=True).start()

    def _run(self, sock: socket.socket, peer: str) -> None:
        try:
            self._handler(sock, peer)
        except OSError as err:
            log.info("%s connection %s ended: %s", self.name, peer, err)
        finally:
            with self._lock:
                self._socks.discard(sock)
            close_socket(sock)


class CoreServer:
    """Base of the controller's servers: a `TcpServer` on (host, port) that runs the subclass's
    `_serve(sock, peer)` for each connection, with `core` (the `Controller`) told of activity."""

    def __init__(self, core, host: str, port: int, name: str) -> None:
        self.core = core
        self._tcp = TcpServer(host, port, name, self._serve, core.touch)

    def start(self) -> None:
        self._tcp.start()

    def stop(self) -> None:
        self._tcp.stop()

    def connection_count(self) -> int:
        return self._tcp.connection_count()

    def _serve(self, sock: socket.socket, peer: str) -> None:
        raise NotImplementedError(f"{type(self).__name__} must define _serve(sock, peer)")


def recv_exact(sock: socket.socket, n: int, alive: Callable[[], bool]) -> bytes:
    """Exactly n bytes from a socket with a timeout; raises ConnectionError on EOF or shutdown."""
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except socket.timeout:
            if not alive():
                raise ConnectionAbortedError("controller shutting down") from None
            continue
        if not chunk:
            raise ConnectionResetError("peer closed the connection")
        buf.extend(chunk)
    return bytes(buf)


def iter_lines(sock: socket.socket, alive: Callable[[], bool], max_line: int = 1 << 20):
    """Yield decoded lines (without the newline) until EOF or shutdown."""
    buf = b""
    while alive():
        try:
            chunk = sock.recv(65536)
        except socket.timeout:
            continue
        if not chunk:
            if buf:
                yield buf.decode("utf-8", "replace")
            return
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            yield line.rstrip(b"\r").decode("utf-8", "replace")
        if len(buf) > max_line:
            raise ConnectionError(f"line longer than {max_line} bytes")
