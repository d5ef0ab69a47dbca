"""The flight log our vehicle writes, read by ArduPilot's own tools (issue 15): GPS records that date the log and
give ``mavflighttime.py`` the flight's time and distance, ARM, EV, CMD and the PARM table, each laid out as in a
real ArduCopter 4.7 SITL log (tests/data/ardupilot), and our own ingest still reading it. Plus one check over
MAVLink UDP: AUTO refuses arming on the ground, a mission started the ArduCopter way turns the nose to the leg."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

import logtools  # noqa: E402
from infra.mavlink.commands import CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT, NAV_COMMANDS  # noqa: E402
from infra.mavlink.frames import HOME_LAT_DEG  # noqa: E402
from infra.mavlink.mission import MissionItem  # noqa: E402
from sitl.flightlog import FlightLog  # noqa: E402
from sitl.flightlog.layouts import LAYOUTS  # noqa: E402
from sitl.model.params import WindParams  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from sitl.vehicle_params import PARAMS  # noqa: E402
from tests.logpaths import REPO  # noqa: E402

REAL_47 = REPO / "tests" / "data" / "ardupilot" / "loweheiser.bin"  # ArduCopter 4.7.0-dev SITL (its README)
BIN = Path(sys.executable).parent


def mission(alt=10.0):
    return [MissionItem(CMD_NAV_WAYPOINT), MissionItem(CMD_NAV_TAKEOFF, down_m=-alt, relative=False),
            MissionItem(CMD_NAV_WAYPOINT, 100.0, 0.0, -alt, speed_m_s=8.0),
            MissionItem(CMD_NAV_WAYPOINT, 100.0, 100.0, -alt, hold_s=2.0)]


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """GUIDED arm, AUTO (the mission starts), at its end LAND, touch-down disarms: the log and the truth."""
    path = tmp_path_factory.mktemp("log") / "flight.bin"
    v = Vehicle(Plant(wind=WindParams.calm()), mission=mission())
    log = FlightLog(path, params=dict(v.params), noise=False).open(v.state.fuel_capacity_l, 5.0).attach(v)
    truth = []
    v.on_step.append(lambda veh: truth.append((veh.time_s, veh.state.pos_ned_m.copy(), veh.state.vel_ned_m_s.copy())))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.set_mode("AUTO").ok
    while not v.ms.mission_done and v.time_s < 120:
        v.step()
    assert v.ms.mission_done and v.set_mode("LAND").ok
    while v.armed and v.time_s < 200:
        v.step()
    assert not v.armed
    log.close()
    return path, truth, v


def read(path, types):
    mlog = mavutil.mavlink_connection(str(path))
    out = []
    while (m := mlog.recv_match(type=types)) is not None:
        out.append(m)
    return out


def test_mavflighttime_gives_the_flights_time_and_distance(flight):
    path, truth, _ = flight
    out = subprocess.run([sys.executable, str(BIN / "mavflighttime.py"), str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    line_t = next(ln for ln in out.stdout.splitlines() if ln.startswith("Total time in air"))
    line_d = next(ln for ln in out.stdout.splitlines() if ln.startswith("Total distance travelled"))
    mins, secs = line_t.split(":", 1)[1].strip().split(":")
    flown_s = 60 * int(mins) + int(secs)
    dist_m = float(line_d.split(":")[1].split()[0])
    # the truth by mavflighttime's own rule (in the air while the ground speed is over 3 m/s), on the 5 Hz grid
    g = [(t, p, vel) for t, p, vel in truth if abs(t / 0.2 - round(t / 0.2)) < 1e-6]
    fast = [t for t, _, vel in g if math.hypot(vel[0], vel[1]) > 3.0]
    assert flown_s == pytest.approx(fast[-1] - fast[0], abs=2.0)  # whole seconds printed, one speed dip allowed
    path_m = sum(float(np.hypot(*(b[1][:2] - a[1][:2]))) for a, b in zip(g, g[1:]))
    assert path_m > 190.0
    assert dist_m == pytest.approx(path_m, rel=0.02)  # flat-earth vs its haversine: far below 2 % over 200 m


def test_gps_records_date_the_log_and_carry_the_track(flight):
    path, truth, _ = flight
    gps = read(path, ["GPS"])
    assert len(gps) == pytest.approx(truth[-1][0] * 5, abs=2)  # 5 Hz
    assert time.gmtime(gps[0]._timestamp).tm_year == 2026  # not 1970: week/ms from sitl.flightlog's UTC start
    assert {m.Status for m in gps} == {6} and {m.I for m in gps} == {0} and {m.U for m in gps} == {1}
    t_log = np.array([m.TimeUS * 1e-6 for m in gps])
    dt_gps = np.array([m._timestamp for m in gps]) - gps[0]._timestamp
    np.testing.assert_allclose(dt_gps, t_log - t_log[0], atol=2e-3)  # the GPS clock runs with TimeUS (1 ms GMS)
    k = len(gps) // 2
    t, pos, vel = min(truth, key=lambda r: abs(r[0] - t_log[k]))
    m = gps[k]
    assert (m.Lat - HOME_LAT_DEG) * math.pi / 180 * 6378137.0 == pytest.approx(pos[0], abs=0.02)  # 1e-7 deg
    assert m.Spd == pytest.approx(math.hypot(vel[0], vel[1]), abs=1e-3)
    assert m.GCrs == pytest.approx(math.degrees(math.atan2(vel[1], vel[0])) % 360.0, abs=0.5)
    assert m.VZ == pytest.approx(vel[2], abs=1e-3)


def test_arm_ev_cmd_parm_as_arducopter_writes_them(flight):
    path, _, v = flight
    arm = read(path, ["ARM"])
    assert [(m.ArmState, m.ArmChecks, m.Forced, m.Method) for m in arm] == [(1, 1, 0, 1), (0, 0, 0, 13)]
    ev = [m.Id for m in read(path, ["EV"])]
    # AP_Logger.h LogEvent: ARMED, AUTO_ARMED, NOT_LANDED, LAND_COMPLETE_MAYBE, LAND_COMPLETE, DISARMED
    assert ev == [10, 15, 28, 17, 18, 11]
    modes = [(m.ModeNum, m.Rsn) for m in read(path, ["MODE"])]
    assert modes == [(0, 26), (4, 2), (4, 2), (3, 2), (9, 2)]  # boot, GUIDED, again on arming, AUTO, LAND
    cmds = read(path, ["CMD"])
    n = len(v.ms.mission)
    whole = cmds[:n]  # the whole mission when the log starts (Write_EntireMission)
    assert [m.CNum for m in whole] == list(range(n)) and {m.CTot for m in whole} == {n}
    assert [m.CId for m in whole] == [it.command for it in v.ms.mission]
    started = [m.CNum for m in cmds[n:]]  # then each command as it starts, DO commands too (AP_Mission logs both)
    assert started == list(range(1, n))
    assert any(it.command not in NAV_COMMANDS for it in v.ms.mission[1:])  # the DO_CHANGE_SPEED for the 8 m/s
    wp = next(m for m in whole if m.CNum == n - 1)
    assert (wp.Frame, wp.Alt, wp.Prm1) == (3, pytest.approx(10.0), 2.0)  # relative alt 10 m, hold 2 s
    assert (wp.Lat - HOME_LAT_DEG) * math.pi / 180 * 6378137.0 == pytest.approx(100.0, abs=0.02)
    parm = {m.Name: (m.Value, m.Default) for m in read(path, ["PARM"])}
    for name, spec in PARAMS.items():  # every parameter of the vehicle's table, with its default
        assert parm[name][0] == pytest.approx(v.params[name], rel=1e-6), name
        assert parm[name][1] == pytest.approx(spec.default, rel=1e-6), name


def test_layouts_equal_a_real_arducopter_47_log():
    if not REAL_47.exists():
        pytest.skip(f"no real ArduCopter 4.7 log at {REAL_47}")
    fmt, fmtu = {}, {}
    for m in read(REAL_47, ["FMT", "FMTU"]):
        if m.get_type() == "FMT":
            fmt[m.Name] = (m.Type, m.Format, m.Columns)
        else:
            fmtu[m.FmtType] = (m.UnitIds, m.MultIds)
    for name in ("GPS", "ARM", "EV", "CMD", "PARM", "MODE"):
        lay = LAYOUTS[name]
        tid, f, cols = fmt[name]
        assert (f, cols) == (lay.format, lay.columns_text), name
        assert fmtu[tid] == (lay.units, lay.mults), name


def test_parameter_set_in_flight_is_logged(tmp_path):
    v = Vehicle(Plant())
    log = FlightLog(tmp_path / "p.bin", params=dict(v.params)).open(v.state.fuel_capacity_l, 5.0).attach(v)
    v.advance(1.0)
    assert v.set_param("WPNAV_SPEED", 800.0).ok
    v.advance(1.0)
    log.close()
    rows = [(m.TimeUS, m.Value) for m in read(tmp_path / "p.bin", ["PARM"]) if m.Name == "WPNAV_SPEED"]
    assert rows[0][1] == 1000.0 and rows[-1] == (pytest.approx(1.0e6, abs=1.1e5), 800.0)


def test_our_ingest_still_reads_the_log(flight):
    path, truth, _ = flight
    df = logtools.ingest(path)
    assert len(df) > 100
    t = np.array([r[0] for r in truth])
    x = np.array([r[1][0] for r in truth])
    ok = df["x_m"].notna().to_numpy()
    # noise off: the north position back to the float32 storage's centimetre
    np.testing.assert_allclose(df["x_m"].to_numpy()[ok], np.interp(df["time_s"].to_numpy()[ok], t, x), atol=0.02)


# ------------------------------------------------------------------------------------------------ over UDP
def test_over_mavlink_auto_refuses_arming_and_a_started_mission_turns_the_nose():
    from tests.sitl.test_vehicle import Sim
    mav = mavutil.mavlink
    items = [MissionItem(CMD_NAV_WAYPOINT), MissionItem(CMD_NAV_TAKEOFF, down_m=-8.0, relative=False),
             MissionItem(CMD_NAV_WAYPOINT, 0.0, 150.0, -8.0)]  # east: bearing 90 deg
    with Sim(speed=20.0, wall_timeout_s=30.0, mission=items) as sim:
        sim.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 100000)  # ATTITUDE at 10 Hz, however streams start
        sim.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 3).result == mav.MAV_RESULT_ACCEPTED  # AUTO, disarmed
        ack = sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result != mav.MAV_RESULT_ACCEPTED
        txt = sim.wait("STATUSTEXT", lambda m: "not armable" in m.text, timeout=3)
        assert txt is not None and txt.text == "Arm: AUTO mode not armable"
        assert not sim.vehicle.armed
        # the ArduCopter way: arm in GUIDED, then MISSION_START
        assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 4).result == mav.MAV_RESULT_ACCEPTED
        assert sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        assert sim.command(mav.MAV_CMD_MISSION_START, 0, 0).result == mav.MAV_RESULT_ACCEPTED
        att = sim.wait("ATTITUDE", lambda m: abs(math.remainder(m.yaw - math.pi / 2, 2 * math.pi)) < math.radians(3),
                       timeout=15)
        assert att is not None, "the nose never turned east toward the waypoint"
        assert sim.vehicle.mode == "AUTO" and -sim.vehicle.state.pos_ned_m[2] > 6.0


def test_att_desyaw_is_the_yaw_command(flight):
    """ATT.DesYaw is the heading the vehicle was commanded (sitl.autopilot's shaped yaw), Yaw the plant's: on the
    corner at 100 m north the command leads the plant by its 0.5 s yaw lag."""
    path, _, _ = flight
    att = read(path, ["ATT"])
    lead = [math.remainder(math.radians(m.DesYaw - m.Yaw), 2 * math.pi) for m in att]
    assert max(lead) > math.radians(5.0)  # turning east at the corner: the command ahead of the heading
    # and at rest on a leg the two agree to the 0.01 deg of the log (noise off)
    assert sorted(abs(x) for x in lead)[len(lead) // 2] < math.radians(0.05)
