"""Rotor power from momentum theory (CONTROL_AND_MODEL §3.2).

Scalar float functions (the plant's inner loop calls them every 10 ms); they also accept NumPy arrays where noted
(the planner evaluates a piece of path at every speed of its grid at once).
"""

from __future__ import annotations

import numpy as np

from sitl.model.params import AirframeParams


def hover_ideal_power_w(thrust_n, p: AirframeParams):
    """Ideal induced hover power P_id = T^1.5 / sqrt(2 ρ n A1), W (momentum theory, CAM §3.2). Arrays OK."""
    return thrust_n ** 1.5 / (2.0 * p.air_density_kg_m3 * p.rotor_area_total_m2) ** 0.5


def hover_induced_velocity_m_s(thrust_n, p: AirframeParams):
    """v_h = sqrt(T / (2 ρ n A1)), m/s. Arrays OK."""
    return (thrust_n / (2.0 * p.air_density_kg_m3 * p.rotor_area_total_m2)) ** 0.5


def induced_velocity_m_s(v_h_m_s, airspeed_m_s):
    """Forward-flight induced velocity from v_i⁴ + V² v_i² = v_h⁴ (Glauert, level flight, small disk angle):
    v_i² = (−V² + sqrt(V⁴ + 4 v_h⁴)) / 2 (CAM §3.2). Written in the cancellation-free form 2v_h⁴/(V² + sqrt(...)).
    Arrays OK."""
    v2 = airspeed_m_s * airspeed_m_s
    vh4 = v_h_m_s ** 4
    den = v2 + (v2 * v2 + 4.0 * vh4) ** 0.5
    if isinstance(den, np.ndarray):
        den = np.where(den > 0.0, den, np.inf)           # no thrust in still air: v_i = 0
    elif not den > 0.0:
        return 0.0 * v_h_m_s
    return (2.0 * vh4 / den) ** 0.5


def shaft_power_w(thrust_n: float, airspeed_m_s: float, thrust_work_w: float, p: AirframeParams) -> float:
    """Rotor shaft power, W (CAM §3.2):
    ``P = κ T v_i + P_pr0 (1 + 4.65 μ²) + T⃗·v⃗_a``, ``P_pr0 = P_id,hover (1/FM − κ)`` so that hover gives P_id/FM,
    floored at ``shaft_power_floor_frac`` × hover (LIMITS: braking and descent do not regenerate).

    Parameters
    ----------
    thrust_n : total rotor thrust magnitude, N.
    airspeed_m_s : horizontal air-relative speed, m/s (the Glauert inflow; vertical motion enters via thrust_work_w).
    thrust_work_w : T⃗·v⃗_a, the power the thrust vector delivers to the airframe, W (drag, climb and acceleration work;
        = D·V in steady level flight).

    Arrays OK (one value per element).
    """
    many = isinstance(thrust_n, np.ndarray)
    if not many and thrust_n <= 0.0:
        return 0.0
    given = thrust_n
    if many:
        thrust_n = np.maximum(thrust_n, 0.0)             # no thrust, no power (masked below)
    p_id = hover_ideal_power_w(thrust_n, p)
    v_h = hover_induced_velocity_m_s(thrust_n, p)
    v_i = induced_velocity_m_s(v_h, airspeed_m_s)
    mu = airspeed_m_s / p.tip_speed_m_s
    p_pr0 = p_id * (1.0 / p.figure_of_merit - p.induced_kappa)
    shaft = p.induced_kappa * thrust_n * v_i + p_pr0 * (1.0 + 4.65 * mu * mu) + thrust_work_w
    floor = p.shaft_power_floor_frac * p_id / p.figure_of_merit
    if many:
        return np.where(given > 0.0, np.maximum(shaft, floor), 0.0)
    return shaft if shaft > floor else floor


def electrical_power_w(shaft_w: float, p: AirframeParams) -> float:
    """Bus (ESC input) power P_elec = P_shaft / η_mot+ESC + P_aux, W (CAM §3.2). Arrays OK."""
    return shaft_w / p.eta_motor_esc + p.avionics_power_w


def hover_electrical_power_w(mass_kg, p: AirframeParams, g_m_s2: float | None = None):
    """Hover bus power at a mass: P_id(m g)/FM/η + P_aux, W (CAM §3.2: 18 kg → 1.82 kW). Arrays OK."""
    from sitl.model.constants import GRAVITY_M_S2
    g = GRAVITY_M_S2 if g_m_s2 is None else g_m_s2
    return hover_ideal_power_w(mass_kg * g, p) / p.figure_of_merit / p.eta_motor_esc + p.avionics_power_w


def level_flight_electrical_power_w(mass_kg: float, airspeed_m_s: float, p: AirframeParams) -> float:
    """Steady level flight along body x at an airspeed (drag from airframe.drag_axis_n), W: a convenience for
    checks against LIMITS ("1.56 / 1.42 / 1.38 / 1.63 kW at 6 / 8 / 10 / 15 m/s")."""
    from sitl.model.airframe import drag_axis_n
    from sitl.model.constants import GRAVITY_M_S2
    drag = drag_axis_n(airspeed_m_s, p.drag_b_x_n_s_m, p.drag_cda_x_m2, p.air_density_kg_m3,
                       p.drag_blend_lo_m_s, p.drag_blend_hi_m_s)
    weight = mass_kg * GRAVITY_M_S2
    thrust = (weight * weight + drag * drag) ** 0.5
    return electrical_power_w(shaft_power_w(thrust, airspeed_m_s, drag * airspeed_m_s, p), p)


def load_power_w(mass_kg: float, vel_air_ned_m_s, accel_ned_m_s2, p: AirframeParams,
                 g_m_s2: float | None = None) -> float:
    """Electrical load of the rotors and avionics from the motion, W: CAM §2.4
    ``P_dem = P_ind+prof(m, v_a)/η_m + F·v_a/η_m + P_aux`` with the rotor power of CAM §3.2 (:func:`shaft_power_w`).

    The thrust vector is the one that makes the motion: ``T⃗ = m (a⃗ − g e_down) + D⃗(v⃗_a)`` with the airframe's drag
    (:func:`sitl.model.airframe.drag_axis_n` along NED x and y, ``drag_b_z_n_s_m`` vertically), as ``sitl.plant``
    integrates it (the plant takes the horizontal drag in the heading frame; with b_x = b_y the two agree). So a
    speed, a climb rate and an acceleration give the bus power the plant draws for them (crank power not included).

    Parameters
    ----------
    mass_kg : vehicle mass, kg.
    vel_air_ned_m_s : air-relative velocity (north, east, down), m/s; each component a float or an array (one
        value per sample, the result then an array).
    accel_ned_m_s2 : acceleration (north, east, down), m/s², the same way.
    """
    from sitl.model.airframe import drag_axis_n
    from sitl.model.constants import GRAVITY_M_S2
    g = GRAVITY_M_S2 if g_m_s2 is None else g_m_s2
    if isinstance(vel_air_ned_m_s[0], np.ndarray) and vel_air_ned_m_s[0].ndim > 0:     # components as arrays
        vn, ve, vd = (np.asarray(v, float) for v in vel_air_ned_m_s)
        an, ae, ad = (np.asarray(v, float) for v in accel_ned_m_s2)
    else:
        vn, ve, vd = (float(v) for v in vel_air_ned_m_s)
        an, ae, ad = (float(v) for v in accel_ned_m_s2)
    lo, hi, rho = p.drag_blend_lo_m_s, p.drag_blend_hi_m_s, p.air_density_kg_m3
    tn = mass_kg * an + drag_axis_n(vn, p.drag_b_x_n_s_m, p.drag_cda_x_m2, rho, lo, hi)
    te = mass_kg * ae + drag_axis_n(ve, p.drag_b_y_n_s_m, p.drag_cda_y_m2, rho, lo, hi)
    td = mass_kg * (ad - g) + p.drag_b_z_n_s_m * vd
    thrust = (tn * tn + te * te + td * td) ** 0.5
    work = tn * vn + te * ve + td * vd
    return electrical_power_w(shaft_power_w(thrust, (vn * vn + ve * ve) ** 0.5, work, p), p)
