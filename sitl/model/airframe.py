"""Translational airframe relations.

For now: the horizontal force input of the thesis model (eq. 2.26-2.27, ``m v̇ = F − b v``) reconstructed from a
logged attitude when a log carries no thrust or force channel. The rotor thrust of a multirotor points along body −z;
its vertical part carries the weight plus the vertical acceleration, so

    T = m (g − a_d) / (cos φ cos θ),      F_ned = R(φ, θ, ψ) · [0, 0, −T]

with ``a_d`` the down acceleration (NED) and R the body-to-NED rotation (ZYX Euler). Only the horizontal components
are returned by :func:`horizontal_force_from_attitude`; they scale with the mass given, which is why a log with no
known mass cannot identify the mass (logtools identify says so).
"""

from __future__ import annotations

import numpy as np

from sitl.model.constants import GRAVITY_M_S2


def horizontal_force_from_attitude(mass_kg, roll_rad, pitch_rad, yaw_rad, accel_down_m_s2=0.0):
    """Horizontal thrust force in NED from attitude, for a thrust that holds the vertical motion.

    Parameters
    ----------
    mass_kg : float or array_like
        Vehicle mass, kg.
    roll_rad, pitch_rad, yaw_rad : array_like
        ZYX Euler angles of the body frame (FRD) relative to NED, rad.
    accel_down_m_s2 : array_like, optional
        Down acceleration (NED z, positive down), m/s^2; 0 for level flight.

    Returns
    -------
    fx_n, fy_n : ndarray
        North and east force, N. NaN where the tilt is 90° or more (no vertical thrust component).
    """
    phi = np.asarray(roll_rad, float)
    theta = np.asarray(pitch_rad, float)
    psi = np.asarray(yaw_rad, float)
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    tilt_cos = cphi * cth
    with np.errstate(divide="ignore", invalid="ignore"):
        thrust = np.where(tilt_cos > 1e-3, np.asarray(mass_kg, float) * (GRAVITY_M_S2 - accel_down_m_s2) / tilt_cos,
                          np.nan)
    # Third column of R_ZYX(psi, theta, phi): the body z axis expressed in NED.
    zx = cpsi * sth * cphi + spsi * sphi
    zy = spsi * sth * cphi - cpsi * sphi
    return -thrust * zx, -thrust * zy


# ------------------------------------------------------------------------------------------------------- drag
# Scalar (float) functions: the plant calls them 10^5 times per mission, where math on floats beats numpy.

def smoothstep(u):
    """3u² − 2u³ on [0, 1], clamped outside. Arrays OK (one value per element)."""
    if isinstance(u, np.ndarray):
        u = np.clip(u, 0.0, 1.0)
    elif u <= 0.0:
        return 0.0
    elif u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


def drag_axis_n(v_air_m_s: float, b_lin_n_s_m: float, cda_m2: float, rho_kg_m3: float,
                v_lo_m_s: float, v_hi_m_s: float) -> float:
    """Drag force along one axis, N, positive along the air-relative velocity (subtract it from the thrust).

    Linear ``b v`` below ``v_lo``, quadratic ``½ρ C_D A |v| v`` above ``v_hi``, smoothstep blend between
    (CONTROL_AND_MODEL §3.2, §2.4; the thesis's linear fit holds below ~6 m/s). Arrays of ``v_air_m_s`` OK.
    """
    speed = abs(v_air_m_s)
    s = smoothstep((speed - v_lo_m_s) / (v_hi_m_s - v_lo_m_s))
    lin = b_lin_n_s_m * v_air_m_s
    if not isinstance(s, np.ndarray) and s == 0.0:
        return lin
    quad = 0.5 * rho_kg_m3 * cda_m2 * speed * v_air_m_s
    return lin + s * (quad - lin)


def drag_axis_n_array(v_air_m_s, b_lin_n_s_m: float, cda_m2: float, rho_kg_m3: float,
                      v_lo_m_s: float, v_hi_m_s: float):
    """:func:`drag_axis_n` over an array of air-relative velocities (the same equation, numpy-vectorised for the
    controllers' preview horizons; a test holds the two equal)."""
    import numpy as np

    v = np.asarray(v_air_m_s, dtype=float)
    speed = np.abs(v)
    u = np.clip((speed - v_lo_m_s) / (v_hi_m_s - v_lo_m_s), 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)
    lin = b_lin_n_s_m * v
    return lin + s * (0.5 * rho_kg_m3 * cda_m2 * speed * v - lin)


def drag_axis_derivative(v_air_m_s: float, b_lin_n_s_m: float, cda_m2: float, rho_kg_m3: float,
                         v_lo_m_s: float, v_hi_m_s: float) -> float:
    """d(drag_axis_n)/dv, N·s/m (analytic, for the Jacobians)."""
    speed = abs(v_air_m_s)
    width = v_hi_m_s - v_lo_m_s
    u = (speed - v_lo_m_s) / width
    k = 0.5 * rho_kg_m3 * cda_m2
    if u <= 0.0:
        return b_lin_n_s_m
    if u >= 1.0:
        return 2.0 * k * speed
    s = u * u * (3.0 - 2.0 * u)
    ds_dspeed = 6.0 * u * (1.0 - u) / width
    # F = (1−s) b v + s k |v| v ;  d/dv s(|v|) = s'·sign(v), and sign(v)·(k|v|v − b v) = k v² − b|v|
    return (1.0 - s) * b_lin_n_s_m + s * 2.0 * k * speed + ds_dspeed * (k * v_air_m_s * v_air_m_s - b_lin_n_s_m * speed)
