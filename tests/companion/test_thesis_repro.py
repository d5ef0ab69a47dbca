"""Thesis dispatch reproduction (companion/thesis_repro.py): the degenerate LPs, substitution scaling, the
charge-sustaining bound on every corrected figure, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from companion import optimal as o
from companion import thesis_repro as tr
from sitl.model import params as P

DT = 1.0


def synthetic_load(n: int = 600, seed: int = 0) -> np.ndarray:
    """Seeded 1-s bus load, ~1.5 kW ± 0.3 kW: an OU process (τ 10 s, 80 % of the variance's sd) plus white noise,
    clipped to [300, 2400] W (inside the 2.5 kW rating, so generator-only B1 is feasible)."""
    rng = np.random.default_rng(seed)
    a = np.exp(-DT / 10.0)
    ou = np.empty(n)
    x = 0.0
    for k in range(n):
        x = a * x + np.sqrt(1.0 - a * a) * rng.normal()
        ou[k] = x
    return np.clip(1500.0 + 300.0 * (0.8 * ou + 0.6 * rng.normal(size=n)), 300.0, 2400.0)


@pytest.fixture(scope="module")
def params():
    return P.default()


@pytest.fixture(scope="module")
def load():
    return synthetic_load()


@pytest.fixture(scope="module")
def sweep(params, load):
    return tr.thesis_reproduction(load, DT, params)


def _row(rows, policy, soc0):
    (r,) = [r for r in rows if r["policy"] == policy and abs(r["soc0"] - soc0) < 1e-12]
    return r


# ------------------------------------------------------------------------------------------------ distributed
def test_distributed_lp_spends_all_available_energy(params, load):
    """T-5.27 binds whenever the pack cannot carry the whole load. Degenerate LP: check the energy total, not the
    vertex (any β with Σ P_2 ΔT = E_avail has the same objective; a uniform β is one of them)."""
    bat = o.planning_battery(params, 0.95, None)
    e_load = float(np.sum(load) * DT)
    e_avail = 0.3 * e_load
    d = tr.distributed_dispatch_thesis(load, load, DT, e_avail, bat.pd_max_bus_w)
    assert d.energy_used_j == pytest.approx(e_avail, rel=1e-7)
    assert float(np.sum(d.battery_power_w) * DT) == pytest.approx(e_avail, rel=1e-7)
    assert d.degenerate and "degenerate" in d.note
    assert np.all((d.beta >= -1e-12) & (d.beta <= 1.0 + 1e-12))
    assert np.all(d.battery_power_w <= bat.pd_max_bus_w + 1e-6)
    np.testing.assert_allclose(d.battery_power_w + d.generator_power_w, load, atol=1e-9)   # bus balance T-5.26
    # another optimal point of the same face: the uniform share β = 1 − E/E_load gives the same Σ P_2
    beta_u = 1.0 - e_avail / e_load
    assert float(np.sum(load - beta_u * load) * DT) == pytest.approx(float(np.sum(d.battery_power_w) * DT), rel=1e-7)


def test_distributed_slack_energy_row_is_unique(params, load):
    """A pack larger than the mission: the row is slack, β sits at its P_dis,max floor (unique, not degenerate)."""
    bat = o.planning_battery(params, 0.95, None)
    d = tr.distributed_dispatch_thesis(load, load, DT, 2.0 * float(np.sum(load) * DT), bat.pd_max_bus_w)
    assert not d.degenerate
    np.testing.assert_allclose(d.battery_power_w, np.minimum(load, bat.pd_max_bus_w), atol=1e-6)


# ---------------------------------------------------------------------------------------------- decentralized
def test_decentralized_printed_form_follows_request_when_energy_suffices(load):
    """CAM §5.4: with uniform weights and Σ P_sup ΔT ≤ E_avail the LP's unique answer is P_2 = P_sup."""
    p_sup = tr.aggregator_support_w(load, DT, 2000.0, tau_s=20.0)
    e_need = float(np.sum(p_sup) * DT)
    d = tr.decentralized_dispatch_thesis(load, DT, 1.5 * e_need, 2000.0, p_sup_w=p_sup)
    np.testing.assert_allclose(d.battery_power_w, p_sup, atol=1e-6)
    assert d.energy_used_j == pytest.approx(e_need, rel=1e-7) and not d.degenerate
    assert np.all(p_sup >= 0.0) and np.all(d.generator_power_w >= -1e-9)


def test_charge_sustaining_decentralized_ends_at_or_above_soc0(params, load, sweep):
    """E_N ≥ E_0 holds to the LP tolerance, both in the sweep and in a weighted case where cycling pays (peak
    weights 3× the rest, above the 1/η² ≈ 1.1 round-trip cost), so the battery really discharges and recharges."""
    for r in sweep:
        if r["policy"] == "decentralized_cs":
            assert r["soc_end"] >= r["soc0"] - 1e-6, r
    w = np.where(load > 1700.0, 3.0, 1.0)
    kw = dict(p2_min_w=-300.0, weights=w, e_headroom_j=2e5, eta_dis=0.95, eta_chg=0.95, tau_s=20.0)
    cs = tr.decentralized_dispatch_thesis(load, DT, 3e5, 2000.0, charge_sustaining=True, **kw)
    assert cs.energy_used_j <= 1e-6 * 3e5                      # E_0 − E_N ≤ tolerance (J)
    assert float(np.sum(np.maximum(cs.battery_power_w, 0.0)) * DT) > 1e4   # not vacuous: ≥ 10 kJ discharged
    assert float(np.sum(np.minimum(cs.battery_power_w, 0.0)) * DT) < -1e4  # and recharged
    free = tr.decentralized_dispatch_thesis(load, DT, 3e5, 2000.0, charge_sustaining=False, **kw)
    assert free.energy_used_j > 1e4                            # without E_N ≥ E_0 the pack is drawn down


# ---------------------------------------------------------------------------------------------- reproduction
def test_full_battery_thesis_saving_is_large_substitution(sweep, params):
    """Thesis rules, full 5 Ah pack, 600 s at 1.5 kW: the pack holds ~2/3 of the mission's energy, so the raw
    "saving" is tens of % (the thesis's 34.56 / 50.05 % are this kind of number), the pack ends empty, and once
    the energy is charged back at λ the plan is no better than B1."""
    for policy in ("distributed", "decentralized"):
        r = _row(sweep, policy, params.battery.soc_max)
        assert r["full"] and r["thesis_claim_pct"] == tr.THESIS_CLAIMS[f"{policy}_pct"]
        assert 20.0 < r["saving_thesis_pct"] < 80.0, r
        assert r["soc_end"] == pytest.approx(params.battery.soc_min, abs=2e-3)
        assert r["saving_corrected_pct"] < 0.5 and r["saving_corrected_pct"] < r["saving_thesis_pct"] - 20.0
        assert r["lam_source"] == "lp_dual" and 4.0 < r["lam"] < 7.0     # CAM §4: s0 ≈ 5.2 fuel J per chem J
    # the sweep (Figs. 6.7-6.12): the raw saving grows with the initial SOC and vanishes at soc_min
    s = [_row(sweep, "distributed", x)["saving_thesis_pct"] for x in (0.2, 0.4, 0.6, 0.8, 0.95)]
    assert s[0] == pytest.approx(0.0, abs=1e-6) and np.all(np.diff(s) > 0.0)


def test_thesis_saving_halves_when_the_mission_doubles(load, params, sweep):
    """Substitution signature (CAM §4.5): the same pack energy displaces roughly the same kg of fuel, while B1's
    fuel doubles exactly (the profile is tiled), so the % halves. The band 0.45-0.55 leaves room for where the
    battery's energy lands (the degenerate vertex, the aggregator's halved offset) on a nearly affine map."""
    long = tr.thesis_reproduction(np.tile(load, 2), DT, params, soc0_values=(), policies=("distributed",
                                                                                          "decentralized"))
    for policy in ("distributed", "decentralized"):
        short_r = _row(sweep, policy, params.battery.soc_max)
        long_r = _row(long, policy, params.battery.soc_max)
        assert long_r["fuel_gen_only_kg"] == pytest.approx(2.0 * short_r["fuel_gen_only_kg"], rel=1e-12)
        ratio = long_r["saving_thesis_pct"] / short_r["saving_thesis_pct"]
        assert 0.45 < ratio < 0.55, (policy, ratio)


def test_corrected_saving_never_beats_the_charge_sustaining_optimum(sweep):
    """The optimum's fuel is convex in its end-energy bound and λ is its subgradient at E_0, so every plan's
    λ-corrected fuel is ≥ the optimum's (see thesis_reproduction). 0.01 pp covers HiGHS's tolerances."""
    assert len(sweep) == 15
    for r in sweep:
        assert r["saving_corrected_pct"] <= r["saving_opt_pct"] + 0.01, r
        assert r["b1_over_rating_s"] == 0.0


def test_markdown_table_shows_thesis_and_corrected(sweep):
    md = tr.markdown_table(sweep)
    table = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len(table) == len(sweep) + 2 and "34.56" in md and "50.05" in md    # header, rule, one line per row
    full = [ln for ln in table if "| 0.95 |" in ln and ("34.56" in ln or "50.05" in ln)]
    assert len(full) == 2                                  # thesis figures only beside the full-battery rows
    assert set(tr.THESIS_CLAIMS) == set(tr.THESIS_CLAIM_SOURCES)
    assert tr.THESIS_CLAIMS == {"lqr_blind_pct": 3.5, "lqr_aware_pct": 4.5, "distributed_pct": 34.56,
                                "decentralized_pct": 50.05}
    assert "Fig. 6.12" in tr.THESIS_CLAIM_SOURCES["decentralized_pct"]


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_input_raises_naming_the_constraint(params, load):
    neg = load.copy()
    neg[5] = -10.0
    with pytest.raises(ValueError, match="negative power"):
        tr.thesis_reproduction(neg, DT, params)
    with pytest.raises(ValueError, match="empty profile"):
        tr.thesis_reproduction([], DT, params)
    with pytest.raises(ValueError, match=r"outside the SOC window \[soc_min 0.2, soc_max 0.95\]"):
        tr.thesis_reproduction(load, DT, params, soc0_values=(0.99,))
    with pytest.raises(ValueError, match="soc_min"):
        tr.thesis_reproduction(load, DT, params, soc0_values=(0.1,))
    with pytest.raises(ValueError, match="negative power"):
        tr.distributed_dispatch_thesis(neg, load, DT, 1e5, 2000.0)
    with pytest.raises(ValueError, match="empty profile"):
        tr.decentralized_dispatch_thesis([], DT, 1e5, 2000.0)
    with pytest.raises(ValueError, match="T-5.27"):     # β = 1 still needs battery energy it does not have
        tr.distributed_dispatch_thesis(load, 0.5 * load, DT, 1e3, 2000.0)
    with pytest.raises(ValueError, match="P_dis,max"):
        tr.distributed_dispatch_thesis(load, np.zeros_like(load), DT, 1e9, 100.0)
    with pytest.raises(ValueError, match="unknown policies"):
        tr.thesis_reproduction(load, DT, params, policies=("centralized",))
