"""Engine (Willans line), speed governor, generator, battery ECM and the DC bus (CONTROL_AND_MODEL §3.3-§3.5).

Scalar float functions: the plant calls them every 10 ms. Sign conventions: battery current and power > 0 =
discharging; generator current ≥ 0 (rectifier). Every bus solution carries all its powers so that

    p_gen_mech_w + p_batt_chem_w = p_load_w + p_loss_w

holds to rounding (tests check it), with ``p_batt_chem_w = OCV·I`` and losses = generator (P_0g + R_g I²) +
battery (R0 I² + V1 I, the RC branch) + converter.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from typing import NamedTuple

from sitl.model.params import BatteryParams, BusParams, EngineParams, FuelParams, GeneratorParams, HybridParams


# ------------------------------------------------------------------------------------------------------ engine
def engine_friction_w(omega_rad_s: float, ep: EngineParams) -> float:
    """Speed-dependent loss P_loss(ω) = P_loss,n (ω/ω_n)², W (CAM §3.3; Willans line)."""
    r = omega_rad_s / ep.rated_rad_s
    return ep.friction_loss_rated_w * r * r


def enrichment_factor(torque_frac: float, ep: EngineParams) -> float:
    """Full-load enrichment: fuel × (1 + k·clip((T/T_max − 0.85)/0.15, 0, 1)) (LIMITS, map iii, chosen)."""
    if torque_frac <= ep.enrichment_start_frac or ep.enrichment_max_frac == 0.0:
        return 1.0
    x = (torque_frac - ep.enrichment_start_frac) / (1.0 - ep.enrichment_start_frac)
    return 1.0 + ep.enrichment_max_frac * (x if x < 1.0 else 1.0)


def engine_fuel_power_w(brake_torque_nm: float, omega_rad_s: float, ep: EngineParams) -> float:
    """Fuel power P_fuel = ṁ_f H_LV = (P_e + P_loss(ω)) / e × enrichment, W (Willans line, Guzzella & Sciarretta;
    CAM §3.3). ``P_e = T_e ω`` is brake power; closed throttle (T_e ω ≤ −P_loss) burns nothing."""
    indicated = brake_torque_nm * omega_rad_s + engine_friction_w(omega_rad_s, ep)
    if indicated <= 0.0:
        return 0.0
    return indicated / ep.willans_e * enrichment_factor(brake_torque_nm / ep.wot_torque_nm, ep)


def engine_speed_derivative(omega_rad_s: float, brake_torque_nm: float, load_mech_w: float,
                            ep: EngineParams) -> float:
    """J dω/dt = T_e − P_mech/ω, rad/s² (CAM §3.3)."""
    load_torque = load_mech_w / omega_rad_s if omega_rad_s > 1.0 else 0.0
    return (brake_torque_nm - load_torque) / ep.inertia_kg_m2


def speed_schedule_rad_s(p_mech_w: float, ep: EngineParams) -> float:
    """Governor speed setpoint: rated speed (fixed) or the lowest speed making the power at 85 % WOT torque,
    floored (variable; LIMITS maps ii/iii), rad/s."""
    if ep.speed_mode == "fixed":
        return ep.rated_rad_s
    w = p_mech_w / (ep.schedule_torque_frac * ep.wot_torque_nm)
    lo = ep.speed_floor_rpm * (2.0 * math.pi / 60.0)
    return lo if w < lo else (ep.rated_rad_s if w > ep.rated_rad_s else w)


class GovernorState(NamedTuple):
    integral_rad: float     # ∫(ω* − ω) dt
    torque_nm: float        # brake torque after the throttle lag


def governor_step(state: GovernorState, omega_rad_s: float, setpoint_rad_s: float, dt_s: float,
                  ep: EngineParams) -> GovernorState:
    """PI speed governor with anti-windup and a first-order throttle lag (CAM §3.3: ~1 s load recovery).

    The brake torque is bounded by closed throttle (−P_loss/ω: motoring) and WOT (``wot_torque_nm``)."""
    err = setpoint_rad_s - omega_rad_s
    t_min = -engine_friction_w(omega_rad_s, ep) / omega_rad_s if omega_rad_s > 1.0 else 0.0
    integ = state.integral_rad + err * dt_s
    cmd = ep.governor_kp_nm_s_rad * err + ep.governor_ki_nm_rad * integ
    if cmd > ep.wot_torque_nm:
        cmd = ep.wot_torque_nm
        if err > 0.0:
            integ = state.integral_rad          # anti-windup: stop integrating into the limit
    elif cmd < t_min:
        cmd = t_min
        if err < 0.0:
            integ = state.integral_rad
    a = 1.0 - math.exp(-dt_s / ep.throttle_time_constant_s)
    torque = state.torque_nm + a * (cmd - state.torque_nm)
    if torque < t_min:
        torque = t_min
    return GovernorState(integ, torque)


# --------------------------------------------------------------------------------------------------- generator
def generator_emf_v(omega_rad_s: float, ep: EngineParams, gp: GeneratorParams) -> float:
    """Open-circuit voltage V_0 = k_e ω (k_e: 50 V at ω_n, CAM §3.3). An active rectifier holds V_0 at its rated
    value down to half the rated speed (LIMITS maps ii/iii assume one), below which it scales ∝ ω."""
    v = gp.emf_rated_v * omega_rad_s / ep.rated_rad_s
    if gp.rectifier == "active":
        v = 2.0 * v
        if v > gp.emf_rated_v:
            v = gp.emf_rated_v
    return v if v > 0.0 else 0.0


def generator_loss_w(i_gen_a: float, omega_rad_s: float, ep: EngineParams, gp: GeneratorParams) -> float:
    """P_mech − P_el = P_0g + R_g I², W (CAM §3.3). P_0g scales ∝ ω (estimate) so a stopped generator loses
    nothing. The droop R_d is the voltage regulation (largely commutation overlap, non-dissipative); its heat is
    inside R_g."""
    return gp.no_load_loss_w * (omega_rad_s / ep.rated_rad_s) + gp.r_loss_ohm * i_gen_a * i_gen_a


# ----------------------------------------------------------------------------------------------------- battery
def ocv_v(soc: float, bp: BatteryParams) -> float:
    """Pack open-circuit voltage, V: the per-cell table of CAM §3.4 (ArduPilot SITL) × n_series, linear
    interpolation, held flat outside the table."""
    xs, ys = bp.ocv_soc, bp.ocv_cell_v
    if soc <= xs[0]:
        return ys[0] * bp.n_series
    if soc >= xs[-1]:
        return ys[-1] * bp.n_series
    k = bisect_right(xs, soc)
    x0, x1 = xs[k - 1], xs[k]
    return (ys[k - 1] + (ys[k] - ys[k - 1]) * (soc - x0) / (x1 - x0)) * bp.n_series


def battery_step(soc: float, v1_v: float, current_a: float, dt_s: float, bp: BatteryParams) -> tuple[float, float]:
    """One step of the ECM at constant current, exact: dSOC/dt = −I/(3600 Q); dV1/dt = −V1/τ1 + I/C1 with
    C1 = τ1/R1 (CAM §3.4). Returns (soc, v1_v)."""
    a = math.exp(-dt_s / bp.tau1_s)
    return soc - current_a * dt_s / (3600.0 * bp.capacity_ah), v1_v * a + bp.r1_ohm * current_a * (1.0 - a)


def soc_equilibrium_passive(p_load_w: float, bp: BatteryParams, gp: GeneratorParams) -> float:
    """SOC at which a passive bus stops charging/discharging: OCV = V with I_b = 0, i.e. the generator alone
    carries P_L, V² − V_0 V + R_d P_L = 0 (CAM §3.5: "≈ 80 %"). Inverse of the OCV table."""
    disc = gp.emf_rated_v * gp.emf_rated_v - 4.0 * gp.r_droop_ohm * p_load_w
    v = 0.5 * (gp.emf_rated_v + math.sqrt(max(disc, 0.0)))
    cell = v / bp.n_series
    xs, ys = bp.ocv_soc, bp.ocv_cell_v
    if cell <= ys[0]:
        return xs[0]
    if cell >= ys[-1]:
        return xs[-1]
    k = bisect_right(ys, cell)
    return xs[k - 1] + (xs[k] - xs[k - 1]) * (cell - ys[k - 1]) / (ys[k] - ys[k - 1])


# --------------------------------------------------------------------------------------------------------- bus
class BusSolution(NamedTuple):
    v_bus_v: float
    i_gen_a: float           # ≥ 0
    i_batt_a: float          # > 0 discharging (battery terminal current)
    v_batt_v: float          # battery terminal voltage
    p_load_w: float          # load actually served (less than demanded only if the bus collapses)
    p_gen_el_w: float        # V·I_g delivered to the bus
    p_gen_mech_w: float      # generator shaft power = engine load
    p_batt_term_w: float     # V_batt·I
    p_batt_chem_w: float     # OCV·I
    p_loss_w: float          # generator + battery (R0, RC branch) + converter
    p_conv_loss_w: float
    gen_limited: bool        # generator at its current limit (or unable to supply)
    blocked: bool            # rectifier blocks (I_g = 0)


def _solution(v_bus, i_g, i_b, v_batt, p_load, p_b_bus, ocv, v1, omega, ep, gp, bp, limited, blocked):
    p_gen_el = v_bus * i_g
    gen_loss = generator_loss_w(i_g, omega, ep, gp)
    p_term = v_batt * i_b
    conv_loss = p_term - p_b_bus
    batt_loss = bp.r0_ohm * i_b * i_b + v1 * i_b
    return BusSolution(v_bus, i_g, i_b, v_batt, p_load, p_gen_el, p_gen_el + gen_loss, p_term, ocv * i_b,
                       gen_loss + batt_loss + conv_loss, conv_loss, limited, blocked)


def passive_bus(p_load_w: float, emf_v: float, ocv_v_: float, v1_v: float, omega_rad_s: float,
                ep: EngineParams, gp: GeneratorParams, bp: BatteryParams,
                i_gen_max_a: float | None = None) -> BusSolution:
    """Battery directly across the bus, generator a droop source V_0 − R_d I_g, ESCs a constant-power load
    (CAM §3.5):  G = 1/R_d + 1/R_b, G_s = V_0/R_d + E/R_b, V = (G_s + sqrt(G_s² − 4 G P_L)) / (2G), with the
    battery source E = OCV − V1 behind R_b = R0. Rectifier blocking (I_g < 0) and the generator current limit
    (a current source at I_max) are handled; if no real solution exists the bus sits at its maximum-power point
    and serves less than P_L. ``i_gen_max_a`` overrides the rating (an active rectifier's power limit)."""
    i_max = gp.max_current_a if i_gen_max_a is None else i_gen_max_a
    r_b = bp.r0_ohm
    e = ocv_v_ - v1_v
    limited = False
    blocked = False
    if emf_v > 0.0:
        g = 1.0 / gp.r_droop_ohm + 1.0 / r_b
        gs = emf_v / gp.r_droop_ohm + e / r_b
        disc = gs * gs - 4.0 * g * p_load_w
        if disc < 0.0:
            disc = 0.0
        v = (gs + math.sqrt(disc)) / (2.0 * g)
        i_g = (emf_v - v) / gp.r_droop_ohm
    else:
        i_g = -1.0
    if i_g < 0.0:                                     # rectifier blocks: battery alone, V² − E V + R_b P_L = 0
        blocked = True
        i_g = 0.0
        disc = e * e - 4.0 * r_b * p_load_w
        v = 0.5 * (e + math.sqrt(disc if disc > 0.0 else 0.0))
    elif i_g > i_max:                                 # generator current-limited: V²/R_b − V(I_max + E/R_b) + P_L = 0
        limited = True
        i_g = i_max
        b = i_g + e / r_b
        disc = b * b - 4.0 * p_load_w / r_b
        v = 0.5 * r_b * (b + math.sqrt(disc if disc > 0.0 else 0.0))
    i_b = (e - v) / r_b
    return _solution(v, i_g, i_b, v, v * (i_g + i_b), v * i_b, ocv_v_, v1_v, omega_rad_s, ep, gp, bp,
                     limited, blocked)


def battery_current_for_power(p_term_w: float, e_v: float, r0_ohm: float) -> float:
    """Terminal power P = (E − R0 I) I solved for the current (the smaller root), A; P beyond E²/(4R0) is clipped."""
    disc = e_v * e_v - 4.0 * r0_ohm * p_term_w
    return (e_v - math.sqrt(disc if disc > 0.0 else 0.0)) / (2.0 * r0_ohm)


def clamp_battery_power_w(p_cmd_w: float, soc: float, e_v: float, bp: BatteryParams) -> float:
    """Battery terminal power a DC-DC may draw: inside the SOC window and the charge / continuous-discharge current
    limits (CAM §3.4)."""
    if p_cmd_w > 0.0:
        if soc <= bp.soc_min:
            return 0.0
        i = bp.max_discharge_a
        p_max = (e_v - bp.r0_ohm * i) * i
        return p_cmd_w if p_cmd_w < p_max else p_max
    if soc >= bp.soc_max:
        return 0.0
    i = bp.max_charge_a
    p_min = -(e_v + bp.r0_ohm * i) * i
    return p_cmd_w if p_cmd_w > p_min else p_min


def battery_setpoint_for_generator_w(p_load_w: float, p_gen_cmd_w: float, busp: BusParams) -> float:
    """The DC-DC regulating the generator's delivered power instead of the battery's: the battery gives the bus
    what the load needs beyond ``p_gen_cmd_w``, P_b,bus = P_L − P_g*, drawn at its terminals as P_b,bus / η
    discharging and η P_b,bus charging (:func:`active_bus`'s converter, inverted), W. Applied at every sub-step of
    the load, the engine sees the commanded power and the battery every change of the load inside the control
    period (a converter's current loop is far faster than the 0.1-s command)."""
    bus = p_load_w - p_gen_cmd_w
    eta = busp.converter_eff
    return bus / eta if bus >= 0.0 else bus * eta


def active_bus(p_load_w: float, p_batt_cmd_w: float, emf_v: float, ocv_v_: float, v1_v: float, soc: float,
               omega_rad_s: float, ep: EngineParams, gp: GeneratorParams, bp: BatteryParams,
               busp: BusParams, i_gen_max_a: float | None = None) -> BusSolution:
    """Bidirectional DC-DC: the battery follows P_b* (terminal power, clamped to its limits), the bus receives
    η P_b* (discharge) or gives |P_b*|/η (charge), and the generator supplies the rest P_g = P_L − η P_b* at
    V = (V_0 + sqrt(V_0² − 4 R_d P_g))/2 (CAM §3.5). The rectifier cannot sink power (P_b* is cut to P_L/η); if
    the generator cannot deliver P_g (current limit, engine stopped) the converter makes up the deficit from the
    battery and the bus sits at V_0 − R_d I_max (or the battery voltage with no generator)."""
    i_max = gp.max_current_a if i_gen_max_a is None else i_gen_max_a
    eta = busp.converter_eff
    e = ocv_v_ - v1_v
    p_b = clamp_battery_power_w(p_batt_cmd_w, soc, e, bp)
    if p_b > 0.0 and eta * p_b > p_load_w:
        p_b = p_load_w / eta
    p_b_bus = eta * p_b if p_b >= 0.0 else p_b / eta
    p_g = p_load_w - p_b_bus
    limited = False
    blocked = p_g <= 0.0
    i_g = 0.0
    v = 0.0
    if p_g > 0.0:
        disc = emf_v * emf_v - 4.0 * gp.r_droop_ohm * p_g
        if disc >= 0.0 and emf_v > 0.0:
            v = 0.5 * (emf_v + math.sqrt(disc))
            i_g = p_g / v
        if i_g > i_max or v == 0.0:
            limited = True
            i_g = i_max
            v = emf_v - gp.r_droop_ohm * i_g
            if v <= 0.0:
                i_g = 0.0
            p_g = v * i_g if v > 0.0 else 0.0
            p_b_bus = p_load_w - p_g                      # the converter covers the deficit
            p_b = p_b_bus / eta if p_b_bus >= 0.0 else p_b_bus * eta
    i_b = battery_current_for_power(p_b, e, bp.r0_ohm)
    v_batt = e - bp.r0_ohm * i_b
    if v == 0.0:
        v = v_batt                                        # no generator: converter passes the battery voltage
    served = v * i_g + p_b_bus
    return _solution(v, i_g, i_b, v_batt, served, p_b_bus, ocv_v_, v1_v, omega_rad_s, ep, gp, bp,
                     limited, blocked)


# --------------------------------------------------------------------------------------------------- steady state
def active_rectifier_current_limit_a(omega_rad_s: float, v_bus_v: float, i_prev_a: float, ep: EngineParams,
                                     gp: GeneratorParams, reserve_frac: float = 0.03) -> float:
    """Current an active rectifier lets the generator deliver so that the shaft load stays below the WOT torque
    (with a small reserve), A: without it a governed engine below its scheduled speed stalls (load torque P/ω rises
    as ω falls). Estimate: I = ((1 − r) T_max ω − P_0g(ω)) / (V + R_g I_prev), capped at the rating."""
    p_avail = (1.0 - reserve_frac) * ep.wot_torque_nm * omega_rad_s - generator_loss_w(0.0, omega_rad_s, ep, gp)
    if p_avail <= 0.0:
        return 0.0
    i = p_avail / (v_bus_v + gp.r_loss_ohm * i_prev_a) if v_bus_v > 1.0 else gp.max_current_a
    return i if i < gp.max_current_a else gp.max_current_a


def steady_generator(p_el_w: float, emf_v: float, gp: GeneratorParams) -> tuple[float, float]:
    """Bus voltage and current of the droop generator alone delivering P_el: V² − V_0 V + R_d P = 0, (V, I)."""
    disc = emf_v * emf_v - 4.0 * gp.r_droop_ohm * p_el_w
    v = 0.5 * (emf_v + math.sqrt(disc if disc > 0.0 else 0.0))
    return v, p_el_w / v


def steady_fuel_power_w(p_gen_el_w: float, params: HybridParams, omega_rad_s: float | None = None) -> float:
    """Fuel power at a steady generator output (engine at its scheduled speed, torque balancing the generator),
    W: the static fuel map used by identification defaults and tests (CAM §3.3: 18 kg hover → ≈ 1.2 L/h)."""
    ep, gp = params.engine, params.generator
    if omega_rad_s is None:
        # the schedule needs the shaft power, which needs the speed (P_0g ∝ ω): two fixed-point passes suffice
        omega_rad_s = ep.rated_rad_s
        for _ in range(3):
            v, i = steady_generator(p_gen_el_w, generator_emf_v(omega_rad_s, ep, gp), gp)
            omega_rad_s = speed_schedule_rad_s(p_gen_el_w + generator_loss_w(i, omega_rad_s, ep, gp), ep)
    v, i = steady_generator(p_gen_el_w, generator_emf_v(omega_rad_s, ep, gp), gp)
    p_mech = p_gen_el_w + generator_loss_w(i, omega_rad_s, ep, gp)
    return engine_fuel_power_w(p_mech / omega_rad_s, omega_rad_s, ep)


def fuel_rate_l_h(fuel_power_w: float, fp: FuelParams) -> float:
    """Volumetric fuel flow from fuel power, L/h (LHV and density, CAM §3.3)."""
    return fuel_power_w / fp.lhv_j_kg / fp.density_kg_l * 3600.0
