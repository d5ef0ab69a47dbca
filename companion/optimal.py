"""Clairvoyant fuel-optimal battery dispatch: the benchmark's exact optimum (CONTROL_AND_MODEL §4, §4.5, §5.5; LIMITS).

Pure functions (numpy/scipy only, no I/O). The plant's static fuel map comes from ``sitl.model.powertrain``
(:func:`steady_fuel_power_w`) and every limit from ``sitl.model.params``; nothing is re-derived here.

Planning model (LIMITS "Battery": the LP/DP plan on a fixed OCV(SOC0)):

* Engine always on; generator electrical power ``0 ≤ P_g ≤ generator.rated_power_w``; fuel power ``F(P_g)`` (W).
* Active bus: battery terminal power ``P_b`` (> 0 discharging) passes a converter of efficiency ``η_c``
  (``bus.converter_eff``): the bus receives ``η_c P_b`` when discharging and gives ``|P_b|/η_c`` when charging.
  Bus balance ``P_g + P_d − P_c = P_L`` with bus-side ``P_d, P_c ≥ 0`` as separate variables.
* Battery chemical energy ``E = SOC · Q · 3600 · OCV(SOC0)``;
  ``E[k+1] = E[k] − Δt (P_d / (η_c η_b) − η_c η_b P_c)``, ``η_b = 1 − (R0 + R1) I_1C / OCV(SOC0)`` (ohmic loss at
  the 1C charge current; an override is accepted).
* Terminal power limits from the 1C charge / 10C continuous-discharge currents (as ``clamp_battery_power_w``),
  SOC window ``[soc_min, soc_max]``, and charge sustaining ``SOC_N ≥ soc_end_min`` (default SOC0, §4.5 rule 2).

With a convex fuel map this LP is the exact global optimum (§4, §5.5); the DP is for cross-checks and for
non-convex maps. The LP uses the "filling" form of the piecewise-linear curve (LIMITS "Timing"): the generator
power is a sum of segment fills ``0 ≤ δ_j ≤ w_j`` costed at increasing slopes, so no epigraph rows are needed.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from sitl.model import powertrain as pt
from sitl.model.params import HybridParams

_CONVEXITY_SAMPLES = 501


class Result(NamedTuple):
    battery_power_w: np.ndarray     # battery terminal power per step, W (> 0 discharging), length N
    generator_power_w: np.ndarray   # generator electrical power per step, W, length N
    soc: np.ndarray                 # SOC at the N+1 step boundaries (planning model)
    fuel_kg: float                  # fuel over the mission on the map the solver used
    status: str                     # "optimal" or the solver's message
    lam: float = float("nan")       # λ, fuel J per chemical J: dual of SOC_N ≥ soc_end_min (LP only; nan if slack)
    costate: np.ndarray | None = None   # fuel J per chemical J of E[k+1], k = 0..N−1 (LP energy-row duals)


class PlanningBattery(NamedTuple):
    """The battery as the planners see it: a chemical store with constant efficiencies and power limits."""

    e_per_soc_j: float      # chemical J per unit SOC
    eta_dis: float          # bus-side → chemical: chem = P_d / eta_dis
    eta_chg: float          # chem = eta_chg · P_c
    pd_max_bus_w: float     # max bus-side discharge power
    pc_max_bus_w: float     # max bus-side charge power
    eta_conv: float         # the bus converter's efficiency


def planning_battery(params: HybridParams, soc0: float, eta_batt: float | None = None) -> PlanningBattery:
    """The planning model of ``params.battery`` linearised at ``soc0``: energy per unit SOC at the open-circuit
    voltage there, the converter's efficiency times ``eta_batt`` both ways (default: the ohmic efficiency at the
    maximum charge current, ``1 − (R0 + R1)·I_c,max / OCV``), and the bus-side power limits at the C-rates (the
    RC branch at rest, as :func:`sitl.model.powertrain.clamp_battery_power_w` with V1 = 0). Every planner here
    (LP, DP, the ECMS equivalence) and the dispatch policies that plan share it."""
    bp, busp = params.battery, params.bus
    ocv = pt.ocv_v(soc0, bp)
    if eta_batt is None:
        eta_batt = 1.0 - (bp.r0_ohm + bp.r1_ohm) * bp.max_charge_a / ocv
    eta_c = busp.converter_eff
    i_d, i_c = bp.max_discharge_a, bp.max_charge_a
    p_dis_term = (ocv - bp.r0_ohm * i_d) * i_d            # as clamp_battery_power_w, V1 = 0
    p_chg_term = (ocv + bp.r0_ohm * i_c) * i_c
    return PlanningBattery(bp.capacity_ah * 3600.0 * ocv, eta_c * eta_batt, eta_c * eta_batt,
                    eta_c * p_dis_term, p_chg_term / eta_c, eta_c)


def _fuel_power_fn(params: HybridParams) -> Callable[[float], float]:
    return lambda p: pt.steady_fuel_power_w(float(p), params)


# ----------------------------------------------------------------------------------------------------- fuel map
def fuel_map_pwl(params: HybridParams, n_segments: int = 8, p_max_w: float | None = None,
                 fuel_power_w: Callable[[float], float] | None = None, rel_tol: float = 1e-9):
    """Convex piecewise-linear fit of the plant's steady fuel power (W) versus generator electrical power (W).

    Returns ``(breakpoints_w, slopes, intercepts)``: ``n_segments + 1`` equally spaced breakpoints on
    ``[0, p_max_w]`` (default the generator rating) and, per segment, the secant ``F ≈ slopes[j]·P + intercepts[j]``.
    For a convex map the secants' upper envelope ``max_j`` equals the interpolant, which lies on or above the map.
    Fuel *mass* rate is ``F / fuel.lhv_j_kg`` (``powertrain.fuel_rate_l_h`` for L/h).

    Raises ValueError if the map (sampled at 501 points) or the secant slopes are not convex: the LP is then not
    the optimum and :func:`optimal_dispatch_dp` is needed.
    """
    if n_segments < 1:
        raise ValueError("fuel_map_pwl: n_segments must be ≥ 1")
    f = fuel_power_w or _fuel_power_fn(params)
    p_max = params.generator.rated_power_w if p_max_w is None else float(p_max_w)
    xs = np.linspace(0.0, p_max, _CONVEXITY_SAMPLES)
    fs = np.array([f(x) for x in xs])
    scale = max(1.0, float(np.max(np.abs(fs))))
    d2 = np.diff(fs, 2)
    if np.min(d2) < -rel_tol * scale:
        k = int(np.argmin(d2)) + 1
        raise ValueError(f"fuel_map_pwl: fuel map is not convex (second difference {d2[k - 1]:.3g} W at "
                         f"P_g = {xs[k]:.0f} W): use optimal_dispatch_dp")
    bps = np.linspace(0.0, p_max, n_segments + 1)
    fb = np.array([f(x) for x in bps])
    slopes = np.diff(fb) / np.diff(bps)
    if np.any(np.diff(slopes) < -rel_tol * max(1.0, float(np.max(np.abs(slopes))))):
        raise ValueError("fuel_map_pwl: fuel map is not convex (secant slopes decrease): use optimal_dispatch_dp")
    intercepts = fb[:-1] - slopes * bps[:-1]
    return bps, slopes, intercepts


def pwl_fuel_power_w(p_gen_w, pwl) -> np.ndarray:
    """Evaluate the PWL fit (upper envelope of its lines), W."""
    _, slopes, intercepts = pwl
    p = np.asarray(p_gen_w, dtype=float)
    return np.max(p[..., None] * slopes + intercepts, axis=-1)


def generator_only_fuel_kg(load_w, dt_s: float, params: HybridParams, pwl=None, n_segments: int = 8) -> float:
    """Fuel of the battery-idle baseline (B1: generator follows the load), kg, on the same PWL map as the LP.
    Loads above the rating are evaluated on the extrapolated last segment (B1 is then infeasible; callers check)."""
    pwl = fuel_map_pwl(params, n_segments) if pwl is None else pwl
    return float(np.sum(pwl_fuel_power_w(np.asarray(load_w, float), pwl)) * dt_s / params.fuel.lhv_j_kg)


# ------------------------------------------------------------------------------------------------ feasibility
def _check_feasible(load: np.ndarray, dt_s, params: HybridParams, soc0: float, soc_end: float,
                    bat: PlanningBattery) -> None:
    bp = params.battery
    p_rated = params.generator.rated_power_w
    if not (bp.soc_min - 1e-12 <= soc0 <= bp.soc_max + 1e-12):
        raise ValueError(f"optimal dispatch: soc0 {soc0:.3f} outside the SOC window [{bp.soc_min}, {bp.soc_max}]")
    if soc_end > bp.soc_max + 1e-12:
        raise ValueError(f"optimal dispatch: end SOC {soc_end:.3f} above soc_max {bp.soc_max}")
    if np.any(load < 0.0):
        raise ValueError("optimal dispatch: negative load (the rectifier cannot sink power)")
    over = load - (p_rated + bat.pd_max_bus_w)
    if np.any(over > 1e-9):
        k = int(np.argmax(over))
        raise ValueError(f"optimal dispatch: load {load[k]:.0f} W at step {k} exceeds the generator rating "
                         f"({p_rated:.0f} W) plus the battery discharge-power limit ({bat.pd_max_bus_w:.0f} W)")
    # Highest reachable energy at every step: discharge only what the rating forces, charge at the limit otherwise
    # (capped at soc_max). The dynamics are monotone, so this path bounds every feasible one from above.
    e_min, e_max = bp.soc_min * bat.e_per_soc_j, bp.soc_max * bat.e_per_soc_j
    need = np.maximum(load - p_rated, 0.0) / bat.eta_dis * dt_s
    gain = np.minimum(bat.pc_max_bus_w, np.maximum(p_rated - load, 0.0)) * bat.eta_chg * dt_s
    e = soc0 * bat.e_per_soc_j
    for k in range(load.size):
        e = min(e_max, e + gain[k] - need[k])
        if e < e_min - 1e-6:
            raise ValueError(f"optimal dispatch: battery too small for the load above the generator rating: SOC "
                             f"window (soc_min {bp.soc_min}) violated at step {k} even with maximum charging")
    if e < soc_end * bat.e_per_soc_j - 1e-6:
        raise ValueError(f"optimal dispatch: charge-sustaining end condition SOC_N ≥ {soc_end:.3f} unreachable "
                         f"(best {e / bat.e_per_soc_j:.3f}) with the charge-power limit and generator rating")


# -------------------------------------------------------------------------------------------------------- LP
def optimal_dispatch_lp(load_w, dt_s, params: HybridParams, soc0: float, soc_end_min: float | None = None,
                        n_segments: int = 8, pwl=None, eta_batt: float | None = None,
                        ramp_w_per_s: float | None = None, terminal_price: float | None = None,
                        soc_ocv: float | None = None, p_gen_prev_w: float | None = None) -> Result:
    """Clairvoyant fuel-optimal dispatch over the whole load profile (HiGHS LP, sparse, filling form).

    ``load_w``: bus load per step (W), ``dt_s`` step length; ``soc_end_min`` defaults to ``soc0`` (charge
    sustaining, §4.5). ``pwl`` overrides the fitted map (``fuel_map_pwl`` output; must be convex). Infeasible limits
    raise ValueError naming the constraint. ``Result.lam`` is the dual of the end-SOC bound in fuel J per chemical J
    (the equivalence factor for :func:`corrected_fuel_kg`); when the battery idles the optimum is degenerate and λ
    may be either one-sided value (F'·η_dis or F'/η_chg). ``ramp_w_per_s`` adds ``|P_g[k+1] − P_g[k]| ≤ r Δt``
    (LIMITS OPT: 300 W/s); its infeasibility is reported by the solver, not pre-checked.

    ``dt_s`` may be an array (one length per step: the receding-horizon policy uses fine steps near and coarse ones
    far). ``terminal_price`` (fuel J per chemical J) replaces the hard end bound by a value on the end energy,
    ``min fuel − price·E_N`` (the end bound then defaults to soc_min): the MPC's co-state. ``soc_ocv`` fixes the
    OCV of the planning model (default soc0). ``p_gen_prev_w`` (with a ramp) ties the first step to the generator's
    present power.
    """
    load = np.asarray(load_w, dtype=float).ravel()
    n = load.size
    if n == 0:
        raise ValueError("optimal_dispatch_lp: empty load profile")
    dts = np.broadcast_to(np.asarray(dt_s, dtype=float), (n,)).copy()
    if np.any(~np.isfinite(dts)) or np.any(dts <= 0.0):
        raise ValueError("optimal_dispatch_lp: step lengths must be finite and > 0")
    if terminal_price is not None:
        soc_end = params.battery.soc_min if soc_end_min is None else float(soc_end_min)
    else:
        soc_end = soc0 if soc_end_min is None else float(soc_end_min)
    bat = planning_battery(params, soc0 if soc_ocv is None else soc_ocv, eta_batt)
    dt_s = dts
    _check_feasible(load, dt_s, params, soc0, soc_end, bat)
    bps, slopes, intercepts = fuel_map_pwl(params, n_segments) if pwl is None else pwl
    if np.any(np.diff(slopes) < -1e-12):
        raise ValueError("optimal_dispatch_lp: PWL slopes decrease (non-convex map): use optimal_dispatch_dp")
    m = slopes.size
    widths = np.diff(bps)
    f0 = float(intercepts[0] + slopes[0] * bps[0])       # fuel power at the first breakpoint
    lhv = params.fuel.lhv_j_kg
    bp = params.battery

    # variables: δ[k, j] (n·m) | P_d[k] (n) | P_c[k] (n) | E[k+1] (n)
    i_d, i_c, i_e = n * m, n * m + n, n * m + 2 * n
    nv = n * m + 3 * n
    c = np.zeros(nv)
    c[:n * m] = (dt_s[:, None] * slopes[None, :]).ravel()   # fuel J (kg costs ~1e-7: below HiGHS's tolerances)
    if terminal_price is not None:
        c[-1] = -float(terminal_price)
    k = np.arange(n)
    # bus rows: Σ_j δ[k,j] + P_d[k] − P_c[k] = P_L[k] − bps[0]
    rows_bus = np.concatenate([np.repeat(k, m), k, k])
    cols_bus = np.concatenate([np.arange(n * m), i_d + k, i_c + k])
    vals_bus = np.concatenate([np.ones(n * m), np.ones(n), -np.ones(n)])
    # energy rows: E[k+1] − E[k] + Δt P_d/η_dis − Δt η_chg P_c = 0 (E[0] = E0 moved to the right-hand side)
    rows_e = np.concatenate([k, k[1:], k, k]) + n
    cols_e = np.concatenate([i_e + k, i_e + k[:-1], i_d + k, i_c + k])
    vals_e = np.concatenate([np.ones(n), -np.ones(n - 1), dt_s / bat.eta_dis, -dt_s * bat.eta_chg])
    a_eq = sp.csr_matrix((np.concatenate([vals_bus, vals_e]), (np.concatenate([rows_bus, rows_e]),
                                                                np.concatenate([cols_bus, cols_e]))),
                         shape=(2 * n, nv))
    e0 = soc0 * bat.e_per_soc_j
    b_eq = np.concatenate([load - bps[0], np.zeros(n)])
    b_eq[n] = e0
    lo = np.zeros(nv)
    hi = np.empty(nv)
    hi[:n * m] = np.tile(widths, n)
    hi[i_d:i_d + n] = bat.pd_max_bus_w
    hi[i_c:i_c + n] = bat.pc_max_bus_w
    lo[i_e:] = bp.soc_min * bat.e_per_soc_j
    hi[i_e:] = bp.soc_max * bat.e_per_soc_j
    lo[-1] = max(lo[-1], soc_end * bat.e_per_soc_j)
    bounds = np.column_stack([lo, hi])
    a_ub = b_ub = None
    if ramp_w_per_s is not None and n > 1:
        kk = np.arange(n - 1)
        r = np.repeat(kk, m)
        cols_next = ((kk + 1)[:, None] * m + np.arange(m)).ravel()
        cols_now = (kk[:, None] * m + np.arange(m)).ravel()
        d = sp.csr_matrix((np.concatenate([np.ones(r.size), -np.ones(r.size)]),
                           (np.concatenate([r, r]), np.concatenate([cols_next, cols_now]))), shape=(n - 1, nv))
        a_ub = sp.vstack([d, -d]).tocsr()
        b_ub = np.tile(float(ramp_w_per_s) * dt_s[1:], 2)
    if ramp_w_per_s is not None and p_gen_prev_w is not None:
        first = sp.csr_matrix((np.ones(m), (np.zeros(m, int), np.arange(m))), shape=(1, nv))
        rows0 = sp.vstack([first, -first]).tocsr()
        r0 = float(ramp_w_per_s) * dt_s[0]
        b0 = np.array([p_gen_prev_w + r0 - bps[0], -(p_gen_prev_w - r0 - bps[0])])
        a_ub = rows0 if a_ub is None else sp.vstack([a_ub, rows0]).tocsr()
        b_ub = b0 if b_ub is None else np.concatenate([b_ub, b0])
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if res.status != 0:
        what = " (generator ramp limit with the battery limits)" if ramp_w_per_s is not None and res.status == 2 \
            else ""
        raise ValueError(f"optimal_dispatch_lp: HiGHS failed{what}: {res.message}")
    x = res.x
    pd_bus, pc_bus = x[i_d:i_d + n], x[i_c:i_c + n]
    p_gen = x[:n * m].reshape(n, m).sum(axis=1) + bps[0]
    p_batt = pd_bus / bat.eta_conv - pc_bus * bat.eta_conv
    soc = np.concatenate([[e0], x[i_e:]]) / bat.e_per_soc_j
    fuel = float((float(c[:n * m] @ x[:n * m]) + float(np.sum(dt_s)) * f0) / lhv)
    lam = float("nan")
    if terminal_price is not None:
        lam = float(terminal_price)
    else:
        try:
            lam = float(res.lower.marginals[-1])      # d(fuel J)/d(E_N lower bound, J)
        except AttributeError:
            pass
    costate = None
    try:
        costate = -np.asarray(res.eqlin.marginals[n:2 * n], float)
    except AttributeError:
        pass
    return Result(p_batt, p_gen, soc, fuel, "optimal", lam, costate)


# -------------------------------------------------------------------------------------------------------- DP
def fuel_power_curve(params: HybridParams, n_points: int = 501, p_max_w: float | None = None):
    """Vectorised fuel power F(P_g), W: linear interpolation of ``steady_fuel_power_w`` (any map, convex or not)."""
    p_max = params.generator.rated_power_w if p_max_w is None else float(p_max_w)
    xs = np.linspace(0.0, p_max, n_points)
    fs = np.array([pt.steady_fuel_power_w(x, params) for x in xs])
    return lambda p: np.interp(p, xs, fs)


def optimal_dispatch_dp(load_w, dt_s: float, params: HybridParams, soc0: float, soc_end_min: float | None = None,
                        soc_grid_n: int = 401, n_controls: int = 81, fuel_map: Callable | None = None,
                        n_segments: int = 8, eta_batt: float | None = None,
                        soc_span: tuple[float, float] | None = None) -> Result:
    """Dynamic programming on an SOC grid for the problem of :func:`optimal_dispatch_lp` (Sundström & Guzzella style):
    bus-side battery power on a grid of ``n_controls`` values from −P_c,max to P_d,max (0 included), cost-to-go
    linearly interpolated between ``soc_grid_n`` SOC points (SOC0 and the end bound are grid points), vectorised over
    grid × controls. ``fuel_map`` (vectorised F(P_g) in W) defaults to the LP's PWL fit, for like-for-like checks;
    pass :func:`fuel_power_curve` for the plant's own (possibly non-convex) map. Memory N × soc_grid_n floats.
    ``soc_span = (lo, hi)`` restricts the grid (and the state) to a band inside the SOC window: charge-sustaining
    optima move the SOC by a few % only, so a band buys resolution; the DP then solves a restriction (≥ the optimum).
    """
    load = np.asarray(load_w, dtype=float).ravel()
    n = load.size
    soc_end = soc0 if soc_end_min is None else float(soc_end_min)
    bat = planning_battery(params, soc0, eta_batt)
    _check_feasible(load, dt_s, params, soc0, soc_end, bat)
    bp = params.battery
    p_rated = params.generator.rated_power_w
    if fuel_map is None:
        pwl = fuel_map_pwl(params, n_segments)
        fuel_map = lambda p: pwl_fuel_power_w(p, pwl)  # noqa: E731
    e_scale = bat.e_per_soc_j
    s_lo, s_hi = bp.soc_min, bp.soc_max
    if soc_span is not None:
        s_lo, s_hi = max(s_lo, float(soc_span[0])), min(s_hi, float(soc_span[1]))
        if not (s_lo <= soc0 <= s_hi and soc_end <= s_hi):
            raise ValueError(f"optimal_dispatch_dp: soc_span {soc_span} must contain soc0 and the end SOC")
    grid = np.unique(np.concatenate([np.linspace(s_lo, s_hi, soc_grid_n), [soc0, max(soc_end, s_lo)]]))
    grid = grid[(grid >= s_lo - 1e-12) & (grid <= s_hi + 1e-12)]
    n_neg = max(1, int(round(n_controls * bat.pc_max_bus_w / (bat.pc_max_bus_w + bat.pd_max_bus_w))))
    u = np.unique(np.concatenate([np.linspace(-bat.pc_max_bus_w, 0.0, n_neg + 1),
                                  np.linspace(0.0, bat.pd_max_bus_w, max(2, n_controls - n_neg))]))
    dsoc = -dt_s * np.where(u > 0.0, u / bat.eta_dis, u * bat.eta_chg) / e_scale     # per control
    big = 1e30
    nxt = grid[:, None] + dsoc[None, :]                                            # (G, U)
    out = (nxt < s_lo - 1e-12) | (nxt > s_hi + 1e-12)
    lhv = params.fuel.lhv_j_kg

    def stage(k):
        pg = load[k] - u
        ok = (pg >= -1e-9) & (pg <= p_rated + 1e-9)
        cost = np.where(ok, fuel_map(np.clip(pg, 0.0, p_rated)) * dt_s / lhv, big)
        return cost

    v = np.where(grid >= soc_end - 1e-12, 0.0, big)
    values = np.empty((n + 1, grid.size))
    values[n] = v
    for k in range(n - 1, -1, -1):
        tot = stage(k)[None, :] + np.interp(nxt, grid, values[k + 1])
        tot[out] = big
        values[k] = np.minimum(tot.min(axis=1), big)
    # forward pass from the actual state, re-optimising against the interpolated cost-to-go
    soc = np.empty(n + 1)
    soc[0] = soc0
    ub = np.empty(n)
    fuel = 0.0
    for k in range(n):
        s_next = soc[k] + dsoc
        tot = stage(k) + np.interp(s_next, grid, values[k + 1])
        tot[(s_next < s_lo - 1e-12) | (s_next > s_hi + 1e-12)] = big
        j = int(np.argmin(tot))
        if tot[j] >= big / 2:
            raise ValueError(f"optimal_dispatch_dp: no feasible control at step {k} on the SOC grid "
                             f"(refine soc_grid_n / n_controls)")
        ub[k] = u[j]
        soc[k + 1] = s_next[j]
        fuel += float(fuel_map(min(max(load[k] - u[j], 0.0), p_rated))) * dt_s / lhv
    p_batt = np.where(ub > 0.0, ub / bat.eta_conv, ub * bat.eta_conv)
    return Result(p_batt, load - ub, soc, fuel, "optimal")


class OnOffResult(NamedTuple):
    battery_power_w: np.ndarray     # bus-side battery power per step (> 0 discharging), W
    generator_power_w: np.ndarray   # W, 0 while the engine is off
    engine_on: np.ndarray           # bool per step
    soc: np.ndarray                 # N+1 step boundaries (planning model)
    fuel_kg: float
    restarts: int
    status: str


def optimal_dispatch_dp_onoff(load_w, dt_s: float, params: HybridParams, soc0: float,
                              soc_end_min: float | None = None, soc_grid_n: int = 2001, n_controls: int = 61,
                              fuel_map: Callable | None = None, eta_batt: float | None = None,
                              engine_on0: bool = True) -> OnOffResult:
    """DP over (SOC, engine on/off) for the engine-off optimum (LIMITS map iv; Sundström & Guzzella style).

    Engine on: generator ``P_L − u`` for bus-side battery power ``u`` on a grid, fuel ``F(P_g)`` (idle fuel included
    at ``P_g = 0``). Engine off: the battery carries the whole load through the converter (bus-side ``u = P_L``
    within the discharge limit), no fuel; and since the bus then sits at the battery's voltage, a stop is allowed
    only where ``OCV(SOC) − (R0 + R1)·I ≥`` the undervoltage limit (``undervoltage_cell_v × n_series``) at the load's
    current. Off → on costs ``engine.restart_fuel_j`` of fuel and ``engine.cranking_energy_j`` from the battery;
    on → off is free. Unlike the LP's fixed-OCV(SOC0) energy, the SOC moves by ``chemical power / (Q·OCV(SOC))``
    here: engine-off plans discharge deep, where OCV is 10 % lower. ``fuel_map`` defaults to the plant's own map
    (:func:`fuel_power_curve`). LIMITS "Timing": a 401-point grid misjudges on/off plans by up to 0.5 pp, hence
    2001 by default. The forward pass re-optimises against the interpolated cost-to-go from the true state.
    """
    load = np.asarray(load_w, dtype=float).ravel()
    n = load.size
    if n == 0:
        raise ValueError("optimal_dispatch_dp_onoff: empty load profile")
    soc_end = soc0 if soc_end_min is None else float(soc_end_min)
    bat = planning_battery(params, soc0, eta_batt)
    _check_feasible(load, dt_s, params, soc0, soc_end, bat)
    bp, ep = params.battery, params.engine
    p_rated = params.generator.rated_power_w
    lhv = params.fuel.lhv_j_kg
    fuel_map = fuel_power_curve(params) if fuel_map is None else fuel_map
    s_lo, s_hi = bp.soc_min, bp.soc_max
    grid = np.unique(np.concatenate([np.linspace(s_lo, s_hi, soc_grid_n), [soc0, max(soc_end, s_lo)]]))
    q_as = bp.capacity_ah * 3600.0
    ocv_grid = np.array([pt.ocv_v(x, bp) for x in grid])
    e_per_soc = q_as * ocv_grid                                       # chemical J per unit SOC at each grid point
    n_neg = max(1, int(round(n_controls * bat.pc_max_bus_w / (bat.pc_max_bus_w + bat.pd_max_bus_w))))
    u = np.unique(np.concatenate([np.linspace(-bat.pc_max_bus_w, 0.0, n_neg + 1),
                                  np.linspace(0.0, bat.pd_max_bus_w, max(2, n_controls - n_neg))]))
    r_batt = bp.r0_ohm + bp.r1_ohm
    # terminal power behind the converter, then chemical power = terminal + (R0 + R1) I² at the grid point's OCV:
    # engine-off steps run the pack at 5-8C, where a linear efficiency fitted at 1C misses most of the loss
    term_on = np.where(u > 0.0, u / bat.eta_conv, u * bat.eta_conv)

    def chem_w(term, ocv):
        i = term / ocv
        return term + r_batt * i * i

    chem_on = chem_w(term_on[None, :], ocv_grid[:, None])             # (G, U)
    dsoc_on = -dt_s * chem_on / e_per_soc[:, None]
    v_min = bp.undervoltage_cell_v * bp.n_series
    ok_off = load <= bat.pd_max_bus_w + 1e-9
    crank_dsoc = ep.cranking_energy_j / bat.eta_dis / e_per_soc       # (G,)
    restart_kg = ep.restart_fuel_j / lhv
    big = 1e30
    nxt_on = grid[:, None] + dsoc_on
    out_on = (nxt_on < s_lo - 1e-12) | (nxt_on > s_hi + 1e-12)

    def off_step(k):
        """(next SOC, feasible) per grid point for an engine-off step k."""
        term = load[k] / bat.eta_conv
        i = term / ocv_grid
        feasible = ok_off[k] & (ocv_grid - r_batt * i >= v_min)
        return grid - dt_s * chem_w(term, ocv_grid) / e_per_soc, feasible

    def stage_on(k):
        pg = load[k] - u
        ok = (pg >= -1e-9) & (pg <= p_rated + 1e-9)
        return np.where(ok, fuel_map(np.clip(pg, 0.0, p_rated)) * dt_s / lhv, big)

    def interp(values, s):
        r = np.interp(s, grid, values)
        return np.where((s < s_lo - 1e-12) | (s > s_hi + 1e-12), big, r)

    v_on = np.where(grid >= soc_end - 1e-12, 0.0, big)
    vals_on = np.empty((n + 1, grid.size))
    vals_off = np.empty((n + 1, grid.size))
    vals_on[n], vals_off[n] = v_on, v_on.copy()
    for k in range(n - 1, -1, -1):
        tot = stage_on(k)[None, :] + np.interp(nxt_on, grid, vals_on[k + 1])
        tot[out_on] = big
        best_on = np.minimum(tot.min(axis=1), big)
        s_off, feas = off_step(k)
        best_off = np.where(feas, interp(vals_off[k + 1], s_off), big)
        vals_on[k] = np.minimum(best_on, best_off)
        vals_off[k] = np.minimum(np.minimum(best_off, interp(best_on, grid - crank_dsoc) + restart_kg), big)
    soc = np.empty(n + 1)
    soc[0] = soc0
    ub = np.empty(n)
    on = np.empty(n, bool)
    fuel = 0.0
    restarts = 0
    state_on = bool(engine_on0)
    for k in range(n):
        s = soc[k]
        ocv = pt.ocv_v(s, bp)
        eps = q_as * ocv
        s_on = s - (0.0 if state_on else ep.cranking_energy_j / bat.eta_dis / eps)
        nxt = s_on - dt_s * chem_w(term_on, ocv) / eps
        c_on = stage_on(k) + interp(vals_on[k + 1], nxt)
        j = int(np.argmin(c_on))
        cost_on = c_on[j] + (0.0 if state_on else restart_kg)
        cost_off = big
        s_off = s - dt_s * chem_w(load[k] / bat.eta_conv, ocv) / eps
        if ok_off[k] and ocv - r_batt * load[k] / bat.eta_conv / ocv >= v_min:
            cost_off = float(interp(vals_off[k + 1], np.array([s_off]))[0])
        if min(cost_on, cost_off) >= big / 2:
            raise ValueError(f"optimal_dispatch_dp_onoff: no feasible control at step {k} on the SOC grid")
        if cost_off < cost_on:
            on[k], ub[k] = False, load[k]
            soc[k + 1] = s_off
            state_on = False
        else:
            if not state_on:
                restarts += 1
                fuel += restart_kg
            on[k], ub[k] = True, u[j]
            soc[k + 1] = nxt[j]
            fuel += float(fuel_map(min(max(load[k] - u[j], 0.0), p_rated))) * dt_s / lhv
            state_on = True
    p_gen = np.where(on, load - ub, 0.0)
    return OnOffResult(ub, p_gen, on, soc, fuel, restarts, "optimal")


# ---------------------------------------------------------------------------------------------- SOC correction
def battery_chem_energy_j(soc_a: float, soc_b: float, params: HybridParams, n: int = 201) -> float:
    """∫ OCV dQ from soc_a to soc_b, J (Q · 3600 · ∫OCV(SOC) dSOC, trapezoid on the OCV table)."""
    s = np.linspace(soc_a, soc_b, n)
    v = np.array([pt.ocv_v(x, params.battery) for x in s])
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(s)) * params.battery.capacity_ah * 3600.0)


def default_equivalence(params: HybridParams, p_ref_w: float = 1500.0, eta_batt: float | None = None,
                        soc_ref: float = 0.8) -> float:
    """s0 = F'(P_ref) / (η_conv η_b), fuel J per chemical J: the marginal fuel of recharging a joule (§4, ECMS s0
    ≈ 1/(η_g e η_chg) ≈ 5.2); F' by central difference on the plant's map."""
    h = 10.0
    d = (pt.steady_fuel_power_w(p_ref_w + h, params) - pt.steady_fuel_power_w(p_ref_w - h, params)) / (2 * h)
    bat = planning_battery(params, soc_ref, eta_batt)
    return d / bat.eta_chg


def corrected_fuel_kg(fuel_kg: float, soc_start: float, soc_end: float, params: HybridParams,
                      equivalence: float | None = None, equivalence_surplus: float | None = None) -> float:
    """§4.5 rule 2: m_corr = m + s·ΔE_b,chem / H_LV with ΔE = E(soc_start) − E(soc_end) (a battery ending lower is
    charged, one ending higher credited). ``equivalence`` s in fuel J per chemical J (LP: ``Result.lam``); default
    :func:`default_equivalence`. ``equivalence_surplus``, if given, prices a battery that ended *higher* (the
    end-energy value function has a kink at E_0 when the optimum leaves the battery idle: a deficit costs the
    recharge price F'/η_chg, a surplus is worth only what it can displace, F'·η_dis; :func:`end_energy_prices`)."""
    s = default_equivalence(params) if equivalence is None else float(equivalence)
    d_e = battery_chem_energy_j(soc_end, soc_start, params)
    if d_e < 0.0 and equivalence_surplus is not None:
        s = float(equivalence_surplus)
    return float(fuel_kg + s * d_e / params.fuel.lhv_j_kg)


def end_energy_prices(load_w, dt_s, params: HybridParams, soc0: float, d_soc: float = 0.01,
                      base: Result | None = None, **lp_kw) -> tuple[float, float]:
    """(deficit price, surplus price), fuel J per chemical J: one-sided slopes of the charge-sustaining optimum's
    fuel versus its end-SOC bound, by re-solving the LP with ``SOC_N ≥ soc0 ± d_soc``. The value function is convex,
    so the deficit price is ≥ the surplus price; charging a deficit at the first and crediting a surplus at the
    second is the conservative §4.5 correction (no policy gains by ending off SOC0)."""
    bat = planning_battery(params, soc0, lp_kw.get("eta_batt"))
    base = optimal_dispatch_lp(load_w, dt_s, params, soc0, **lp_kw) if base is None else base
    lhv = params.fuel.lhv_j_kg
    bp = params.battery
    up_soc = min(soc0 + d_soc, bp.soc_max)
    dn_soc = max(soc0 - d_soc, bp.soc_min)
    prices = []
    for s_end in (up_soc, dn_soc):
        if abs(s_end - soc0) < 1e-9:
            prices.append(float("nan"))
            continue
        r = optimal_dispatch_lp(load_w, dt_s, params, soc0, soc_end_min=s_end, **lp_kw)
        prices.append((r.fuel_kg - base.fuel_kg) * lhv / ((s_end - soc0) * bat.e_per_soc_j))
    up, dn = prices
    if not math.isfinite(up):
        up = dn
    if not math.isfinite(dn):
        dn = up
    return float(up), float(min(dn, up))


__all__ = ["Result", "PlanningBattery", "planning_battery", "fuel_map_pwl", "pwl_fuel_power_w", "generator_only_fuel_kg",
           "optimal_dispatch_lp", "fuel_power_curve", "optimal_dispatch_dp", "OnOffResult", "optimal_dispatch_dp_onoff",
           "battery_chem_energy_j", "default_equivalence", "corrected_fuel_kg", "end_energy_prices"]
