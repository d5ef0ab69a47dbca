"""What the ``companion run`` integration tests share (test_companion_run.py, test_companion_faults.py,
test_companion_signing.py, test_companion_mission.py): the two processes they start (``Proc``, :func:`vehicle`,
:func:`companion`), a decoder of what the companion sends (``_SetpointRecorder``) and its check against the
vehicle's limits (:func:`m1_limits`, :func:`check_setpoints`), a spy on the battery setpoints a ``Link`` sends
(:func:`_record_battery_setpoints`), and ``MEASURED``, where the tests keep the numbers they print (``pytest -s``).

Every subprocess has a wall-clock bound (``--wall-timeout`` on the vehicle, ``timeout=`` on every wait) and is
killed by its pid at teardown (the ``procs`` fixture, conftest.py; the dialect is generated there too).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from companion.dispatch import soc_limits_w  # noqa: E402
from companion.evaluate import reference_speed_limit_m_s  # noqa: E402
from companion.limits import SetpointLimits  # noqa: E402
from companion.link import Link  # noqa: E402
from infra.mavlink.commands import CMD_DO_SET_MODE  # noqa: E402
from sitl.model import missions as ms  # noqa: E402
from sitl.model.params import default  # noqa: E402
from tests.logpaths import REPO  # noqa: E402

PY = sys.executable
MEASURED: dict = {}


class Proc:
    """A subprocess with its stderr collected by a thread (so a full pipe never blocks it)."""

    def __init__(self, args, name: str):
        self.name = name
        self.p = subprocess.Popen([PY, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=dict(os.environ))
        self.err_lines: list[str] = []
        self.out = ""
        self._t_err = threading.Thread(target=self._read_err, daemon=True)
        self._t_out = threading.Thread(target=self._read_out, daemon=True)
        self._t_err.start()
        self._t_out.start()

    def _read_err(self):
        for line in self.p.stderr:
            self.err_lines.append(line)

    def _read_out(self):
        self.out = self.p.stdout.read()

    @property
    def stderr(self) -> str:
        return "".join(self.err_lines)

    def wait(self, timeout: float) -> int:
        rc = self.p.wait(timeout=timeout)
        self._t_err.join(5)
        self._t_out.join(5)
        return rc

    def wait_line(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in ln for ln in self.err_lines):
                return True
            if self.p.poll() is not None:
                return any(text in ln for ln in self.err_lines)
            time.sleep(0.02)
        return False

    def kill(self):
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
            self.p.wait(5)


def vehicle(port: int, duration: float, *extra, wall_timeout: float = 80.0, armed_guided: bool = True) -> list[str]:
    """``sitl run`` for M1, by default armed in GUIDED as an operator would leave it for the companion."""
    return ["-m", "sitl.cli", "run", "--mission", "M1", "--out", f"udp:127.0.0.1:{port}", "--duration",
            str(duration), "--wall-timeout", str(wall_timeout), *(["--armed-guided"] if armed_guided else []),
            *extra]


def companion(port: int, policy: str, duration: float, summary, *extra) -> list[str]:
    return ["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", policy, "--mission",
            "M1", "--duration", str(duration), "--summary", str(summary), "--connect-timeout", "20", *extra]


class _SetpointRecorder:
    """Decodes what the companion sends (before the relay's loss) with the vehicle's dialect."""

    def __init__(self):
        from infra.mavlink import dialect
        self.mod = dialect.load()
        self.mav = self.mod.MAVLink(None)
        self.mav.robust_parsing = True
        self.targets: list = []
        self.battery: list[float] = []
        self.commands: list[int] = []        # COMMAND_LONG / COMMAND_INT ids; SET_MODE as -1
        self.modes: list[int] = []           # the custom modes its MAV_CMD_DO_SET_MODE commands asked for
        self.param_sets: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, direction: str, data: bytes) -> None:
        if direction != "up":
            return
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = self.mod.HEADER_LEN_V1 + 2
        for m in self.mav.parse_buffer(data) or []:
            t = m.get_type()
            with self.lock:
                if t == "SET_POSITION_TARGET_LOCAL_NED":
                    self.targets.append(m)
                elif t == "HYBRID_BATTERY_SETPOINT":
                    self.battery.append(m.power_w)
                elif t in ("COMMAND_LONG", "COMMAND_INT"):
                    self.commands.append(m.command)
                    if m.command == CMD_DO_SET_MODE:          # param2: the custom mode
                        self.modes.append(int(m.param2))
                elif t == "SET_MODE":
                    self.commands.append(-1)
                elif t == "PARAM_SET":
                    self.param_sets.append(m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id)


def m1_limits() -> SetpointLimits:
    """The companion's clamps for M1 on the default plant."""
    mission = ms.get_mission("M1", 0)
    return SetpointLimits.for_vehicle(default(), reference_speed_limit_m_s(mission))


def check_setpoints(rec: "_SetpointRecorder", lim: SetpointLimits) -> None:
    """Every decoded position target finite and inside ``lim``; every battery setpoint NaN (passive) or inside the
    widest charge/discharge window the pack has at any SOC."""
    assert rec.targets
    for m in rec.targets:
        mask = m.type_mask
        pos = None if mask & 0x7 else (m.x, m.y, m.z)
        vel = None if mask & 0x38 else (m.vx, m.vy, m.vz)
        acc = None if mask & 0x1C0 else (m.afx, m.afy, m.afz)
        vals = [x for g in (pos, vel, acc) if g is not None for x in g] + ([m.yaw] if not mask & 0x400 else [])
        assert all(math.isfinite(x) for x in vals)
        assert lim.check_position_target(pos, vel, acc), (pos, vel, acc)
    params = default()
    socs = np.linspace(params.battery.soc_min, params.battery.soc_max, 61)
    worst_chg = max(soc_limits_w(x, params)[0] for x in socs)
    worst_dis = max(soc_limits_w(x, params)[1] for x in socs)
    for p in rec.battery:
        assert math.isnan(p) or -worst_chg - 1e-3 <= p <= worst_dis + 1e-3


def _record_battery_setpoints(link: Link) -> list[float]:
    """The list every battery setpoint the link sends is appended to (as sent: clamped, NaN = passive)."""
    sent: list[float] = []
    real = link.send_battery_setpoint

    def spy(power_w, soc=None):
        v = real(power_w, soc)
        sent.append(v)
        return v

    link.send_battery_setpoint = spy
    return sent
