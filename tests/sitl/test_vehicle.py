"""The simulated vehicle over real UDP on 127.0.0.1: pymavlink and MAVSDK 4.x clients, as against ArduCopter SITL.

Every test runs the vehicle endpoint (on ``sitl.plant.Plant``) in a thread with a wall-clock bound, and every wait
has a timeout. The vehicle without MAVLink is tests/sitl/test_modes.py, its clock test_clock.py, the CLI test_cli.py.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import struct
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from infra.mavlink import dialect  # noqa: E402
from infra.mavlink.mission import mission_items_from_waypoints  # noqa: E402
from sitl.mavlink_vehicle import DEFAULT_INTERVALS_S, Clock, MavlinkVehicle, parse_out  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402

GCS = (255, 190)


class Sim:
    """A vehicle endpoint in a thread and a pymavlink GCS on a udpin socket it sends to."""

    def __init__(self, speed=20.0, lockstep=False, wall_timeout_s=20.0, gcs=True, **vehicle_kw):
        self.port = free_port()
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=GCS[0],
                                              source_component=GCS[1]) if gcs else None
        self.plant = Plant()
        self.vehicle = Vehicle(self.plant, **vehicle_kw)
        self.ep = MavlinkVehicle(self.vehicle, [("127.0.0.1", self.port)], Clock(speed=speed, lockstep=lockstep))
        self.error = None
        self.thread = threading.Thread(target=self._run, args=(wall_timeout_s,), daemon=True)

    def _run(self, wall_timeout_s):
        try:
            self.ep.run(wall_timeout_s=wall_timeout_s)
        except BaseException as exc:  # noqa: BLE001 - reported by close()
            self.error = exc

    def __enter__(self):
        self.ep.open()
        self.thread.start()
        if self.gcs is not None:
            hb = self.gcs.wait_heartbeat(timeout=5)
            assert hb is not None, "no heartbeat from the vehicle"
        return self

    def __exit__(self, *exc):
        self.ep.stop()
        self.thread.join(5)
        self.ep.close()
        if self.gcs is not None:
            self.gcs.close()
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error

    # helpers ---------------------------------------------------------------------------------------------
    def command(self, cmd, *params, target=1, timeout=3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs.mav.command_long_send(target, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout)

    def wait(self, mtype, cond=lambda m: True, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.gcs.recv_match(type=mtype, blocking=True, timeout=min(0.2, max(end - time.monotonic(), 0.01)))
            if m is not None and cond(m):
                return m
        return None

    def guided_takeoff(self, alt_m=10.0):
        mavlink = mavutil.mavlink
        assert self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == mavlink.MAV_RESULT_ACCEPTED
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        ack = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        lp = self.wait("LOCAL_POSITION_NED", lambda m: m.z < -(alt_m - 0.3), timeout=8)
        assert lp is not None, "takeoff did not reach altitude"


def send_velocity(gcs, vn, ve, vd, yaw=0.0):
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 0x9C7,
                                               0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0)


# ----------------------------------------------------------------------------------------------- pymavlink
def test_heartbeat_and_streams_look_like_arducopter():
    with Sim(speed=20.0) as sim:
        hb = sim.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert (hb.type, hb.autopilot, hb.custom_mode) == (mavutil.mavlink.MAV_TYPE_HEXAROTOR,
                                                          mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
        assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.get_srcComponent() == 1
        seen = {}
        end = time.monotonic() + 3.0
        want = {"SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
                "HOME_POSITION", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "GENERATOR_STATUS", "EFI_STATUS"}
        batt_ids = set()
        while time.monotonic() < end and not (want <= set(seen) and batt_ids == {0, 1, 2}):
            m = sim.gcs.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            seen[m.get_type()] = m
            if m.get_type() == "BATTERY_STATUS":
                batt_ids.add(m.id)
        assert want <= set(seen), want - set(seen)
        assert batt_ids == {0, 1, 2}   # the log's BAT instances: flight pack, generator, fuel
        ss = seen["SYS_STATUS"]
        bits = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavutil.mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
        assert ss.onboard_control_sensors_health & bits == bits
        gp = seen["GLOBAL_POSITION_INT"]
        assert gp.lat == pytest.approx(-35.363261e7, abs=100) and gp.lon == pytest.approx(149.165230e7, abs=100)
        gen = seen["GENERATOR_STATUS"]
        assert gen.bus_voltage > 10.0
        # the ratio of stream counts in simulated time: ATTITUDE 10 Hz vs GPS_RAW_INT 1 Hz (the pacing against the
        # wall clock is test_speed_paces_simulated_time_by_the_wall_clock, on a simulated wall clock)
        n = {"ATTITUDE": 0, "GPS_RAW_INT": 0}
        t0 = sim.vehicle.time_s
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = sim.gcs.recv_match(type=list(n), blocking=True, timeout=0.2)
            if m is not None:
                n[m.get_type()] += 1
        span = sim.vehicle.time_s - t0
        assert n["ATTITUDE"] == pytest.approx(10 * span, rel=0.25)
        assert n["GPS_RAW_INT"] == pytest.approx(span, abs=2)


def test_pymavlink_guided_arm_takeoff_and_velocity_setpoint():
    mavlink = mavutil.mavlink
    with Sim(speed=20.0) as sim:
        sim.guided_takeoff(10.0)
        hb = sim.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        es = sim.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR)
        assert es is not None
        t_end = time.monotonic() + 4.0
        lp = None
        while time.monotonic() < t_end:  # ~20 Hz wall, as MAVSDK's offboard does; 80 s of sim time at most
            send_velocity(sim.gcs, 4.0, -2.0, 0.0)
            lp = sim.wait("LOCAL_POSITION_NED", timeout=0.05) or lp
            if lp is not None and sim.vehicle.time_s > 40:
                break
        assert lp is not None
        assert (lp.vx, lp.vy) == (pytest.approx(4.0, abs=0.3), pytest.approx(-2.0, abs=0.3))
        assert lp.z == pytest.approx(-10.0, abs=0.5)
        # MAVSDK's offboard.stop() on ArduPilot: BRAKE; then land, which disarms on touch-down
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 17).result == mavlink.MAV_RESULT_ACCEPTED
        assert sim.command(mavlink.MAV_CMD_NAV_LAND).result == mavlink.MAV_RESULT_ACCEPTED
        hb = sim.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.custom_mode == 9
                      and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, timeout=12)
        assert hb is not None, "did not land and disarm"


def test_mission_upload_download_and_auto_flight():
    mavlink = mavutil.mavlink
    wps = [(0.0, 0.0, 10.0), (30.0, 0.0, 10.0), (30.0, 30.0, 15.0), (0.0, 0.0, 10.0)]
    with Sim(speed=40.0) as sim:
        from infra.mavlink.frames import ned_to_global
        items = [(mavlink.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, mavlink.MAV_FRAME_GLOBAL_INT)]  # seq 0: home
        items.append((mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 10.0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
        for n, e, alt in wps:
            lat, lon, _ = ned_to_global(n, e, 0.0)
            items.append((mavlink.MAV_CMD_NAV_WAYPOINT, lat, lon, alt, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
        items.insert(3, (mavlink.MAV_CMD_DO_CHANGE_SPEED, 0.0, 0.0, 0.0, mavlink.MAV_FRAME_MISSION))
        sim.gcs.mav.mission_count_send(1, 1, len(items))
        for _ in range(len(items)):
            req = sim.wait("MISSION_REQUEST_INT", timeout=3)
            assert req is not None
            cmd, lat, lon, alt, frame = items[req.seq]
            p2 = 6.0 if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED else 0.0
            sim.gcs.mav.mission_item_int_send(1, 1, req.seq, frame, cmd, 0, 1, 0.0, p2, 0, 0,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), alt)
        ack = sim.wait("MISSION_ACK", timeout=3)
        assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED
        # download gives back what went up
        sim.gcs.mav.mission_request_list_send(1, 1)
        cnt = sim.wait("MISSION_COUNT", timeout=3)
        assert cnt.count == len(items)
        sim.gcs.mav.mission_request_int_send(1, 1, 4)
        it = sim.wait("MISSION_ITEM_INT", timeout=3)
        assert (it.seq, it.command) == (4, mavlink.MAV_CMD_NAV_WAYPOINT)
        assert (it.x, it.y) == (int(round(items[4][1] * 1e7)), int(round(items[4][2] * 1e7)))
        assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3).result == mavlink.MAV_RESULT_ACCEPTED
        reached = []
        end = time.monotonic() + 10.0
        while time.monotonic() < end and len(items) - 1 not in reached:
            m = sim.gcs.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=0.2)
            if m is not None:
                reached.append(m.seq)
        assert reached == [1, 2, 4, 5, 6], reached  # takeoff and waypoints; the DO item is not "reached"
        assert sim.vehicle.ms.speed_m_s == pytest.approx(6.0)
        p = sim.vehicle.state.pos_ned_m
        assert np.hypot(p[0], p[1]) < 2.5 and p[2] == pytest.approx(-10.0, abs=1.0)
        mc = sim.wait("MISSION_CURRENT", lambda m: m.mission_state == mavlink.MISSION_STATE_COMPLETE, timeout=3)
        assert mc is not None and mc.seq == len(items) - 1


def test_params_get_set_and_reject():
    with Sim(speed=5.0) as sim:
        sim.gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", 500.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        pv = sim.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED")
        assert pv.param_value == 500.0
        assert sim.vehicle.autopilot.params.speed_xy_m_s == pytest.approx(5.0)
        sim.gcs.mav.param_set_send(1, 1, b"WPNAV_SPEED", float("nan"), mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        pv = sim.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED")
        assert pv.param_value == 500.0  # refused; the echo carries the value in force
        sim.gcs.mav.param_request_read_send(1, 1, b"LAND_SPEED", -1)
        pv = sim.wait("PARAM_VALUE", lambda m: m.param_id == "LAND_SPEED")
        assert pv.param_value == 50.0
        sim.gcs.mav.param_request_list_send(1, 1)
        names = set()
        end = time.monotonic() + 3
        while time.monotonic() < end and (not names or len(names) < pv.param_count):
            m = sim.wait("PARAM_VALUE", timeout=0.5)
            if m is not None:
                names.add(m.param_id)
        assert len(names) == pv.param_count and {"WPNAV_SPEED", "MIS_TAKEOFF_ALT"} <= names


def test_lockstep_advances_exactly_one_period_per_setpoint():
    mavlink = mavutil.mavlink
    with Sim(lockstep=True) as sim:
        v = sim.vehicle
        assert v.steps == 0
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
        assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0).result == 0
        assert v.steps == 0  # commands alone never move the clock
        stamps = []
        for k in range(60):
            # a pure tick (everything ignored) while taking off, then velocity setpoints
            if k < 40:
                sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            else:
                send_velocity(sim.gcs, 1.0, 0.0, 0.0)
            lp = sim.wait("LOCAL_POSITION_NED", lambda m, k=k: m.time_boot_ms == (k + 1) * 100, timeout=2)
            assert lp is not None, f"no state for period {k + 1}"
            stamps.append(lp.time_boot_ms)
        assert v.steps == 60 and v.time_s == pytest.approx(6.0)
        assert stamps == [100 * (k + 1) for k in range(60)]
        time.sleep(0.3)
        assert v.steps == 60  # nothing moves without the companion


def test_lockstep_companion_silence_is_link_lost():
    with Sim(lockstep=True) as sim:
        sim.ep.link_timeout_s = 0.5
        sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        sim.thread.join(3)
        assert not sim.thread.is_alive() and sim.ep.link_lost and sim.vehicle.steps == 1


def _lockstep_flight(periods: int) -> np.ndarray:
    mavlink = mavutil.mavlink
    with Sim(lockstep=True) as sim:
        for cmd, *p in ((mavlink.MAV_CMD_DO_SET_MODE, 1, 4), (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                        (mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)):
            assert sim.command(cmd, *p).result == 0
        for k in range(periods):
            send_velocity(sim.gcs, 2.0 * math.sin(0.1 * k), 1.0, 0.0)
            assert sim.wait("LOCAL_POSITION_NED", lambda m, k=k: m.time_boot_ms == (k + 1) * 100, timeout=2)
        s = sim.vehicle.state
        return np.concatenate([s.pos_ned_m, s.vel_ned_m_s, [s.soc, s.fuel_used_l, s.time_s]])


def test_lockstep_runs_are_exactly_repeatable():
    a = _lockstep_flight(80)
    b = _lockstep_flight(80)
    assert np.array_equal(a, b)
    assert a[-1] == pytest.approx(8.0) and a[2] == pytest.approx(-3.0, abs=0.3)  # the takeoff ran first


def test_battery_setpoint_message_reaches_the_plant():
    mod = dialect.load()
    enc = mod.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    with Sim(lockstep=True) as sim:
        def send(power_w, target=1):
            sim.gcs.write(mod.MAVLink_hybrid_battery_setpoint_message(target, 1, power_w).pack(enc))
            sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            n = sim.vehicle.steps + 1
            end = time.monotonic() + 2
            while sim.vehicle.steps < n and time.monotonic() < end:
                time.sleep(0.005)
            time.sleep(0.02)
            return sim.vehicle.last_command.batt_power_setpoint_w

        assert send(1234.5) == pytest.approx(1234.5)
        assert send(-800.0) == pytest.approx(-800.0)
        assert send(float("nan")) is None                    # NaN = passive bus
        assert send(1e9) == pytest.approx(5000.0)             # clamped to HYB_BATT_PMAX
        assert send(float("inf")) == pytest.approx(5000.0)
        assert send(300.0, target=7) == pytest.approx(5000.0)  # for another system: ignored
        # GENERATOR_STATUS reports the setpoint in force as a current at the bus voltage (sent every period here)
        gen = sim.wait("GENERATOR_STATUS", lambda m: abs(m.bat_current_setpoint * m.bus_voltage - 5000.0) < 5.0,
                       timeout=2)
        assert gen is not None and gen.bat_current_setpoint == pytest.approx(5000.0 / gen.bus_voltage, rel=1e-3)
        assert sim.ep.counters.get("other_system", 0) >= 1


def test_generator_setpoint_named_value_reaches_the_plant_with_the_converter_active():
    # NAMED_VALUE_FLOAT HBS_GEN (what companion run sends after the battery setpoint, and the ArduPilot script reads):
    # the plant's Command carries it while a battery setpoint keeps the converter active; NaN clears it
    with Sim(lockstep=True) as sim:
        mav = sim.gcs.mav

        def send(name, value):
            mav.named_value_float_send(0, name, value)
            mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            n = sim.vehicle.steps + 1
            end = time.monotonic() + 2
            while sim.vehicle.steps < n and time.monotonic() < end:
                time.sleep(0.005)
            time.sleep(0.02)
            return sim.vehicle.last_command

        assert send(b"HBS_GEN", 1500.0).gen_power_setpoint_w is None     # a passive bus holds no generator power
        c = send(b"HBS_SETP", 100.0)
        assert c.batt_power_setpoint_w == pytest.approx(100.0) and c.gen_power_setpoint_w == pytest.approx(1500.0)
        assert send(b"HBS_GEN", -20.0).gen_power_setpoint_w == 0.0        # clamped to 0 and up
        assert send(b"HBS_GEN", float("nan")).gen_power_setpoint_w is None
        assert send(b"HBS_GEN", 1200.0).gen_power_setpoint_w == pytest.approx(1200.0)
        c = send(b"HBS_SETP", float("nan"))                               # passive again: nothing to hold it with
        assert c.batt_power_setpoint_w is None and c.gen_power_setpoint_w is None


def test_hostile_input_never_crashes_and_gets_the_right_ack():
    mavlink = mavutil.mavlink
    with Sim(speed=20.0) as sim:
        frame = sim.gcs.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(sim.gcs.mav)
        bad_crc = frame[:-2] + bytes([frame[-2] ^ 0xFF, frame[-1]])
        sim.gcs.write(bad_crc)
        payload = b"\x01\x02\x03"
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, 0xBCDE, 0x0A)  # id 0x0ABCDE
        sim.gcs.write(hdr + payload + b"\x00\x00")
        sim.gcs.write(np.random.default_rng(0).bytes(300))
        # NaN and absurd setpoints are dropped (SET_POSITION_TARGET has no ACK) and counted
        sim.guided_takeoff(5.0)
        nan = float("nan")
        sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x9C7, 0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0)
        sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xFF8, 1e9, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        # commands for system 7 are not for us: no ACK, not executed
        sim.gcs.mav.command_long_send(7, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)
        assert sim.wait("COMMAND_ACK", timeout=0.5) is None
        assert sim.vehicle.mode == "GUIDED"
        assert sim.command(42424).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 2).result == mavlink.MAV_RESULT_DENIED
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 99).result == mavlink.MAV_RESULT_DENIED
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, nan, nan).result == mavlink.MAV_RESULT_DENIED
        assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -5).result == mavlink.MAV_RESULT_DENIED
        # disarm in flight refused (FAILED), as ArduCopter without the force magic
        assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mavlink.MAV_RESULT_FAILED
        assert sim.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3).result == mavlink.MAV_RESULT_FAILED  # no mission
        time.sleep(0.3)
        c = sim.ep.counters
        assert c.get("bad_data", 0) >= 2, c
        assert c.get("setpoint_rejected", 0) >= 2, c
        assert c.get("other_system", 0) >= 1, c
        lp = sim.wait("LOCAL_POSITION_NED", timeout=2)
        assert lp.z == pytest.approx(-5.0, abs=0.5) and sim.thread.is_alive()


def test_takeoff_refused_when_disarmed_and_mode_change_via_set_mode():
    mavlink = mavutil.mavlink
    with Sim(speed=10.0) as sim:
        sim.gcs.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        ack = sim.wait("COMMAND_ACK", timeout=2)
        assert (ack.command, ack.result) == (11, mavlink.MAV_RESULT_ACCEPTED)
        assert sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == mavlink.MAV_RESULT_FAILED
        ack = sim.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242)  # what MAVSDK asks for on connect
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert sim.wait("HOME_POSITION", timeout=2) is not None
        ack = sim.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 1e6)  # GLOBAL_POSITION_INT at 1 Hz
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert sim.ep.intervals_s["GLOBAL_POSITION_INT"] == pytest.approx(1.0)


def test_generator_commands_and_data_streams():
    mavlink = mavutil.mavlink
    with Sim(lockstep=True) as sim:
        def tick():
            n = sim.vehicle.steps + 1
            sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            assert sim.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == n * 100, timeout=2) is not None
            return sim.vehicle.last_command

        assert sim.command(mavlink.MAV_CMD_DO_ENGINE_CONTROL, 0).result == mavlink.MAV_RESULT_ACCEPTED
        assert tick().engine == "stop"
        assert sim.command(mavlink.MAV_CMD_DO_ENGINE_CONTROL, 3).result == mavlink.MAV_RESULT_DENIED
        # Loweheiser: EFI 0, state 1 run, governor 0 manual, throttle 50 % -> a speed demand, 0..100 % = 0..8000 rpm
        # (SIM_Loweheiser's scale, the plant's rated speed: a plan's 7600 rpm fits)
        assert sim.command(10151, 0, 1, 0, 50).result == mavlink.MAV_RESULT_ACCEPTED
        cmd = tick()
        assert cmd.engine == "run" and cmd.governor_rpm == pytest.approx(4000.0)
        assert sim.command(10151, 0, 1, 0, 95).result == mavlink.MAV_RESULT_ACCEPTED
        assert tick().governor_rpm == pytest.approx(7600.0)
        assert sim.command(10151, 0, 2, 1).result == mavlink.MAV_RESULT_ACCEPTED
        cmd = tick()
        assert cmd.engine == "idle" and cmd.governor_rpm is None
        assert sim.command(10151, 0, 1, 0, 150).result == mavlink.MAV_RESULT_DENIED
        # REQUEST_DATA_STREAM: EXTENDED_STATUS off, POSITION at 2 Hz
        sim.gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 0, 0)
        sim.gcs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 2, 1)
        # a deadline rather than a fixed sleep: the endpoint thread may not run for a while (machine stalls)
        end = time.monotonic() + 3.0
        while time.monotonic() < end and sim.ep.intervals_s["GLOBAL_POSITION_INT"] != pytest.approx(0.5):
            time.sleep(0.01)
        assert sim.ep.intervals_s["SYS_STATUS"] is None
        assert sim.ep.intervals_s["GLOBAL_POSITION_INT"] == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------------- MAVSDK 4.x
def test_mavsdk_reads_position_battery_mode_and_generator_status():
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    with Sim(speed=5.0, gcs=False) as sim:
        async def client():
            cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
            async with mavsdk.Mavsdk(cfg) as m:
                await m.add_any_connection(f"udpin://127.0.0.1:{sim.port}")
                system = await m.first_autopilot(timeout_s=5)
                assert system is not None
                tel = TelemetryAsync(system)

                async def first(gen, want=lambda x: True):
                    async for x in gen:
                        if want(x):
                            return x

                pv = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned()), 5)
                # the flight pack: BATTERY_STATUS id 0 (ids 1 and 2 are the generator and the fuel-flow monitors,
                # the latter at a fixed 1 V; whichever the vehicle sent last may come first)
                batt = await asyncio.wait_for(first(tel.subscribe_battery(), lambda b: b.id == 0), 5)
                mode = await asyncio.wait_for(first(tel.subscribe_flight_mode()), 5)
                gen = await asyncio.wait_for(first(MavlinkDirectAsync(system).subscribe_message("GENERATOR_STATUS")),
                                             5)
                return pv, batt, mode, json.loads(gen.fields_json)

        pv, batt, mode, gen = asyncio.run(asyncio.wait_for(client(), 18))
        assert abs(pv.position.down_m) < 0.1
        assert batt.voltage_v == pytest.approx(sim.plant.state.batt_voltage_v, rel=0.1)
        assert 0 < batt.remaining_percent <= 100
        assert mode.name == "STABILIZED"  # ArduCopter STABILIZE (custom_mode 0)
        assert gen["message_name"] == "GENERATOR_STATUS" and gen["bus_voltage"] > 10.0


def test_mavsdk_action_arm_takeoff_offboard_velocity_and_land():
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    with Sim(speed=10.0, gcs=False) as sim:
        async def wait_for(gen, cond, timeout):
            async def go():
                async for x in gen:
                    if cond(x):
                        return x
            return await asyncio.wait_for(go(), timeout)

        async def client():
            cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
            async with mavsdk.Mavsdk(cfg) as m:
                await m.add_any_connection(f"udpin://127.0.0.1:{sim.port}")
                system = await m.first_autopilot(timeout_s=5)
                tel, action = TelemetryAsync(system), ActionAsync(system)
                assert await wait_for(tel.subscribe_health_all_ok(), bool, 5)
                await action.set_takeoff_altitude(8.0)
                await action.arm()
                await action.takeoff()  # ArduPilot flavour: DO_SET_MODE GUIDED, then NAV_TAKEOFF 8 m
                await wait_for(tel.subscribe_in_air(), bool, 5)
                pv = await wait_for(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -7.7, 8)
                off = OffboardAsync(system)
                await off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
                await off.start()  # ArduPilot flavour: DO_SET_MODE GUIDED, setpoints type_mask 0x9c7 at 20 Hz
                fm = await tel.flight_mode()  # GUIDED since the takeoff: MAVSDK calls it OFFBOARD
                v = await wait_for(tel.subscribe_position_velocity_ned(),
                                   lambda p: abs(p.velocity.north_m_s - 2.0) < 0.2, 5)
                await off.stop()  # BRAKE
                await action.land()
                await wait_for(tel.subscribe_armed(), lambda a: not a, 10)
                return pv, fm, v

        pv, fm, v = asyncio.run(asyncio.wait_for(client(), 19))
        assert pv.position.down_m == pytest.approx(-8.0, abs=0.4)
        assert v.velocity.north_m_s == pytest.approx(2.0, abs=0.2)
        assert fm.name == "OFFBOARD"
        assert not sim.vehicle.armed and sim.vehicle.mode == "LAND"


def test_parse_out_and_mission_items():
    assert parse_out("udp:127.0.0.1:14550") == ("127.0.0.1", 14550)
    with pytest.raises(ValueError):
        parse_out("udp:127.0.0.1:0")
    items = mission_items_from_waypoints([(0, 0, -10, 2, 4), (20, 0, -10, 5, 0)], 10.0, payload_drop=(0, 1.0))
    cmds = [i.command for i in items]
    assert cmds == [16, 22, 16, 211, 16, 16]
    assert items[2].hold_s == items[4].hold_s == 2.0  # the drop sits in the middle of the hold
    assert math.isclose(items[1].down_m, -10.0)


def test_wind_message_reports_the_plant_wind_as_ardupilot_does():
    """WIND: direction the wind blows FROM (deg), horizontal speed, vertical speed up-positive; the companion turns
    it back into the NED wind vector (a 6 m/s wind blowing towards the east comes from 270°)."""
    import math as _m

    from sitl.model.params import WindParams
    plant = Plant(wind=WindParams((0.0, 6.0, 0.0), 0.0))
    v = Vehicle(plant)
    ep = MavlinkVehicle(v, [("127.0.0.1", free_port())], Clock(speed=None))
    ep.open()
    try:
        for _ in range(3):
            v.step()
        m = ep.builder.build("WIND")
        assert m.direction == pytest.approx(270.0, abs=1e-3) and m.speed == pytest.approx(6.0, abs=1e-4)
        d = _m.radians(m.direction)
        back = (-m.speed * _m.cos(d), -m.speed * _m.sin(d), -m.speed_z)
        assert back == pytest.approx(tuple(plant.state.wind_ned_m_s), abs=1e-4)
    finally:
        ep.close()
    assert "WIND" in DEFAULT_INTERVALS_S
