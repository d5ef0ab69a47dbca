"""Conformance in flight: modes and their refusals, arm / takeoff / land / RTL, "fly there" in the three MAVLink
ways (and MAVSDK's goto_location), velocity and position setpoints and GUID_TIMEOUT, heading in GUIDED and AUTO,
MISSION_CURRENT in AUTO, then the DataFlash log the flight left. One vehicle start per vehicle for the module; the
checks run in file order and each makes sure of its own starting state (airborne in GUIDED, or landed).

Tolerances are in metres or degrees with their reason; every wait is bounded in simulated and wall seconds.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import subprocess
import sys
import time

import pytest

from tests.conformance import wire
from tests.conformance.client import MAV, MODES

ARRIVE_M = 2.5   # "got there": ArduCopter's WPNAV_RADIUS default 2 m, plus SITL's GPS noise (~0.3 m)


def offset(c, north_m: float, east_m: float):
    """The lat/lon (deg) ``north_m``/``east_m`` from where the vehicle is now."""
    gp = c.last["GLOBAL_POSITION_INT"]
    lat, lon = gp.lat / 1e7, gp.lon / 1e7
    return (lat + math.degrees(north_m / 6378137.0),
            lon + math.degrees(east_m / (6378137.0 * math.cos(math.radians(lat)))))


def fly_until_there(c, lat, lon, sim_s: float = 40.0, heading_log=None, alt_m: float | None = None):
    """Wait until within ARRIVE_M of lat/lon (and, with ``alt_m``, check the height above home there); with
    ``heading_log`` a list, append (simulated s, distance m, ground speed m/s, yaw error deg) for each ATTITUDE on
    the way: yaw against the bearing from the vehicle to the target."""
    def cond(m):
        if m.get_type() == "ATTITUDE" and heading_log is not None and "GLOBAL_POSITION_INT" in c.last:
            gp = c.last["GLOBAL_POSITION_INT"]
            bearing = wire.bearing_deg(gp.lat / 1e7, gp.lon / 1e7, lat, lon)
            heading_log.append((c.sim_s, c.distance_to(lat, lon), math.hypot(gp.vx, gp.vy) / 100.0,
                                wire.angle_diff_deg(math.degrees(m.yaw) % 360.0, bearing)))
        return m.get_type() == "GLOBAL_POSITION_INT" and c.distance_to(lat, lon) < ARRIVE_M
    c.wait(cond, sim_s, f"arrival within {ARRIVE_M} m of {lat:.6f}, {lon:.6f}")
    if alt_m is not None:   # and at the height asked, above home, once settled (±1 m: the altitude loop's band)
        c.sleep(2.0)
        up = c.last["GLOBAL_POSITION_INT"].relative_alt / 1000.0
        assert abs(up - alt_m) < 1.0, f"at {up:.1f} m above home, asked {alt_m} m"


def turn_time_s(log, within_deg: float = 15.0) -> float | None:
    """Simulated seconds from the first sample to the first one with the yaw within ``within_deg`` of the bearing to
    the target (None if never)."""
    t0 = log[0][0]
    for t, d, v, err in log:
        if err < within_deg:
            return t - t0
    return None


def assert_faces_target(log, what, turn_s: float):
    """The nose turns to the target within ``turn_s`` simulated s of the start (yaw within 15 deg of the bearing),
    then stays within 25 deg of it on 90 % of the samples taken while cruising (more than 12 m to go, faster than
    3 m/s). ArduCopter's default WP_YAW_BEHAVIOR 2 points the nose along its path to the next waypoint. Measured on
    ArduCopter SITL: the 90 deg corners of AUTO turned 0.3-0.6 s after the corner (it starts turning before it),
    130 deg from a hover in GUIDED in 2.0 s, the yaw within 2 deg once cruising. The bounds (2 s at a corner, 4 s
    from a hover) leave room for a slower yaw loop, not for flying a leg on the old heading."""
    assert log, f"{what}: no samples"
    turned = turn_time_s(log)
    t0 = log[0][0]
    cruise = [err for t, d, v, err in log if turned is not None and t - t0 > turned and d > 12.0 and v > 3.0]
    ok = sum(err < 25.0 for err in cruise) / len(cruise) if cruise else 0.0
    if os.environ.get("CONFORMANCE_VERBOSE"):
        print(f"\n  {what}: turned in {turned if turned is None else round(turned, 1)} s, {len(cruise)} cruise "
              f"samples, {100 * ok:.0f} % within 25 deg, "
              f"median {sorted(cruise)[len(cruise) // 2] if cruise else float('nan'):.1f} deg")
        for t, d, v, err in log[::5]:
            print(f"    t {t - t0:5.1f} s  to go {d:5.1f} m  speed {v:4.1f} m/s  yaw error {err:5.1f} deg")
    assert turned is not None and turned <= turn_s, \
        f"{what}: the nose came within 15 deg of the target after " \
        f"{'never' if turned is None else f'{turned:.1f} s'} (bound {turn_s} s)"
    assert len(cruise) >= 10, f"{what}: only {len(cruise)} cruise samples"
    assert ok >= 0.9, f"{what}: yaw off the bearing to the target on {100 * (1 - ok):.0f} % of the cruise " \
                      f"(median error {sorted(cruise)[len(cruise) // 2]:.0f} deg)"


# ----------------------------------------------------------------------------------------------- on the ground
# ArduCopter 4.7, disarmed on the ground with a GPS fix and a mission loaded: every one of these modes may be
# entered (a mode's "allows arming" is a separate matter, checked below).
GROUND_MODES = ("GUIDED", "LOITER", "ALT_HOLD", "POSHOLD", "RTL", "LAND", "AUTO", "STABILIZE")


def test_modes_on_ground(vehicle):
    """Disarmed with a fix and a mission: each mode is ACCEPTED and shows in HEARTBEAT.custom_mode."""
    vehicle.ready()
    c = vehicle.client
    wire.upload(c, wire.square_mission(c.home()))
    for name in GROUND_MODES:
        assert c.set_mode(name) == MAV.MAV_RESULT_ACCEPTED, f"mode {name} refused on the ground"
        c.wait_mode(name)


def test_arming_refused_in_auto(vehicle):
    """Arming in AUTO on the ground is refused (ArduCopter's AUTO allows arming only with AUTO_OPTIONS bit 0, off
    by default), a STATUSTEXT says so, and the vehicle stays disarmed, in AUTO, on the ground."""
    vehicle.ready()
    c = vehicle.client
    wire.upload(c, wire.square_mission(c.home()))
    assert c.set_mode("AUTO") == MAV.MAV_RESULT_ACCEPTED
    c.wait_mode("AUTO")
    n_texts = len(c.texts)
    ack = c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result != MAV.MAV_RESULT_ACCEPTED, "armed in AUTO on the ground"
    c.sleep(2.0)
    assert not c.armed() and c.mode() == MODES["AUTO"]
    # the operator is told why, as ArduCopter does ("Arm: Mode not armable"): a STATUSTEXT naming arming
    assert any("arm" in t.lower() for t in c.texts[n_texts:]), f"no STATUSTEXT about arming: {c.texts[n_texts:]}"
    assert c.last["GLOBAL_POSITION_INT"].relative_alt / 1000.0 < 1.0


def test_arming_refused_in_rtl_and_land(vehicle):
    """Arming in RTL or LAND on the ground is refused too (neither mode allows arming in ArduCopter), the vehicle
    staying disarmed."""
    c = vehicle.client
    for name in ("RTL", "LAND"):
        assert c.set_mode(name) == MAV.MAV_RESULT_ACCEPTED
        c.wait_mode(name)
        ack = c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result != MAV.MAV_RESULT_ACCEPTED, f"armed in {name} on the ground"
        c.sleep(1.0)
        assert not c.armed()


def test_arm_and_takeoff(vehicle):
    """GUIDED, arm (ACCEPTED, the armed flag in HEARTBEAT), NAV_TAKEOFF 10 m: climbs to 10 m (±0.7 m, the
    position controller's settling band) and holds there, in GUIDED, within 1.5 m horizontally of the lift-off."""
    c = vehicle.client
    assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
    n0, e0, _, _ = c.position()
    vehicle.takeoff(10.0)
    c.sleep(3.0)
    n, e, up, _ = c.position()
    assert up == pytest.approx(10.0, abs=0.7)
    assert math.hypot(n - n0, e - e0) < 1.5
    assert c.armed() and c.mode() == MODES["GUIDED"]


def test_modes_in_flight(vehicle):
    """Airborne: LOITER, ALT_HOLD, POSHOLD and BRAKE are ACCEPTED and reported, each held 1 simulated s (the
    sticks centred by RC_CHANNELS_OVERRIDE, so the manual modes hold height), then back to GUIDED; the vehicle
    stays within 3 m of its height meanwhile (ALT_HOLD's climb-rate deadband on a centred stick)."""
    vehicle.airborne()
    c = vehicle.client
    _, _, up0, _ = c.position()
    for name in ("LOITER", "ALT_HOLD", "POSHOLD", "BRAKE"):
        c.m.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
        assert c.set_mode(name) == MAV.MAV_RESULT_ACCEPTED, f"mode {name} refused in flight"
        c.wait_mode(name)
        c.m.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
        c.sleep(1.0)
        assert abs(c.position()[2] - up0) < 3.0, f"height lost in {name}"
    c.m.mav.rc_channels_override_send(1, 1, 0, 0, 0, 0, 0, 0, 0, 0)   # overrides released
    assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
    c.wait_mode("GUIDED")


# ----------------------------------------------------------------------------------------------- fly there
def test_goto_do_reposition(vehicle):
    """COMMAND_INT MAV_CMD_DO_REPOSITION (global, relative altitude) 40 m north: ACCEPTED, the vehicle gets there
    and stays in GUIDED."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 40.0, 0.0)
    ack = c.command_int(MAV.MAV_CMD_DO_REPOSITION, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        (-1, MAV.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan),
                        round(lat * 1e7), round(lon * 1e7), 12.0)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"DO_REPOSITION: result {ack.result}"
    fly_until_there(c, lat, lon, alt_m=12.0)
    assert c.mode() == MODES["GUIDED"]


def test_nav_controller_output_guided(vehicle):
    """NAV_CONTROLLER_OUTPUT while flying to a DO_REPOSITION target 50 m east: wp_dist is the distance to the
    target (within 3 m: the message and the position are sampled up to 0.25 s apart at up to 10 m/s) and
    target_bearing its bearing (within 10 deg), on every sample more than 10 m out."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 0.0, 50.0)
    ack = c.command_int(MAV.MAV_CMD_DO_REPOSITION, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        (-1, MAV.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan),
                        round(lat * 1e7), round(lon * 1e7), 12.0)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    samples = []

    def cond(m):
        if m.get_type() == "NAV_CONTROLLER_OUTPUT" and "GLOBAL_POSITION_INT" in c.last:
            gp = c.last["GLOBAL_POSITION_INT"]
            d = c.distance_to(lat, lon)
            if d > 10.0:
                samples.append((m.wp_dist, d, m.target_bearing,
                                wire.bearing_deg(gp.lat / 1e7, gp.lon / 1e7, lat, lon)))
        return m.get_type() == "GLOBAL_POSITION_INT" and c.distance_to(lat, lon) < ARRIVE_M
    c.wait(cond, 40.0, "arrival at the DO_REPOSITION target")
    assert len(samples) >= 5
    for wp_dist, d, tb, b in samples:
        assert abs(wp_dist - d) < 3.0, f"wp_dist {wp_dist} m at {d:.1f} m from the target"
        assert wire.angle_diff_deg(tb, b) < 10.0, f"target_bearing {tb} deg, bearing {b:.0f} deg"


def test_goto_mission_item_guided(vehicle):
    """MISSION_ITEM_INT with current=2 (the "guided mode waypoint" of the mission protocol, what MAVProxy's
    `guided LAT LON ALT` sends) 40 m east: MISSION_ACK ACCEPTED and the vehicle gets there."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 0.0, 40.0)
    c.drain(0.05)
    c.m.mav.mission_item_int_send(1, 1, 0, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV.MAV_CMD_NAV_WAYPOINT, 2, 0,
                                  0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 12.0, MAV.MAV_MISSION_TYPE_MISSION)
    ack = c.wait_msg("MISSION_ACK", 3.0)
    assert ack.type == MAV.MAV_MISSION_ACCEPTED, f"MISSION_ACK type {ack.type}"
    fly_until_there(c, lat, lon, alt_m=12.0)


def test_goto_mission_item_float_guided(vehicle):
    """The same in the float MISSION_ITEM, frame GLOBAL_RELATIVE_ALT, current=2: exactly what MAVProxy's
    `guided LAT LON ALT` sends (MAVProxy/modules/mavproxy_mode.py, cmd_guided), 40 m west: MISSION_ACK ACCEPTED
    and the vehicle gets there."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 0.0, -40.0)
    c.drain(0.05)
    c.m.mav.mission_item_send(1, 1, 0, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_CMD_NAV_WAYPOINT, 2, 0,
                              0, 0, 0, 0, lat, lon, 12.0, MAV.MAV_MISSION_TYPE_MISSION)
    ack = c.wait_msg("MISSION_ACK", 3.0)
    assert ack.type == MAV.MAV_MISSION_ACCEPTED, f"MISSION_ACK type {ack.type}"
    fly_until_there(c, lat, lon, alt_m=12.0)


def test_goto_position_target_global_int(vehicle):
    """SET_POSITION_TARGET_GLOBAL_INT, position only (type_mask 0x0DF8), 40 m south: the vehicle gets there."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, -40.0, 0.0)
    c.m.mav.set_position_target_global_int_send(0, 1, 1, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                round(lat * 1e7), round(lon * 1e7), 12.0, 0, 0, 0, 0, 0, 0, 0, 0)
    fly_until_there(c, lat, lon, alt_m=12.0)


def test_mavproxy_guided_and_fence(vehicle):
    """MAVProxy 1.8.75 as a user runs it, airborne in GUIDED: it connects ("online system 1"), its fence module
    reads SYS_STATUS ("fence present") and says nothing of a "fence breach" (see test_fence_not_breached), and its
    `guided LAT LON ALT` 35 m north-west is ACCEPTED (MAVProxy 1.8.75 sends DO_REPOSITION) and flown there."""
    from tests.conformance.mavproxy import MAVProxy
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 25.0, -25.0)
    with vehicle.released() as port:
        mp = MAVProxy(port)
        try:
            assert mp.wait_for("online system 1", 30.0), mp.output[-1500:]
            # its fence module has read SYS_STATUS (the geofence "present" bit: ArduCopter 4.7 sets it)
            assert mp.wait_for("fence present", 15.0), mp.output[-1500:]
            mp.send(f"guided {lat:.7f} {lon:.7f} 12")
            assert mp.wait_for("ACCEPTED", 15.0) or mp.wait_for("Guided", 1.0), mp.output[-1500:]
            time.sleep(1.0)          # more SYS_STATUS for its fence judgement while it flies
        finally:
            mp.stop()
    out = mp.output
    assert "fence breach" not in out, out[-1500:]
    assert "FAILED" not in out and "DENIED" not in out and "UNSUPPORTED" not in out, out[-1500:]
    fly_until_there(vehicle.client, lat, lon, alt_m=12.0)


def test_heading_guided(vehicle):
    """In GUIDED, flying to a point 60 m south-west (DO_REPOSITION), the nose points where the vehicle goes."""
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, -42.0, -42.0)
    ack = c.command_int(MAV.MAV_CMD_DO_REPOSITION, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        (-1, MAV.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan),
                        round(lat * 1e7), round(lon * 1e7), 12.0)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"DO_REPOSITION: result {ack.result}"
    log: list = []
    fly_until_there(c, lat, lon, heading_log=log)
    assert_faces_target(log, "GUIDED", turn_s=4.0)


def test_mavsdk_goto_location(vehicle):
    """MAVSDK 4.1 action.goto_location (altitude AMSL, yaw NaN) 30 m north-east: the vehicle gets there."""
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    vehicle.airborne()
    c = vehicle.client
    lat, lon = offset(c, 21.0, 21.0)
    amsl = c.last["GLOBAL_POSITION_INT"].alt / 1000.0

    async def client():
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{vehicle.port}")
            system = await m.first_autopilot(timeout_s=10)
            assert system is not None, "MAVSDK found no autopilot"
            await ActionAsync(system).goto_location(lat, lon, amsl, math.nan)

    with vehicle.released():
        asyncio.run(asyncio.wait_for(client(), 30))
    fly_until_there(vehicle.client, lat, lon)


# ----------------------------------------------------------------------------------------------- setpoints
def send_velocity(c, vn, ve, vd=0.0):
    c.m.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, vn, ve, vd,
                                               0, 0, 0, 0, 0)


def test_velocity_setpoint(vehicle):
    """SET_POSITION_TARGET_LOCAL_NED velocity only (0x0DC7) 3 m/s north at 4 Hz for 8 s: after 4 s the ground
    velocity is within 0.3 m/s of it (ArduCopter SITL tracked ±0.02 m/s; 0.3 m/s leaves room for a simpler
    velocity loop without accepting a wrong direction or scale)."""
    vehicle.airborne()
    c = vehicle.client
    samples = []
    t0 = c.sim_s
    while c.sim_s - t0 < 8.0:
        send_velocity(c, 3.0, 0.0)
        c.sleep(0.25)
        if c.sim_s - t0 > 4.0:
            lp = c.last["LOCAL_POSITION_NED"]
            samples.append((lp.vx, lp.vy))
    assert samples
    for vx, vy in samples:
        assert vx == pytest.approx(3.0, abs=0.3) and vy == pytest.approx(0.0, abs=0.3)


def test_hud_and_outputs_in_flight(vehicle):
    """Flying at 3 m/s north (velocity setpoints): VFR_HUD's groundspeed is that speed (±0.4 m/s), its heading
    the yaw of ATTITUDE (±3 deg, integer degrees), its alt the altitude above sea level of GLOBAL_POSITION_INT
    (±1 m) and its throttle 1..99 %; SERVO_OUTPUT_RAW drives six motors between idle and full (1000..2000 us, above
    1100 us: airborne)."""
    vehicle.airborne()
    c = vehicle.client
    t0 = c.sim_s
    while c.sim_s - t0 < 5.0:
        send_velocity(c, 3.0, 0.0)
        c.sleep(0.25)
    hud = c.wait_msg("VFR_HUD", 2.0)
    att, gp = c.last["ATTITUDE"], c.last["GLOBAL_POSITION_INT"]
    assert hud.groundspeed == pytest.approx(3.0, abs=0.4)
    assert wire.angle_diff_deg(hud.heading, math.degrees(att.yaw) % 360.0) <= 3.0
    assert hud.alt == pytest.approx(gp.alt / 1000.0, abs=1.0)
    assert 1 <= hud.throttle <= 99
    so = c.wait_msg("SERVO_OUTPUT_RAW", 2.0)
    motors = [getattr(so, f"servo{i}_raw") for i in range(1, 7)]
    assert all(1100 < m < 2000 for m in motors), motors


def test_guided_timeout(vehicle):
    """Velocity setpoints stop: the vehicle keeps going for a while, then stops by itself within GUID_TIMEOUT + 4 s
    (the braking from 3 m/s at ArduCopter's default 2.5 m/s² takes ~1.5 s; 4 s bounds it with margin)."""
    vehicle.airborne()
    c = vehicle.client
    timeout_s = vehicle.client.param("GUID_TIMEOUT").param_value
    t0 = c.sim_s
    while c.sim_s - t0 < 4.0:
        send_velocity(c, 0.0, 3.0)
        c.sleep(0.25)
    t_last = c.sim_s
    c.sleep(timeout_s * 0.5)
    lp = c.last["LOCAL_POSITION_NED"]
    assert math.hypot(lp.vx, lp.vy) > 2.0, "stopped before GUID_TIMEOUT"
    c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and math.hypot(m.vx, m.vy) < 0.3,
           timeout_s + 4.0 - (c.sim_s - t_last), "the stop after GUID_TIMEOUT")


def test_position_setpoint(vehicle):
    """SET_POSITION_TARGET_LOCAL_NED position only (0x0DF8, LOCAL_NED about the EKF origin) 25 m from here: the
    vehicle gets within ARRIVE_M and holds the height asked (±1 m)."""
    vehicle.airborne()
    c = vehicle.client
    lp = c.wait_msg("LOCAL_POSITION_NED", 2.0)
    n, e, d = lp.x + 15.0, lp.y - 20.0, -12.0
    c.m.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 0x0DF8, n, e, d, 0, 0, 0,
                                               0, 0, 0, 0, 0)
    c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and math.hypot(m.x - n, m.y - e) < ARRIVE_M, 40.0,
           "arrival at the local position target")
    c.sleep(2.0)
    assert c.last["LOCAL_POSITION_NED"].z == pytest.approx(d, abs=1.0)


# ----------------------------------------------------------------------------------------------- AUTO
def test_auto_mission_heading(vehicle):
    """AUTO in flight on the 5-item square mission: MISSION_CURRENT.seq walks 1 (takeoff) → 2 → 3 → 4 with
    total 4, the vehicle passes within ARRIVE_M of each corner, and at each corner turns to face the next one
    (within 2 s) and keeps facing it (assert_faces_target)."""
    vehicle.airborne()
    c = vehicle.client
    items = wire.square_mission(c.home())
    wire.upload(c, items)
    assert c.set_mode("AUTO") == MAV.MAV_RESULT_ACCEPTED
    c.wait_mode("AUTO")
    seen, heading_problems = [], []
    vehicle.reached = set()
    c.on_message = lambda m: vehicle.reached.add(m.seq) if m.get_type() == "MISSION_ITEM_REACHED" else None
    for seq in (2, 3, 4):
        lat, lon = items[seq]["x"] / 1e7, items[seq]["y"] / 1e7
        c.wait_msg("MISSION_CURRENT", 40.0, lambda m: m.seq >= seq, f"MISSION_CURRENT seq {seq}")
        mc = c.last["MISSION_CURRENT"]
        seen.append(mc.seq)
        assert mc.total == len(items) - 1
        log: list = []
        fly_until_there(c, lat, lon, 60.0, heading_log=log)
        if seq > 2:     # the first leg starts from wherever GUIDED left the vehicle: the others are 40 m legs
            try:
                assert_faces_target(log, f"AUTO leg to item {seq}", turn_s=2.0)
            except AssertionError as exc:    # the mission is flown to its end first (mission_item_reached)
                heading_problems.append(str(exc).split("\n")[0])
    c.sleep(2.0)
    c.on_message = None
    assert seen == [2, 3, 4]
    assert not heading_problems, "; ".join(heading_problems)


def test_mission_item_reached(vehicle):
    """In the AUTO flight of test_auto_mission_heading, MISSION_ITEM_REACHED came for the corners 2 and 3 (each
    reached before the next leg; the last one's message may follow the mission's end)."""
    reached = getattr(vehicle, "reached", None)
    assert reached is not None, "run with test_auto_mission_heading (it records the messages)"
    assert {2, 3} <= reached, f"MISSION_ITEM_REACHED for {sorted(reached)}"


def test_rtl(vehicle):
    """RTL: ACCEPTED, the vehicle comes back over home (within ARRIVE_M), lands and disarms by itself."""
    vehicle.airborne()
    c = vehicle.client
    home = c.home()
    assert c.set_mode("RTL") == MAV.MAV_RESULT_ACCEPTED
    c.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and c.distance_to(*home) < ARRIVE_M, 60.0,
           "the return over home")
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
           and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, 90.0, "the landing and disarm after RTL")
    assert c.position()[2] < 1.0


def test_land(vehicle):
    """Take off to 6 m, LAND: ACCEPTED, descends where it is (within 1.5 m horizontally), touches down and
    disarms by itself."""
    c = vehicle.client
    vehicle.takeoff(6.0)
    n0, e0, _, _ = c.position()
    assert c.set_mode("LAND") == MAV.MAV_RESULT_ACCEPTED
    c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
           and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, 60.0, "touchdown and disarm")
    n, e, up, _ = c.position()
    assert up < 1.0 and math.hypot(n - n0, e - e0) < 1.5


def test_goto_during_takeoff(vehicle):
    """From the ground: GUIDED, arm, NAV_TAKEOFF 10 m, and at 5 m, mid-climb, DO_REPOSITION 40 m north at 12 m:
    ACCEPTED, and the vehicle flies there (ArduCopter leaves the climb for the new target at once); then LAND."""
    c = vehicle.client
    vehicle.landed()
    vehicle.ready()
    assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
    vehicle.arm()
    assert c.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0).result == MAV.MAV_RESULT_ACCEPTED
    c.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > 5000, 20.0, "the climb past 5 m")
    lat, lon = offset(c, 40.0, 0.0)
    ack = c.command_int(MAV.MAV_CMD_DO_REPOSITION, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        (-1, MAV.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan),
                        round(lat * 1e7), round(lon * 1e7), 12.0)
    try:
        assert ack.result == MAV.MAV_RESULT_ACCEPTED, f"DO_REPOSITION mid-climb: result {ack.result}"
        fly_until_there(c, lat, lon, 30.0, alt_m=12.0)
    finally:
        vehicle.landed()


# ----------------------------------------------------------------------------------------------- the log
@pytest.fixture(scope="module")
def flight_log(vehicle):
    """The DataFlash log of the module's flight (the checks above; the vehicle stopped), with the parameter list and
    the battery voltages by id seen on the link before the stop. The log checks assume that whole flight: run on
    their own they see a short log (no mission, seconds in the air) and say so."""
    params = vehicle.all_params()
    volts = dict(vehicle.client.battery_volts)
    path = vehicle.stop()
    assert path is not None and path.exists(), "no DataFlash log written"
    assert path.stat().st_size > 0, f"{path} is empty (the log checks read the module's flight: run them with it)"
    from pymavlink import DFReader
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    recs: dict[str, list] = {}
    while True:
        m = log.recv_match(type=["GPS", "ARM", "EV", "CMD", "PARM", "BAT", "MODE"])
        if m is None:
            break
        recs.setdefault(m.get_type(), []).append(m)
    return path, recs, params, volts


def test_log_records(vehicle, flight_log):
    """The log has GPS records with a real GPS week (not 1970), ARM (armed and disarmed), EV, CMD (the uploaded
    mission) and PARM."""
    _, recs, _, _ = flight_log
    for t in ("GPS", "ARM", "EV", "CMD", "PARM"):
        assert recs.get(t), f"no {t} records"
    assert any(g.GWk > 2000 and g.Status >= 3 for g in recs["GPS"]), "no GPS record with a fix and a GPS week"
    assert {a.ArmState for a in recs["ARM"]} >= {0, 1}


def test_log_flight_time(vehicle, flight_log):
    """pymavlink's mavflighttime reads a non-zero time in the air and distance travelled from the log (it counts
    GPS ground speed above 3 m/s as in the air)."""
    path = flight_log[0]
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavflighttime", str(path)], capture_output=True,
                         text=True, timeout=120).stdout
    t = re.search(r"Total time in air: (\d+):(\d+)", out)
    d = re.search(r"Total distance travelled: ([\d.]+) meters", out)
    assert t and d, out[-500:]
    assert int(t.group(1)) * 60 + int(t.group(2)) > 10
    assert float(d.group(1)) > 100.0     # the checks fly several 40 m legs


def test_log_params_on_link(vehicle, flight_log):
    """Every parameter the log's PARM records name is in the list the link gives (values may differ: a firmware
    logs a parameter again when it changes, e.g. learnt offsets)."""
    _, recs, params, _ = flight_log
    missing = sorted({p.Name for p in recs["PARM"]} - set(params))
    assert not missing, f"{len(missing)} PARM names not on the link, e.g. {missing[:5]}"


def test_log_battery_instances(vehicle, flight_log):
    """BATTERY_STATUS id N and the log's BAT instance N are the same battery: each id on the link has BAT records
    of that instance whose median voltage is within 1 V of the link's (the two sampled at different moments of a
    flight whose load changes the pack's voltage by a fraction of a volt)."""
    _, recs, _, volts = flight_log
    assert 0 in volts, "no BATTERY_STATUS id 0 on the link"
    for bid, vs in volts.items():
        log_v = sorted(b.Volt for b in recs.get("BAT", []) if b.Inst == bid)
        assert log_v, f"BATTERY_STATUS id {bid} has no BAT instance {bid} in the log"
        link_med, log_med = sorted(vs)[len(vs) // 2], log_v[len(log_v) // 2]
        assert abs(link_med - log_med) < 1.0, f"id {bid}: link {link_med:.2f} V, log BAT[{bid}] {log_med:.2f} V"
