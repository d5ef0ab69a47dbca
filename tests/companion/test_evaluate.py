"""The benchmark harness (companion/evaluate.py) and `companion evaluate`: fair-comparison properties on M1.

One module-scoped evaluation of M1 seed 0 with every policy on the default plant (about 30 s on one core) feeds
the property tests; the CLI tests fly M4 with a few policies.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from companion import evaluate as ev
from companion.dispatch import POLICY_NAMES
from sitl.model import params as P
from tests.logpaths import REPO

#: Resolution of "beats": the plant is scored on its full ECM, governor and 0.1-s bus while the optimum plans on a
#: fixed-OCV, linear-efficiency, 1-s model (LIMITS: ±0.05 %), and its two executions differ by up to 0.1 % on M4;
#: 0.1 % of M1's ~127 g is 0.13 g.
BEAT_TOL_PCT = 0.1
#: Passive is a different bus (no converter); LIMITS finding 3 measures it within ±0.2 % of the active optimum.
PASSIVE_BAND_PCT = 0.3
ACTIVE = ("gen-only", "distributed", "decentralized", "ecms", "ecms-const", "mpc", "optimal")


@pytest.fixture(scope="module")
def m1_rows():
    rows = ev.evaluate_group("M1", 0, POLICY_NAMES, P.default(), 0.8, traces=True)
    return {r["policy"]: r for r in rows}


def test_one_row_per_policy_with_finite_numbers(m1_rows):
    assert set(m1_rows) == set(POLICY_NAMES)
    for name, r in m1_rows.items():
        for k in ev.ROW_FIELDS[3:]:
            if k in ("saving_vs_passive_pct", "execution"):
                continue
            assert math.isfinite(float(r[k])), (name, k)
        assert r["soc_start"] == 0.8
        assert 0.0 < r["fuel_used_l"] < 1.0 and 0.0 < r["fuel_left_pct"] < 100.0


def test_no_active_policy_beats_the_optimum(m1_rows):
    """Corrected fuel (both sides priced by the optimum's own one-sided end-energy slopes): every policy on the
    active converter is at or above `optimal` within the resolution; the engine-off class against its DP bound."""
    for name in ACTIVE:
        assert m1_rows[name]["gap_to_optimal_pct"] >= -BEAT_TOL_PCT, (name, m1_rows[name]["gap_to_optimal_pct"])
    assert m1_rows["engine-off"]["gap_to_optimal_pct"] >= -BEAT_TOL_PCT
    # the engine-off optimum may stop the engine, so it is the lower bound of the two
    assert (m1_rows["optimal-engine-off"]["fuel_used_corrected_l"]
            <= m1_rows["optimal"]["fuel_used_corrected_l"] * (1.0 + BEAT_TOL_PCT / 100.0))


def test_passive_is_near_the_active_optimum_and_says_so(m1_rows):
    """The passive bus has no converter to lose 3.5 % in; it may score on either side of the active optimum."""
    assert abs(m1_rows["passive"]["gap_to_optimal_pct"]) < PASSIVE_BAND_PCT


def test_the_optimum_is_charge_sustaining_and_within_limits(m1_rows):
    r = m1_rows["optimal"]
    assert abs(r["soc_end"] - 0.8) < 0.005
    assert r["charge_overcurrent_s"] == 0.0 and r["soc_low_s"] == 0.0
    assert r["execution"] in ("plan", "costate")


def test_distributed_substitutes_battery_for_fuel_and_pays_for_it(m1_rows):
    """The thesis's distributed rule empties the pack: far less raw fuel, end SOC at the floor, and once the energy
    is charged back it is worse than generator-only (LIMITS T4)."""
    d, g = m1_rows["distributed"], m1_rows["gen-only"]
    assert d["soc_end"] < 0.25
    assert d["fuel_used_l"] < 0.75 * g["fuel_used_l"]
    assert d["fuel_used_corrected_l"] > g["fuel_used_corrected_l"]


def test_engine_off_class_respects_the_charge_limit(m1_rows):
    """On M1 a stop barely pays with the 5 Ah pack (hover at 8C through the converter and R·I²): whatever the
    engine-off rows do, they never charge above 1C, and every engine-on policy keeps the engine running."""
    for name in ("engine-off", "optimal-engine-off"):
        assert m1_rows[name]["charge_overcurrent_s"] == 0.0, name
    for name in ACTIVE:
        assert m1_rows[name]["engine_off_s"] == 0.0, name


def test_lateral_rows_keep_the_battery_passive_and_change_the_energy(m1_rows):
    """LQR rows vary the lateral law with the battery passive; the aware law tracks better than the blind one, and
    the electrical energy is what the lateral law changes (same path and arrival times)."""
    b, a, base = m1_rows["lqr-blind"], m1_rows["lqr-aware"], m1_rows["passive"]
    assert a["tracking_rms_m"] < b["tracking_rms_m"]
    for r in (a, b):
        assert r["load_energy_wh"] != base["load_energy_wh"]
    # dispatch rows share one lateral law: same tracking to the metre's hundredth... the mass differs a little
    assert abs(m1_rows["ecms"]["tracking_rms_m"] - base["tracking_rms_m"]) < 0.05


def _chemical_energy_j(soc_lo: float, soc_hi: float, bp) -> float:
    """∫ OCV dQ from ``soc_lo`` to ``soc_hi``, J, written out from the pack's table: the OCV is linear between the
    table's points (and flat outside it), so trapezoids over those points and the two ends are exact."""
    xs = np.asarray(bp.ocv_soc, float)
    ocv = np.asarray(bp.ocv_cell_v, float) * bp.n_series
    socs = np.unique(np.concatenate([[soc_lo, soc_hi], xs[(xs > soc_lo) & (xs < soc_hi)]]))
    v = np.interp(socs, xs, ocv)
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(socs))) * bp.capacity_ah * 3600.0


def test_corrected_fuel_uses_one_sided_prices(m1_rows):
    """Corrected fuel from first principles: the raw fuel plus the chemical energy the pack ended short (or long),
    priced at the deficit price (or the surplus price) in fuel J per chemical J, over the fuel's heating value."""
    p = P.default()
    rho, lhv = p.fuel.density_kg_l, p.fuel.lhv_j_kg
    sides = set()
    for name, r in m1_rows.items():
        assert r["lambda"] >= r["lambda_surplus"] > 0.0, name
        lo, hi = sorted((r["soc_end"], r["soc_start"]))
        short_j = math.copysign(_chemical_energy_j(lo, hi, p.battery), r["soc_start"] - r["soc_end"])
        price = r["lambda"] if short_j >= 0.0 else r["lambda_surplus"]
        sides.add(short_j >= 0.0)
        want_l = (r["fuel_used_l"] * rho + price * short_j / lhv) / rho
        # was: opt.corrected_fuel_kg recomputed here (the function under test), passive only, rel 1e-9. Now every
        # row against the formula written out; rel 1e-7 because the harness integrates the OCV with a 201-point
        # trapezoid, whose error at the table's kinks is largest on the row that spends the most SOC (distributed,
        # 0.6 of SOC: measured 9 nl of its 0.18 l, 5e-8 of it); 1e-7 allows 18 nl there
        assert r["fuel_used_corrected_l"] == pytest.approx(want_l, rel=1e-7), name
    assert sides == {True, False}         # both prices exercised: some rows end below SOC0, some above


def test_generator_below_hover_is_refused_naming_the_constraint():
    p = P.default()
    weak = replace(p, generator=replace(p.generator, rated_power_w=900.0))
    with pytest.raises(ev.EvaluationError, match="below the hover power"):
        ev.evaluate_group("M1", 0, ("gen-only",), weak)


def test_the_same_rows_in_process_and_on_an_external_dask_cluster(external_cluster):
    """Two (mission, seed) groups on a ``dask scheduler`` + ``dask worker`` started by the test: every figure equals
    the in-process run's exactly (only the measured wall time per step differs)."""
    p = P.default()
    local = ev.evaluate(["M1"], ("passive", "ecms"), 2, p, workers=1)
    remote = ev.evaluate(["M1"], ("passive", "ecms"), 2, p, scheduler=external_cluster)
    assert [(r["mission"], r["seed"], r["policy"]) for r in remote] == [(r["mission"], r["seed"], r["policy"])
                                                                       for r in local]
    for a, b in zip(local, remote):
        a, b = dict(a), dict(b)
        a.pop("wall_ms_per_step"), b.pop("wall_ms_per_step")
        assert a.keys() == b.keys()
        for k in a:                                   # exactly equal (NaN where there is nothing to compare)
            assert a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k])), k


# ------------------------------------------------------------------------------------------------------- CLI
def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=600)


def test_cli_writes_csv_markdown_and_plots(tmp_path):
    out = tmp_path / "results.csv"
    r = run_cli("evaluate", "--missions", "M4", "--policies", "passive,gen-only,ecms,optimal", "--seeds", "1",
                "--workers", "1", "-q", "-o", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(out.open()))
    assert [x["policy"] for x in rows] == ["passive", "gen-only", "ecms", "optimal"]
    assert list(rows[0]) == list(ev.ROW_FIELDS)
    md = out.with_suffix(".md").read_text()
    assert "| M4 | optimal | 1 |" in md
    assert (tmp_path / "results_plots" / "M4_seed0.png").stat().st_size > 10_000
    # no temporaries left; the finished group is kept beside the CSV, and a repeated run reuses it
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == [".results.csv.groups"]
    assert [p.suffix for p in (tmp_path / ".results.csv.groups").iterdir()] == [".pkl"]
    first = out.read_bytes()
    r = run_cli("evaluate", "--missions", "M4", "--policies", "passive,gen-only,ecms,optimal", "--seeds", "1",
                "--workers", "1", "-o", str(out))
    assert r.returncode == 0 and "M4 seed 0 kept from an earlier run" in r.stderr, r.stderr
    assert out.read_bytes() == first                  # the same rows, wall time included: nothing flew again
    # other inputs are another group: --soc0 flies again
    r = run_cli("evaluate", "--missions", "M4", "--policies", "passive", "--seeds", "1", "--soc0", "0.7",
                "--workers", "1", "--no-plots", "-o", str(tmp_path / "b.csv"))
    assert r.returncode == 0 and "M4 seed 0 done" in r.stderr, r.stderr


def test_cli_sweeps_parameter_sets(tmp_path):
    """Two parameter sets in one run: a params column first, each set's rows scored against its own optimum, one
    table per set."""
    out = tmp_path / "sweep.csv"
    r = run_cli("evaluate", "--missions", "M1", "--policies", "passive,ecms,optimal", "--seeds", "1", "--params",
                "default,large_battery", "--workers", "2", "-q", "--no-plots", "-o", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["params", *ev.ROW_FIELDS]
    assert [(x["params"], x["policy"]) for x in rows] == [
        (p, q) for p in ("default", "large_battery") for q in ("passive", "ecms", "optimal")]
    by = {(x["params"], x["policy"]): x for x in rows}
    fuel = {k: float(x["fuel_used_corrected_l"]) for k, x in by.items()}
    for p in ("default", "large_battery"):
        # was: the optimum's gap to itself == 0.0 (true by construction). Now an independent oracle on the same
        # mission, seed and set: the optimum's corrected fuel is at or below the active policy's (within the
        # planning-model resolution) and within the passive band of the passive bus's ...
        assert fuel[(p, "optimal")] <= fuel[(p, "ecms")] * (1.0 + BEAT_TOL_PCT / 100.0), p
        assert abs(fuel[(p, "passive")] / fuel[(p, "optimal")] - 1.0) < PASSIVE_BAND_PCT / 100.0, p
        # ... and each row's gap is to its own set's optimum, recomputed from the CSV's own corrected fuels (to the
        # CSV's 6 significant digits: two roundings of at most 5e-6 each, 1e-3 of a percentage point; 2e-3 allowed)
        for q in ("passive", "ecms", "optimal"):
            want_pct = 100.0 * (fuel[(p, q)] - fuel[(p, "optimal")]) / fuel[(p, "optimal")]
            assert float(by[(p, q)]["gap_to_optimal_pct"]) == pytest.approx(want_pct, abs=2e-3), (p, q)
    # the larger pack changes the plant: the two sets' optima differ
    assert by[("default", "optimal")]["fuel_used_corrected_l"] != by[("large_battery", "optimal")][
        "fuel_used_corrected_l"]
    md = out.with_suffix(".md").read_text()
    assert "params default," in md and "params large_battery," in md


@pytest.mark.parametrize("args, message", [
    (("--missions", "M9"), "unknown M9"),
    (("--policies", "ecms,fastest"), "unknown fastest"),
    (("--seeds", "0"), "--seeds must be"),
    (("--soc0", "0.99"), "outside the battery's SOC window"),
    (("--params", "no_such_preset"), "neither a preset"),
])
def test_cli_bad_input_is_one_line_exit_2_no_output(tmp_path, args, message):
    out = tmp_path / "r.csv"
    r = run_cli("evaluate", *args, "-o", str(out))
    assert r.returncode == 2
    assert message in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_infeasible_params_name_the_constraint(tmp_path):
    weak = tmp_path / "weak.toml"
    weak.write_text("[generator]\nrated_power_w = 900.0\n")
    out = tmp_path / "r.csv"
    r = run_cli("evaluate", "--missions", "M1", "--params", str(weak), "-o", str(out))
    assert r.returncode == 2 and "below the hover power" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("[battery]\ncapacity_ahh = 5.0\n")
    r = run_cli("evaluate", "--missions", "M1", "--params", str(bad), "-o", str(out))
    assert r.returncode == 2 and "capacity_ahh" in r.stderr
    assert not out.exists()


def test_thesis_markdown_puts_the_claims_beside_our_figures(m1_rows):
    """`--thesis`: the thesis's rules on M1's load with a full pack give a large raw 'saving' (substitution) that
    turns negative once the energy is charged back; the LQR rows sit beside the thesis's 3.5 / 4.5 %."""
    md = ev.thesis_markdown(P.default(), list(m1_rows.values()), "M1")
    assert "34.56" in md and "50.05" in md
    assert "| lqr-blind | 3.5 |" in md and "| lqr-aware | 4.5 |" in md
    full = [line for line in md.splitlines() if line.startswith("| distributed | 0.95 |")]
    cells = [c.strip() for c in full[0].strip("|").split("|")]
    thesis_style, corrected = float(cells[4]), float(cells[9])
    assert thesis_style > 20.0 and corrected < 0.0


def _identified(**changes):
    import dataclasses as dc
    from sitl.model.hybrid import model_params
    hmp = dc.asdict(model_params(P.default()))
    hmp.update(changes)
    return {"model": "hybrid", "hybrid_model_params": hmp}


def test_identified_model_sets_the_design_airframe_only():
    p = P.default()
    d = ev.design_params_from_identified(_identified(b_x_n_s_m=2.5), p)
    assert d.airframe.drag_b_x_n_s_m == 2.5 and d.battery == p.battery and d.engine == p.engine


@pytest.mark.parametrize("change, message", [
    (dict(b_x_n_s_m=-1.0), "b_x_n_s_m = -1 must be > 0"),
    (dict(gamma_kg_j=-1e-8), "gamma_kg_j"),
    (dict(dry_mass_kg=float("nan")), "dry_mass_kg must be a finite number"),
    (dict(dry_mass_kg=200.0), "not within a factor 2"),
    (dict(blend_lo_m_s=9.0), "blend_hi_m_s"),
])
def test_inconsistent_identified_model_names_the_constraint(change, message):
    with pytest.raises(ev.EvaluationError, match=message.replace("(", r"\(")):
        ev.design_params_from_identified(_identified(**change), P.default())


def test_negative_fuel_work_coefficient_within_its_noise_is_zero():
    # α < 0 is physically impossible, but an estimate of -0.26 std is "not told from 0": taken as 0; -3 std is not
    model = _identified(alpha_kg_j=-5.6e-10)
    model["params"] = {"alpha": {"value": -5.6e-10, "std": 2.1e-9}}
    d = ev.design_params_from_identified(model, P.default())
    assert d == ev.design_params_from_identified(_identified(alpha_kg_j=0.0), P.default())
    model["params"]["alpha"]["std"] = 1.8e-10
    with pytest.raises(ev.EvaluationError, match="alpha_kg_j"):
        ev.design_params_from_identified(model, P.default())
    with pytest.raises(ev.EvaluationError, match="alpha_kg_j"):      # no std given: no benefit of the doubt
        ev.design_params_from_identified(_identified(alpha_kg_j=-5.6e-10), P.default())


def test_thesis_model_identification_is_refused():
    with pytest.raises(ev.EvaluationError, match="not a hybrid-model identification"):
        ev.design_params_from_identified({"model": "thesis", "params": {}}, P.default())


def test_cli_bad_model_json_exit_2(tmp_path):
    import json
    bad = tmp_path / "params.json"
    bad.write_text(json.dumps(_identified(b_y_n_s_m=0.0)))
    out = tmp_path / "r.csv"
    r = run_cli("evaluate", "--missions", "M1", "--model", str(bad), "-o", str(out))
    assert r.returncode == 2 and "b_y_n_s_m" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    bad.write_text("{not json")
    r = run_cli("evaluate", "--missions", "M1", "--model", str(bad), "-o", str(out))
    assert r.returncode == 2 and "not JSON" in r.stderr


def test_outputs_get_the_users_umask_not_private_modes(tmp_path):
    """mkstemp/mkdtemp make private files; what evaluate writes is renamed into place with the umask's mode."""
    import os
    from companion import results as res
    out = tmp_path / "t.md"
    old = os.umask(0o022)
    try:
        res.write_text(out, "x\n")
    finally:
        os.umask(old)
    assert (out.stat().st_mode & 0o777) == 0o644


def test_killed_evaluate_leaves_no_workers_behind(tmp_path):
    """SIGTERM to `companion evaluate` (2 worker processes): its workers end with it, within 10 s; it says so in one
    line and exits 143."""
    import signal
    import time
    import psutil
    out = tmp_path / "r.csv"
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "evaluate", "--missions", "M3", "--seeds", "2",
                             "--workers", "2", "-q", "-o", str(out)], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 60.0
        kids = []
        while time.monotonic() < deadline and len(kids) < 2:
            kids = [k for k in parent.children(recursive=True) if "spawn_main" in " ".join(k.cmdline())]
            time.sleep(0.2)
        assert len(kids) >= 2, "the pool never started"
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        gone, alive = psutil.wait_procs(kids, timeout=10)
        assert not alive, f"workers left running: {[k.pid for k in alive]}"
        assert proc.returncode == 143 and err.strip().splitlines()[-1] == "companion: stopped by SIGTERM", err
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
