"""The vehicle's motion when a position cascade flies a reference: the translational half of the plant, no powertrain.

What a load forecast along a reference needs is the motion the vehicle really makes: a position cascade lags a
step of the reference velocity, catches up the lag by flying faster than the reference, and overshoots at the
end of a ramp, and the drag it has no feed-forward for makes it fall behind while it accelerates. The rotor power
of that motion (:func:`sitl.model.rotor.load_power_w`) is what the flight draws; the power of the reference's own
motion misses it (measured on companion plan's M3: −1.9 % of the load energy, on M1 −0.7 %).

:func:`substeps` is the plant's translational step (CAM §3.1): :class:`sitl.plant.Plant` calls it with its
powertrain, which turns each substep's rotor power into fuel burnt and so into mass. The commanded acceleration is
a specific force within the airframe's tilt limit (:func:`attitude_command`), the roll and pitch it needs follow it
with the first-order attitude response (``attitude_time_constant_s``), the yaw its command with
``yaw_time_constant_s``, the thrust holds the commanded vertical (within ``max_thrust_n``) along body −z, the drag
acts in the heading frame (the same acceleration as :func:`sitl.model.rigid.translational_accel_ned`, which
tests/sitl/test_rigid_body.py holds to it). :func:`follow_reference` flies it with a constant mass in a steady wind,
or with the caller's power sink in a stepped wind (the plant's own gusts); the controller is the caller's
(``control``: the autopilot's cascade), so this module needs no autopilot. Tests hold it to the plant's trajectory
and, in gusts, to the plant's load (tests/sitl/test_tracking.py).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from sitl.model.constants import GRAVITY_M_S2
from sitl.model.airframe import drag_axis_n
from sitl.model.params import AirframeParams
from sitl.model.rotor import shaft_power_w

__all__ = ["Motion", "attitude_command", "substeps", "follow_reference"]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Motion(NamedTuple):
    """The translational state the substeps carry (NED, m, m/s, rad) and the last substep's outputs."""

    pn: float
    pe: float
    pd: float
    vn: float
    ve: float
    vd: float
    roll: float
    pitch: float
    yaw: float
    on_ground: bool
    an: float = 0.0        # acceleration of the last substep, m/s²
    ae: float = 0.0
    ad: float = 0.0
    thrust: float = 0.0    # N


def attitude_command(accel_ned_cmd, yaw_rad: float, tan_max_tilt: float) -> tuple[float, bool, float, float]:
    """The specific thrust a commanded acceleration needs (gravity excluded from the command) and the attitude that
    points it (CAM §3.1): ``(f_z, idle, roll_d, pitch_d)``. The horizontal part is cut to the tilt limit, the vertical
    kept; ``idle``: the command asks for no thrust (free fall), the rotors idle level."""
    ax_c, ay_c, az_c = (float(v) for v in accel_ned_cmd)
    fz = az_c - GRAVITY_M_S2                        # specific thrust needed, down component (< 0 = up)
    if fz > -1e-6:
        return 0.0, True, 0.0, 0.0
    fx, fy = ax_c, ay_c
    fh = math.hypot(fx, fy)
    fh_max = -fz * tan_max_tilt
    if fh > fh_max:                                 # tilt limit: keep the vertical, cut the horizontal
        fx, fy = fx * fh_max / fh, fy * fh_max / fh
    cy0, sy0 = math.cos(yaw_rad), math.sin(yaw_rad)
    f_fwd, f_rgt = cy0 * fx + sy0 * fy, -sy0 * fx + cy0 * fy
    pitch_d = math.atan2(-f_fwd, -fz)
    return fz, False, math.atan2(f_rgt * math.cos(pitch_d), -fz), pitch_d


def substeps(s: Motion, fz: float, idle: bool, roll_d: float, pitch_d: float, yaw_c: float, n: int, h: float,
             ap: AirframeParams, wind_ned_m_s, mass_kg: float, power=None) -> Motion:
    """``n`` substeps of ``h`` seconds holding one attitude command (CAM §3.1, the plant's translational equations):
    the roll and pitch follow ``roll_d``/``pitch_d`` with the first-order response ``attitude_time_constant_s``, the
    yaw follows ``yaw_c`` with ``yaw_time_constant_s``, the thrust holds the commanded vertical ``f_z`` (within
    ``max_thrust_n``), along body −z; the drag acts in the heading frame (sitl.model.airframe.drag_axis_n, as
    sitl.model.rigid.translational_accel_ned), gravity; ground contact until the thrust lifts the vehicle, touchdown
    when it comes down. Semi-implicit Euler.

    ``power``: None holds ``mass_kg``; else a generator-like object whose ``send(electrical_w)`` takes each
    substep's rotor power (sitl.model.rotor.shaft_power_w over ``eta_motor_esc``, plus the avionics) and returns the
    mass for the next substep (sitl.plant: the powertrain's fuel burn)."""
    g = GRAVITY_M_S2
    k_att = 1.0 - math.exp(-h / ap.attitude_time_constant_s)
    k_yaw = 1.0 - math.exp(-h / ap.yaw_time_constant_s)
    bx, by, bz = ap.drag_b_x_n_s_m, ap.drag_b_y_n_s_m, ap.drag_b_z_n_s_m
    cdx, cdy, rho = ap.drag_cda_x_m2, ap.drag_cda_y_m2, ap.air_density_kg_m3
    vlo, vhi = ap.drag_blend_lo_m_s, ap.drag_blend_hi_m_s
    t_max = ap.max_thrust_n
    wn, we, wd = (float(v) for v in wind_ned_m_s)
    pn, pe, pd, vn, ve, vd, roll, pitch, yaw, on_ground = s[:10]
    an = ae = adn = 0.0
    thrust = 0.0
    m = mass_kg
    for _ in range(n):
        roll += k_att * (roll_d - roll)
        pitch += k_att * (pitch_d - pitch)
        yaw = _wrap(yaw + k_yaw * _wrap(yaw_c - yaw))
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        tilt_c = cr * cp
        thrust = 0.0 if idle else m * (-fz) / tilt_c              # hold the commanded vertical
        if thrust > t_max:
            thrust = t_max
        # body z in NED (third column of R_ZYX), thrust along −z: as airframe.horizontal_force_from_attitude
        zx = cy * sp * cr + sy * sr
        zy = sy * sp * cr - cy * sr
        ftn, fte, ftd = -thrust * zx, -thrust * zy, -thrust * tilt_c
        van, vae, vad = vn - wn, ve - we, vd - wd
        vf, vr = cy * van + sy * vae, -sy * van + cy * vae           # drag acts in the heading frame
        dfw = drag_axis_n(vf, bx, cdx, rho, vlo, vhi)
        drt = drag_axis_n(vr, by, cdy, rho, vlo, vhi)
        an = (ftn - (cy * dfw - sy * drt)) / m
        ae = (fte - (sy * dfw + cy * drt)) / m
        adn = (ftd - bz * vad) / m + g
        if on_ground:
            if -ftd > m * g:
                on_ground = False
            else:
                an = ae = adn = 0.0
                vn = ve = vd = 0.0
        if not on_ground:
            vn += an * h
            ve += ae * h
            vd += adn * h
            pn += vn * h
            pe += ve * h
            pd += vd * h
            if pd > 0.0 and vd >= 0.0:                                # touchdown
                pd = 0.0
                vn = ve = vd = 0.0
                on_ground = True
        if power is not None:
            # rotor power at the current mass and air-relative velocity (CAM §3.2)
            work = ftn * van + fte * vae + ftd * vad
            shaft = shaft_power_w(thrust, math.sqrt(van * van + vae * vae), work, ap) if thrust > 0.0 else 0.0
            m = power.send(shaft / ap.eta_motor_esc + ap.avionics_power_w)
    return Motion(pn, pe, pd, vn, ve, vd, roll, pitch, yaw, on_ground, an, ae, adn, thrust)


def follow_reference(control: Callable, n_steps: int, dt_s: float, ap: AirframeParams, mass_kg: float,
                     wind_ned_m_s=(0.0, 0.0, 0.0), substep_s: float = 0.025, wind=None, power=None):
    """Fly ``n_steps`` control periods of ``dt_s`` from rest on the ground at the origin, heading north.

    ``control(t_s, pos_ned, vel_ned) -> (accel_ned_cmd, yaw_cmd_rad)`` is called once per period (gravity excluded
    from the acceleration, as :class:`sitl.plant.Command`); the command is held over the period's substeps of
    ``substep_s`` (the attitude and yaw responses are exact exponentials for a held target). ``mass_kg`` is held
    constant (the cascade commands specific force: the mass only scales the drag's deceleration). ``wind_ned_m_s``:
    the steady wind the drag sees.

    ``wind``: a stepped wind instead (:class:`sitl.model.wind.DrydenWind`'s ``step(dt_s, airspeed_m_s, altitude_m)``),
    stepped once per period before its substeps with the airspeed against the last period's wind and the altitude,
    as :meth:`sitl.plant.Plant.step` does: with the plant's generator and seed the gusts are the plant's own.
    ``power``: passed to :func:`substeps` (each substep's rotor power in, the mass out); each period starts with its
    ``mass_kg`` attribute (the mass after the last substep, or as the caller changed it: a payload drop).

    Returns ``(vel (n, 3) m/s, accel (n, 3) m/s², yaw (n,) rad)``, NED, each at the end of its period: the motion the
    load of the period is evaluated on."""
    n_sub = max(1, int(math.ceil(dt_s / substep_s - 1e-9)))
    h = dt_s / n_sub
    tan_max = math.tan(ap.max_tilt_rad)
    s = Motion(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True)
    vel_out = np.zeros((n_steps, 3))
    acc_out = np.zeros((n_steps, 3))
    yaw_out = np.zeros(n_steps)
    w = tuple(float(v) for v in (wind.mean if wind is not None else wind_ned_m_s))
    for k in range(n_steps):
        a_c, yaw_c = control(k * dt_s, np.array(s[0:3]), np.array(s[3:6]))
        if wind is not None:
            airspeed = math.sqrt((s.vn - w[0]) ** 2 + (s.ve - w[1]) ** 2 + (s.vd - w[2]) ** 2)
            w = tuple(float(v) for v in wind.step(dt_s, airspeed, -s.pd))
        fz, idle, roll_d, pitch_d = attitude_command(a_c, s.yaw, tan_max)
        s = substeps(s, fz, idle, roll_d, pitch_d, float(yaw_c), n_sub, h, ap, w,
                     mass_kg if power is None else power.mass_kg, power)
        vel_out[k] = s[3:6]
        acc_out[k] = (s.an, s.ae, s.ad)
        yaw_out[k] = s.yaw
    return vel_out, acc_out, yaw_out
