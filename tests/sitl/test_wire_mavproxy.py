"""MAVProxy 1.8.75 (the ground station the issue tried) against our vehicle over UDP: on connect it says "fence
present" and never "fence breach" (its fence module reads SYS_STATUS's GEOFENCE health bit), and its ``guided LAT LON
ALT`` flies the vehicle there both ways MAVProxy can send it: DO_REPOSITION as COMMAND_INT (its default,
``guided_use_reposition`` 1, frame GLOBAL_RELATIVE_ALT) and the MISSION_ITEM_INT with current = 2 (setting 0).

MAVProxy runs as its own process (own session, working folder in tmp_path for its telemetry log), fed its commands on
stdin, and is killed by its process group at the end whatever happens.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from infra.mavlink.frames import HOME_LAT_DEG, HOME_LON_DEG  # noqa: E402
from sitl.mavlink_vehicle import Clock, MavlinkVehicle  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402

MAVPROXY = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) or shutil.which("mavproxy.py")
E7_M = 0.011131884502145034   # ArduPilot's LOCATION_SCALING_FACTOR (m per 1e-7 deg of latitude)
REACH_M = 0.5                 # the GUIDED position hold's settling, well inside WPNAV_RADIUS (2 m)


class MavProxy:
    """mavproxy.py on ``port`` in ``cwd``: ``send(line)`` types a command, ``text()`` is all it printed."""

    def __init__(self, port: int, cwd):
        self.p = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--nowait",
                                   "--default-modules=mode,fence,arm,cmdlong,wp"], cwd=cwd, stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)

    def text(self) -> str:
        return "".join(self.lines)

    def send(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def wait_for(self, what: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if what in self.text():
                return True
            time.sleep(0.05)
        return False

    def kill(self) -> None:
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.p.wait(5)


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy (mavproxy.py) is not installed in this environment")
@pytest.mark.parametrize("use_reposition", [1, 0])
def test_mavproxy_guided_lat_lon_alt_and_no_fence_breach(tmp_path, use_reposition):
    port = free_port()
    v = Vehicle(Plant())
    ep = MavlinkVehicle(v, [("127.0.0.1", port)], Clock(speed=5.0))
    ep.open()
    runner = threading.Thread(target=ep.run, kwargs={"wall_timeout_s": 60.0}, daemon=True)
    runner.start()
    mp = MavProxy(port, tmp_path)
    try:
        assert mp.wait_for("online system 1", 15.0), mp.text()
        assert mp.wait_for("fence present", 5.0), mp.text()
        mp.send(f"set guided_use_reposition {use_reposition}")
        mp.send("mode guided")
        assert mp.wait_for("Mode GUIDED", 5.0), mp.text()
        mp.send("arm throttle")
        assert mp.wait_for("Arming motors", 5.0), mp.text()
        mp.send("takeoff 10")
        end = time.monotonic() + 15.0
        while time.monotonic() < end and (v.ms.takeoff_down_m is not None or v.state.pos_ned_m[2] > -9.0):
            time.sleep(0.05)
        assert v.ms.takeoff_down_m is None, v.state.pos_ned_m
        dlat, dlon = 1500, -1000     # 1e-7 deg
        mp.send(f"guided {(round(HOME_LAT_DEG * 1e7) + dlat) * 1e-7:.7f} "
                f"{(round(HOME_LON_DEG * 1e7) + dlon) * 1e-7:.7f} 14")
        n = dlat * E7_M
        e = dlon * E7_M * math.cos(math.radians(HOME_LAT_DEG + dlat * 0.5e-7))
        end = time.monotonic() + 20.0
        while time.monotonic() < end:
            p = v.state.pos_ned_m
            if math.hypot(p[0] - n, p[1] - e) < REACH_M and abs(p[2] + 14.0) < REACH_M:
                break
            time.sleep(0.05)
        p = v.state.pos_ned_m
        assert math.hypot(p[0] - n, p[1] - e) < REACH_M and abs(p[2] + 14.0) < REACH_M, (p, n, e, mp.text())
        if use_reposition:
            assert "DO_REPOSITION: ACCEPTED" in mp.text(), mp.text()
        assert v.mode == "GUIDED"
        assert "fence breach" not in mp.text(), mp.text()
    finally:
        mp.kill()
        ep.stop()
        runner.join(5)
        ep.close()
