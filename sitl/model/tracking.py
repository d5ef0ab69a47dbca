"""The vehicle's motion when a position cascade flies a reference: the translational half of the plant, no powertrain.

What a load forecast along a reference needs is the motion the vehicle really makes: a position cascade lags a
step of the reference velocity, catches up the lag by flying faster than the reference, and overshoots at the
end of a ramp, and the drag it has no feed-forward for makes it fall behind while it accelerates. The rotor power
of that motion (:func:`sitl.model.rotor.load_power_w`) is what the flight draws; the power of the reference's own
motion misses it (measured on companion plan's M3: −1.9 % of the load energy, on M1 −0.7 %).

:func:`follow_reference` integrates the plant's translational equations (CAM §3.1, as :class:`sitl.plant.Plant`
steps them): the commanded acceleration is a specific force within the airframe's tilt limit, the roll and pitch
it needs follow it with the first-order attitude response (``attitude_time_constant_s``), the yaw its command with
``yaw_time_constant_s``, the thrust holds the commanded vertical (within ``max_thrust_n``), and the acceleration is
:func:`sitl.model.rigid.translational_accel_ned` (thrust along body −z, the drag in the heading frame, gravity).
The controller is the caller's (``control``: the autopilot's cascade), so this module needs no autopilot.
A test holds it to the plant's trajectory (tests/sitl/test_tracking.py).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from sitl.model.constants import GRAVITY_M_S2
from sitl.model.params import AirframeParams
from sitl.model.rigid import translational_accel_ned

__all__ = ["follow_reference"]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def follow_reference(control: Callable, n_steps: int, dt_s: float, ap: AirframeParams, mass_kg: float,
                     wind_ned_m_s=(0.0, 0.0, 0.0), substep_s: float = 0.025):
    """Fly ``n_steps`` control periods of ``dt_s`` from rest on the ground at the origin, heading north.

    ``control(t_s, pos_ned, vel_ned) -> (accel_ned_cmd, yaw_cmd_rad)`` is called once per period (gravity excluded
    from the acceleration, as :class:`sitl.plant.Command`); the command is held over the period's substeps of
    ``substep_s`` (the attitude and yaw responses are exact exponentials for a held target). ``mass_kg`` is held
    constant (the cascade commands specific force: the mass only scales the drag's deceleration). ``wind_ned_m_s``:
    the steady wind the drag sees.

    Returns ``(vel (n, 3) m/s, accel (n, 3) m/s², yaw (n,) rad)``, NED, each at the end of its period: the motion the
    load of the period is evaluated on."""
    n_sub = max(1, int(math.ceil(dt_s / substep_s - 1e-9)))
    h = dt_s / n_sub
    g = GRAVITY_M_S2
    k_att = 1.0 - math.exp(-h / ap.attitude_time_constant_s)
    k_yaw = 1.0 - math.exp(-h / ap.yaw_time_constant_s)
    tan_max = math.tan(ap.max_tilt_rad)
    wn, we, wd = (float(x) for x in wind_ned_m_s)
    pos = np.zeros(3)
    vel = np.zeros(3)
    roll = pitch = yaw = 0.0
    on_ground = True
    vel_out = np.zeros((n_steps, 3))
    acc_out = np.zeros((n_steps, 3))
    yaw_out = np.zeros(n_steps)
    acc = (0.0, 0.0, 0.0)
    for k in range(n_steps):
        a_c, yaw_c = control(k * dt_s, pos, vel)
        ax_c, ay_c, az_c = (float(v) for v in a_c)
        # the specific thrust the command needs, its horizontal part within the tilt limit (as the plant)
        fz = az_c - g
        fx, fy = ax_c, ay_c
        idle = fz > -1e-6
        if idle:
            fz = fx = fy = 0.0
        else:
            fh = math.hypot(fx, fy)
            fh_max = -fz * tan_max
            if fh > fh_max:
                fx, fy = fx * fh_max / fh, fy * fh_max / fh
        cy0, sy0 = math.cos(yaw), math.sin(yaw)
        f_fwd, f_rgt = cy0 * fx + sy0 * fy, -sy0 * fx + cy0 * fy
        pitch_d = 0.0 if idle else math.atan2(-f_fwd, -fz)
        roll_d = 0.0 if idle else math.atan2(f_rgt * math.cos(pitch_d), -fz)
        pn, pe, pd = (float(v) for v in pos)
        vn, ve, vd = (float(v) for v in vel)
        for _ in range(n_sub):
            roll += k_att * (roll_d - roll)
            pitch += k_att * (pitch_d - pitch)
            yaw = _wrap(yaw + k_yaw * _wrap(float(yaw_c) - yaw))
            cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
            cy, sy = math.cos(yaw), math.sin(yaw)
            thrust = 0.0 if idle else min(mass_kg * (-fz) / (cr * cp), ap.max_thrust_n)
            r = ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),          # R_ZYX, body to NED
                 (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
                 (-sp, cp * sr, cp * cr))
            acc, f_t = translational_accel_ned(r, thrust, (vn - wn, ve - we, vd - wd), mass_kg, ap)
            if on_ground:
                if -f_t[2] > mass_kg * g:
                    on_ground = False
                else:
                    acc = (0.0, 0.0, 0.0)
                    vn = ve = vd = 0.0
            if not on_ground:
                vn += acc[0] * h
                ve += acc[1] * h
                vd += acc[2] * h
                pn += vn * h
                pe += ve * h
                pd += vd * h
                if pd > 0.0 and vd >= 0.0:                      # touchdown
                    pd, vn, ve, vd = 0.0, 0.0, 0.0, 0.0
                    on_ground = True
                    acc = (0.0, 0.0, 0.0)
        pos = np.array([pn, pe, pd])
        vel = np.array([vn, ve, vd])
        vel_out[k] = vel
        acc_out[k] = acc
        yaw_out[k] = yaw
    return vel_out, acc_out, yaw_out
