"""Script server (TCP 30003): receives the URScript programs a client uploads.

We do not interpret URScript. A complete top-level program (`def name():` ... `end`) is handed to
`core.program_received(name, text)`; the controller then runs its own Python implementation of
the command protocol that program implements (sim/ur_controller/interpreter.py). Lines outside a
program are primary commands, passed to `core.primary_command(line)`.
"""
from __future__ import annotations

import logging
import re
import socket

from sim.ur_controller.net import CoreServer, iter_lines

log = logging.getLogger(__name__)
_DEF = re.compile(r"^(def|sec)\s+([A-Za-z_]\w*)\s*\(\s*\)\s*:")


class ScriptServer(CoreServer):
    def __init__(self, core, host: str, port: int = 30003) -> None:
        super().__init__(core, host, port, "script")

    def _serve(self, sock: socket.socket, peer: str) -> None:
        name, lines = None, []
        for line in iter_lines(sock, lambda: self._tcp.running):
            self.core.touch()
            if name is None:
                m = _DEF.match(line)
                if m:
                    name, lines = m.group(2), [line]
                elif line.strip() and not line.lstrip().startswith("#"):
                    self.core.primary_command(line.strip())
                continue
            lines.append(line)
            if line.rstrip() == "end":        # the top-level program ends at column 0
                self.core.program_received(name, "\n".join(lines) + "\n")
                name, lines = None, []
