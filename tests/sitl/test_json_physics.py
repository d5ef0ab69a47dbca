"""sitl.json_physics: our plant answering ArduPilot's JSON backend.

Without the firmware: the servo datagram's layout, the reply's compact form, the battery line, the script's
setpoint servo, a resent frame not stepped twice, a seed giving the same frames. With the firmware (one short real
ArduCopter flight on our plant, our generator on ArduPilot's Loweheiser driver): arm, NAV_TAKEOFF 10 m and hover
there, a GUIDED velocity leg, LAND; the EKF on GPS, the truth file written, BAT in the DataFlash log equal to the
plant's battery, LOEG to the plant's bus voltage, generator current and fuel flow.
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest

from sitl.json_physics import (JSONPhysics, SERVO_MAGIC_16, SERVO_MAGIC_32, TRUTH_COLUMNS, generator_setpoint_from_pwm,
                               parse_servo_packet, reply_line, servo_packet, setpoint_from_pwm)
from sitl.model import params
from sitl.model.constants import GRAVITY_M_S2

os.environ.setdefault("MAVLINK20", "1")

HOVER_PWM = 1640        # about hover for 18 kg (thrust curve of sitl.model.rigid): the frames below fly


def test_servo_packet_layout():
    pwm = list(range(1000, 1016))
    data = struct.pack("<HHI16H", SERVO_MAGIC_16, 800, 12345, *pwm)
    assert parse_servo_packet(data) == (800, 12345, tuple(pwm))
    assert servo_packet(800, 12345, pwm) == data
    wide = struct.pack("<HHI32H", SERVO_MAGIC_32, 400, 7, *range(1100, 1132))
    assert parse_servo_packet(wide)[2][31] == 1131
    for bad in (data[:-2], b"\x00" * 40, struct.pack("<HHI16H", 1234, 800, 1, *pwm), b""):
        with pytest.raises(ValueError):
            parse_servo_packet(bad)


def test_reply_is_one_compact_json_line_ardupilot_parses():
    line = reply_line(1.25, (0.1, -0.2, 0.3), (0.0, 0.0, -9.80665), (1.0, 2.0, -3.5), (0.5, 0.0, -0.25),
                      (1.0, 0.0, 0.0, 0.0), (47.5, 12.25))
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    text = line.decode()
    assert ": " not in text and ", " not in text          # SIM_JSON's sscanf("[%f, %f, %f]") after '"key":'
    d = json.loads(text)
    assert d["timestamp"] == 1.25 and d["imu"]["gyro"] == [0.1, -0.2, 0.3]
    assert d["imu"]["accel_body"] == [0.0, 0.0, -9.80665] and d["position"] == [1.0, 2.0, -3.5]
    assert d["velocity"] == [0.5, 0.0, -0.25] and d["quaternion"] == [1, 0, 0, 0]
    assert d["battery"] == {"voltage": 47.5, "current": 12.25}
    assert "battery" not in json.loads(reply_line(0, (0,) * 3, (0,) * 3, (0,) * 3, (0,) * 3, (1, 0, 0, 0)))


def test_setpoint_servo_scaling_is_the_scripts():
    # hybrid_battery_setpoint.lua defaults: 1000 us passive, 1100..1900 us = -2000..+2000 W, clamped
    assert setpoint_from_pwm(0) is None and setpoint_from_pwm(1000) is None
    assert setpoint_from_pwm(1100) == -2000.0 and setpoint_from_pwm(1500) == 0.0
    assert setpoint_from_pwm(1900) == 2000.0 and setpoint_from_pwm(2000) == 2000.0
    assert setpoint_from_pwm(1700) == pytest.approx(1000.0)


def _fly(phys: JSONPhysics, seconds: float, pwm=HOVER_PWM, rate=800, setpoint_pwm=1000, count0=0):
    replies = []
    n = int(round(seconds * rate))
    for k in range(n):
        replies.append(phys.frame([pwm] * 6 + [0] * 3 + [setpoint_pwm] + [0] * 6, rate, count0 + k))
    return replies


def test_frames_advance_the_plant_and_the_powertrain():
    phys = JSONPhysics(seed=3)
    r = _fly(phys, 4.0, pwm=1800)
    d = json.loads(r[-1])
    assert d["timestamp"] == pytest.approx(4.0, abs=1e-6)           # 3200 frames of 1/800 s
    assert d["position"][2] < -5.0 and d["velocity"][2] < 0.0        # climbing (NED)
    assert d["imu"]["accel_body"][2] < -GRAVITY_M_S2                 # more thrust than weight
    s = phys.state
    assert s.load_power_w > 2000.0 and s.fuel_used_l > 0.0 and s.mass_kg < 18.0
    assert d["battery"]["voltage"] == pytest.approx(s.batt_voltage_v, abs=1e-3)
    assert phys.truth().shape == (41, len(TRUTH_COLUMNS))   # the first frame, then every 0.1 s
    # a resent frame (ArduPilot repeats the packet after 1 s of silence) is answered again, not stepped again
    again = phys.frame([1800] * 6, 800, 3199)
    assert again == r[-1] and phys.resends == 1 and phys.t == pytest.approx(4.0)


def test_battery_setpoint_from_the_servo_and_the_setter():
    phys = JSONPhysics(params=params.default(), seed=0)
    _fly(phys, 1.0, setpoint_pwm=1700)                                # +1000 W from the script's servo
    assert phys.batt_setpoint_w == pytest.approx(1000.0)
    assert phys.state.batt_current_a * phys.state.batt_voltage_v == pytest.approx(1000.0, rel=0.02)
    phys.set_battery_setpoint(None)                                   # the setter overrides: passive
    _fly(phys, 0.5, setpoint_pwm=1700, count0=10_000)
    assert phys.batt_setpoint_w is None
    phys.set_engine("stop")
    _fly(phys, 2.0, count0=20_000)
    assert not phys.state.engine_on and phys.state.gen_power_w == 0.0


def test_the_generator_setpoint_servo_has_the_converter_hold_the_generator_power():
    # the script's second output (SERVO11): 1000 us none, 1100..1900 us = 0..4000 W, clamped
    assert generator_setpoint_from_pwm(0) is None and generator_setpoint_from_pwm(1000) is None
    assert generator_setpoint_from_pwm(1100) == 0.0 and generator_setpoint_from_pwm(1500) == 2000.0
    assert generator_setpoint_from_pwm(2000) == 4000.0
    phys = JSONPhysics(params=params.default(), seed=0)
    rate = 800

    def frame(k, motors, gen_pwm, batt_pwm=1500):
        return phys.frame([motors] * 6 + [0] * 3 + [batt_pwm, gen_pwm] + [0] * 5, rate, k)
    k = 0
    for k in range(rate):                                    # 1 s: 1200 W asked of the generator (1340 us)
        frame(k, HOVER_PWM, 1340)
    assert phys.gen_setpoint_w == pytest.approx(1200.0)
    seen = []
    for j in range(1, 161):                                  # 0.2 s of a load step (the motors to 1790 us)
        frame(k + j, HOVER_PWM + 150, 1340)
        seen.append((phys.state.gen_power_w, phys.state.load_power_w))
    gen, load = np.array(seen).T
    assert np.ptp(load) > 200.0                              # the load rises by hundreds of watts ...
    assert np.abs(gen - 1200.0).max() < 1.0                  # ... and the generator holds its 1200 W to 1 W
    for j in range(161, 161 + rate // 2):                    # the setpoint gone: the battery's 0 W rules again
        frame(k + j, HOVER_PWM, 1000)
    assert phys.gen_setpoint_w is None
    assert abs(phys.state.batt_current_a * phys.state.batt_voltage_v) < 5.0
    frame(k + 2000, HOVER_PWM, 1340, batt_pwm=1000)           # a passive bus holds no generator setpoint
    assert phys.gen_setpoint_w is None and phys.batt_setpoint_w is None


def test_a_device_sees_every_frame():
    seen = []

    class Device:
        def on_frame(self, t_s, state):
            seen.append((t_s, state.bus_voltage_v))

    phys = JSONPhysics()
    phys.attach(Device())
    _fly(phys, 0.1)
    assert len(seen) == 80 and seen[-1][0] == pytest.approx(0.1) and seen[-1][1] > 40.0


def test_battery_line_is_what_plant_battery_lua_parses():
    phys = JSONPhysics(soc0=0.75)
    _fly(phys, 0.2)
    line = phys.battery_line()
    assert line.startswith(b"PB,") and line.endswith(b"\n")
    v, a, mah, pct = (float(x) for x in line[3:-1].split(b","))
    assert v == pytest.approx(phys.state.batt_voltage_v, abs=1e-4) and pct == pytest.approx(75.0, abs=0.5)
    assert mah == pytest.approx(1000.0 * phys.powertrain.ah, abs=0.01)


def test_deterministic_for_a_seed_in_turbulence():
    wind = params.WindParams.moderate((3.0, -1.0, 0.0))
    a = _fly(JSONPhysics(seed=11, wind=wind), 2.0, pwm=1700)
    b = _fly(JSONPhysics(seed=11, wind=wind), 2.0, pwm=1700)
    c = _fly(JSONPhysics(seed=12, wind=wind), 2.0, pwm=1700)
    assert a == b and a != c


def test_truth_file_is_written_atomically(tmp_path):
    phys = JSONPhysics()
    _fly(phys, 1.0)
    out = tmp_path / "truth.csv"
    phys.write_truth(out)
    t = np.genfromtxt(out, delimiter=",", names=True)
    assert t.dtype.names == TRUTH_COLUMNS and len(t) == 11
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truth.csv"]


# ------------------------------------------------------------------------------------------- the real firmware
SPEEDUP = 50            # ArduCopter keeps its lockstep pace up to this; our plant runs ~15x real time here
HOVER_TOL_M = 0.3       # ArduCopter's position controller holds our calm-air hover to ±0.02 m (measured); the
#                         rest is the EKF's baro/GPS height noise it flies on (SITL's sensors), with margin
VELOCITY_TOL_M_S = 0.3  # a GUIDED 3 m/s leg: ArduCopter tracked ±0.02 m/s on its own model
BAT_TOL_V = 0.05        # BAT vs the plant: the scripting monitor has no sensor noise; the line is ≤ 20 ms old
#: LOEG vs the plant (median over the flight): the unit reports every 0.2 s and the truth is sampled every 0.1 s, so
#: a manoeuvre's transient shows; the median is the steady agreement (measured on M1: 0.03 V, 0.14 A, 0.005 l/h)
LOEG_TOL = {"VB": ("bus_voltage_v", 0.1), "CG": ("gen_current_a", 0.5), "FF": ("fuel_flow_l_h", 0.02)}


def _velocity_leg(c, vn, seconds):
    from tests.conformance.client import MAV
    t0 = c.sim_s
    while c.sim_s - t0 < seconds:
        c.m.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, vn, 0, 0,
                                                    0, 0, 0, 0, 0)
        c.sleep(0.25)


def test_arducopter_flies_our_plant(tmp_path):
    from pymavlink import mavutil

    from sitl.ardupilot import ArduPilotSITL
    from tests.arducopter import arducopter_binary
    from tests.conformance.client import MAV, Client
    from tests.net import free_port

    port = free_port()
    sim = ArduPilotSITL(arducopter_binary(), out=f"udp:127.0.0.1:{port}", generator="loweheiser", speedup=SPEEDUP,
                        workdir=tmp_path / "run", physics="plant")
    assert sim.own_generator
    c = Client(port, SPEEDUP)
    try:
        sim.start()
        c.wait(lambda m: m.get_type() == "HEARTBEAT", 30.0, "the first HEARTBEAT", wall_s=30.0)
        for msg_id, hz in ((MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10), (MAV.MAVLINK_MSG_ID_SYS_STATUS, 2)):
            c.interval(msg_id, hz)
        assert c.command(MAV.MAV_CMD_DO_AUX_FUNCTION, 85, 2).result == MAV.MAV_RESULT_ACCEPTED   # generator: run
        c.wait(lambda m: m.get_type() == "SYS_STATUS"
               and m.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK, 120.0, "the pre-arm checks")
        assert c.set_mode("GUIDED") == MAV.MAV_RESULT_ACCEPTED
        t0 = c.sim_s
        while c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != MAV.MAV_RESULT_ACCEPTED:
            assert c.sim_s - t0 < 60.0, f"would not arm: {c.texts[-5:]}"
            c.sleep(2.0)
        assert c.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0).result == MAV.MAV_RESULT_ACCEPTED
        c.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > 9500, 30.0, "the climb")
        c.sleep(5.0)
        t_hover = sim.plant.t
        c.sleep(5.0)
        t_leg = sim.plant.t
        _velocity_leg(c, 3.0, 8.0)
        t_leg_end = sim.plant.t
        c.set_mode("LAND")
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
               and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, 60.0, "touchdown and disarm")
        assert any("is using GPS" in t for t in c.texts), c.texts
        rtf = sim.plant.real_time_factor()
    finally:
        c.close()
        log = sim.stop()
    truth = np.genfromtxt(sim.truth_path, delimiter=",", names=True)
    t = truth["time_s"]
    hover = (t > t_hover) & (t < t_hover + 5.0)
    assert np.all(np.abs(-truth["z_m"][hover] - 10.0) < HOVER_TOL_M), truth["z_m"][hover]
    cruise = (t > t_leg + 4.0) & (t < t_leg_end)          # after the acceleration
    assert np.all(np.abs(truth["vx_m_s"][cruise] - 3.0) < VELOCITY_TOL_M_S), truth["vx_m_s"][cruise]
    assert truth["z_m"][-1] == 0.0 and truth["x_m"][-1] > 15.0    # landed after the leg north
    # ArduPilot's own log: its flight battery is the plant's
    m = mavutil.mavlink_connection(str(log))
    bat, loeg, efi = [], [], 0
    while (x := m.recv_match(type=["BAT", "LOEG", "EFI"])) is not None:
        if x.get_type() == "BAT" and x.Inst == 0:
            bat.append((x.TimeUS * 1e-6, x.Volt, x.Curr))
        elif x.get_type() == "LOEG":
            loeg.append(x)
        elif x.get_type() == "EFI":
            efi += 1
    bat = np.array(bat)
    assert efi > 50
    air = [x for x in loeg if t_hover < x.TimeUS * 1e-6 < t_leg_end]
    assert len(air) > 50
    tl = np.array([x.TimeUS * 1e-6 for x in air])
    for field, (col, tol) in LOEG_TOL.items():
        d = np.array([getattr(x, field) for x in air]) - np.interp(tl, t, truth[col])
        assert np.median(np.abs(d)) < tol, (field, np.median(np.abs(d)))
    flying = (bat[:, 0] > t_hover) & (bat[:, 0] < t_leg_end)
    assert flying.sum() > 100
    v_truth = np.interp(bat[flying, 0], t, truth["batt_voltage_v"])
    assert np.max(np.abs(bat[flying, 1] - v_truth)) < BAT_TOL_V
    i_truth = np.interp(bat[flying, 0], t, truth["batt_current_a"])
    assert np.median(np.abs(bat[flying, 2] - i_truth)) < 0.5
    print(f"real-time factor {rtf:.1f}x; hover z {-truth['z_m'][hover].mean():.3f} m; "
          f"BAT-plant max {np.max(np.abs(bat[flying, 1] - v_truth)):.4f} V")
