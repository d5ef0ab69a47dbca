"""A lower bound on the SOC-corrected fuel of any flight of a planned load on a variable-speed genset, the governor's
transients included: the Lagrangian dual of the end-SOC constraint, by a DP over time (1 s) × engine speed.

Pure functions (numpy, no I/O). Every equation is :mod:`sitl.model.powertrain`'s (CAM §3.3-§3.5); what is relaxed
is said here, and nothing is rounded in the optimiser's favour but on the safe side.

**What is bounded.** Any flight of the 1-s load ``L_k`` (the plan's profile) through :class:`sitl.plant.Powertrain`,
passive or active bus, any battery command, any governor set point, the engine running or stopped (``engine-off``),
provided that (assumption A) the engine's speed stays in a band while it runs: from half the governor's floor to
the rated speed (every policy's set point is at or above the floor; the governor's own schedule lets the speed sag
to ≈ 3500 rpm in M2's gusts, the genset plan to ≈ 4500 rpm; above rated only friction grows). Its fuel
corrected at a price λ (fuel J per chemical J, :func:`companion.optimal.corrected_fuel_kg`) is ``F + λ ΔE_chem``.

**The instant.** Brake power ``u = Tω ≤ T_max ω`` is what the generator takes plus what spins the engine up:
``u = S + k`` with ``k = d(½Jω²)/dt`` and ``S = P + P_0g(ω) + R_g I²`` (P the generator's electrical power). The
plant burns ``(u + P_loss(ω))/e × enrichment``, and with ``s`` = the enrichment's start (85 %), ``m`` its maximum
(+25 %), whenever the enrichment acts ``u ≥ s T_max ω``, so

    fuel ≥ (u + P_loss(ω))/e + κ (u − s T_max ω)⁺,   κ = s m / ((1 − s) e)

(at or below the knee the second term is 0; the right side may be negative at closed throttle, where the plant
burns 0 ≥ it). The current is at least the one at the highest EMF, ``I ≥ I(P) = P / V(P)``, ``V(P) = (V_0 + √(V_0²
− 4 R_d P))/2`` (the active rectifier's rated EMF; a lower EMF only needs more current), convex and increasing in
P. With ``P_0g = a ω`` and ``P_loss = c ω²`` (CAM §3.3) the right side is a jointly convex function of (P, ω, k),
``k/e + R(P, ω, k)``: R holds no k outside the enrichment term and does not decrease with k.

**The second.** Jensen on the convex right side over a step: the step's fuel ≥ ``k̄/e + R(P̄, ω̄, k̄)`` in the means
(``k̄ = ΔKE/1 s``, ω̄ in the band by A), and ``min over ω̄`` of a convex piecewise quadratic is at a candidate in
closed form (the band's ends, the knee ω*, the left piece's stationary point). The ``k/e`` terms telescope over a
running interval to ``(KE_end − KE_start)/e ≥ −½Jω_idle²/e`` (it starts at idle, ends ≥ 0). The WOT limit and the
closed throttle's deceleration limit are relaxed (not imposed): dropping a constraint only lowers the bound.

**The battery.** Chemical power ``OCV·I`` against the power ``P_b = L − P`` it gives the bus: on either bus
``P_b ≤ (OCV − V1 − R0 I) I`` (an active bus's converter only takes more), so ``OCV·I ≥ P_b + R0 I² + V1 I`` with
``|I| ≥ |P_b| / V_cap`` (``V_cap``: 1.1 × (OCV at 100 % + R0 at the charge limit)); the RC branch's
``∫V1 I dt = ½C1 V1_end² + ∫V1²/R1 ≥ 0`` from rest. So ``E_chem ≥ Σ c(L_k − P̄_k)`` with ``c(p) = p + (R0/V_cap²)
p²`` (convex: Jensen again). The SOC window and the C-rates are relaxed. Behind the active bus's DC-DC (every
policy that commands the battery) the converter's ``η`` is exact and can be priced too (``converter=True``: a
tighter bound for those flights, not for the passive bus).

**The DP.** For a fixed λ ≥ 0, ``F + λ E_chem ≥ g(λ)``: the minimum over the engine's path of Σ [R + λ c] + the
restarts (λ × the cranking energy, less the new interval's ½Jω_idle²/e) + ``−½Jω_idle²/e``. The path's state at
each 1-s boundary is the engine speed, in one of ``n_cells`` cells (A, widened to half the floor .. 1.1 × rated for
the boundary speeds) or stopped (the battery carries the load). An edge from cell a to cell b is priced at the
smallest ``k̄`` the two cells allow, ``½J(lo_b² − hi_a²)``, rounded down onto a k grid (R does not decrease with k:
a lower bound); its cost is ``min over P`` of the convex ``R + λc``, sampled on a P grid and bounded below on every
grid interval by the extended secants of its neighbours (convexity), so the grid cannot land above the true
minimum. ``F ≥ g(λ)`` for every charge-sustaining flight (E_chem ≤ 0, weak duality), so ``max_λ g(λ)`` bounds it;
``g(λ_f)`` bounds a flight corrected at its own ``λ_f``.

**What the speed state buys, and what it cannot.** The engine crosses its band in ``band_traverse_s`` (≈ 0.3 s up
at WOT, ≈ 0.3 s down under the generator's load): inside one second every mean speed is reachable, so the DP cannot
tie the mean speed to the ends, and what the state prices is the flywheel: a second above the knee can be helped by
kinetic energy stored before, at most the band's ≈ 0.8 kJ. On this plant no bound over physically admissible engine
paths prices the governor's transients: the engine is fast and the battery takes what it lags. What a flight pays
above this bound is made by the control (the set point's slew, the PI's lag, the torque reserve, the 0.1-s battery
command) and by the plan's dispatch, not by the plant's physics.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from sitl.model import powertrain as pt
from sitl.model.params import HybridParams, RPM_TO_RAD_S

__all__ = ["DualBound", "band_traverse_s", "battery_chem_lower_w", "step_fuel_lower_w", "dual_value", "dual_bound",
           "bound_at_price"]


class _Consts(NamedTuple):
    e: float
    a: float          # P_0g = a ω
    c: float          # P_loss = c ω²
    kappa: float
    s_tmax: float     # s T_max
    lo: float         # the band, rad/s
    hi: float
    p_max: float      # the generator's largest electrical power


def _consts(params: HybridParams) -> _Consts:
    ep, gp = params.engine, params.generator
    s, m = ep.enrichment_start_frac, ep.enrichment_max_frac
    v0 = gp.emf_rated_v
    i = min(gp.max_current_a, v0 / (2.0 * gp.r_droop_ohm))
    return _Consts(ep.willans_e, gp.no_load_loss_w / ep.rated_rad_s, ep.friction_loss_rated_w / ep.rated_rad_s ** 2,
                   s * m / ((1.0 - s) * ep.willans_e) if m > 0.0 else 0.0, s * ep.wot_torque_nm,
                   ep.speed_floor_rpm * RPM_TO_RAD_S, ep.rated_rad_s, (v0 - gp.r_droop_ohm * i) * i)


def _copper_w(p_w, params: HybridParams):
    """R_g I(P)² at the rated EMF (the least current that makes P), W."""
    gp = params.generator
    v0 = gp.emf_rated_v
    p = np.asarray(p_w, float)
    v = 0.5 * (v0 + np.sqrt(np.maximum(v0 * v0 - 4.0 * gp.r_droop_ohm * p, 0.0)))
    i = p / v
    return gp.r_loss_ohm * i * i


def step_fuel_lower_w(p_w, k_w, params: HybridParams):
    """R(P, k) of the module docstring, W of fuel: the least over the band's mean speeds of the step's fuel bound at
    generator power ``p_w`` and kinetic-energy rate ``k_w`` (its ``k/e`` part excluded), broadcast over both."""
    q = _consts(params)
    p, k = np.broadcast_arrays(np.asarray(p_w, float), np.asarray(k_w, float))
    base = p + _copper_w(p, params)                   # P + R_g I²
    slope = q.s_tmax - q.a                            # the enrichment argument falls with ω at this rate
    w_knee = (base + k) / slope

    def r(w):
        return ((base + q.a * w + q.c * w * w) / q.e
                + q.kappa * np.maximum(base + k + q.a * w - q.s_tmax * w, 0.0))
    cands = [np.full(p.shape, q.lo), np.full(p.shape, q.hi), np.clip(w_knee, q.lo, q.hi)]
    if q.kappa > 0.0:                                  # the left piece's stationary point, inside [lo, knee]
        w_st = (q.kappa * slope - q.a / q.e) * q.e / (2.0 * q.c)
        cands.append(np.clip(np.minimum(w_st, w_knee), q.lo, q.hi))
    return np.min(np.stack([r(w) for w in cands]), axis=0)


def band_traverse_s(params: HybridParams) -> tuple[float, float]:
    """(up, down), s: the engine from the floor to the rated speed at WOT with the generator unloaded (its P_0g
    only), and from rated to the floor at closed throttle under the generator's largest power
    (:func:`sitl.model.powertrain.engine_speed_derivative`, 1-ms Euler steps)."""
    ep, gp = params.engine, params.generator
    q = _consts(params)
    h = 1e-3

    def run(w, up):
        t = 0.0
        while (w < q.hi if up else w > q.lo) and t < 60.0:
            if up:
                d = pt.engine_speed_derivative(w, ep.wot_torque_nm, pt.generator_loss_w(0.0, w, ep, gp), ep)
            else:
                d = pt.engine_speed_derivative(w, -pt.engine_friction_w(w, ep) / w,
                                               q.p_max + pt.generator_loss_w(0.0, w, ep, gp), ep)
            w += h * d
            t += h
        return t
    return run(q.lo, True), run(q.hi, False)


def battery_chem_lower_w(p_bus_w, params: HybridParams, converter: bool = False):
    """c(p) = p + (R0/V_cap²) p², W: a convex lower bound on the battery's chemical power when it gives the bus
    ``p_bus_w`` (> 0 discharging; module docstring). ``converter``: behind the active bus's DC-DC (every policy
    that commands the battery; not the passive bus), whose terminal power is ``p/η`` discharging and ``η p``
    charging (:func:`sitl.model.powertrain.active_bus`), in place of p (convex: an increasing convex function of
    a convex one)."""
    bp = params.battery
    v_cap = 1.1 * (pt.ocv_v(1.0, bp) + bp.r0_ohm * bp.max_charge_a)
    p = np.asarray(p_bus_w, float)
    if converter:
        eta = params.bus.converter_eff
        p = np.maximum(p / eta, p * eta)
    return p + (bp.r0_ohm / (v_cap * v_cap)) * p * p


def _convex_min_lower(f):
    """A lower bound on the minimum over the sampled interval of a convex function given by its samples ``f`` (last
    axis, uniform spacing): on each grid interval, the larger of its neighbours' extended secants (each lies below a
    convex function outside its own interval), at its smallest."""
    s = np.diff(f, axis=-1)                                  # per index step; secant j joins samples j and j+1
    fj, fj1 = f[..., :-1], f[..., 1:]
    pad = np.full(f.shape[:-1] + (1,), np.nan)
    sl = np.concatenate([pad, s[..., :-1]], axis=-1)         # secant j−1, extended right over interval j
    sr = np.concatenate([s[..., 1:], pad], axis=-1)          # secant j+1, extended left over interval j
    den = sl - sr
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.clip((s - sr) / np.where(den != 0.0, den, np.nan), 0.0, 1.0)
    out = np.full(fj.shape, np.inf)
    for t in (np.zeros_like(fj), np.ones_like(fj), tx):
        yl = np.where(np.isnan(sl), -np.inf, fj + np.nan_to_num(sl) * t)
        yr = np.where(np.isnan(sr), -np.inf, fj1 + np.nan_to_num(sr) * (t - 1.0))
        v = np.maximum(yl, yr)
        out = np.where(np.isnan(t), out, np.minimum(out, v))
    return np.minimum(np.min(f, axis=-1), np.min(out, axis=-1))


class DualBound(NamedTuple):
    fuel_kg: float           # max over λ of g(λ): below every charge-sustaining flight's fuel
    lam: float               # its maximiser, fuel J per chemical J
    stopped_s: float         # seconds the minimiser at λ keeps the engine stopped
    flywheel_kg: float       # the bound less the same one with k ≡ 0 (no flywheel; not a bound), at the same λ
    n_cells: int


class _Grids(NamedTuple):
    p: np.ndarray
    k: np.ndarray
    r: np.ndarray            # R on (k, p)
    edge_k: np.ndarray       # (cells, cells) index into k, rounded down
    idle_cell: int


def _grids(params: HybridParams, n_cells: int, n_p: int, n_k: int, dt_s: float) -> _Grids:
    q = _consts(params)
    ep = params.engine
    edges = np.linspace(0.5 * q.lo, 1.1 * q.hi, n_cells + 1)
    ke = 0.5 * ep.inertia_kg_m2 * edges ** 2
    kmin = (ke[None, :-1] - ke[1:, None]) / dt_s          # [a, b]: lo_b² − hi_a²
    span = float(np.max(np.abs(kmin)))
    kg = np.linspace(-span, span, n_k)
    idx = np.searchsorted(kg, kmin, side="right") - 1      # the grid value at or below
    idx = np.clip(idx, 0, n_k - 1)
    pg = np.linspace(0.0, q.p_max, n_p)
    r = step_fuel_lower_w(pg[None, :], kg[:, None], params)
    w0 = ep.idle_rpm * RPM_TO_RAD_S
    return _Grids(pg, kg, r, idx, int(np.clip(np.searchsorted(edges, w0) - 1, 0, n_cells - 1)))


def dual_value(load_w, params: HybridParams, lam: float, dt_s: float = 1.0, n_cells: int = 161, n_p: int = 81,
               n_k: int = 321, grids: _Grids | None = None, flywheel: bool = True,
               converter: bool = False) -> tuple[float, float]:
    """``(g(λ) in J of fuel, stopped seconds of its minimiser)`` (module docstring). ``flywheel=False``: every step
    at k = 0 (the same bound with the engine's kinetic energy held: for comparison, not a bound)."""
    g = _grids(params, n_cells, n_p, n_k, dt_s) if grids is None else grids
    ep = params.engine
    load = np.asarray(load_w, float)
    n = load.size
    kin = 0.5 * ep.inertia_kg_m2 * (ep.idle_rpm * RPM_TO_RAD_S) ** 2 / ep.willans_e
    restart = lam * ep.cranking_energy_j - kin
    off_w = lam * battery_chem_lower_w(load, params, converter)
    if not flywheel:
        g = g._replace(k=np.array([0.0]), r=step_fuel_lower_w(g.p[None, :], 0.0, params),
                       edge_k=np.zeros_like(g.edge_k))
    # per step and k value: min over P of R(P, k) + λ c(L − P), bounded below (convex in P)
    step = np.empty((n, g.k.size))
    chunk = max(1, 200000 // (g.k.size * g.p.size))
    for s0 in range(0, n, chunk):
        ld = load[s0:s0 + chunk]
        f = g.r[None, :, :] + lam * battery_chem_lower_w(ld[:, None, None] - g.p[None, None, :], params, converter)
        step[s0:s0 + chunk] = _convex_min_lower(f)
    run = np.full(n_cells, math.inf)
    run[g.idle_cell] = -kin
    off = math.inf
    st_run = np.zeros(n_cells)
    st_off = 0.0
    for t in range(n):
        cost = step[t][g.edge_k]                          # (a, b)
        tot = run[:, None] + cost * dt_s
        j = np.argmin(tot, axis=0)
        new_run = tot[j, np.arange(n_cells)]
        new_st = st_run[j]
        # restart: off → idle cell, then this step's edge from the idle cell
        r_from_off = off + restart + cost[g.idle_cell, :] * dt_s
        better = r_from_off < new_run
        new_run = np.where(better, r_from_off, new_run)
        new_st = np.where(better, st_off, new_st)
        best_run = float(np.min(run))
        o_stay, o_stop = off, best_run
        new_off = min(o_stay, o_stop) + off_w[t] * dt_s
        new_st_off = (st_off if o_stay <= o_stop else float(st_run[int(np.argmin(run))])) + dt_s
        run, st_run, off, st_off = new_run, new_st, new_off, new_st_off
    if off < float(np.min(run)):
        return float(off), float(st_off)
    i = int(np.argmin(run))
    return float(run[i]), float(st_run[i])


def _maximise(f, lo: float, hi: float, tol: float):
    """Golden-section maximum of a concave f on [lo, hi]: (argmax, max)."""
    gr = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - gr * (b - a), a + gr * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = f(d)
    return (c, fc) if fc >= fd else (d, fd)


def _banded(load_w, params: HybridParams, floor_rpm: float | None) -> tuple[np.ndarray, HybridParams]:
    """The load as an array (ValueError if empty, or on a fixed-speed genset) and the parameters with assumption A's
    band for the bound only: from ``floor_rpm``, by default half the governor's floor (a sagging governor's 1-s mean
    speed stays far above it: ≥ 3500 rpm flown in M2's gusts), which costs the bound 0.02 mL on M1, 0.016 % (the
    enrichment knee's speed at cruise power is above the floor anyway)."""
    load = np.asarray(load_w, float)
    if load.size == 0:
        raise ValueError("genset bound: empty load profile")
    if params.engine.speed_mode == "fixed":
        raise ValueError("genset bound: a fixed-speed genset has no speed band (use the static bound)")
    if floor_rpm is None:
        floor_rpm = 0.5 * params.engine.speed_floor_rpm
    return load, dataclasses.replace(params, engine=dataclasses.replace(params.engine, speed_floor_rpm=floor_rpm))


def bound_at_price(load_w, params: HybridParams, lam: float, dt_s: float = 1.0, n_cells: int = 161,
                   converter: bool = False, floor_rpm: float | None = None) -> float:
    """``g(λ)`` in kg of fuel: the bound on ``F + λ ΔE_chem`` of every flight of the load, whatever its end SOC
    (weak duality), so the one to hold a flight SOC-corrected at its own price ``λ`` against (a flight that does
    not end where it started is not held by ``max_λ g``, which is :func:`dual_bound`'s)."""
    load, params = _banded(load_w, params, floor_rpm)
    return dual_value(load, params, float(lam), dt_s, n_cells, converter=converter)[0] / params.fuel.lhv_j_kg


def dual_bound(load_w, params: HybridParams, dt_s: float = 1.0, n_cells: int = 161, n_p: int = 81, n_k: int = 321,
               lam_range=(0.0, 15.0), lam_tol: float = 0.01, converter: bool = False,
               floor_rpm: float | None = None) -> DualBound:
    """The dual bound (module docstring), kg: λ is the maximiser of the same bound with the speed state dropped
    (k ≡ 0: cheap, and the two differ by the flywheel's small term, so their maximisers nearly agree); the DP is then
    solved once at that λ, which is a valid bound at any λ (weak duality), short of the maximum by second order in
    the maximisers' distance. ``floor_rpm``: the band's floor of assumption A (default half the governor's).
    ValueError on an empty load or a fixed-speed genset."""
    load, params = _banded(load_w, params, floor_rpm)
    g = _grids(params, n_cells, n_p, n_k, dt_s)
    lhv = params.fuel.lhv_j_kg
    lam, g0 = _maximise(lambda x: dual_value(load, params, x, dt_s, n_cells, grids=g, flywheel=False,
                                             converter=converter)[0], *lam_range, tol=lam_tol)
    best, stopped = dual_value(load, params, lam, dt_s, n_cells, grids=g, converter=converter)
    return DualBound(best / lhv, lam, stopped, (best - g0) / lhv, n_cells)
