"""Conformance, on the ground: connect and health, parameters, streams and message intervals, batteries, generator
and EFI, the mission protocol. One vehicle start per vehicle for the module; the checks run in file order (the first
one looks at what comes before anything is asked)."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from tests.conformance.client import MAV, MODES
from tests.conformance import wire

MISSION = "M1"   # preloaded on both vehicles (conftest.vehicle)


def test_default_streams(vehicle):
    """Unasked, the autopilot (1/1) heartbeats at 1 Hz of its own time (6 ±1 in 6 simulated s, counted with only
    SYSTEM_TIME asked for, to read that time). ArduCopter streams nothing else until asked
    (../shared/ardupilot/README.md), so a client must ask for what it reads; what else comes unasked is not
    checked (ours streams its telemetry from the start, which a client that asks does not notice)."""
    c = vehicle.client
    assert c.interval(MAV.MAVLINK_MSG_ID_SYSTEM_TIME, 2).result == MAV.MAV_RESULT_ACCEPTED
    c.wait_msg("SYSTEM_TIME", 3.0)
    n = c.listen(6.0)
    assert n.get("HEARTBEAT", 0) == pytest.approx(6, abs=1)


def test_request_data_stream(vehicle):
    """REQUEST_DATA_STREAM (what MAVProxy and older ground stations send): the POSITION group at 2 Hz starts
    GLOBAL_POSITION_INT at that rate (10 ±4 in 5 simulated s: the group's rate is shared out by ArduPilot's
    scheduler), and start_stop 0 stops it again (none in 3 simulated s after 1 s to settle)."""
    c = vehicle.client
    c.m.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_POSITION, 2, 1)
    c.wait_msg("GLOBAL_POSITION_INT", 5.0)
    n = c.listen(5.0)
    assert n.get("GLOBAL_POSITION_INT", 0) == pytest.approx(10, abs=4)
    c.m.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_POSITION, 0, 0)
    c.sleep(1.0)
    assert c.listen(3.0).get("GLOBAL_POSITION_INT", 0) == 0
    vehicle.streams_on = False      # the checks' own rates asked again when next needed


def test_heartbeat_identity(vehicle):
    """HEARTBEAT: a hexarotor, ArduPilot autopilot, custom mode enabled, an ArduCopter mode number, MAVLink 2."""
    c = vehicle.client
    hb = c.wait_msg("HEARTBEAT", 5.0, lambda h: h.get_srcComponent() == 1)
    assert hb.type == MAV.MAV_TYPE_HEXAROTOR
    assert hb.autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode in MODES.values()
    assert not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status in (MAV.MAV_STATE_BOOT, MAV.MAV_STATE_CALIBRATING, MAV.MAV_STATE_STANDBY)
    assert hb.get_msgbuf()[0] == 0xFD, "HEARTBEAT not framed as MAVLink 2"   # v2 start byte (v1: 0xFE)


def test_sys_status_health(vehicle):
    """Once ready, SYS_STATUS says gyro, accelerometer, compass, barometer, GPS and the pre-arm checks are present,
    enabled and healthy (MAVSDK's is_armable needs the pre-arm bit, its mag flag the compass bit)."""
    vehicle.ready()
    ss = vehicle.client.wait_msg("SYS_STATUS", 3.0)
    for name in ("SENSOR_3D_GYRO", "SENSOR_3D_ACCEL", "SENSOR_3D_MAG", "SENSOR_ABSOLUTE_PRESSURE", "SENSOR_GPS",
                 "PREARM_CHECK"):
        bit = getattr(MAV, "MAV_SYS_STATUS_" + name)
        assert ss.onboard_control_sensors_present & bit, f"{name} not present"
        assert ss.onboard_control_sensors_enabled & bit, f"{name} not enabled"
        assert ss.onboard_control_sensors_health & bit, f"{name} not healthy"
    assert ss.voltage_battery > 5000, "SYS_STATUS voltage_battery is the flight pack's, mV"


def test_fence_not_breached(vehicle):
    """No fence breach the way MAVProxy decides it: its fence module (MAVProxy/modules/mavproxy_fence.py) starts
    from 'healthy' and says "fence breach" when SYS_STATUS's GEOFENCE health bit reads clear, whether or not a
    fence is present or enabled. So the bit must read set while nothing is breached."""
    vehicle.streams()
    c = vehicle.client
    for _ in range(3):
        ss = c.wait_msg("SYS_STATUS", 3.0)
        assert ss.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_GEOFENCE, \
            "GEOFENCE health bit clear: MAVProxy prints 'fence breach'"


# ArduCopter 4.7's types (its PARAM_VALUEs; AP_Int8/16/32 and AP_Float in the firmware): FRAME_CLASS,
# BATT_MONITOR INT8; MAV_SYSID, LAND_SPEED INT16; RTL_ALT INT32; WPNAV_SPEED, WPNAV_RADIUS, GUID_TIMEOUT REAL32.
# A client reads the integer ones with get_param_int and the float ones with get_param_float (MAVSDK checks).
INT_TYPES = (MAV.MAV_PARAM_TYPE_UINT8, MAV.MAV_PARAM_TYPE_INT8, MAV.MAV_PARAM_TYPE_UINT16, MAV.MAV_PARAM_TYPE_INT16,
             MAV.MAV_PARAM_TYPE_UINT32, MAV.MAV_PARAM_TYPE_INT32)
EXPECTED_INT = ("FRAME_CLASS", "BATT_MONITOR", "LAND_SPEED", "RTL_ALT")
EXPECTED_FLOAT = ("WPNAV_SPEED", "WPNAV_RADIUS", "GUID_TIMEOUT")
# The system id's parameter: MAV_SYSID since ArduPilot 4.7, SYSID_THISMAV before (the name the MAVSDK call
# used); a client that speaks to both asks for whichever the list has.
SYSID_NAMES = ("MAV_SYSID", "SYSID_THISMAV")


def sysid_name(params) -> str:
    names = [n for n in SYSID_NAMES if n in params]
    assert len(names) == 1, f"system id parameter: {names or 'none'} of {SYSID_NAMES}"
    return names[0]


def test_param_download(vehicle):
    """PARAM_REQUEST_LIST: one param_count throughout, indexes 0..count-1 each once (missing ones re-read by
    index), every value finite, the integer parameters typed as integers and the float ones REAL32; what a client
    reads by name is the same value."""
    params = vehicle.all_params()
    counts = {v[3] for v in params.values()}
    assert len(counts) == 1, f"param_count changes during the download: {sorted(counts)}"
    count = counts.pop()
    assert sorted(v[2] for v in params.values()) == list(range(count))
    assert all(math.isfinite(v[0]) for v in params.values())
    sysid = sysid_name(params)
    for name in (sysid, *EXPECTED_INT):
        assert name in params, f"{name} not in the list"
        assert params[name][1] in INT_TYPES, f"{name} typed {params[name][1]}, not an integer type"
        assert float(params[name][0]).is_integer()
    for name in EXPECTED_FLOAT:
        assert name in params, f"{name} not in the list"
        assert params[name][1] == MAV.MAV_PARAM_TYPE_REAL32, f"{name} typed {params[name][1]}"
    assert params[sysid][0] == 1
    one = vehicle.client.param("GUID_TIMEOUT")
    assert one.param_value == params["GUID_TIMEOUT"][0]   # (ArduPilot answers a by-name read with index 65535)


def test_param_set_echo(vehicle):
    """PARAM_SET is answered with PARAM_VALUE carrying the new value (and the parameter's own type)."""
    c = vehicle.client
    old = c.param("WPNAV_SPEED")
    c.drain(0.05)
    c.m.mav.param_set_send(1, 1, b"WPNAV_SPEED", old.param_value + 50.0, old.param_type)
    echo = c.wait_msg("PARAM_VALUE", 3.0, lambda p: p.param_id == "WPNAV_SPEED")
    assert echo.param_value == pytest.approx(old.param_value + 50.0) and echo.param_type == old.param_type
    c.m.mav.param_set_send(1, 1, b"WPNAV_SPEED", old.param_value, old.param_type)
    back = c.wait_msg("PARAM_VALUE", 3.0, lambda p: p.param_id == "WPNAV_SPEED")
    assert back.param_value == pytest.approx(old.param_value)


def test_mavsdk_get_param(vehicle):
    """MAVSDK 4.1: get_param_int of the system id parameter is 1 (WRONG_TYPE on a REAL32-typed one) and
    get_param_float("WPNAV_SPEED") a speed in cm/s."""
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.param import ParamAsync
    sysid = sysid_name(vehicle.all_params())

    async def client():
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{vehicle.port}")
            system = await m.first_autopilot(timeout_s=10)
            assert system is not None, "MAVSDK found no autopilot"
            p = ParamAsync(system)
            return await p.get_param_int(sysid), await p.get_param_float("WPNAV_SPEED")

    with vehicle.released():
        got_sysid, speed = asyncio.run(asyncio.wait_for(client(), 30))
    assert got_sysid == 1
    assert 20 <= speed <= 2000


REQUESTED = {"VFR_HUD": 4, "RC_CHANNELS": 4, "SERVO_OUTPUT_RAW": 4, "EKF_STATUS_REPORT": 4,
             "NAV_CONTROLLER_OUTPUT": 4, "ATTITUDE": 10, "GLOBAL_POSITION_INT": 10, "SYS_STATUS": 2,
             "GPS_RAW_INT": 2, "SYSTEM_TIME": 2}


def test_requested_streams(vehicle):
    """SET_MESSAGE_INTERVAL for each message is ACCEPTED and the message then comes at that rate, counted over 10
    simulated s (±35 %: ArduPilot spreads the sends over its scheduler slots and bandwidth; the count is in the
    vehicle's own time, from time_boot_ms); HEARTBEAT stays at 1 Hz."""
    c = vehicle.client
    for name, hz in REQUESTED.items():
        ack = c.interval(getattr(MAV, "MAVLINK_MSG_ID_" + name), hz)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL {name}: result {ack.result}"
    c.sleep(1.0)
    n = c.listen(10.0)
    for name, hz in REQUESTED.items():
        assert n.get(name, 0) == pytest.approx(10 * hz, rel=0.35), f"{name}: {n.get(name, 0)} in 10 s, asked {hz} Hz"
    assert n.get("HEARTBEAT", 0) == pytest.approx(10, abs=2)


def test_requested_stream_fields(vehicle):
    """The requested messages mean what they say on the ground, disarmed: VFR_HUD airspeed/groundspeed ~0 and a
    heading in 0..359; RC_CHANNELS with channels; SERVO_OUTPUT_RAW motor outputs at or below the 1100 us idle; the
    EKF's flags say it has an attitude and an absolute horizontal position."""
    vehicle.ready()
    c = vehicle.client
    for name in ("VFR_HUD", "RC_CHANNELS", "SERVO_OUTPUT_RAW", "EKF_STATUS_REPORT", "NAV_CONTROLLER_OUTPUT"):
        c.interval(getattr(MAV, "MAVLINK_MSG_ID_" + name), 4)
    hud = c.wait_msg("VFR_HUD", 3.0)
    assert abs(hud.groundspeed) < 0.5 and 0 <= hud.heading < 360
    rc = c.wait_msg("RC_CHANNELS", 3.0)
    assert rc.chancount >= 4 and 900 <= rc.chan1_raw <= 2100
    so = c.wait_msg("SERVO_OUTPUT_RAW", 3.0)
    assert all(getattr(so, f"servo{i}_raw") <= 1100 for i in range(1, 7))
    ekf = c.wait_msg("EKF_STATUS_REPORT", 3.0)
    need = MAV.EKF_ATTITUDE | MAV.EKF_POS_HORIZ_ABS
    assert ekf.flags & need == need, f"EKF flags {ekf.flags:#x}"
    c.wait_msg("NAV_CONTROLLER_OUTPUT", 3.0)


def test_get_message_interval(vehicle):
    """MAV_CMD_GET_MESSAGE_INTERVAL is ACCEPTED and answered with MESSAGE_INTERVAL giving the rate set."""
    c = vehicle.client
    vfr = MAV.MAVLINK_MSG_ID_VFR_HUD
    assert c.interval(vfr, 5).result == MAV.MAV_RESULT_ACCEPTED
    c.drain(0.05)
    c.m.mav.command_long_send(1, 1, MAV.MAV_CMD_GET_MESSAGE_INTERVAL, 0, vfr, 0, 0, 0, 0, 0, 0)
    mi = c.wait_msg("MESSAGE_INTERVAL", 3.0, lambda m: m.message_id == vfr)
    assert mi.interval_us == 200000
    ack = c.wait_msg("COMMAND_ACK", 3.0, lambda a: a.command == MAV.MAV_CMD_GET_MESSAGE_INTERVAL)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED


def test_interval_disable(vehicle):
    """SET_MESSAGE_INTERVAL -1 stops a stream: no VFR_HUD in 3 simulated s after it (1 s to settle)."""
    c = vehicle.client
    assert c.interval(MAV.MAVLINK_MSG_ID_VFR_HUD, -1).result == MAV.MAV_RESULT_ACCEPTED
    c.sleep(1.0)
    assert c.listen(3.0).get("VFR_HUD", 0) == 0
    assert c.interval(MAV.MAVLINK_MSG_ID_VFR_HUD, 4).result == MAV.MAV_RESULT_ACCEPTED


def test_request_message(vehicle):
    """MAV_CMD_REQUEST_MESSAGE: AUTOPILOT_VERSION (what MAVSDK asks on connect) and HOME_POSITION, each once."""
    c = vehicle.client
    ack = c.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    av = c.wait_msg("AUTOPILOT_VERSION", 3.0)
    assert av.capabilities & MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    ack = c.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    home = c.wait_msg("HOME_POSITION", 3.0)
    assert home.latitude == pytest.approx(-35.363261e7, abs=200) and home.longitude == pytest.approx(149.16523e7,
                                                                                                    abs=200)


def test_unknown_command_unsupported(vehicle):
    """A command the vehicle does not know (31999: no MAV_CMD of any dialect pymavlink carries) is
    answered COMMAND_ACK UNSUPPORTED, so a client fails at once instead of after its retries."""
    ack = vehicle.client.command(31999)
    assert ack.result == MAV.MAV_RESULT_UNSUPPORTED, f"result {ack.result}"


def test_get_home_position(vehicle):
    """MAV_CMD_GET_HOME_POSITION (the older way to ask for home, still sent by some ground stations): ACCEPTED and
    a HOME_POSITION follows (once home is set: with the first 3D fix)."""
    vehicle.ready()
    c = vehicle.client
    c.drain(0.05)
    ack = c.command(MAV.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"GET_HOME_POSITION: result {ack.result}"
    c.wait_msg("HOME_POSITION", 3.0)


def test_do_set_home(vehicle):
    """COMMAND_INT MAV_CMD_DO_SET_HOME (param1 0: at the given point) 30 m north of home: ACCEPTED and
    HOME_POSITION moves there (within 0.5 m: the 1e-7 deg wire resolution is 1 cm); set back the same way."""
    vehicle.ready()
    c = vehicle.client
    lat0, lon0 = c.home()
    alt0 = c.last["HOME_POSITION"].altitude / 1000.0
    for lat in (lat0 + math.degrees(30.0 / 6378137.0), lat0):
        ack = c.command_int(MAV.MAV_CMD_DO_SET_HOME, MAV.MAV_FRAME_GLOBAL, (0,), round(lat * 1e7), round(lon0 * 1e7),
                            alt0)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"DO_SET_HOME: result {ack.result}"
        c.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION)
        h = c.wait_msg("HOME_POSITION", 3.0, lambda h: abs(h.latitude / 1e7 - lat) * 111e3 < 0.5,
                       "HOME_POSITION at the new home")
        assert abs(h.longitude / 1e7 - lon0) * 111e3 * math.cos(math.radians(lat0)) < 0.5
    c.last.pop("HOME_POSITION", None)


def test_battery_ids(vehicle):
    """BATTERY_STATUS: id 0 is the flight pack (a voltage of a lithium pack, > 10 V, and a remaining %), and
    SYS_STATUS's voltage_battery is that same pack; the ids are the configured monitors' instances, one each
    (BATT_MONITOR, BATT2_MONITOR, ... not 0 in the parameter list: id N is monitor N + 1)."""
    vehicle.streams()
    c = vehicle.client
    c.interval(MAV.MAVLINK_MSG_ID_BATTERY_STATUS, 4)
    c.battery_ids.clear()
    c.listen(6.0)
    b0 = c.wait_msg("BATTERY_STATUS", 6.0, lambda b: b.id == 0)
    v0 = wire.battery_voltage_v(b0)
    assert v0 > 10.0, f"BATTERY_STATUS id 0 reads {v0:.2f} V: not a flight pack"
    assert 0 <= b0.battery_remaining <= 100
    ss = c.wait_msg("SYS_STATUS", 3.0)
    assert ss.voltage_battery / 1000.0 == pytest.approx(v0, abs=0.5)  # same pack, read 0.5 s apart at most
    params = vehicle.all_params()
    configured = {k for k, name in enumerate(["BATT_MONITOR"] + [f"BATT{n}_MONITOR" for n in range(2, 10)])
                  if params.get(name, (0,))[0] != 0}
    assert c.battery_ids == configured, f"BATTERY_STATUS ids {sorted(c.battery_ids)}, monitors {sorted(configured)}"


def test_mavsdk_battery(vehicle):
    """MAVSDK 4.1's telemetry battery (what its users read as "the battery"): the samples of id 0 carry the flight
    pack's voltage (> 10 V; the issue saw MAVSDK show a 1.0 V fuel pseudo-battery) and a remaining % in 0..100.
    BATTERY_STATUS asked at 4 Hz first: MAVSDK does not ask, and ArduCopter streams nothing unasked."""
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    vehicle.client.interval(MAV.MAVLINK_MSG_ID_BATTERY_STATUS, 4)

    async def client():
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{vehicle.port}")
            system = await m.first_autopilot(timeout_s=10)
            assert system is not None, "MAVSDK found no autopilot"
            samples = []
            async for b in TelemetryAsync(system).subscribe_battery():
                samples.append(b)
                if sum(x.id == 0 for x in samples) >= 3 or len(samples) >= 30:
                    return samples

    with vehicle.released():
        samples = asyncio.run(asyncio.wait_for(client(), 30))
    zero = [b for b in samples if b.id == 0]
    assert zero, f"no battery id 0 from MAVSDK (ids {sorted({b.id for b in samples})})"
    for b in zero:
        assert b.voltage_v > 10.0, f"MAVSDK battery id 0 at {b.voltage_v:.2f} V"
        assert 0.0 <= b.remaining_percent <= 100.0


def test_generator_and_efi_status(vehicle):
    """With the Loweheiser generator: GENERATOR_STATUS and EFI_STATUS come when asked; DO_AUX_FUNCTION 85
    (generator) "run" is ACCEPTED; within 40 simulated s (its start and warm-up) the generator reports GENERATING
    with a speed and a bus voltage, and the engine (EFI_STATUS, the same engine) turns and burns fuel: rpm > 0 and
    fuel_consumed growing over 5 s. ArduCopter's simulated engine turns at 8000 rpm; the value is not compared."""
    c = vehicle.client
    for name in ("GENERATOR_STATUS", "EFI_STATUS"):
        ack = c.interval(getattr(MAV, "MAVLINK_MSG_ID_" + name), 2)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
    c.wait_msg("GENERATOR_STATUS", 3.0)
    c.wait_msg("EFI_STATUS", 3.0)
    ack = c.command(MAV.MAV_CMD_DO_AUX_FUNCTION, 85, 2)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"DO_AUX_FUNCTION 85 run: result {ack.result}"
    g = c.wait_msg("GENERATOR_STATUS", 40.0, lambda g: g.status & MAV.MAV_GENERATOR_STATUS_FLAG_GENERATING,
                   "GENERATOR_STATUS GENERATING")
    assert g.generator_speed > 0 and g.bus_voltage > 10.0
    e0 = c.wait_msg("EFI_STATUS", 3.0)
    c.sleep(5.0)
    e1 = c.wait_msg("EFI_STATUS", 3.0)
    assert e1.rpm > 0 and math.isfinite(e1.fuel_consumed)
    assert e1.fuel_consumed > e0.fuel_consumed, f"fuel_consumed {e0.fuel_consumed} -> {e1.fuel_consumed} cm3"


def test_mission_current_total(vehicle):
    """MISSION_CURRENT.total is the number of items a client downloads less home (item 0): ArduPilot sends
    ``num_commands() - 1`` (libraries/GCS_MAVLink/GCS_Common.cpp, send_mission_current), as the message's
    definition asks; seq is a valid index. On mission M1 as preloaded (ArduCopter: uploaded by sitl.ardupilot;
    ours: ``--mission M1``): hundreds of items with speed changes."""
    c = vehicle.client
    n = len(wire.download(c))
    assert c.interval(MAV.MAVLINK_MSG_ID_MISSION_CURRENT, 2).result == MAV.MAV_RESULT_ACCEPTED
    mc = c.wait_msg("MISSION_CURRENT", 3.0)
    assert mc.total == n - 1, f"MISSION_CURRENT.total {mc.total} for {n} items (home included)"
    assert 0 <= mc.seq < n


RELATIVE_FRAMES = (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def test_mission_upload_download(vehicle):
    """A 5-item mission (home, takeoff, 3 waypoints, MISSION_ITEM_INT, relative-altitude frame) uploads with
    MISSION_ACK ACCEPTED, downloads back item for item (positions within 1e-7 deg, the wire's resolution), and
    the items' fields as sent."""
    c = vehicle.client
    items = wire.square_mission(c.home())
    wire.upload(c, items)
    got = wire.download(c)
    assert len(got) == len(items)
    for a, b in zip(items[1:], got[1:]):     # item 0 is home: the vehicle writes its own
        assert b.command == a["command"]
        # ArduPilot stores no frame variant: a relative-altitude _INT item comes back as the plain relative frame
        assert b.frame in RELATIVE_FRAMES, f"item {b.seq} frame {b.frame}"
        assert b.x * 1e7 == pytest.approx(a["x"], abs=1) and b.y * 1e7 == pytest.approx(a["y"], abs=1)
        assert b.z == pytest.approx(a["z"], abs=0.01)


def test_reboot(vehicle):
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 1, reboot the autopilot), disarmed: ACCEPTED, then the vehicle
    comes back: its clock restarts (a time_boot_ms more than 1 s below the one before it) and it heartbeats again.
    Last in the module: the vehicle starts over."""
    c = vehicle.client
    seen = {"last": None, "restarted": None}

    def watch(m):
        tb = getattr(m, "time_boot_ms", None)
        if tb is None:
            return
        if seen["last"] is not None and tb < seen["last"] - 1000 and seen["restarted"] is None:
            seen["restarted"] = m
        seen["last"] = tb

    c.on_message = watch
    try:
        c.interval(MAV.MAVLINK_MSG_ID_SYSTEM_TIME, 2)
        c.sleep(1.5)
        ack = c.command(MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"reboot: result {ack.result}"
        # ArduCopter's streams restart with its clock: ask for SYSTEM_TIME every wall second until one shows the
        # restart (bounded in wall seconds: the simulated clock is what is being waited for)
        end = time.monotonic() + 40.0
        last_ask = 0.0
        while seen["restarted"] is None and time.monotonic() < end:
            if time.monotonic() - last_ask > 1.0:
                c.m.mav.command_long_send(1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                          MAV.MAVLINK_MSG_ID_SYSTEM_TIME, 5e5, 0, 0, 0, 0, 0)
                last_ask = time.monotonic()
            c.recv(0.05)
    finally:
        c.on_message = None
    assert seen["restarted"] is not None, "no message with a restarted clock within 40 wall s of the reboot"
    c.sim_s = seen["last"] / 1000.0
    vehicle.streams_on = False
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 10.0, "a heartbeat after the reboot")
