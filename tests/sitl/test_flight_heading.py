"""The vehicle's heading, as ArduCopter's AutoYaw gives it (issue 15): WP_YAW_BEHAVIOR in AUTO and RTL, the yaw
of GUIDED targets (position: face the destination; yaw: that heading; yaw rate: that rate), all reached within
ATC_SLEW_YAW. On simulated time through ``Vehicle.step``; one test over MAVLink UDP reads ATTITUDE.yaw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from infra.mavlink.commands import CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT
from infra.mavlink.mission import MissionItem, mission_items_from_waypoints
from sitl.autopilot import GuidedTarget
from sitl.model.params import WindParams
from sitl.plant import Plant
from sitl.vehicle import Vehicle

SLEW = math.radians(60.0)  # ATC_SLEW_YAW default 6000 cdeg/s


def wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def square_mission(alt=10.0, side=80.0):
    """Home, takeoff, then a square flown north, east, south, west (bearings 0, 90, 180, -90 deg)."""
    corners = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    return [MissionItem(CMD_NAV_WAYPOINT), MissionItem(CMD_NAV_TAKEOFF, down_m=-alt, relative=False)] + \
        [MissionItem(CMD_NAV_WAYPOINT, n, e, -alt) for n, e in corners]


def fly_auto(v: Vehicle, until_s: float):
    """Fly AUTO; record (time, yaw command, plant yaw, current seq, position, velocity) each period."""
    assert v.arm().ok and v.set_mode("AUTO").ok
    rows = []
    while v.time_s < until_s and not v.ms.mission_done:
        v.step()
        rows.append((v.time_s, v.last_command.yaw_rad, v.state.yaw_rad, v.ms.mission_index,
                     v.state.pos_ned_m.copy(), v.state.vel_ned_m_s.copy()))
    return rows


def test_auto_faces_each_next_waypoint_and_turns_within_the_slew_limit():
    v = Vehicle(Plant(wind=WindParams.calm()), mission=square_mission())
    rows = fly_auto(v, 200.0)
    assert v.ms.mission_done
    bearings = {2: 0.0, 3: math.pi / 2, 4: math.pi, 5: -math.pi / 2}  # the legs: north, east, south, west
    for seq, bearing in bearings.items():
        leg = [r for r in rows if r[3] == seq]
        # at cruise (over 9 of the 10 m/s WPNAV_SPEED): after the corner's turn, before the braking
        mid = [r for r in leg if math.hypot(*r[5][:2]) > 9.0]
        assert len(mid) > 20, seq
        # the nose on the leg's bearing: the cascade overshoots a pass-through corner by ~2 m and closes that
        # cross-track error along the leg, so the path runs up to ~5 deg off the bearing early on, 2-3 deg later
        err = np.degrees([abs(wrap(r[2] - bearing)) for r in mid])
        assert np.median(err) < 3.0 and err.max() < 8.0, (seq, np.median(err), err.max())
        # and on the ground track itself (what ArduCopter's "next waypoint" yaw follows): half the time within
        # 1 deg; the rest is the heading shaping (1 / ATC_ANG_YAW_P = 0.22 s) and the plant's yaw lag (0.5 s)
        # behind the track as it settles out of the corner
        track = [abs(wrap(r[2] - math.atan2(r[5][1], r[5][0]))) for r in mid]
        assert math.degrees(float(np.median(track))) < 1.0, seq
    cmds = np.unwrap([r[1] for r in rows])
    rate = np.abs(np.diff(cmds)) / v.period_s
    assert rate.max() <= SLEW * (1 + 1e-9)  # the command never turns faster than ATC_SLEW_YAW
    assert rate.max() > 0.9 * SLEW          # and the 90-degree corners do use it


def test_wp_yaw_behavior_0_never_turns():
    v = Vehicle(Plant(wind=WindParams.calm()), mission=square_mission(), params={"WP_YAW_BEHAVIOR": 0})
    rows = fly_auto(v, 200.0)
    assert v.ms.mission_done
    assert max(abs(r[2]) for r in rows) < math.radians(0.5)  # started at yaw 0, the plant's heading stays


def test_rtl_holds_the_heading_with_the_default_behaviour():
    v = Vehicle(Plant(wind=WindParams.calm()))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(10.0).ok
    v.advance(8.0)
    assert v.set_guided_target(GuidedTarget(pos_ned_m=np.array([0.0, 60.0, -10.0]))).ok
    v.advance(25.0)
    yaw_out = v.state.yaw_rad
    assert abs(wrap(yaw_out - math.pi / 2)) < math.radians(3.0)  # flew east facing east
    assert v.set_mode("RTL").ok
    yaws = []
    while v.armed and v.time_s < 120:
        v.step()
        yaws.append(v.state.yaw_rad)
    assert not v.armed
    # WP_YAW_BEHAVIOR 2: RTL flies home backwards rather than turning (0.5 deg: the plant's settling only)
    assert max(abs(wrap(y - yaw_out)) for y in yaws) < math.radians(0.5)


def guided_vehicle() -> Vehicle:
    v = Vehicle(Plant(wind=WindParams.calm()))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(10.0).ok
    v.advance(8.0)
    assert v.ms.takeoff_down_m is None and abs(v.state.yaw_rad) < 1e-6
    return v


def test_guided_position_target_faces_the_destination():
    v = guided_vehicle()
    goal = np.array([-40.0, -40.0, -10.0])  # south-west: bearing -135 deg
    assert v.set_guided_target(GuidedTarget(pos_ned_m=goal)).ok
    v.advance(10.0)
    assert abs(wrap(v.state.yaw_rad - math.radians(-135.0))) < math.radians(3.0)


def test_guided_yaw_is_reached_at_the_slew_rate_and_held():
    v = guided_vehicle()
    here = v.state.pos_ned_m.copy()
    assert v.set_guided_target(GuidedTarget(pos_ned_m=here, yaw_rad=math.radians(120.0))).ok
    t0, yaws = v.time_s, []
    while v.time_s < t0 + 6.0:
        v.step()
        yaws.append((v.time_s - t0, v.last_command.yaw_rad))
    # 120 deg at 60 deg/s is 2 s at best: 1 s in, the command is past 40 deg and short of 61 deg
    at1 = next(y for t, y in yaws if t >= 1.0 - 1e-9)
    assert math.radians(40.0) < at1 < math.radians(61.0)
    assert abs(wrap(v.state.yaw_rad - math.radians(120.0))) < math.radians(1.0)


def test_guided_yaw_rate_turns_at_that_rate():
    v = guided_vehicle()
    rate = math.radians(20.0)
    t0, y0 = v.time_s, v.last_command.yaw_rad if v.last_command else 0.0
    for _ in range(40):  # 4 s, the target refreshed as a companion streams it
        assert v.set_guided_target(GuidedTarget(vel_ned_m_s=np.zeros(3), yaw_rate_rad_s=rate)).ok
        v.step()
    turned = np.unwrap([y0, v.last_command.yaw_rad])[1] - y0
    # 20 deg/s for 4 s is 80 deg, less what the ATC_ACCEL_Y_MAX ramp (0.07 s to 20 deg/s) costs: under 1 deg
    assert math.degrees(turned) == pytest.approx(80.0, abs=1.0)
    assert v.time_s - t0 == pytest.approx(4.0)


def test_guided_velocity_target_without_yaw_faces_the_travel():
    v = guided_vehicle()
    for _ in range(60):
        assert v.set_guided_target(GuidedTarget(vel_ned_m_s=np.array([0.0, -3.0, 0.0]))).ok
        v.step()
    # ArduCopter's default auto yaw follows the velocity target's direction (AC_PosControl
    # calculate_yaw_and_rate_yaw, above 5 % of WPNAV_SPEED): west, -90 deg
    assert abs(wrap(v.state.yaw_rad + math.pi / 2)) < math.radians(2.0)


def test_m1_is_no_longer_flown_backwards():
    """M1 (the issue's case): along its legs the nose points along the ground track, not against it."""
    from sitl.model.missions import get_mission
    m = get_mission("M1", 0)
    v = Vehicle(Plant(wind=m.wind), mission=mission_items_from_waypoints(m.waypoints, m.altitude_m))
    rows = fly_auto(v, 150.0)
    fast = [r for r in rows if math.hypot(*r[5][:2]) > 4.0]
    assert len(fast) > 200
    err = np.array([abs(wrap(r[2] - math.atan2(r[5][1], r[5][0]))) for r in fast])
    # the wind (6 m/s moderate, Dryden gusts) makes the ground track differ from the path the nose follows,
    # and corners are turned at 60 deg/s: most of the time within 20 deg, never backwards
    assert np.median(np.degrees(err)) < 10.0
    assert np.degrees(err).max() < 90.0
