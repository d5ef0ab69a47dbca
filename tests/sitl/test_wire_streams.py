"""What our vehicle sends, against what ArduCopter 4.7 SITL sends (issue 15), over real UDP: the streams off until
asked (VFR_HUD, RC_CHANNELS, SERVO_OUTPUT_RAW, EKF_STATUS_REPORT, NAV_CONTROLLER_OUTPUT) and their rates in
simulated time, REQUEST_DATA_STREAM groups, GET_MESSAGE_INTERVAL's answers, SYS_STATUS's bits (the geofence as
MAVProxy reads it), MISSION_CURRENT, the three BATTERY_STATUS ids against the log's BAT instances, GENERATOR_STATUS
and DO_AUX_FUNCTION 85, home (GET_HOME_POSITION, DO_SET_HOME) and the reboot.

What ArduCopter does is what its SITL did with a pymavlink ground station (../shared/ardupilot/arducopter,
Loweheiser configuration): each number quoted below comes from that run.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from infra.mavlink.frames import HOME_LAT_DEG, HOME_LON_DEG  # noqa: E402
from infra.mavlink.mission import mission_items_from_waypoints  # noqa: E402
from sitl.flightlog import FlightLog  # noqa: E402
from sitl.model.missions import get_mission  # noqa: E402
from sitl.mavlink_vehicle import Clock, MavlinkVehicle  # noqa: E402
from sitl.mavlink_vehicle.streams import OFF_UNTIL_ASKED  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402
from tests.sitl.test_vehicle import Sim, send_velocity  # noqa: E402
from tests.sitl.test_wire_fly_here import take_off  # noqa: E402

M = mavutil.mavlink
LAT0, LON0 = round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7)


def count(sim, names, wall_s):
    """How many of each of ``names`` arrive in ``wall_s``, and the simulated seconds that took."""
    n = dict.fromkeys(names, 0)
    t0 = sim.vehicle.time_s
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = sim.gcs.recv_match(type=list(names), blocking=True, timeout=0.05)
        if m is not None:
            n[m.get_type()] += 1
    return n, sim.vehicle.time_s - t0


def test_new_streams_are_off_until_asked_then_at_the_rate_asked():
    with Sim(speed=20.0) as sim:
        n, _ = count(sim, OFF_UNTIL_ASKED, 1.0)
        assert n == dict.fromkeys(OFF_UNTIL_ASKED, 0)
        for name in OFF_UNTIL_ASKED:
            ack = sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(M, f"MAVLINK_MSG_ID_{name}"), 2e5)
            assert ack.result == M.MAV_RESULT_ACCEPTED, name
        n, dt = count(sim, OFF_UNTIL_ASKED, 1.5)
        for name in OFF_UNTIL_ASKED:
            # 5 Hz of simulated time; +-2 for the two ends of the window (the clock is read around the receive loop)
            assert n[name] == pytest.approx(5.0 * dt, abs=2), (name, n, dt)
        # -1 stops one; 0 puts it back to its default, which is off
        sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1)
        sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_RC_CHANNELS, 0)
        time.sleep(0.1)
        n, _ = count(sim, ("VFR_HUD", "RC_CHANNELS"), 0.5)
        assert n == {"VFR_HUD": 0, "RC_CHANNELS": 0}


def test_request_data_stream_groups_are_ardupilots():
    with Sim(speed=20.0) as sim:
        # MAV_DATA_STREAM 3 RC_CHANNELS, 11 EXTRA2, 12 EXTRA3, 2 EXTENDED_STATUS, 10 EXTRA1 (ArduPilot 4.7's tables)
        for group, names in ((3, ("RC_CHANNELS", "SERVO_OUTPUT_RAW")), (11, ("VFR_HUD",)),
                             (12, ("EKF_STATUS_REPORT", "BATTERY_STATUS")), (2, ("NAV_CONTROLLER_OUTPUT",)),
                             (10, ("GENERATOR_STATUS", "EFI_STATUS"))):
            sim.gcs.mav.request_data_stream_send(1, 1, group, 4, 1)
            n, _ = count(sim, names, 0.5)
            assert all(n[x] > 0 for x in names), (group, n)
            assert all(sim.ep.intervals_s[x] == pytest.approx(0.25) for x in names), group
        assert sim.ep.intervals_s["LOCAL_POSITION_NED"] == pytest.approx(0.2)   # not in those groups: untouched
        # and a stop (start_stop 0) turns the group off
        sim.gcs.mav.request_data_stream_send(1, 1, 11, 4, 0)
        time.sleep(0.1)
        assert sim.ep.intervals_s["VFR_HUD"] is None


def test_get_message_interval_answers_as_arducopter():
    """ArduCopter: a streamed message's interval in us and ACCEPTED; a message it can send but does not stream,
    -1 and ACCEPTED; an id it has no message for (9999, WIND_COV 231), 0 and FAILED; MESSAGE_INTERVAL before the
    ack."""
    with Sim(speed=20.0) as sim:
        sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, 2e5)
        for mid, us, result in ((M.MAVLINK_MSG_ID_VFR_HUD, 200000, M.MAV_RESULT_ACCEPTED),
                                (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200000, M.MAV_RESULT_ACCEPTED),
                                (M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, -1, M.MAV_RESULT_ACCEPTED),
                                (9999, 0, M.MAV_RESULT_FAILED), (231, 0, M.MAV_RESULT_FAILED)):
            sim.gcs.mav.command_long_send(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, mid, 0, 0, 0, 0, 0, 0)
            got = sim.wait(["MESSAGE_INTERVAL", "COMMAND_ACK"],
                           lambda m: m.get_type() == "MESSAGE_INTERVAL" or m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL)
            assert got.get_type() == "MESSAGE_INTERVAL" and (got.message_id, got.interval_us) == (mid, us), mid
            ack = sim.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL)
            assert ack.result == result, mid


def test_sys_status_bits_and_fence_as_mavproxy_reads_them():
    """MAVProxy's fence module says "fence breach" when the GEOFENCE health bit is clear. ArduCopter 4.7 with
    FENCE_ENABLE 0: GEOFENCE present and healthy, not enabled; the altitude and position controllers present
    always, enabled and healthy only in flight."""
    with Sim(speed=20.0, wall_timeout_s=30.0) as sim:
        fence = M.MAV_SYS_STATUS_GEOFENCE
        ctl = M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        ss = sim.wait("SYS_STATUS")
        assert ss.onboard_control_sensors_present & fence and ss.onboard_control_sensors_health & fence
        assert not ss.onboard_control_sensors_enabled & fence
        assert ss.onboard_control_sensors_present & ctl == ctl and not ss.onboard_control_sensors_enabled & ctl
        for bit in (M.MAV_SYS_STATUS_PREARM_CHECK, M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER,
                    M.MAV_SYS_STATUS_AHRS):
            assert ss.onboard_control_sensors_health & ss.onboard_control_sensors_enabled & bit, bit
        take_off(sim, 6.0)
        ss = sim.wait("SYS_STATUS")
        assert ss.onboard_control_sensors_enabled & ctl == ctl and ss.onboard_control_sensors_health & ctl == ctl
        assert ss.onboard_control_sensors_health & fence
        hb = sim.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert hb.system_status == M.MAV_STATE_ACTIVE   # STANDBY while landed, ACTIVE in the air (ArduCopter)
        assert hb.base_mode & M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED


def test_stream_contents_on_the_ground_and_in_flight():
    with Sim(speed=20.0, wall_timeout_s=40.0) as sim:
        for name in OFF_UNTIL_ASKED:
            sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(M, f"MAVLINK_MSG_ID_{name}"), 2e5)
        # on the ground, disarmed: motors at idle, no RC moved, the EKF's flags ArduCopter's EKF3 sets (0x33F)
        so = sim.wait("SERVO_OUTPUT_RAW")
        assert [getattr(so, f"servo{i}_raw") for i in range(1, 8)] == [1100] * 6 + [0]
        rc = sim.wait("RC_CHANNELS")
        assert rc.chancount == 8 and (rc.chan1_raw, rc.chan3_raw) == (1500, 1000)
        assert sim.wait("EKF_STATUS_REPORT").flags == 0x33F
        take_off(sim, 10.0)
        # 3 m/s north in GUIDED (velocity setpoints): VFR_HUD's ground speed, heading, altitude (MSL) and climb
        for _ in range(40):
            send_velocity(sim.gcs, 3.0, 0.0, 0.0)
            hud = sim.wait("VFR_HUD", timeout=0.3)
            if hud is not None and abs(hud.groundspeed - 3.0) < 0.05:
                break
        s = sim.vehicle.state
        assert hud.groundspeed == pytest.approx(3.0, abs=0.05)   # 5 cm/s: the velocity loop's settling here
        assert hud.alt == pytest.approx(584.0 - float(s.pos_ned_m[2]), abs=0.3)   # 0.3 m: one report's climb
        assert abs(hud.climb) < 0.3   # level flight: what is left of the climb-out's vertical speed
        dh = (hud.heading - math.degrees(s.yaw_rad) + 180.0) % 360.0 - 180.0
        assert abs(dh) <= 2   # whole degrees on the wire, and the yaw moves between the report and this read
        assert 0 < hud.throttle <= 100
        so = sim.wait("SERVO_OUTPUT_RAW")
        assert 1100 < so.servo1_raw < 1900 and so.servo1_raw == so.servo6_raw
        # a position target 30 m east: NAV_CONTROLLER_OUTPUT gives its distance and bearing (90 deg)
        here = np.array(s.pos_ned_m, float)
        sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8, here[0],
                                                       here[1] + 30.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0)
        nav = sim.wait("NAV_CONTROLLER_OUTPUT", lambda m: m.wp_dist > 20)
        p = sim.vehicle.state.pos_ned_m
        # 1 m / 3 deg: the vehicle moves between the report and this read of its state (up to 0.1 s at 10 m/s)
        assert nav.wp_dist == pytest.approx(math.hypot(here[0] - p[0], here[1] + 30.0 - p[1]), abs=1.5)
        assert nav.target_bearing == pytest.approx(90, abs=3)


def test_mission_current_counts_as_arducopter():
    """ArduCopter: total = the items a client downloads less home; NO_MISSION (1) with none; NOT_STARTED (2),
    mission_mode 0 with one loaded outside AUTO; ACTIVE (3), mission_mode 1 in AUTO (disarmed too)."""
    m1 = get_mission("M1", 0)
    items = mission_items_from_waypoints(m1.waypoints, getattr(m1, "altitude_m", None),
                                         getattr(m1, "payload_drop", None))
    with Sim(speed=20.0, mission=items) as sim:
        sim.gcs.mav.mission_request_list_send(1, 1)
        n = sim.wait("MISSION_COUNT").count
        assert n > 100
        # the older MISSION_REQUEST is answered with the float MISSION_ITEM (degrees), as ArduPilot answers it
        sim.gcs.mav.mission_request_send(1, 1, 2)
        it = sim.wait(["MISSION_ITEM", "MISSION_ITEM_INT"])
        assert it.get_type() == "MISSION_ITEM" and it.seq == 2
        assert it.command != 16 or abs(it.x - HOME_LAT_DEG) < 0.1   # a waypoint's latitude in degrees
        mc = sim.wait("MISSION_CURRENT")
        assert (mc.total, mc.mission_state, mc.mission_mode) == (n - 1, 2, 0)
        assert sim.command(M.MAV_CMD_DO_SET_MODE, 1, 3).result == M.MAV_RESULT_ACCEPTED
        mc = sim.wait("MISSION_CURRENT", lambda m: m.mission_mode == 1)
        assert (mc.seq, mc.total, mc.mission_state) == (1, n - 1, 3)   # ArduCopter: seq 1 once in AUTO
    with Sim(speed=20.0) as sim:
        mc = sim.wait("MISSION_CURRENT")
        assert (mc.seq, mc.total, mc.mission_state, mc.mission_mode) == (0, 0, 1, 0)


def test_battery_ids_are_the_logs_bat_instances(tmp_path):
    """BATTERY_STATUS id k and the log's BAT instance k describe the same monitor: 0 the flight pack, 1 the
    generator's electrical side (bus volts, generator amps), 2 fuel flow (1 V, l/h as amps, ml as mAh); each
    function and type UNKNOWN as ArduPilot sends them. Compared at the same state (the last logged period)."""
    plant = Plant()
    v = Vehicle(plant)
    path = tmp_path / "b.bin"
    log = FlightLog(path, params=dict(v.params), seed=0, noise=False).open(float(plant.state.fuel_capacity_l),
                                                                           float(plant.params.battery.capacity_ah))
    log.attach(v)
    ep = MavlinkVehicle(v, [("127.0.0.1", free_port())], Clock(speed=None))
    ep.open()
    try:
        v.set_engine("run")
        for _ in range(50):
            v.step()
        wire = {k: ep.builder.build("BATTERY_STATUS", k) for k in (0, 1, 2)}
    finally:
        ep.close()
        log.close()
    mlog = mavutil.mavlink_connection(str(path))
    bat = {}
    while True:
        m = mlog.recv_match(type="BAT")
        if m is None:
            break
        bat[m.Inst] = m
    assert set(bat) == set(wire) == {0, 1, 2}
    for k, b in wire.items():
        assert b.id == k and (b.battery_function, b.type) == (M.MAV_BATTERY_FUNCTION_UNKNOWN,
                                                              M.MAV_BATTERY_TYPE_UNKNOWN)
        volts = sum(c for c in b.voltages if c != 65535) / 1000.0
        # mV and cA on the wire; the log's floats: 1 mV, 1 cA of rounding
        assert volts == pytest.approx(bat[k].Volt, abs=1e-3), k
        assert b.current_battery / 100.0 == pytest.approx(bat[k].Curr, abs=0.01), k
    assert wire[0].voltages[0] > 10000 and wire[2].voltages[0] == 1000
    assert wire[2].current_consumed == pytest.approx(bat[2].CurrTot, abs=1)   # ml used, 1 ml rounding


def test_generator_aux_function_and_status():
    with Sim(speed=20.0, wall_timeout_s=30.0) as sim:
        gen = sim.wait("GENERATOR_STATUS", lambda g: g.runtime >= 2)
        # one state flag, as ArduPilot's Loweheiser driver: running; runtime counts the engine's seconds and the
        # maintenance time runs down from the driver's 300 h
        assert gen.status == M.MAV_GENERATOR_STATUS_FLAG_GENERATING and gen.bus_voltage > 10.0
        assert gen.runtime == pytest.approx(sim.vehicle.time_s, abs=1.5)   # running since t = 0; 1 s steps + lag
        assert gen.time_until_maintenance == 300 * 3600 - gen.runtime
        assert math.isnan(gen.bat_current_setpoint)   # passive: no setpoint
        # DO_AUX_FUNCTION 85 (ArduPilot's generator aux function): 0 stop; an unknown function FAILED; a
        # position beyond 2 DENIED
        assert sim.command(M.MAV_CMD_DO_AUX_FUNCTION, 7, 2).result == M.MAV_RESULT_FAILED
        assert sim.command(M.MAV_CMD_DO_AUX_FUNCTION, 85, 3).result == M.MAV_RESULT_DENIED
        assert sim.command(M.MAV_CMD_DO_AUX_FUNCTION, 85, 0).result == M.MAV_RESULT_ACCEPTED
        off = sim.wait("GENERATOR_STATUS", lambda g: g.status == M.MAV_GENERATOR_STATUS_FLAG_OFF, 10.0)
        assert off is not None and sim.vehicle.ms.engine == "stop"
        efi = sim.wait("EFI_STATUS")
        assert efi.health == 1 and math.isnan(efi.injection_time) and efi.spark_dwell_time == 0.0
        # and run again: the engine starts (WARMING_UP while it cranks, ArduPilot's warm-up) then GENERATING
        sim.wait("EFI_STATUS", lambda e: e.rpm < 100, 10.0)
        assert sim.command(M.MAV_CMD_DO_AUX_FUNCTION, 85, 2).result == M.MAV_RESULT_ACCEPTED
        assert sim.wait("GENERATOR_STATUS", lambda g: g.status == M.MAV_GENERATOR_STATUS_FLAG_GENERATING,
                        10.0) is not None


def test_home_get_and_set_as_arducopter():
    """DO_SET_HOME (COMMAND_INT, frame GLOBAL) +1000e-7 deg north and +1001e-7 east of the origin: ArduCopter put
    it at x = 11.1319 m, y = 9.0871 m and 590 m (MSL as sent); param1 1 puts it where the vehicle is. The EKF
    origin stays (GPS_GLOBAL_ORIGIN)."""
    with Sim(speed=20.0) as sim:
        assert sim.command(M.MAV_CMD_GET_HOME_POSITION).result == M.MAV_RESULT_ACCEPTED
        h = sim.wait("HOME_POSITION")
        assert (h.latitude, h.longitude) == (LAT0, LON0) and all(math.isnan(q) for q in h.q)
        sim.gcs.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 0,
                                     LAT0 + 1000, LON0 + 1001, 590.0)
        assert sim.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_SET_HOME).result == M.MAV_RESULT_ACCEPTED
        h = sim.wait("HOME_POSITION", lambda m: m.latitude != LAT0)
        # the origin here is CMAC itself (ArduCopter's was 1e-7 deg west of it): the same +1001e-7 east lands 1.1 cm
        # further east here, within the 2 cm allowed
        assert (h.x, h.y, h.z) == pytest.approx((11.1319, 9.0871, -6.0), abs=0.02)
        assert (h.latitude, h.longitude, h.altitude) == (LAT0 + 1000, LON0 + 1001, 590000)
        assert sim.command(M.MAV_CMD_DO_SET_HOME, 1).result == M.MAV_RESULT_ACCEPTED
        h = sim.wait("HOME_POSITION", lambda m: m.latitude == LAT0)
        assert abs(h.x) < 0.01 and abs(h.y) < 0.01
        sim.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        o = sim.wait("GPS_GLOBAL_ORIGIN")
        assert (o.latitude, o.longitude, o.altitude) == (LAT0, LON0, 584000)


def test_reboot_refused_armed_and_restarts_the_boot_clock_disarmed():
    with Sim(speed=20.0, wall_timeout_s=30.0) as sim:
        assert sim.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == M.MAV_RESULT_ACCEPTED
        assert sim.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        assert sim.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_FAILED
        assert sim.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED
        sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, 2e5)
        sim.gcs.mav.param_set_send(1, 1, b"LAND_SPEED", 80, 4)
        assert sim.wait("PARAM_VALUE", lambda m: m.param_id == "LAND_SPEED").param_value == 80
        before = sim.wait("ATTITUDE", lambda m: m.time_boot_ms > 2000)   # the messages after it are newer
        assert before is not None
        assert sim.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_ACCEPTED
        after = sim.wait("ATTITUDE", lambda m: m.time_boot_ms < 1000, 3.0)
        assert after is not None    # the boot clock starts again
        assert sim.vehicle.mode == "STABILIZE" and sim.ep.intervals_s["VFR_HUD"] is None
        assert sim.vehicle.params["LAND_SPEED"] == 80   # parameters are kept, as in ArduPilot's storage
        assert sim.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2).result == M.MAV_RESULT_UNSUPPORTED


def test_every_mode_the_vehicle_flies_is_taken_on_the_wire():
    """ALT_HOLD (2) and POSHOLD (16), which the vehicle flies, are accepted by DO_SET_MODE and SET_MODE and show in
    HEARTBEAT.custom_mode; a number that is no mode of ArduCopter's stays DENIED."""
    with Sim(speed=20.0) as sim:
        assert sim.command(M.MAV_CMD_DO_SET_MODE, 1, 2).result == M.MAV_RESULT_ACCEPTED
        assert sim.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.custom_mode == 2) is not None
        sim.gcs.mav.set_mode_send(1, 1, 16)
        ack = sim.wait("COMMAND_ACK", lambda m: m.command == 11)   # ArduPilot acks SET_MODE with its message id
        assert ack.result == M.MAV_RESULT_ACCEPTED and sim.vehicle.mode == "POSHOLD"
        assert sim.command(M.MAV_CMD_DO_SET_MODE, 1, 99).result == M.MAV_RESULT_DENIED
