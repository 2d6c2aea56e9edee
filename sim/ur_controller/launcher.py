"""Start and stop the simulated controller as a child process (for tests, the CLI and dry runs)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

READY_PREFIX = "UR-SIM-CONTROLLER READY"
TIMING_PREFIX = "UR-SIM-CONTROLLER TIMING "


class ControllerStartError(RuntimeError):
    """The controller process did not come up; the message carries its log."""


class ControllerProcess:
    """A running controller child process. Use as a context manager or call `stop()`; the child
    also exits by itself when this process dies (it watches its parent pid)."""

    def __init__(self, proc: subprocess.Popen, log_path: str, host: str) -> None:
        self.proc, self.log_path, self.host = proc, log_path, host
        self.stdout_lines: list[str] = []
        self._ready = threading.Event()
        self._drainer = threading.Thread(target=self._drain, daemon=True)
        self._drainer.start()

    def _drain(self) -> None:
        for line in self.proc.stdout:
            self.stdout_lines.append(line.rstrip("\n"))
            if line.startswith(READY_PREFIX):
                self._ready.set()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return f.read()
        except OSError:
            return ""

    def timing(self) -> dict | None:
        """The controller's loop timing (`sim.ur_controller.loop_timing.LoopTiming.to_dict()`),
        once it has exited in order (`stop()`); None before, or when it was killed."""
        for line in reversed(self.stdout_lines):
            if line.startswith(TIMING_PREFIX):
                return json.loads(line[len(TIMING_PREFIX):])
        return None

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.05):
                return
            if not self.alive():
                break
        self.kill()
        log = self.log_text()[-4000:]
        self.stop()
        raise ControllerStartError(
            f"the simulated UR controller did not become ready within {timeout_s:g} s "
            f"(exit code {self.proc.poll()}); its log:\n{log}")

    def kill(self) -> None:
        """SIGKILL (a controller crash / pulled cable, as tests need) and reap."""
        if self.alive():
            self.proc.send_signal(signal.SIGKILL)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait up to timeout_s, then SIGKILL. Returns the exit code."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self._drainer.join(timeout=1.0)            # its last lines (the loop's timing) read first
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        try:
            os.unlink(self.log_path)
        except OSError:
            pass
        return self.proc.poll()

    def __enter__(self) -> "ControllerProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def launch(host: str = "127.0.0.1", idle_timeout_s: float = 120.0, extra_args: list[str] | None = None,
           startup_timeout_s: float = 60.0) -> ControllerProcess:
    """Start `python -m sim.ur_controller` bound to `host`, watching this process, and wait until
    it listens. Raises ControllerStartError (with the child's log) if it does not come up."""
    from sim.ur_controller.net import require_loopback

    host = require_loopback(host)
    log_file = tempfile.NamedTemporaryFile(prefix="ur_controller_", suffix=".log", delete=False)
    cmd = [sys.executable, "-m", "sim.ur_controller", "--host", host, "--idle-timeout", str(idle_timeout_s),
           "--parent-pid", str(os.getpid()), "-v", *(extra_args or [])]
    env = dict(os.environ)
    repo_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = repo_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log_file, text=True, env=env,
                            start_new_session=False)
    log_file.close()
    child = ControllerProcess(proc, log_file.name, host)
    child.wait_ready(startup_timeout_s)
    return child
