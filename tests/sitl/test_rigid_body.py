"""sitl.model.rigid: the rigid hexa-X body ArduCopter flies through the JSON backend.

Its translational acceleration under the attitude and thrust it flies equals the point-mass plant's (the same
force, drag, wind and mass); hover PWM balances the weight; roll, pitch and yaw steps of ArduPilot's hexa-X mixer
turn the body the way ArduPilot expects."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.model import params
from sitl.model.constants import GRAVITY_M_S2
from sitl.model.rigid import (HEXA_X, RigidBody, RigidParams, pwm_for_thrust_fraction, quat_from_euler,
                              rotation_matrix, thrust_fraction, throttle_from_pwm, translational_accel_ned,
                              euler_from_quat, torque_per_thrust_m)
from sitl.plant import Command, Plant

AP = params.default().airframe
RP = RigidParams()


@pytest.mark.parametrize("cmd_acc, vel, wind", [
    ((1.2, -0.7, -0.4), (3.0, -1.5, 0.4), (2.0, 1.0, 0.0)),
    ((-2.5, 3.0, 0.6), (-7.2, 5.1, -1.0), (-1.0, 3.5, 0.3)),      # the drag blend and quadratic ranges
    ((0.1, 0.0, -1.0), (12.0, 0.5, 0.0), (0.0, 0.0, 0.0)),
])
def test_translational_acceleration_equals_the_point_mass_plant(cmd_acc, vel, wind):
    """One 0.01-s plant sub-step in the air at a known velocity and (mean, non-turbulent) wind: the rigid body's
    acceleration at the plant's attitude, thrust and mass is the plant's, to float precision (1e-12 m/s²: the
    two differ only in rounding, quaternion vs. Euler trigonometry)."""
    p = params.default()
    plant = Plant(p, wind=params.WindParams(mean_ned_m_s=wind))
    plant.on_ground, plant.pd = False, -20.0
    plant.vn, plant.ve, plant.vd = vel
    plant.yaw = 0.6
    m0 = plant.mass_kg
    s = plant.step(Command(np.array(cmd_acc), yaw_rad=0.9), 0.01)
    assert not s.on_ground and np.allclose(s.wind_ned_m_s, wind)
    r = rotation_matrix(quat_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad))
    va = np.array(vel) - np.array(wind)
    acc, _ = translational_accel_ned(r, s.thrust_n, va, m0, p.airframe)
    assert np.max(np.abs(np.array(acc) - s.accel_ned_m_s2)) < 1e-12
    assert np.linalg.norm(s.accel_ned_m_s2) > 0.1      # a real acceleration was compared

    # and the RigidBody's own step uses that equation: the same attitude and total thrust give the same accel
    body = RigidBody(p.airframe)
    body.on_ground = False
    body.pos = [0.0, 0.0, -20.0]
    body.vel = list(vel)
    body.q = quat_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad)
    frac = s.thrust_n / p.airframe.max_thrust_n
    pwm = [pwm_for_thrust_fraction(frac, RP)] * 6
    body.motor_thrust = [s.thrust_n / 6.0] * 6                     # settled motors: the lag holds them
    body.step(pwm, 1e-4, m0, wind)
    assert body.thrust_n == pytest.approx(s.thrust_n, rel=1e-9)
    assert np.max(np.abs(np.array(body.accel_ned) - s.accel_ned_m_s2)) < 1e-6   # thrust through the PWM curve


def test_thrust_curve_inverts_ardupilots():
    for f in (0.0, 0.05, 0.3, 0.5, 0.9, 1.0):
        pwm = pwm_for_thrust_fraction(f, RP)
        assert thrust_fraction(throttle_from_pwm(pwm, RP), RP) == pytest.approx(f, abs=1e-12)
    assert thrust_fraction(throttle_from_pwm(1000.0 + 1000.0 * RP.spin_min * 0.9, RP), RP) == 0.0
    assert thrust_fraction(throttle_from_pwm(2000.0, RP), RP) == 1.0


def test_hover_pwm_balances_weight():
    """All six motors at the PWM of thrust fraction m g / T_max: after the motor lag (1 s ≫ 0.08 s) the body
    hangs still (vertical acceleration < 1e-6 m/s²) and the accelerometer reads −g along body z."""
    m = 18.0
    body = RigidBody(AP)
    body.on_ground = False
    body.pos = [0.0, 0.0, -10.0]
    body.motor_thrust = [m * GRAVITY_M_S2 / 6.0] * 6
    pwm = [pwm_for_thrust_fraction(m * GRAVITY_M_S2 / AP.max_thrust_n, RP)] * 6
    for _ in range(400):
        body.step(pwm, 0.0025, m)
    assert abs(body.accel_ned[2]) < 1e-6 and abs(body.vel[2]) < 1e-6
    assert body.specific_force_body == pytest.approx((0.0, 0.0, -GRAVITY_M_S2), abs=1e-6)
    assert max(abs(w) for w in body.gyro_body) < 1e-9
    assert 1000.0 < body.electrical_power_w < 2500.0               # CAM §3.2: ~1.8 kW hover


def _mixer_step(axis: str, amount: float = 0.03):
    """ArduPilot's hexa-X mix of a positive roll, pitch or yaw demand on top of hover (AP_MotorsMatrix factors:
    roll cos(θ + 90°), pitch cos θ, yaw the spin factor), 0.3 s from hover; returns the body rates."""
    m = 18.0
    hover = m * GRAVITY_M_S2 / AP.max_thrust_n
    body = RigidBody(AP)
    body.on_ground, body.pos = False, [0.0, 0.0, -10.0]
    body.motor_thrust = [m * GRAVITY_M_S2 / 6.0] * 6
    pwm = []
    for angle, yaw_factor in HEXA_X:
        f = {"roll": math.cos(math.radians(angle + 90.0)), "pitch": math.cos(math.radians(angle)),
             "yaw": yaw_factor}[axis]
        pwm.append(pwm_for_thrust_fraction(hover + amount * f, RP))
    for _ in range(120):
        body.step(pwm, 0.0025, m)
    return body.gyro_body, body.euler


@pytest.mark.parametrize("axis, k", [("roll", 0), ("pitch", 1), ("yaw", 2)])
def test_attitude_steps_turn_the_way_ardupilot_expects(axis, k):
    rates, euler = _mixer_step(axis)
    assert rates[k] > 0.01                  # rad/s, the demanded axis, positive (yaw: 0.017, roll/pitch: ~0.5)
    assert euler[k] > 0.0
    others = [abs(rates[j]) for j in range(3) if j != k]
    assert max(others) < 0.02 * rates[k]                           # and not the other two (symmetric frame)


def test_reaction_torque_per_thrust_from_momentum_theory():
    # 18 kg: 29.4 N per rotor, 249 W shaft (P_id/FM), Ω = 140 m/s / 0.356 m = 394 rad/s: k_Q = 0.0215 m
    assert torque_per_thrust_m(AP, 18.0) == pytest.approx(0.0215, abs=0.0005)


def test_ground_contact_stands_level_and_reads_the_ground_reaction():
    body = RigidBody(AP, yaw_rad=0.5)
    pwm = [pwm_for_thrust_fraction(0.2, RP)] * 6                    # spinning, thrust below the weight
    for _ in range(200):
        body.step(pwm, 0.0025, 18.0)
    assert body.on_ground and body.pos == [0.0, 0.0, 0.0]
    assert body.specific_force_body == pytest.approx((0.0, 0.0, -GRAVITY_M_S2), abs=1e-9)
    assert euler_from_quat(body.q)[2] == pytest.approx(0.5, abs=1e-12)
    pwm = [pwm_for_thrust_fraction(0.8, RP)] * 6
    for _ in range(200):
        body.step(pwm, 0.0025, 18.0)
    assert not body.on_ground and body.pos[2] < -0.2 and body.vel[2] < -0.5
