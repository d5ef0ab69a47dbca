"""Arming and the modes as ArduCopter has them (issue 15): which modes arm (AUTO only with AUTO_OPTIONS bit 0),
a mission started the ArduCopter way, ALT_HOLD and POSHOLD without sticks, and the mission's current seq at every
stage (home is item 0, the index is the wire's seq, it ends at the last item). Vehicle level, simulated time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from infra.mavlink.commands import CMD_DO_CHANGE_SPEED, CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT, NAV_COMMANDS
from infra.mavlink.frames import HOME
from infra.mavlink.mission import MissionItem, mission_items_from_waypoints, wire_items
from sitl.autopilot import GuidedTarget
from sitl.model.params import WindParams
from sitl.plant import Plant
from sitl.vehicle import VEHICLE_MODES, Vehicle


def short_mission():
    return [MissionItem(CMD_NAV_WAYPOINT), MissionItem(CMD_NAV_TAKEOFF, down_m=-8.0, relative=False),
            MissionItem(CMD_NAV_WAYPOINT, 30.0, 0.0, -8.0, speed_m_s=5.0),
            MissionItem(CMD_NAV_WAYPOINT, 30.0, 30.0, -8.0, speed_m_s=8.0)]


@pytest.mark.parametrize("mode, armable", [("STABILIZE", True), ("ALT_HOLD", True), ("GUIDED", True),
                                           ("LOITER", True), ("POSHOLD", True), ("AUTO", False), ("RTL", False),
                                           ("LAND", False), ("BRAKE", False)])
def test_which_modes_arm_on_the_ground(mode, armable):
    v = Vehicle(Plant(), mission=short_mission())
    assert v.set_mode(mode).ok
    r = v.arm()
    assert r.ok is armable and v.armed is armable
    if not armable:
        # AP_Arming_Copter::arm_checks' wording: "Arm: " + the mode's name + " mode not armable"
        assert r.reason == f"Arm: {mode} mode not armable"
        assert v.arm(force=True).ok  # a forced arm skips the mode check, as ArduCopter's does


def test_auto_arms_with_auto_options_bit_0_and_then_flies_the_mission():
    v = Vehicle(Plant(), mission=short_mission(), params={"AUTO_OPTIONS": 1})
    assert v.set_mode("AUTO").ok and v.arm().ok
    v.advance(10.0)
    assert -v.state.pos_ned_m[2] > 5.0  # climbing the take-off item
    v2 = Vehicle(Plant(), mission=short_mission(), params={"AUTO_OPTIONS": 2})  # another bit: still refused
    assert v2.set_mode("AUTO").ok and not v2.arm().ok


def test_mission_started_the_ardupilot_way_from_guided_on_the_ground():
    v = Vehicle(Plant(), mission=short_mission())
    assert v.set_mode("GUIDED").ok and v.arm().ok
    assert v.set_mode("AUTO").ok  # MAV_CMD_MISSION_START reaches the vehicle as this
    v.advance(10.0)
    assert -v.state.pos_ned_m[2] > 5.0


def test_auto_armed_on_the_ground_needs_a_takeoff_first():
    items = [MissionItem(CMD_NAV_WAYPOINT), MissionItem(CMD_NAV_WAYPOINT, 20.0, 0.0, -8.0)]
    v = Vehicle(Plant(), mission=items)
    assert v.set_mode("GUIDED").ok and v.arm().ok
    r = v.set_mode("AUTO")
    assert not r.ok and r.reason == "Auto: Missing Takeoff Cmd" and v.mode == "GUIDED"  # ModeAuto::init


def test_alt_hold_holds_altitude_and_drifts_with_the_wind():
    wind = WindParams(mean_ned_m_s=(0.0, 5.0, 0.0))  # 5 m/s from the west, no turbulence
    v = Vehicle(Plant(wind=wind, seed=3))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(12.0).ok
    v.advance(15.0)
    here = v.state.pos_ned_m.copy()
    assert v.set_mode("ALT_HOLD").ok and v.mode_number == 2
    alts = []
    for _ in range(300):  # 30 s
        v.step()
        alts.append(-v.state.pos_ned_m[2])
    drift = v.state.pos_ned_m[:2] - here[:2]
    # level attitude: the drag pushes the vehicle east toward the wind's speed (drag time constant ~9 s), so
    # 30 s drift well over 50 m; north it stays within a few metres
    assert drift[1] > 50.0 and abs(drift[0]) < 5.0
    assert abs(math.degrees(v.state.roll_rad)) < 1.0 and abs(math.degrees(v.state.pitch_rad)) < 1.0
    # the altitude captured on entry held to 0.5 m while the vehicle is blown along
    assert max(abs(a - (-here[2])) for a in alts) < 0.5


def test_poshold_holds_position_in_the_same_wind():
    wind = WindParams(mean_ned_m_s=(0.0, 5.0, 0.0))
    v = Vehicle(Plant(wind=wind, seed=3))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(12.0).ok
    v.advance(15.0)
    assert v.set_mode("POSHOLD").ok and v.mode_number == 16
    here = v.state.pos_ned_m.copy()
    v.advance(5.0)
    worst = 0.0
    for _ in range(250):
        v.step()
        worst = max(worst, float(np.linalg.norm(v.state.pos_ned_m - here)))
    assert worst < 1.0  # it leans into the wind and stays put (1 m: the braking of the entry speed)


def test_alt_hold_and_poshold_by_number_and_from_the_ground():
    v = Vehicle(Plant())
    assert v.set_mode(2).ok and v.mode == "ALT_HOLD" and v.arm().ok
    v.advance(3.0)
    assert v.landed and v.last_command.accel_ned_m_s2[2] >= 9.8  # centred sticks on the ground: it stays idle
    assert v.set_mode(16).ok and v.mode == "POSHOLD"
    assert not v.set_mode(99).ok
    assert VEHICLE_MODES["ALT_HOLD"] == 2 and VEHICLE_MODES["POSHOLD"] == 16  # ArduCopter's Mode::Number


def test_preloaded_mission_index_is_the_wire_seq():
    from sitl.model.missions import get_mission
    m = get_mission("M1", 0)
    items = mission_items_from_waypoints(m.waypoints, m.altitude_m)
    v = Vehicle(Plant(), mission=items)
    wire = wire_items(items, HOME)
    # the case: 408 items on the wire but the vehicle counted 378; now the same list, item for item
    assert len(v.ms.mission) == len(wire)
    assert [it.command for it in v.ms.mission] == [w.command for w in wire]
    assert len(wire_items(v.ms.mission, HOME)) == len(wire)  # stored as it is sent: nothing added twice
    assert sum(it.command == CMD_DO_CHANGE_SPEED for it in v.ms.mission) > 0


def test_current_seq_walks_the_nav_items_and_ends_at_the_last():
    items = short_mission()
    v = Vehicle(Plant(wind=WindParams.calm()), mission=items)
    stored = v.ms.mission
    assert [it.command for it in stored].count(CMD_DO_CHANGE_SPEED) == 2  # one per speed change
    assert v.ms.mission_index == 0  # home, before the mission starts
    assert v.arm().ok and v.set_mode("AUTO").ok
    seen = []
    while v.time_s < 120 and not v.ms.mission_done:
        v.step()
        if not seen or seen[-1] != v.ms.mission_index:
            seen.append(v.ms.mission_index)
    assert v.ms.mission_done
    navs = [k for k, it in enumerate(stored) if k and it.command in NAV_COMMANDS]
    currents = [e[1] for e in v.events if e[0] == "current"]
    assert currents == navs  # each NAV item current once, in order; the DO items never
    assert v.ms.mission_index == len(stored) - 1 == navs[-1]  # ends at the last item
    assert seen == sorted(seen)


def test_a_fly_here_sent_during_the_takeoff_climb_is_flown_after_it():
    """ArduCopter flies a GUIDED destination sent just before the take-off's top (ModeGuided::set_destination); ours
    lets the climb finish and then flies the latest target held back meanwhile (it used to drop it for good)."""
    v = Vehicle(Plant(wind=WindParams.calm()))
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(10.0).ok
    while -v.state.pos_ned_m[2] < 9.3:  # where a ground station sees "nearly there" and sends its next command
        v.step()
    assert v.ms.takeoff_down_m is not None  # still climbing
    assert v.set_guided_target(GuidedTarget(pos_ned_m=np.array([-30.0, 20.0, -12.0]))).ok
    v.advance(20.0)
    assert np.linalg.norm(v.state.pos_ned_m - [-30.0, 20.0, -12.0]) < 0.5
    assert v.counters.get("setpoint_during_takeoff") == 1
