"""Reproduction of the thesis's battery-dispatch claims (T-5.25–5.32, §6.3–6.4) beside their SOC-corrected values.

Pure functions (numpy/scipy, HiGHS through ``scipy.optimize.linprog``; no I/O). Equations are referenced as in
``companion.optimal``: "CAM §x" = shared/reference/CONTROL_AND_MODEL.md, "T-x" = thesis equation x; LIMITS = the
prototype study (table T4 is the substitution baseline these figures must be read against).

What the thesis reports (:data:`THESIS_CLAIMS`): a full battery "saves" 34.56 % (distributed, T-5.25–5.28) and
50.05 % (decentralized, T-5.29–5.32) of the cruise's initial fuel. Neither LP has an end-of-mission charge condition,
so the battery simply substitutes for fuel (CAM §4.5, §5.2): the "saving" is the pack's energy divided by the
mission's, and it halves when the mission doubles. :func:`thesis_reproduction` reruns both rules on a load profile,
with the battery allowed to empty, and puts next to each figure

* the same run's λ-corrected fuel, CAM §4.5 rule 2 (``companion.optimal.corrected_fuel_kg``: the energy taken from the
  pack is charged back at λ, the dual of the charge-sustaining optimum's ``E_N ≥ E_0`` row), and
* the charge-sustaining optimum's saving (``companion.optimal.optimal_dispatch_lp``, CAM §5.5), which bounds every
  corrected figure (see :func:`thesis_reproduction`).

Denominator of every "% saved" here: the generator-only fuel (B1, the generator follows the load, no battery) of the
same load profile on the same piecewise-linear fuel map (``companion.optimal.generator_only_fuel_kg``). The thesis
divides by "the initial fuel in the reservoir at the beginning of the cruise phase" (§6.3, §6.4), whose value it does
not give (and its fuel state's units are unclear, CAM §2.3.5). B1's mission fuel is the only denominator defined by the
profile alone, it is LIMITS T4's convention, and it equals the thesis's exactly when the tank held just that cruise's
fuel; with more fuel aboard the thesis-convention figure is *smaller* than ours (same kg saved, larger denominator),
so ours is the most favourable reading of the thesis's convention.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import brentq, linprog

from companion import optimal as opt
from sitl.model import powertrain as pt
from sitl.model.params import HybridParams

#: The thesis's headline savings, % (values as printed; where each is: :data:`THESIS_CLAIM_SOURCES`).
THESIS_CLAIMS: dict[str, float] = {
    "lqr_blind_pct": 3.5,        # composite LQR without battery-disturbance information ("blind")
    "lqr_aware_pct": 4.5,        # disturbance-aware composite LQR (the upper end of "3.5 − 4.5 %")
    "distributed_pct": 34.56,    # distributed battery dispatch, full battery
    "decentralized_pct": 50.05,  # decentralized battery dispatch, full battery
}

#: Where each number of :data:`THESIS_CLAIMS` is printed in the thesis (section / figure ids).
THESIS_CLAIM_SOURCES: dict[str, str] = {
    "lqr_blind_pct": "§6.2, Fig. 6.6 a (lower end of the 3.5–4.5 % range; % of the fuel at the start of cruise)",
    "lqr_aware_pct": "§6.2, Fig. 6.6 b; Abstract; ch. 7 Summary (4.5 %)",
    "distributed_pct": "§6.3 (after Fig. 6.8), Fig. 6.9; Abstract; ch. 7 Summary; LP T-5.25–5.28 (§5.4)",
    "decentralized_pct": "§6.4 (after Fig. 6.10), last panel of Fig. 6.12; Abstract; ch. 7 Summary; "
                         "LP T-5.29–5.32 (§5.4). §6.4 states it as leftover fuel (% of the initial volume), the "
                         "Abstract and ch. 7 as fuel saved",
}

#: Which :data:`THESIS_CLAIMS` entry a reproduction policy is compared with (full battery only).
_CLAIM_OF_POLICY = {"distributed": "distributed_pct", "decentralized": "decentralized_pct"}

POLICIES = ("distributed", "decentralized", "decentralized_cs")

_DEGENERATE_NOTE = ("degenerate LP: the objective is parallel to the energy row, so every allocation that spends the "
                    "available energy is optimal and HiGHS returns an arbitrary vertex (CAM §5.3/§5.4); only the "
                    "energy total is meaningful, not the time profile")


class ThesisDispatch(NamedTuple):
    """Result of one thesis dispatch LP (all arrays per step, length N)."""

    battery_power_w: np.ndarray    # P_2, battery power delivered to the bus, W (> 0 discharging, < 0 charging)
    generator_power_w: np.ndarray  # generator electrical power, W (bus balance: P_g = P_L − P_2)
    beta: np.ndarray               # generator share P_g / P_3,base (distributed: the decision variable β_k, T-5.28)
    energy_used_j: float           # energy taken from the battery, in the units of e_avail_j (< 0: net charge)
    energy_avail_j: float          # the E_2^tot given (T-5.27 / T-5.32)
    p_sup_w: np.ndarray | None     # decentralized: the aggregator's published support request P_sup (T-5.30)
    degenerate: bool               # the optimal face holds more than one allocation (see ``note``)
    note: str


# ------------------------------------------------------------------------------------------------- validation
def _profile(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise ValueError(f"{name}: empty profile (need at least one step)")
    if n is not None and a.size != n:
        raise ValueError(f"{name}: length {a.size} differs from the load profile's {n}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite value at step {int(np.argmin(np.isfinite(a)))}")
    if np.any(a < 0.0):
        k = int(np.argmin(a))
        raise ValueError(f"{name}: negative power {a[k]:.1f} W at step {k} (bus load and generator output must be "
                         f"≥ 0: the rectifier cannot sink power)")
    return a


def _positive(v: float, name: str, strict: bool = True) -> float:
    v = float(v)
    if not math.isfinite(v) or (v <= 0.0 if strict else v < 0.0):
        raise ValueError(f"{name} must be {'> 0' if strict else '≥ 0'} and finite, got {v!r}")
    return v


def _check_soc0(soc0: float, params: HybridParams) -> float:
    bp = params.battery
    soc0 = float(soc0)
    if not (bp.soc_min - 1e-12 <= soc0 <= bp.soc_max + 1e-12):
        raise ValueError(f"soc0 {soc0:.3f} outside the SOC window [soc_min {bp.soc_min}, soc_max {bp.soc_max}]")
    return min(max(soc0, bp.soc_min), bp.soc_max)


# ------------------------------------------------------------------------------------------------ distributed
def distributed_dispatch_thesis(load_w, p_gen_base_w, dt_s: float, e_avail_j: float,
                                p_dis_max_w: float) -> ThesisDispatch:
    """Distributed battery dispatch, thesis T-5.25–5.28 as the LP of CAM §5.3.

    ``max_β Σ_k P_2[k]`` s.t. ``P_2[k] = P_4[k] − β_k P_3[k]`` (T-5.26), ``Σ_k P_2[k] ΔT ≤ E_2^tot`` (T-5.27),
    ``β_k ∈ [0, 1]`` (T-5.28), plus CAM §5.3's ``P_2 ≤ P_dis,max`` (a bound on β). Labels as CAM §5.3: 2 = battery,
    3 = generator (its baseline output), 4 = load. As printed there are no efficiencies: ``e_avail_j`` is the energy
    the battery may still deliver *to the bus* (J), and ``P_2`` may go negative (lossless charging) only where the
    baseline generator output exceeds the load.

    Parameters
    ----------
    load_w : (N,) bus load P_4 per step, W (≥ 0).
    p_gen_base_w : (N,) baseline generator output P_3, W (≥ 0); generator-only (B1) is ``p_gen_base_w = load_w``.
    dt_s : step ΔT, s.   e_avail_j : E_2^tot, J (≥ 0).   p_dis_max_w : battery discharge limit (bus side), W.

    Returns
    -------
    ThesisDispatch with ``beta`` = β_k. The objective equals the energy row (``max Σ P_2`` ⇔ ``min Σ β P_3``, and
    the row is ``−ΔT Σ β P_3 ≤ E − ΔT Σ P_4``), so the LP is **degenerate** whenever the energy row binds: the energy
    total is determined, the time profile is whatever vertex HiGHS picks (CAM §5.3 saw β = 0 for the first 288 s,
    then β = 1). ``degenerate``/``note`` say so. The row is slack only when the battery can carry all the load its
    discharge limit allows (with ``P_3 = P_4``: ``E_2^tot ≥ ΔT Σ min(P_4, P_dis,max)``); β then sits at its floor,
    uniquely.

    Raises ValueError for bad input or an infeasible problem (constraint named).
    """
    p4 = _profile(load_w, "load_w")
    p3 = _profile(p_gen_base_w, "p_gen_base_w", p4.size)
    dt_s = _positive(dt_s, "dt_s")
    e_avail = _positive(e_avail_j, "e_avail_j", strict=False)
    p_max = _positive(p_dis_max_w, "p_dis_max_w", strict=False)
    n = p4.size
    # P_2 ≤ P_dis,max  ⇔  β_k ≥ (P_4 − P_dis,max) / P_3
    lo = np.zeros(n)
    has3 = p3 > 0.0
    lo[has3] = np.maximum(0.0, (p4[has3] - p_max) / p3[has3])
    bad = (~has3 & (p4 > p_max + 1e-9)) | (lo > 1.0 + 1e-12)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"distributed_dispatch_thesis: load {p4[k]:.0f} W at step {k} exceeds the baseline generator "
                         f"output ({p3[k]:.0f} W) plus the battery discharge limit P_dis,max ({p_max:.0f} W)")
    lo = np.minimum(lo, 1.0)
    # least battery energy any β can use: all β at 1 (T-5.27 must still hold)
    e_floor = float(np.sum(p4 - p3) * dt_s)
    if e_floor > e_avail * (1.0 + 1e-9) + 1e-9:
        raise ValueError(f"distributed_dispatch_thesis: energy constraint T-5.27 infeasible: even β = 1 needs "
                         f"{e_floor:.0f} J from the battery, E_2^tot = {e_avail:.0f} J")
    res = linprog(p3 * dt_s, A_ub=-(p3 * dt_s)[None, :], b_ub=[e_avail - float(np.sum(p4) * dt_s)],
                  bounds=np.column_stack([lo, np.ones(n)]), method="highs")
    if res.status != 0:
        raise ValueError(f"distributed_dispatch_thesis: HiGHS failed: {res.message}")
    beta = np.clip(res.x, lo, 1.0)
    p_gen = beta * p3
    p2 = p4 - p_gen
    used = float(np.sum(p2) * dt_s)
    binding = used >= e_avail - 1e-6 * max(1.0, e_avail)
    free = np.count_nonzero(has3 & (lo < 1.0))
    degenerate = bool(binding and free >= 2)
    note = _DEGENERATE_NOTE if degenerate else "energy row slack or a single free step: the solution is unique"
    return ThesisDispatch(p2, p_gen, beta, used, e_avail, None, degenerate, note)


# ---------------------------------------------------------------------------------------------- decentralized
def aggregator_support_w(load_w, dt_s: float, p_dis_max_w: float, *, tau_s: float = 20.0,
                         support_offset_w: float = 0.0, p2_min_w=0.0, p_gen_max_w: float | None = None,
                         p_gen_ref_w=None) -> np.ndarray:
    """The generator-as-aggregator's published support request (CAM §5.4, thesis T-5.30's P_sup), W per step.

    ``P_g,ref = clip(LPF_τs(P_L) − support_offset_w, 0, p_gen_max_w)`` (causal first-order filter started at
    ``P_L[0]``; ``tau_s = 0`` is no filter) unless ``p_gen_ref_w`` is given, and
    ``P_sup = clip(P_L − P_g,ref, P_2,min, P_dis,max)``: the battery covers what lies above the generator's smooth
    trajectory and, where ``P_2,min < 0``, absorbs dips. CAM §5.4's SOC feedback ``k_soc(SOC_ref − SOC)`` has no
    place in a batch LP published before the battery answers; the battery LP's energy rows do that job, and
    ``support_offset_w`` is the charge-depleting counterpart (a constant extra request, e.g. the mean power a full
    pack can give over the mission: "the power that the battery will supplement depends on the initial SOC", §6.4).
    """
    p_l = _profile(load_w, "load_w")
    dt_s = _positive(dt_s, "dt_s")
    p_max = _positive(p_dis_max_w, "p_dis_max_w", strict=False)
    p2_min = np.broadcast_to(np.asarray(p2_min_w, dtype=float), p_l.shape)
    if p_gen_ref_w is None:
        tau = float(tau_s)
        if not math.isfinite(tau) or tau < 0.0:
            raise ValueError(f"tau_s must be ≥ 0 and finite, got {tau_s!r}")
        a = 1.0 if tau == 0.0 else 1.0 - math.exp(-dt_s / tau)
        lpf = np.empty_like(p_l)
        y = p_l[0]
        for k, x in enumerate(p_l):
            y += a * (x - y)
            lpf[k] = y
        ref = lpf - float(support_offset_w)
    else:
        ref = np.asarray(p_gen_ref_w, dtype=float).ravel()
        if ref.size != p_l.size:
            raise ValueError(f"p_gen_ref_w: length {ref.size} differs from the load profile's {p_l.size}")
    ref = np.clip(ref, 0.0, np.inf if p_gen_max_w is None else float(p_gen_max_w))
    return np.minimum(np.maximum(p_l - ref, p2_min), p_max)


def decentralized_dispatch_thesis(load_w, dt_s: float, e_avail_j: float, p_dis_max_w: float, *,
                                  p_sup_w=None, tau_s: float = 20.0, support_offset_w: float | None = None,
                                  p_gen_max_w: float | None = None, p2_min_w=0.0, weights=None,
                                  charge_sustaining: bool = False, e_headroom_j: float = 0.0,
                                  eta_dis: float = 1.0, eta_chg: float = 1.0) -> ThesisDispatch:
    """Decentralized battery dispatch, thesis T-5.29–5.32 in CAM §5.4's well-posed form.

    The generator (aggregator) publishes ``P_sup`` (:func:`aggregator_support_w` unless ``p_sup_w`` is given); the
    battery answers with the LP ``max Σ_k w_k P_2[k]`` s.t. ``P_2,min[k] ≤ P_2[k] ≤ P_sup[k]`` (T-5.30/5.31),
    ``P_2 = P⁺ − P⁻``, ``E[k+1] = E[k] − ΔT (P⁺/η_dis − η_chg P⁻)``, ``E_0 − E_avail ≤ E[k] ≤ E_0 + E_headroom``
    (T-5.32 with SOC dynamics, CAM §5.4) and, with ``charge_sustaining``, ``E_N ≥ E_0``. With ``η = 1``,
    ``P_2,min = 0`` and uniform weights this is T-5.29–5.32 as printed.

    Parameters
    ----------
    load_w : (N,) bus load, W.  dt_s : step, s.
    e_avail_j : energy the battery may give before it is empty, J, in the units of the energy balance (chemical J
        when ``eta_dis < 1``; bus J for the printed lossless form).
    p_dis_max_w : discharge limit, bus side, W.
    support_offset_w : aggregator's constant extra request (see :func:`aggregator_support_w`); default
        ``η_dis E_avail / (N ΔT)`` (the mean support the pack can give: a full pack is used up) when not
        ``charge_sustaining``, else 0.
    p_gen_max_w : generator rating; caps P_g,ref and raises P_2,min to ``P_L − p_gen_max_w`` where needed.
    p2_min_w : scalar or (N,) lower bound of P_2, W (< 0 allows charging; T-5.31's ``P_2,min^out``).
    weights : (N,) w_k ≥ 0, marginal fuel saved per bus watt (CAM §5.4); default uniform (T-5.29 as printed).
    e_headroom_j : energy the battery may take above E_0 before it is full (same units as ``e_avail_j``).

    Returns
    -------
    ThesisDispatch (``energy_used_j = E_0 − E_N``; ``beta = P_g/P_L``, Fig. 6.10's post-processed share). With
    uniform weights and ``Σ P_sup⁺ ΔT / η_dis > E_avail`` the LP is degenerate (CAM §5.4), flagged like
    :func:`distributed_dispatch_thesis`. A 1e-6-relative throughput penalty keeps P⁺ and P⁻ from being both
    positive in one step (which would waste energy at no objective cost).
    """
    p_l = _profile(load_w, "load_w")
    n = p_l.size
    dt_s = _positive(dt_s, "dt_s")
    e_avail = _positive(e_avail_j, "e_avail_j", strict=False)
    e_head = _positive(e_headroom_j, "e_headroom_j", strict=False)
    p_max = _positive(p_dis_max_w, "p_dis_max_w", strict=False)
    eta_d = _positive(eta_dis, "eta_dis")
    eta_c = _positive(eta_chg, "eta_chg")
    if eta_d > 1.0 or eta_c > 1.0:
        raise ValueError(f"efficiencies must be ≤ 1 (eta_dis {eta_d}, eta_chg {eta_c})")
    p2_lo = np.array(np.broadcast_to(np.asarray(p2_min_w, dtype=float), (n,)))
    if p_gen_max_w is not None:
        p2_lo = np.maximum(p2_lo, p_l - _positive(p_gen_max_w, "p_gen_max_w", strict=False))
    if np.any(p2_lo > p_max + 1e-9):
        k = int(np.argmax(p2_lo - p_max))
        raise ValueError(f"decentralized_dispatch_thesis: load {p_l[k]:.0f} W at step {k} exceeds the generator "
                         f"rating plus the battery discharge limit P_dis,max ({p_max:.0f} W)")
    if p_sup_w is None:
        if support_offset_w is None:
            support_offset_w = 0.0 if charge_sustaining else eta_d * e_avail / (n * dt_s)
        p_sup = aggregator_support_w(p_l, dt_s, p_max, tau_s=tau_s, support_offset_w=support_offset_w,
                                     p2_min_w=p2_lo, p_gen_max_w=p_gen_max_w)
    else:
        p_sup = np.asarray(p_sup_w, dtype=float).ravel()
        if p_sup.size != n or not np.all(np.isfinite(p_sup)):
            raise ValueError(f"p_sup_w: need {n} finite values")
        p_sup = np.minimum(np.maximum(p_sup, p2_lo), p_max)      # T-5.30/5.31 bounds must be compatible
    if weights is None:
        w = np.ones(n)
        uniform = True
    else:
        w = np.asarray(weights, dtype=float).ravel()
        if w.size != n or not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError(f"weights: need {n} finite values ≥ 0")
        uniform = bool(np.ptp(w) <= 1e-12 * max(1.0, float(np.max(w))))

    # variables: P⁺[k] (n) | P⁻[k] (n) | e[k] = E[k+1] − E_0 (n)
    i_p, i_m, i_e = 0, n, 2 * n
    eps = 1e-6 * max(float(np.mean(w)), 1e-12)
    c = np.concatenate([(-w + eps) * dt_s, (w + eps) * dt_s, np.zeros(n)])
    k = np.arange(n)
    rows = np.concatenate([k, k[1:], k, k])
    cols = np.concatenate([i_e + k, i_e + k[:-1], i_p + k, i_m + k])
    vals = np.concatenate([np.ones(n), -np.ones(n - 1), np.full(n, dt_s / eta_d), np.full(n, -dt_s * eta_c)])
    a_eq = sp.csr_matrix((vals, (rows, cols)), shape=(n, 3 * n))
    lo = np.concatenate([np.maximum(p2_lo, 0.0), np.maximum(-p_sup, 0.0), np.full(n, -e_avail)])
    hi = np.concatenate([np.maximum(p_sup, 0.0), np.maximum(-p2_lo, 0.0), np.full(n, e_head)])
    if charge_sustaining:
        lo[-1] = max(lo[-1], 0.0)
    res = linprog(c, A_eq=a_eq, b_eq=np.zeros(n), bounds=np.column_stack([lo, hi]), method="highs")
    if res.status != 0:
        what = " (E_N ≥ E_0 with the charge bound P_2,min)" if charge_sustaining else ""
        raise ValueError(f"decentralized_dispatch_thesis: energy constraint T-5.32 infeasible{what} or HiGHS "
                         f"failed: {res.message}")
    x = res.x
    p2 = x[i_p:i_p + n] - x[i_m:i_m + n]
    p_gen = p_l - p2
    used = float(-x[i_e + n - 1])
    beta = np.divide(p_gen, p_l, out=np.ones(n), where=p_l > 0.0)
    want = float(np.sum(np.maximum(p_sup, 0.0)) * dt_s / eta_d)
    degenerate = bool(uniform and want > e_avail * (1.0 + 1e-9) and not charge_sustaining)
    note = _DEGENERATE_NOTE if degenerate else ("weighted or energy-unconstrained: P_2 follows P_sup where the "
                                                "energy allows, the largest weights first")
    return ThesisDispatch(p2, p_gen, beta, used, e_avail, p_sup, degenerate, note)


# ---------------------------------------------------------------------------------------------- reproduction
def _soc_after(used_chem_j: float, soc0: float, params: HybridParams) -> float:
    """SOC after taking ``used_chem_j`` chemical J from soc0 (inverse of ``optimal.battery_chem_energy_j``)."""
    bp = params.battery
    if abs(used_chem_j) < 1e-9:
        return soc0
    g = lambda s: opt.battery_chem_energy_j(s, soc0, params) - used_chem_j  # noqa: E731
    lo, hi = (bp.soc_min - 0.05, soc0) if used_chem_j > 0.0 else (soc0, bp.soc_max + 0.05)
    return float(brentq(g, lo, hi, xtol=1e-10))


def _marginal_fuel(p_gen_w: np.ndarray, params: HybridParams, h_w: float = 10.0) -> np.ndarray:
    """dF/dP_g of the plant's static map (central difference), fuel W per electrical W: CAM §5.4's weights."""
    p_max = params.generator.rated_power_w
    out = np.empty(p_gen_w.size)
    for k, p in enumerate(np.clip(p_gen_w, h_w, p_max - h_w)):
        out[k] = (pt.steady_fuel_power_w(p + h_w, params) - pt.steady_fuel_power_w(p - h_w, params)) / (2 * h_w)
    return out


def thesis_reproduction(load_w, dt_s: float, params: HybridParams,
                        soc0_values: Sequence[float] = (0.80, 0.60, 0.40, 0.20), battery_full: bool = True, *,
                        policies: Sequence[str] = POLICIES, tau_s: float = 20.0, n_segments: int = 8) -> list[dict]:
    """Thesis dispatch rules at each initial SOC of a sweep (thesis Figs. 6.7–6.12), raw and SOC-corrected.

    Parameters
    ----------
    load_w : (N,) bus load per step, W (from a simulated mission; ≥ 0, not empty).
    dt_s : step, s.   params : plant (battery, converter, generator rating, fuel map).
    soc0_values : initial SOCs, each inside ``[soc_min, soc_max]``.
    battery_full : add the full pack, ``soc0 = soc_max`` (the thesis's headline case), in front of the sweep if absent.
    policies : any of ``"distributed"`` (T-5.25–5.28, baseline P_3 = B1's generator output = the load),
        ``"decentralized"`` (T-5.29–5.32, aggregator LPF τ = ``tau_s`` with the depleting offset, marginal-fuel
        weights, no charging) and ``"decentralized_cs"`` (the same with charging allowed at the 1C limit and
        ``E_N ≥ E_0``).

    Every run uses the planning model of ``companion.optimal`` (converter η_c and battery η_b of
    :func:`companion.optimal.planning_battery` at soc0, discharge/charge limits, generator rating, fuel on the
    ``fuel_map_pwl`` fit, whose B1 fuel is the denominator). The pack may be emptied to ``soc_min``: the available chemical energy is
    ``battery_chem_energy_j(soc_min, soc0)`` (the OCV integral, which is ≤ the LP's fixed-OCV(soc0) energy, so every
    thesis plan is feasible for the LP too), the distributed LP gets its bus-side value ``η_dis ×`` that, and the end
    SOC inverts the same integral, so the correction charges back exactly the energy used.

    Returns one dict per (soc0, policy), sweep order, with keys: ``policy``, ``soc0``, ``full`` (soc0 = soc_max),
    ``fuel_kg``, ``fuel_gen_only_kg`` (B1), ``saving_thesis_pct`` (raw, % of B1), ``soc_end``, ``fuel_corrected_kg``
    (CAM §4.5 rule 2 with λ), ``saving_corrected_pct``, ``battery_energy_used_wh`` (chemical, E_0 − E_N),
    ``battery_share_pct`` (bus energy from the battery, % of the mission's load energy: the substitution ratio),
    ``lam`` (fuel J per chemical J), ``lam_source`` ("lp_dual" or "default_equivalence"), ``fuel_opt_kg`` and
    ``saving_opt_pct`` (the charge-sustaining optimum), ``b1_over_rating_s`` (seconds B1 exceeds the rating),
    ``degenerate``, ``thesis_claim_pct`` (the thesis figure this row reproduces, or None).

    Why ``saving_corrected_pct ≤ saving_opt_pct``: the optimum's fuel V(b) as a function of the end-energy bound
    ``E_N ≥ b`` is convex (an LP's optimal value in its right-hand side), and λ is its subgradient at b = E_0, so
    ``V(E_N) ≥ V(E_0) − λ (E_0 − E_N)``. A thesis plan is feasible for the bound b = its own E_N, so its fuel
    ``m ≥ V(E_N)`` and ``m + λ (E_0 − E_N) ≥ V(E_0)``: no corrected figure beats the optimum (up to solver
    tolerances, and exactly only while the load stays within the generator rating, where B1 itself is feasible).
    """
    load = _profile(load_w, "load_w")
    dt_s = _positive(dt_s, "dt_s")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ValueError(f"thesis_reproduction: unknown policies {unknown} (known: {', '.join(POLICIES)})")
    bp = params.battery
    sweep = [_check_soc0(s, params) for s in soc0_values]
    if battery_full and not any(abs(s - bp.soc_max) < 1e-12 for s in sweep):
        sweep.insert(0, bp.soc_max)
    if not sweep:
        raise ValueError("thesis_reproduction: empty soc0 sweep (give soc0_values or battery_full=True)")
    pwl = opt.fuel_map_pwl(params, n_segments)
    lhv = params.fuel.lhv_j_kg
    p_rated = params.generator.rated_power_w
    fuel_b1 = opt.generator_only_fuel_kg(load, dt_s, params, pwl)
    e_load = float(np.sum(load) * dt_s)
    over_s = float(np.count_nonzero(load > p_rated) * dt_s)

    def fuel_of(p_gen):
        return float(np.sum(opt.pwl_fuel_power_w(p_gen, pwl)) * dt_s / lhv)

    rows: list[dict] = []
    for soc0 in sweep:
        bat = opt.planning_battery(params, soc0, None)
        best = opt.optimal_dispatch_lp(load, dt_s, params, soc0, pwl=pwl)
        lam, lam_src = best.lam, "lp_dual"
        if not math.isfinite(lam):
            lam, lam_src = opt.default_equivalence(params), "default_equivalence"
        saving_opt = 100.0 * (fuel_b1 - best.fuel_kg) / fuel_b1
        # usable chemical energy, within both the OCV integral and the LP's fixed-OCV(soc0) planning model
        e_avail = min(opt.battery_chem_energy_j(bp.soc_min, soc0, params), (soc0 - bp.soc_min) * bat.e_per_soc_j)
        e_head = min(opt.battery_chem_energy_j(soc0, bp.soc_max, params), (bp.soc_max - soc0) * bat.e_per_soc_j)
        for policy in policies:
            if policy == "distributed":
                d = distributed_dispatch_thesis(load, load, dt_s, bat.eta_dis * e_avail, bat.pd_max_bus_w)
                # P_2 ≥ 0 here (P_3 = P_4): chemical energy = bus energy / η_dis
                used_chem = float(np.sum(np.maximum(d.battery_power_w, 0.0)) * dt_s / bat.eta_dis)
            else:
                cs = policy == "decentralized_cs"
                p2_min = -np.minimum(bat.pc_max_bus_w, np.maximum(p_rated - load, 0.0)) if cs else 0.0
                offset = 0.0 if cs else bat.eta_dis * e_avail / (load.size * dt_s)
                p_sup = aggregator_support_w(load, dt_s, bat.pd_max_bus_w, tau_s=tau_s, support_offset_w=offset,
                                             p2_min_w=p2_min, p_gen_max_w=p_rated)
                # a request below zero would force charging (T-5.30), infeasible for a full pack with E_N ≥ E_0:
                # charging stays allowed down to P_2,min but is the battery's choice
                p_sup = np.maximum(p_sup, 0.0)
                w = _marginal_fuel(load - np.maximum(p_sup, 0.0), params)
                # the thesis rule (like B1 and the distributed LP) knows no generator rating: only the
                # charge-sustaining variant, compared with the rated optimum, must respect it
                d = decentralized_dispatch_thesis(load, dt_s, e_avail, bat.pd_max_bus_w, p_sup_w=p_sup,
                                                  p_gen_max_w=p_rated if cs else None, p2_min_w=p2_min, weights=w,
                                                  charge_sustaining=cs, e_headroom_j=e_head if cs else 0.0,
                                                  eta_dis=bat.eta_dis, eta_chg=bat.eta_chg)
                used_chem = d.energy_used_j
            fuel = fuel_of(d.generator_power_w)
            soc_end = _soc_after(used_chem, soc0, params)
            fuel_corr = opt.corrected_fuel_kg(fuel, soc0, soc_end, params, lam)
            full = abs(soc0 - bp.soc_max) < 1e-12
            claim = THESIS_CLAIMS[_CLAIM_OF_POLICY[policy]] if full and policy in _CLAIM_OF_POLICY else None
            rows.append({
                "policy": policy,
                "soc0": soc0,
                "full": full,
                "fuel_kg": fuel,
                "fuel_gen_only_kg": fuel_b1,
                "saving_thesis_pct": 100.0 * (fuel_b1 - fuel) / fuel_b1,
                "soc_end": soc_end,
                "fuel_corrected_kg": fuel_corr,
                "saving_corrected_pct": 100.0 * (fuel_b1 - fuel_corr) / fuel_b1,
                "battery_energy_used_wh": used_chem / 3600.0,
                "battery_share_pct": 100.0 * float(np.sum(d.battery_power_w) * dt_s) / e_load if e_load > 0 else 0.0,
                "lam": float(lam),
                "lam_source": lam_src,
                "fuel_opt_kg": best.fuel_kg,
                "saving_opt_pct": saving_opt,
                "b1_over_rating_s": over_s,
                "degenerate": d.degenerate,
                "thesis_claim_pct": claim,
            })
    return rows


def _fmt(v, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def markdown_table(rows: Sequence[dict]) -> str:
    """Our figures beside the thesis's and the SOC-corrected ones, as a Markdown table (rows of
    :func:`thesis_reproduction`). The thesis column is filled only for the full-battery rows it reports."""
    head = ("| policy | SOC0 | fuel g | B1 g | saved, thesis-style % | thesis % | end SOC | battery Wh "
            "| battery share % | saved, λ-corrected % | charge-sustaining optimum % |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['soc0']:.2f} | {1e3 * r['fuel_kg']:.1f} | {1e3 * r['fuel_gen_only_kg']:.1f} "
            f"| {r['saving_thesis_pct']:.2f} | {_fmt(r.get('thesis_claim_pct'), '.2f')} | {r['soc_end']:.3f} "
            f"| {r['battery_energy_used_wh']:.1f} | {r['battery_share_pct']:.1f} | {r['saving_corrected_pct']:.2f} "
            f"| {r['saving_opt_pct']:.2f} |")
    lines.append("")
    lines.append("Savings are % of the generator-only (B1) fuel of the same profile; thesis-style = battery allowed "
                 "to empty, raw fuel; λ-corrected = the energy taken from the pack charged back at λ "
                 "(CAM §4.5 rule 2). "
                 f"Thesis LQR claims (not reproduced here): blind {THESIS_CLAIMS['lqr_blind_pct']} %, aware "
                 f"{THESIS_CLAIMS['lqr_aware_pct']} % ({THESIS_CLAIM_SOURCES['lqr_blind_pct'].split(',')[0]}).")
    return "\n".join(lines)


__all__ = ["THESIS_CLAIMS", "THESIS_CLAIM_SOURCES", "POLICIES", "ThesisDispatch", "distributed_dispatch_thesis",
           "aggregator_support_w", "decentralized_dispatch_thesis", "thesis_reproduction", "markdown_table"]
