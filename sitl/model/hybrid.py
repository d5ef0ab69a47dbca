"""The corrected flight + energy model (CONTROL_AND_MODEL §2.4): the one identification and the controllers use.

State ``x = [x, y, v_x, v_y, m_f, E_b]`` (state.HYBRID), input ``u = [F_x, F_y, P_b]`` (P_b > 0 = discharge):

    m = m_dry + m_f
    m v̇ = F − D(v − w)                              drag: linear → quadratic blend (airframe.drag_axis_n)
    −ṁ_f = θ0 + θ1 P_hov(m) + α F_x v_ax + β F_y v_ay − γ P_b + m_f / T_f
    Ė_b = −P_b / η_dis (P_b ≥ 0),  −η_chg P_b (P_b < 0)

with ``P_hov(m) = c_h m^1.5`` the hover electrical power without avionics (momentum theory, CAM §3.2), θ0 the
baseline consumption (engine friction, generator no-load loss, avionics; the intercept the thesis lacks), γ > 0 (a
discharging battery *reduces* fuel flow; CAM §2.3.4) and 1/T_f = 0 by default (mass coupling is carried by P_hov(m);
CAM §2.3.3). :func:`model_params` derives every coefficient from the plant parameters by linearising the plant's own
fuel map (sitl.model.powertrain) at hover, so a mismatch between plant and model is a parameter change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl.model.airframe import drag_axis_derivative, drag_axis_n
from sitl.model.params import HybridParams, default
from sitl.model.powertrain import steady_fuel_power_w
from sitl.model.rotor import hover_electrical_power_w

__all__ = ["HybridModelParams", "model_params", "f", "jacobians", "trim_hover", "hover_power_w"]


@dataclass(frozen=True)
class HybridModelParams:
    dry_mass_kg: float                  # everything but fuel (payload included)
    b_x_n_s_m: float
    b_y_n_s_m: float
    cda_x_m2: float
    cda_y_m2: float
    rho_kg_m3: float
    blend_lo_m_s: float
    blend_hi_m_s: float
    hover_coeff_w_kg15: float           # c_h: P_hov = c_h m^1.5 (electrical, without avionics)
    theta0_kg_s: float                  # baseline fuel flow
    theta1_kg_j: float                  # fuel per joule of hover electrical energy
    alpha_kg_j: float                   # fuel per joule of F_x v_x (mechanical)
    beta_kg_j: float
    gamma_kg_j: float                   # fuel saved per joule of battery discharge
    inv_t_f_1_s: float = 0.0            # thesis-style m_f/T_f term (0: CAM §2.3.3, mass coupling is in P_hov)
    eta_discharge: float = 1.0          # E_b bookkeeping at the battery terminal (ECM losses are the plant's)
    eta_charge: float = 1.0
    wind_x_m_s: float = 0.0             # mean wind (NED x, y) the drag sees: v_a = v − w
    wind_y_m_s: float = 0.0


def hover_power_w(mass_kg, p: HybridModelParams):
    """P_hov(m) = c_h m^1.5, W (momentum theory, CAM §3.2)."""
    return p.hover_coeff_w_kg15 * mass_kg ** 1.5


def model_params(hp: HybridParams | None = None, fuel_kg: float | None = None) -> HybridModelParams:
    """Coefficients of the corrected model derived from the plant at hover (fuel_kg default: full tank).

    θ1 = γ = dṁ_f/dP_g at hover (secant over ±100 W of the plant's steady fuel map), α = β = θ1/η_mot (F·v is
    mechanical: CAM §2.4 lists "θ1 ≈ α ≈ γ·η_m", but a watt of thrust work costs 1/η_m electrical watts, so it is
    α = γ/η_m), θ0 so that the model's hover burn equals the plant's exactly."""
    hp = default() if hp is None else hp
    a = hp.airframe
    fuel_kg = hp.fuel.tank_l * hp.fuel.density_kg_l if fuel_kg is None else fuel_kg
    mass = a.take_off_mass_kg + fuel_kg
    lhv = hp.fuel.lhv_j_kg
    p_hov_el = hover_electrical_power_w(mass, a) - a.avionics_power_w
    c_h = p_hov_el / mass ** 1.5
    p_bus = p_hov_el + a.avionics_power_w
    dp = 100.0
    theta1 = (steady_fuel_power_w(p_bus + dp, hp) - steady_fuel_power_w(p_bus - dp, hp)) / (2.0 * dp) / lhv
    mdot_hover = steady_fuel_power_w(p_bus, hp) / lhv
    return HybridModelParams(
        dry_mass_kg=a.take_off_mass_kg, b_x_n_s_m=a.drag_b_x_n_s_m, b_y_n_s_m=a.drag_b_y_n_s_m,
        cda_x_m2=a.drag_cda_x_m2, cda_y_m2=a.drag_cda_y_m2, rho_kg_m3=a.air_density_kg_m3,
        blend_lo_m_s=a.drag_blend_lo_m_s, blend_hi_m_s=a.drag_blend_hi_m_s, hover_coeff_w_kg15=c_h,
        theta0_kg_s=mdot_hover - theta1 * p_hov_el, theta1_kg_j=theta1,
        alpha_kg_j=theta1 / a.eta_motor_esc, beta_kg_j=theta1 / a.eta_motor_esc, gamma_kg_j=theta1,
        wind_x_m_s=hp.wind.mean_ned_m_s[0], wind_y_m_s=hp.wind.mean_ned_m_s[1])


def _drag(v, b, cda, p):
    return drag_axis_n(v, b, cda, p.rho_kg_m3, p.blend_lo_m_s, p.blend_hi_m_s)


def _ddrag(v, b, cda, p):
    return drag_axis_derivative(v, b, cda, p.rho_kg_m3, p.blend_lo_m_s, p.blend_hi_m_s)


def f(x, u, p: HybridModelParams) -> np.ndarray:
    """ẋ of the corrected model (module docstring; CONTROL_AND_MODEL §2.4). x (6,), u (3,) as state.HYBRID."""
    _, _, vx, vy, m_f, _ = (float(v) for v in x)
    fx, fy, pb = (float(v) for v in u)
    m = p.dry_mass_kg + m_f
    vax, vay = vx - p.wind_x_m_s, vy - p.wind_y_m_s
    burn = (p.theta0_kg_s + p.theta1_kg_j * hover_power_w(m, p) + p.alpha_kg_j * fx * vax
            + p.beta_kg_j * fy * vay - p.gamma_kg_j * pb + m_f * p.inv_t_f_1_s)     # CAM §2.4 regression form
    return np.array([
        vx, vy,
        (fx - _drag(vax, p.b_x_n_s_m, p.cda_x_m2, p)) / m,                          # CAM §2.4, m v̇ = F − D(v_a)
        (fy - _drag(vay, p.b_y_n_s_m, p.cda_y_m2, p)) / m,
        -burn,
        -pb / p.eta_discharge if pb >= 0.0 else -p.eta_charge * pb,                  # CAM §2.4, Ė_b
    ])


def jacobians(x, u, p: HybridModelParams) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (A, B) = (∂f/∂x, ∂f/∂u) of :func:`f` (P_b = 0 takes the discharge branch)."""
    _, _, vx, vy, m_f, _ = (float(v) for v in x)
    fx, fy, pb = (float(v) for v in u)
    m = p.dry_mass_kg + m_f
    vax, vay = vx - p.wind_x_m_s, vy - p.wind_y_m_s
    a = np.zeros((6, 6))
    a[0, 2] = a[1, 3] = 1.0
    a[2, 2] = -_ddrag(vax, p.b_x_n_s_m, p.cda_x_m2, p) / m
    a[3, 3] = -_ddrag(vay, p.b_y_n_s_m, p.cda_y_m2, p) / m
    a[2, 4] = -(fx - _drag(vax, p.b_x_n_s_m, p.cda_x_m2, p)) / (m * m)              # mass coupling
    a[3, 4] = -(fy - _drag(vay, p.b_y_n_s_m, p.cda_y_m2, p)) / (m * m)
    a[4, 2] = -p.alpha_kg_j * fx
    a[4, 3] = -p.beta_kg_j * fy
    a[4, 4] = -(p.theta1_kg_j * 1.5 * p.hover_coeff_w_kg15 * m ** 0.5 + p.inv_t_f_1_s)
    b = np.zeros((6, 3))
    b[2, 0] = b[3, 1] = 1.0 / m
    b[4, 0] = -p.alpha_kg_j * vax
    b[4, 1] = -p.beta_kg_j * vay
    b[4, 2] = p.gamma_kg_j
    b[5, 2] = -1.0 / p.eta_discharge if pb >= 0.0 else -p.eta_charge
    return a, b


def trim_hover(p: HybridModelParams, fuel_kg: float = 2.96, batt_energy_j: float = 0.0,
               pos=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Hover trim (x̄, ū): ground velocity 0, F balancing the drag of the mean wind, P_b = 0.

    The translational rows of f are then 0. The fuel row is the hover burn −(θ0 + θ1 P_hov(m)), not 0: fuel is a
    pure integrator that no equilibrium can stop (CONTROL_AND_MODEL §2.5), unless P_b replaced the whole engine."""
    x = np.array([pos[0], pos[1], 0.0, 0.0, fuel_kg, batt_energy_j])
    u = np.array([_drag(-p.wind_x_m_s, p.b_x_n_s_m, p.cda_x_m2, p), _drag(-p.wind_y_m_s, p.b_y_n_s_m, p.cda_y_m2, p),
                  0.0])
    return x, u

