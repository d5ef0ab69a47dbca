"""The vehicle and its baseline autopilot without MAVLink: the cascade's limits, GUIDED timeout, LAND, RTL and an
AUTO mission with a payload drop, all on simulated time (``Vehicle.step`` / ``advance``)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from infra.mavlink.mission import mission_items_from_waypoints
from sitl.autopilot import Autopilot, GuidedTarget, ModeState, sqrt_controller
from sitl.plant import Plant
from sitl.vehicle import Vehicle
from tests.logpaths import REPO
from tests.sitl import fake_plant


def test_sqrt_controller_linear_then_constant_deceleration():
    assert sqrt_controller(0.5, 1.0, 2.5) == pytest.approx(0.5)
    # far out the commanded speed brakes at exactly the limit: v^2 = 2 a (e - a / (2 p^2))
    v = sqrt_controller(100.0, 1.0, 2.5)
    assert v ** 2 == pytest.approx(2 * 2.5 * (100.0 - 1.25))
    assert sqrt_controller(-100.0, 1.0, 2.5) == pytest.approx(-v)


def test_velocity_control_respects_accel_and_speed_limits():
    ap = Autopilot()
    plant = fake_plant.Plant()
    plant.step(fake_plant.Command(np.array([0.0, 0.0, -1.0])), 0.5)  # get off the ground
    a = ap.velocity_control(plant.state, np.array([100.0, 0.0, -100.0]), 0.1)
    p = ap.params
    assert np.hypot(a[0], a[1]) <= p.accel_xy_max_m_s2 + 1e-9
    assert np.hypot(a[0], a[1]) <= p.jerk_xy_m_s3 * 0.1 + 1e-9  # first step: jerk-limited from zero
    ms = ModeState(mode="GUIDED", armed=True)
    ms.target = GuidedTarget(vel_ned_m_s=np.array([20.0, 0.0, 0.0]), time_s=plant.state.time_s)
    ap.reset()
    for _ in range(300):
        cmd = ap.step(plant.state, ms, 0.1)
        plant.step(cmd, 0.1)
        ms.target.time_s = plant.state.time_s
    assert plant.state.vel_ned_m_s[0] == pytest.approx(p.speed_xy_m_s, abs=0.2)  # WPNAV_SPEED caps 20 m/s


def test_guided_velocity_times_out_to_hold():
    v = Vehicle(fake_plant.Plant())
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(5.0).ok
    while v.ms.takeoff_down_m is not None and v.time_s < 20:
        v.step()
    assert v.set_guided_target(GuidedTarget(vel_ned_m_s=np.array([3.0, 0.0, 0.0]))).ok
    v.advance(2.0)
    assert v.state.vel_ned_m_s[0] == pytest.approx(3.0, abs=0.3)
    v.advance(8.0)  # GUID_TIMEOUT 3 s: brake and hold
    assert abs(v.state.vel_ned_m_s[0]) < 0.3
    assert ("timeout", None) in v.events


def test_land_descends_slowly_and_disarms():
    v = Vehicle(fake_plant.Plant())
    v.set_mode("GUIDED"), v.arm(), v.takeoff(4.0)
    v.advance(8.0)
    assert v.set_mode("LAND").ok
    vds = []
    while v.armed and v.time_s < 60:
        v.step()
        vds.append(v.state.vel_ned_m_s[2])
    assert not v.armed and v.landed
    assert 0.4 < max(vds) < 0.6 + 1e-6  # LAND_SPEED 0.5 m/s below LAND_ALT_LOW


def test_rtl_returns_home_lands_and_disarms():
    v = Vehicle(Plant())
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(6.0).ok
    v.advance(6.0)
    assert v.set_guided_target(GuidedTarget(pos_ned_m=np.array([40.0, -30.0, -6.0]))).ok
    v.advance(25.0)
    assert np.hypot(*(v.state.pos_ned_m[:2] - [40.0, -30.0])) < 1.0
    assert v.set_mode("RTL").ok
    peak = 0.0
    while v.armed and v.time_s < 150:
        v.step()
        peak = max(peak, -v.state.pos_ned_m[2])
    assert not v.armed and v.landed
    assert peak == pytest.approx(15.0, abs=0.5)  # RTL_ALT 15 m above home first
    assert np.hypot(*v.state.pos_ned_m[:2]) < 1.0


def test_auto_flies_m4_and_drops_the_payload_mid_hold():
    from sitl.model.missions import get_mission
    m = get_mission("M4", 0)
    v = Vehicle(Plant(wind=m.wind),
                mission=mission_items_from_waypoints(m.waypoints, m.altitude_m, m.payload_drop))
    # ArduCopter's way: arm where arming is allowed (AUTO refuses it by default), then AUTO starts the mission
    assert v.arm().ok and v.set_mode("AUTO").ok
    released_at, done_at = None, None
    while v.time_s < m.duration_s and done_at is None:
        v.step()
        if released_at is None and v.last_command.release_payload:
            released_at = v.time_s
            w = m.waypoints[m.payload_drop[0]]
            assert np.linalg.norm(v.state.pos_ned_m - [w.north_m, w.east_m, w.down_m]) < 1.0
        if any(e[0] == "mission_done" for e in v.events):
            done_at = v.time_s
        v.events.clear()
    assert released_at is not None and done_at is not None and done_at < m.duration_s


def test_vehicle_and_autopilot_import_no_mavlink():
    code = ("import sys, sitl.autopilot, sitl.vehicle; "
            "print(','.join(m for m in ('pymavlink', 'mavsdk') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr
