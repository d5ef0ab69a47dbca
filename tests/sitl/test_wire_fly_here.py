""""Fly here" on our vehicle over real UDP, the three ways ArduCopter takes a latitude / longitude (issue 15):
MAV_CMD_DO_REPOSITION (COMMAND_INT; COMMAND_LONG is UNSUPPORTED on ArduCopter 4.7), MISSION_ITEM_INT with current = 2
(MAVProxy's ``guided LAT LON ALT``, answered with MISSION_ACK) and SET_POSITION_TARGET_GLOBAL_INT (its altitude
frames and type masks), and MAVSDK's ``action.goto_location``.

The expected local positions are worked out here from ArduPilot's constant, not from the code under test: 1e-7
degree of latitude is 0.011131884502145034 m (LOCATION_SCALING_FACTOR, libraries/AP_Math/definitions.h), a
degree of longitude that times the cosine of the mean latitude. Real ArduCopter 4.7 SITL, its EKF origin at
-35.3632610, 149.1652299, put a home set +1000e-7 deg north and +1001e-7 deg east of that origin at
x = 11.131884574890137 m, y = 9.087124824523926 m (HOME_POSITION after DO_SET_HOME, seen with pymavlink); the
arithmetic is checked against those two numbers.

A GUIDED takeoff in this vehicle drops the streamed targets that reach it while it climbs
(sitl.vehicle.set_guided_target), so each flight here waits for the takeoff to complete before it streams anything;
a fly-here command leaves the climb (a test below).
"""

from __future__ import annotations

import asyncio
import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from infra.mavlink.frames import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, latlon_from_ne, ne_from_latlon  # noqa: E402
from sitl.mavlink_vehicle import Clock, MavlinkVehicle  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402
from tests.sitl.test_vehicle import Sim  # noqa: E402

M = mavutil.mavlink
LAT0, LON0 = round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7)
E7_M = 0.011131884502145034   # ArduPilot's LOCATION_SCALING_FACTOR (module doc)
# Settling of the position controller after a move of tens of metres, within the wall time the tests give it:
# 0.5 m horizontally and vertically (WPNAV_RADIUS is 2 m; the GUIDED position hold converges well inside it).
REACH_M = 0.5


def expected_ne(dlat_e7: int, dlon_e7: int) -> tuple[float, float]:
    lat_mean = (LAT0 + dlat_e7 / 2.0) * 1e-7
    return dlat_e7 * E7_M, dlon_e7 * E7_M * math.cos(math.radians(lat_mean))


def test_flat_earth_arithmetic_matches_arducopter():
    # ArduCopter's own numbers for +1000e-7 deg (module doc), to the float32 it sends them in
    # (float32 on the wire: 1e-6 relative, so 2e-5 m here)
    origin_lon = 1491652299e-7
    n, e = ne_from_latlon((LAT0 + 1000) * 1e-7, origin_lon + 1001e-7, HOME_LAT_DEG, origin_lon)
    assert n == pytest.approx(11.131884574890137, abs=2e-5) and e == pytest.approx(9.087124824523926, abs=2e-5)
    # and the inverse takes a point 1 km out back to itself to the micrometre
    lat, lon = latlon_from_ne(700.0, -700.0, HOME_LAT_DEG, HOME_LON_DEG)
    assert ne_from_latlon(lat, lon, HOME_LAT_DEG, HOME_LON_DEG) == pytest.approx((700.0, -700.0), abs=1e-6)


def take_off(sim, alt_m=10.0):
    """GUIDED takeoff to ``alt_m``, returning once the vehicle has finished it (module doc)."""
    sim.guided_takeoff(alt_m)
    done = sim.wait("STATUSTEXT", lambda m: "Takeoff complete" in m.text or sim.vehicle.ms.takeoff_down_m is None,
                    8.0)
    assert done is not None and sim.vehicle.ms.takeoff_down_m is None


def wait_at(sim, ned, timeout=10.0):
    """The LOCAL_POSITION_NED once within REACH_M of ``ned`` (None if it never gets there)."""
    return sim.wait("LOCAL_POSITION_NED", lambda m: np.hypot(m.x - ned[0], m.y - ned[1]) < REACH_M
                    and abs(m.z - ned[2]) < REACH_M, timeout)


def command_int(sim, cmd, frame, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
    sim.gcs.mav.command_int_send(1, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
    return sim.wait("COMMAND_ACK", lambda m: m.command == cmd, 3.0)


def test_do_reposition_command_int_flies_there_and_switches_to_guided_only_when_asked():
    with Sim(speed=20.0, wall_timeout_s=40.0) as sim:
        # disarmed: FAILED, and the mode is not changed (deliberate: ArduCopter accepts and flies nowhere)
        ack = command_int(sim, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, math.nan,
                          LAT0 + 2695, LON0 + 1500, 15.0)
        assert ack.result == M.MAV_RESULT_FAILED and sim.vehicle.mode == "STABILIZE"
        take_off(sim, 10.0)
        n, e = expected_ne(2695, 1500)
        ack = command_int(sim, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, math.nan,
                          LAT0 + 2695, LON0 + 1500, 15.0)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert wait_at(sim, (n, e, -15.0)) is not None, sim.vehicle.state.pos_ned_m
        # NAV_CONTROLLER_OUTPUT, asked for, says where it flies: there, 0 m away
        sim.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 62, 2e5)
        nav = sim.wait("NAV_CONTROLLER_OUTPUT", timeout=3)
        assert nav is not None and nav.wp_dist <= 1
        # COMMAND_LONG: UNSUPPORTED, as ArduCopter 4.7 answers it
        ack = sim.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, HOME_LAT_DEG, HOME_LON_DEG, 12.0)
        assert ack.result == M.MAV_RESULT_UNSUPPORTED
        # in LOITER without the change-mode flag: DENIED and the mode stays; with it: GUIDED and flown to
        assert sim.command(M.MAV_CMD_DO_SET_MODE, 1, 5).result == M.MAV_RESULT_ACCEPTED
        ack = command_int(sim, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_INT, -1, 0, 0, math.nan, LAT0, LON0,
                          HOME_ALT_M + 12.0)
        assert ack.result == M.MAV_RESULT_DENIED and sim.vehicle.mode == "LOITER"
        ack = command_int(sim, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_INT, -1, 1, 0, math.nan, LAT0, LON0,
                          HOME_ALT_M + 12.0)   # above mean sea level
        assert ack.result == M.MAV_RESULT_ACCEPTED and sim.vehicle.mode == "GUIDED"
        assert wait_at(sim, (0.0, 0.0, -12.0)) is not None, sim.vehicle.state.pos_ned_m
        # what Location::sanitize would change is DENIED: "here" (lat = lon = 0), a relative altitude of 0; so is a
        # latitude beyond 90 degrees
        for x, y, z in ((0, 0, 10.0), (LAT0, LON0, 0.0), (900000001, LON0, 10.0)):
            ack = command_int(sim, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, 0, x, y, z)
            assert ack.result == M.MAV_RESULT_DENIED, (x, y, z)


def test_guided_mission_item_current_2_is_acked_and_flown_to():
    with Sim(speed=20.0, wall_timeout_s=40.0) as sim:
        # not in GUIDED: MISSION_ACK ERROR (ArduCopter's do_guided takes it only in GUIDED)
        sim.gcs.mav.mission_item_int_send(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 2, 0,
                                          0, 0, 0, 0, LAT0 + 900, LON0 - 900, 11.0, 0)
        ack = sim.wait("MISSION_ACK", timeout=3)
        assert ack is not None and ack.type == M.MAV_MISSION_ERROR
        take_off(sim, 10.0)
        sim.gcs.mav.mission_item_int_send(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 2, 0,
                                          0, 0, 0, 0, LAT0 + 900, LON0 - 900, 11.0, 0)
        ack = sim.wait("MISSION_ACK", timeout=3)
        assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED
        n, e = expected_ne(900, -900)
        assert wait_at(sim, (n, e, -11.0)) is not None, sim.vehicle.state.pos_ned_m
        assert len(sim.vehicle.ms.mission) == 0   # not part of the mission


def test_fly_here_during_a_guided_takeoff_leaves_the_climb():
    """ArduCopter leaves a GUIDED takeoff for a DO_REPOSITION target at once; so does ours (the real command
    handler, in process, at a known point of the climb), and the guided waypoint likewise."""
    for kind in ("reposition", "waypoint"):
        v = Vehicle(Plant())
        ep = MavlinkVehicle(v, [("127.0.0.1", free_port())], Clock(speed=None))
        ep.open()
        try:
            assert v.set_mode("GUIDED").ok and v.arm(True).ok and v.takeoff(10.0).ok
            for _ in range(10):
                v.step()
            assert v.ms.takeoff_down_m is not None   # still climbing
            if kind == "reposition":
                msg = ep.mod.MAVLink_command_int_message(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                         M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, LAT0 + 900, LON0,
                                                         6.0)
                assert ep.command_handler.reposition(msg) == M.MAV_RESULT_ACCEPTED
            else:
                item = ep.mod.MAVLink_mission_item_int_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                               M.MAV_CMD_NAV_WAYPOINT, 2, 0, 0, 0, 0, 0, LAT0 + 900,
                                                               LON0, 6.0)
                assert ep.command_handler.guided_waypoint(item)
            assert v.ms.takeoff_down_m is None and v.ms.target is not None
            n, _ = expected_ne(900, 0)
            assert v.ms.target.pos_ned_m == pytest.approx([n, 0.0, -6.0], abs=1e-6)
            for _ in range(300):
                v.step()
            p = v.state.pos_ned_m
            assert math.hypot(p[0] - n, p[1]) < REACH_M and abs(p[2] + 6.0) < REACH_M, (kind, p)
        finally:
            ep.close()


@pytest.mark.parametrize("frame, alt, down", [(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 13.0, -13.0),
                                              (M.MAV_FRAME_GLOBAL_INT, HOME_ALT_M + 14.0, -14.0),
                                              (M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 12.0, -12.0)])
def test_set_position_target_global_int_position_in_each_altitude_frame(frame, alt, down):
    with Sim(speed=20.0, wall_timeout_s=30.0) as sim:
        take_off(sim, 10.0)
        n, e = expected_ne(-1800, 2000)
        sim.gcs.mav.set_position_target_global_int_send(0, 1, 1, frame, 0x0DF8, LAT0 - 1800, LON0 + 2000, alt,
                                                        0, 0, 0, 0, 0, 0, 0, 0)
        assert wait_at(sim, (n, e, down)) is not None, (sim.vehicle.state.pos_ned_m, n, e, down)


def test_set_position_target_global_int_velocity_and_refusals():
    with Sim(speed=20.0, wall_timeout_s=30.0) as sim:
        take_off(sim, 10.0)
        # velocity only (position ignored): the lat/lon fields mean nothing then
        for _ in range(20):
            sim.gcs.mav.set_position_target_global_int_send(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DC7, 0, 0,
                                                            0, 2.0, -1.0, 0, 0, 0, 0, 0, 0)
            lp = sim.wait("LOCAL_POSITION_NED", lambda m: abs(m.vx - 2.0) < 0.1 and abs(m.vy + 1.0) < 0.1, 0.3)
            if lp is not None:
                break
        assert lp is not None, sim.vehicle.state.vel_ned_m_s
        # refused and counted: a partly ignored position, force, and position + velocity above terrain
        before = sim.ep.counters.get("setpoint_rejected", 0)
        for mask, frame in ((0x0DF9, M.MAV_FRAME_GLOBAL_INT), (0x0E38 | 0x200, M.MAV_FRAME_GLOBAL_INT),
                            (0x0DC0, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)):
            sim.gcs.mav.set_position_target_global_int_send(0, 1, 1, frame, mask, LAT0, LON0, 600.0,
                                                            0, 0, 0, 0, 0, 0, 0, 0)
        assert sim.wait("HEARTBEAT", timeout=3) is not None
        assert sim.ep.counters.get("setpoint_rejected", 0) - before == 3


def test_mavsdk_goto_location():
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    n, e = expected_ne(1800, -1200)
    with Sim(speed=10.0, gcs=False, wall_timeout_s=40.0) as sim:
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
                await action.takeoff()
                await wait_for(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -7.7, 8)
                await asyncio.sleep(1.0)   # the takeoff's last 0.3 m (module doc)
                await action.goto_location((LAT0 + 1800) * 1e-7, (LON0 - 1200) * 1e-7, HOME_ALT_M + 9.0, 0.0)
                return await wait_for(tel.subscribe_position_velocity_ned(),
                                      lambda p: math.hypot(p.position.north_m - n, p.position.east_m - e) < REACH_M
                                      and abs(p.position.down_m + 9.0) < REACH_M, 15)

        pv = asyncio.run(asyncio.wait_for(client(), 35))
        assert pv is not None and sim.vehicle.mode == "GUIDED"
