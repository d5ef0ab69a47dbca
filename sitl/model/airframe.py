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
