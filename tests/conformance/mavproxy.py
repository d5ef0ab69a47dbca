"""MAVProxy (the ground station of ArduPilot's own developers) as a subprocess on the link's port: its console
commands written to its stdin, its console output collected by a thread, every wait bounded in wall seconds, the
process killed by its pid. Its state (logs, ~/.mavproxy) goes to a temporary folder."""

from __future__ import annotations

import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest


class MAVProxy:
    def __init__(self, port: int, modules: str = "mode,fence"):
        pytest.importorskip("MAVProxy", reason="MAVProxy is not installed (pip install '.[test]')")
        script = pathlib.Path(sys.executable).parent / "mavproxy.py"
        if not script.exists():
            pytest.skip(f"MAVProxy's mavproxy.py is not beside {sys.executable}")
        self.home = tempfile.mkdtemp(prefix="conformance-mavproxy-")
        env = dict(os.environ, HOME=self.home)
        self.p = subprocess.Popen([sys.executable, str(script), f"--master=udpin:127.0.0.1:{port}", "--no-state",
                                   f"--default-modules={modules}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, cwd=self.home, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, text: str, wall_s: float) -> bool:
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            if text in self.output:
                return True
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        return text in self.output

    def send(self, command: str) -> None:
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()

    def stop(self) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
        self.p.wait(10)
        self._t.join(5)
        shutil.rmtree(self.home, ignore_errors=True)
