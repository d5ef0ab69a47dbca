"""The two vehicles the conformance checks run against, and the expected failures of ours.

``vehicle`` is parametrised ("arducopter", "ours") and module-scoped: each test module starts each vehicle once
(real ArduCopter SITL through sitl.ardupilot, or ``sitl run`` as a subprocess), gives its checks a connected
:class:`Subject`, and stops it (by its pid / process group) at the end of the module. A check named in
differences.DELIBERATE is marked xfail(strict=True) for "ours": if it starts passing, it must leave the list.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import subprocess
import sys
import pytest

os.environ.setdefault("MAVLINK20", "1")

from tests.conformance.client import MAV, MODES, Client, Timeout  # noqa: E402
from tests.conformance.differences import DELIBERATE  # noqa: E402
from tests.arducopter import arducopter_binary  # noqa: E402
from tests.logpaths import REPO  # noqa: E402
from tests.net import free_port  # noqa: E402

VEHICLES = ("arducopter", "ours")
SPEEDUP = 10.0            # both vehicles: ArduCopter's EKF needs ~40 simulated s before it takes GPS (4 s wall)
OURS_WALL_LIMIT_S = 300
ARMABLE = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD")   # ArduCopter's modes that allow arming   # `sitl run --wall-timeout`: ours ends itself if a module hangs


def check_name(item) -> str:
    """The check a test item is: its function's name without ``test_``."""
    name = getattr(item, "originalname", None) or item.name.split("[")[0]
    return name[5:] if name.startswith("test_") else name


def pytest_collection_modifyitems(config, items):
    for item in items:
        cs = getattr(item, "callspec", None)
        if cs is None or cs.params.get("vehicle") != "ours":
            continue
        reason = DELIBERATE.get(check_name(item))
        if reason is not None:
            item.add_marker(pytest.mark.xfail(strict=True, reason=reason))


class Subject:
    """A started vehicle and the client connected to it."""

    def __init__(self, kind: str, workdir: pathlib.Path, mission: str | None = None):
        self.kind = kind
        self.mission = mission
        self.work = workdir
        self.port = free_port()
        self.client: Client | None = None
        self.sim = None              # ArduPilotSITL
        self.proc = None             # ours: the `sitl run` process
        self.err = None
        self.log_path: pathlib.Path | None = None
        self.stopped = False
        self.streams_on = False
        self.params_cache: dict | None = None
        self.generator_asked = False

    # ------------------------------------------------------------------------------------------------ life
    def start(self) -> None:
        self.client = Client(self.port, SPEEDUP)
        if self.kind == "arducopter":
            from sitl.ardupilot import ArduPilotSITL
            # its own network namespace, MAVLink bridged to our UDP port on 127.0.0.1 (sitl/ardupilot.py)
            self.sim = ArduPilotSITL(arducopter_binary(), out=f"udp:127.0.0.1:{self.port}", generator="loweheiser",
                                     mission=self.mission, speedup=SPEEDUP, workdir=self.work / "ardupilot")
            self.sim.start()
        else:
            self.log_path = self.work / "ours.bin"
            self.err = open(self.work / "ours.err", "w")     # its stderr, for a failed module's inspection
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sitl.cli", "run", "--out", f"udp:127.0.0.1:{self.port}", "--speed",
                 str(SPEEDUP), "--duration", "5000", "--wall-timeout", str(OURS_WALL_LIMIT_S), "--log",
                 str(self.log_path), *(["--mission", self.mission] if self.mission else [])],
                cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=self.err)
        self.client.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 30.0,
                         "the first HEARTBEAT", wall_s=30.0)

    def stop(self) -> pathlib.Path | None:
        """Stop the vehicle (idempotent) and return the DataFlash log it wrote."""
        if self.stopped:
            return self.log_path
        self.stopped = True
        if self.client is not None:
            self.client.close()
        if self.sim is not None:
            self.log_path = self.sim.stop()
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)      # a clean stop: the log closed whole (docs/sitl.md)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        if self.err is not None:
            self.err.close()
        return self.log_path

    # ------------------------------------------------------------------------------------------------ helpers
    def all_params(self) -> dict[str, tuple]:
        """The parameter list, downloaded once per module: {name: (value, type, index, count)}."""
        if self.params_cache is None:
            self.params_cache = self.client.params()
        return self.params_cache

    @contextlib.contextmanager
    def released(self):
        """Hand the link's port to another client (MAVSDK, MAVProxy) for a while: the vehicle keeps sending to it
        and takes replies from it; the pymavlink client comes back on the same port afterwards."""
        self.client.close()
        try:
            yield self.port
        finally:
            old = self.client
            self.client = Client(self.port, SPEEDUP)
            self.client.texts = old.texts   # sim_s unknown again: the waits start from the first time seen
            self.client.wait(lambda m: m.get_type() == "HEARTBEAT", 10.0, "HEARTBEAT after the other client")
            self.streams_on = False      # the other client may have set its own rates (MAVProxy does): ours again
            self.streams()

    STREAMS = {  # message id: Hz, what the flight checks read
        MAV.MAVLINK_MSG_ID_ATTITUDE: 10, MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10, MAV.MAVLINK_MSG_ID_SYS_STATUS: 2,
        MAV.MAVLINK_MSG_ID_GPS_RAW_INT: 2, MAV.MAVLINK_MSG_ID_VFR_HUD: 4, MAV.MAVLINK_MSG_ID_MISSION_CURRENT: 2,
        MAV.MAVLINK_MSG_ID_HOME_POSITION: 1, MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2,
        MAV.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 4, MAV.MAVLINK_MSG_ID_BATTERY_STATUS: 2,
        MAV.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 2, MAV.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2,
    }

    def streams(self) -> None:
        """Ask for the streams the checks read (once)."""
        if self.streams_on:
            return
        for msg_id, hz in self.STREAMS.items():
            try:
                self.client.interval(msg_id, hz)
            except Timeout:
                pass  # the check that reads it says so
        self.streams_on = True

    def ready(self, sim_s: float = 120.0) -> None:
        """Streams on, the generator asked to run (DO_AUX_FUNCTION 85 "run", as a companion does: ArduCopter's
        Loweheiser driver refuses arming with "requested state is not RUN"; the ack is the generator check's
        business), then wait until the vehicle says it may arm: SYS_STATUS's pre-arm health bit and a 3D GPS fix
        (ArduCopter: with "EKF3 IMU0 is using GPS", ~40 simulated s after boot)."""
        self.streams()
        c = self.client
        if not self.generator_asked:
            try:
                c.command(MAV.MAV_CMD_DO_AUX_FUNCTION, 85, 2)
            except Timeout:
                pass
            self.generator_asked = True
        pre = MAV.MAV_SYS_STATUS_PREARM_CHECK

        def ekf_ok():   # the EKF out of its constant-position mode, with an absolute horizontal position
            e = c.last.get("EKF_STATUS_REPORT")
            return e is None or (e.flags & MAV.EKF_POS_HORIZ_ABS and not e.flags & MAV.EKF_CONST_POS_MODE)

        c.wait(lambda m: c.last.get("GPS_RAW_INT") is not None and c.last["GPS_RAW_INT"].fix_type >= 3
               and ekf_ok(), sim_s, "a 3D fix and the EKF's absolute position")
        if c.mode() not in [MODES[m] for m in ARMABLE]:
            # ArduCopter's pre-arm checks fail in a mode that cannot arm (AUTO, RTL, LAND, BRAKE)
            assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
            c.wait_mode("GUIDED")
        c.wait(lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & pre, 60.0,
               "the pre-arm checks to pass")

    def arm(self, sim_s: float = 30.0) -> None:
        """Arm (retrying every 2 simulated s, as a GCS operator would, while the pre-arm checks settle)."""
        c = self.client
        t0 = c.sim_s
        while True:
            ack = c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if ack.result == MAV.MAV_RESULT_ACCEPTED:
                c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                       and m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, "the armed flag")
                return
            if c.sim_s - t0 > sim_s:
                raise AssertionError(f"the vehicle would not arm (last ack {ack.result}; texts {c.texts[-5:]})")
            c.sleep(2.0)

    def takeoff(self, alt_m: float = 10.0) -> None:
        """GUIDED, arm, NAV_TAKEOFF ``alt_m``, wait until within 0.7 m of it (ArduCopter SITL reached 9.5 m of 10 in
        7-8 s; the tolerance is the position controller's overshoot/undershoot band)."""
        c = self.client
        self.ready()
        assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
        self.arm()
        ack = c.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"NAV_TAKEOFF: result {ack.result}"
        c.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt / 1000.0 > alt_m - 0.7, 30.0,
               f"the climb to {alt_m} m")

    def airborne(self, alt_m: float = 10.0) -> None:
        """Make sure the vehicle flies in GUIDED at about ``alt_m`` (take off if it is on the ground)."""
        c = self.client
        self.streams()
        c.sleep(0.5)
        if not c.armed() or c.last.get("GLOBAL_POSITION_INT") is None \
                or c.last["GLOBAL_POSITION_INT"].relative_alt / 1000.0 < 2.0:
            if c.armed():
                self.landed()
            self.takeoff(alt_m)
        elif c.mode() != 4:
            assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED

    def landed(self, sim_s: float = 60.0) -> None:
        """LAND and wait for the disarm on touchdown."""
        c = self.client
        if not c.armed():
            return
        c.set_mode("LAND")
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
               and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, sim_s, "touchdown and disarm")


@pytest.fixture(scope="module", params=VEHICLES)
def vehicle(request, tmp_path_factory):
    """The started vehicle (a module's ``MISSION = "M1"`` preloads that mission on both); its working folder (the
    firmware's files, the logs, ours' stderr) under pytest's temporary root, which keeps the last few runs."""
    work = tmp_path_factory.mktemp(f"conformance-{request.param}")
    s = Subject(request.param, work, getattr(request.module, "MISSION", None))
    try:
        s.start()
        yield s
    finally:
        s.stop()
