"""``companion plan --table``: the planner's must-show numbers and the Pareto front, flown in-process.

For each mission (M2 over 5 wind seeds): the nominal flight, the plan with time free and the plan arriving by the
nominal flight's own path time (same arrival: the honest comparison), each flown on the in-process plant with the
passive battery (:func:`companion.evaluate.fly`, SOC-corrected at the clairvoyant LP's λ of its own load); the
plan's predicted fuel, its bound and gap. Then fuel against arrival time for one mission (plans at a
sweep of deadlines): a markdown table and a PNG (matplotlib, Agg).
"""

from __future__ import annotations

import math
import pathlib
import sys

import numpy as np

from companion import dispatch as dp
from companion import evaluate as ev
from companion import optimal as opt
from companion import planner as pl
from sitl.model import missions as ms
from sitl.model.params import HybridParams

__all__ = ["flown_corrected_l", "must_show_rows", "pareto_rows", "table_cmd"]


def flown_corrected_l(mission: ms.Mission, params: HybridParams, soc0: float = 0.8,
                      policy: str = "passive", forecast: bool = False,
                      lateral: str | None = None) -> tuple[float, float]:
    """(SOC-corrected fuel L, tracking RMS m) of ``mission`` flown in-process with a dispatch policy (default the
    passive battery: the bus with no EMS; on a variable-speed genset its buffer lets the governor follow the schedule,
    where generator-only must keep a torque reserve). ``forecast``: give the policy the mission-plan load forecast
    (:func:`companion.evaluate.forecast_load`, as ``companion evaluate`` does; ``genset-plan`` needs it).
    ``lateral``: a lateral law ("lqr-aware", ...) flying the reference instead of the position cascade."""
    fc = ev.forecast_load(mission, params, soc0) if forecast else None
    law = None
    if lateral is not None:
        from companion.lateral import make_lateral_law
        law = make_lateral_law(lateral)
    f = ev.fly(mission, params, dp.make_policy(policy), soc0, fc, lateral=law)
    try:
        lam, lam_s = opt.end_energy_prices(f.trace["load_w"], 1.0, params, soc0)
    except ValueError:
        lam = lam_s = opt.default_equivalence(params, soc_ref=soc0)
    c = opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, params, lam, lam_s)
    return c / params.fuel.density_kg_l, f.tracking_rms_m


def must_show_rows(params: HybridParams, missions=("M1", "M2", "M3", "M4", "M5"), m2_seeds: int = 5,
                   soc0: float = 0.8, progress=None) -> list[dict]:
    rows = []
    for name in missions:
        for seed in range(m2_seeds if name == "M2" else 1):
            m = ms.get_mission(name, seed)
            free = pl.plan(m, params, soc0)
            t_nom = ms.path_time_s(m)
            try:
                same = pl.plan(m, params, soc0, arrive_by_s=t_nom, with_bound=False)
            except pl.PlanError:             # the mission as given is faster than the limits allow (M5)
                same = None
            nom_l, nom_rms = flown_corrected_l(free.mission, params, soc0)
            free_l, free_rms = flown_corrected_l(free.planned, params, soc0)
            same_l, same_rms = (flown_corrected_l(same.planned, params, soc0) if same is not None
                                else (float("nan"), float("nan")))
            nan = float("nan")
            rows.append(dict(mission=name, seed=seed, nominal_l=nom_l, nominal_s=t_nom,
                             free_l=free_l, free_s=ms.path_time_s(free.planned),
                             free_pred_l=free.predicted_planned["fuel_corrected_l"],
                             free_pred_sd_l=free.predicted_planned["fuel_turbulence_sd_l"],
                             free_seed_pred_l=free.predicted_planned.get("fuel_seed_corrected_l", float("nan")),
                             bound_l=free.bound["fuel_l"], gap_pct=free.bound["gap_pct"],
                             same_l=same_l, same_s=ms.path_time_s(same.planned) if same else nan,
                             same_pred_l=same.predicted_planned["fuel_corrected_l"] if same else nan,
                             nominal_pred_l=free.predicted_nominal["fuel_gen_only_l"],
                             genset_pct=free.predicted_planned["genset_saving_pct"],
                             rms=(nom_rms, free_rms, same_rms)))
            if progress:
                progress(name, seed)
    return rows


def must_show_markdown(rows, title: str) -> str:
    out = [f"**{title}**", "",
           "| mission | seed | nominal mL / s | time free: flown mL / s, saved % | "
           "predicted mL ± turbulence sd (flown − predicted %) | this seed's gusts: predicted mL (flown − it %) | "
           "bound mL, gap % | same arrival: flown mL / s, saved % | genset part % | tracking RMS m nom/free/same |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sv_f = 100.0 * (1.0 - r["free_l"] / r["nominal_l"])
        sv_s = 100.0 * (1.0 - r["same_l"] / r["nominal_l"])
        err = 100.0 * (r["free_l"] / r["free_pred_l"] - 1.0)
        same = (f"{1e3 * r['same_l']:.1f} / {r['same_s']:.0f}, {sv_s:.1f}" if math.isfinite(r["same_l"])
                else "impossible within the limits")
        seed = r.get("free_seed_pred_l", float("nan"))
        seed = (f"{1e3 * seed:.1f} ({100.0 * (r['free_l'] / seed - 1.0):+.2f})" if math.isfinite(seed)
                else "calm: as predicted")
        out.append(f"| {r['mission']} | {r['seed']} | {1e3 * r['nominal_l']:.1f} / {r['nominal_s']:.0f} | "
                   f"{1e3 * r['free_l']:.1f} / {r['free_s']:.0f}, {sv_f:.1f} | {1e3 * r['free_pred_l']:.1f} ± "
                   f"{1e3 * r['free_pred_sd_l']:.1f} ({err:+.2f}) | {seed} | "
                   f"{1e3 * r['bound_l']:.1f}, {r['gap_pct']:.2f} | "
                   f"{same} | {r['genset_pct']:.3f} | "
                   + " / ".join(f"{x:.1f}" for x in r["rms"]) + " |")
    m2 = [r for r in rows if r["mission"] == "M2"]
    if len(m2) > 1:
        f = np.array([100.0 * (1.0 - r["free_l"] / r["nominal_l"]) for r in m2])
        s = np.array([100.0 * (1.0 - r["same_l"] / r["nominal_l"]) for r in m2])
        e = np.array([100.0 * (r["free_l"] / r["free_pred_l"] - 1.0) for r in m2])
        g = np.array([100.0 * (r["free_l"] / r["free_seed_pred_l"] - 1.0) for r in m2])
        out += ["", f"M2 over {len(m2)} seeds: saved {f.mean():.1f} ± {f.std(ddof=1):.1f} % time free, "
                    f"{s.mean():.1f} ± {s.std(ddof=1):.1f} % at the same arrival; flown − predicted "
                    f"{e.mean():+.2f} ± {e.std(ddof=1):.2f} % (each flight one draw of the turbulence), "
                    f"flown − predicted in the seed's own gusts {g.min():+.2f} to {g.max():+.2f} %."]
    return "\n".join(out) + "\n"


def pareto_rows(mission: ms.Mission, params: HybridParams, soc0: float = 0.8, n: int = 6) -> list[dict]:
    """Plans at deadlines from the fastest feasible to the free optimum's arrival (predicted fuel)."""
    free = pl.plan_speeds(mission, params)
    fast = pl.plan_speeds(mission, params, time_price_l_per_h=1e4)
    rows = []
    for t in np.linspace(fast.path_time_s + 1.0, free.path_time_s, n):
        sp = free if t >= free.path_time_s - 1e-6 else pl.plan_speeds(mission, params, arrive_by_s=float(t) + 1e-6)
        prof = pl.predict_profile(pl.planned_mission(mission, sp.legs, sp.speeds_m_s), params)
        rows.append(dict(deadline_s=float(t), path_time_s=sp.path_time_s,
                         fuel_l=prof.fuel_gen_only_kg / params.fuel.density_kg_l,
                         price_l_per_h=sp.time_price_l_per_h))
    nom = pl.predict_profile(pl.nominal_mission(mission), params)
    rows.append(dict(deadline_s=float("nan"), path_time_s=ms.path_time_s(mission),
                     fuel_l=nom.fuel_gen_only_kg / params.fuel.density_kg_l, price_l_per_h=float("nan"),
                     nominal=True))
    return rows


def pareto_markdown(rows, name: str) -> str:
    out = [f"**Fuel against arrival time, {name} (predicted, generator following the load)**", "",
           "| arrival s | fuel mL | price of time L/h |", "|---|---|---|"]
    for r in rows:
        label = " (nominal)" if r.get("nominal") else ""
        price = "–" if not math.isfinite(r["price_l_per_h"]) else f"{r['price_l_per_h']:.2f}"
        out.append(f"| {r['path_time_s']:.0f}{label} | {1e3 * r['fuel_l']:.1f} | {price} |")
    return "\n".join(out) + "\n"


def plot_pareto(rows, path, name: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from infra.files import replacing
    front = [r for r in rows if not r.get("nominal")]
    nom = [r for r in rows if r.get("nominal")]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["path_time_s"] for r in front], [1e3 * r["fuel_l"] for r in front], "o-", label="planned")
    ax.plot([r["path_time_s"] for r in nom], [1e3 * r["fuel_l"] for r in nom], "s", label="nominal")
    ax.set_xlabel("arrival at the last waypoint, s")
    ax.set_ylabel("fuel, mL")
    ax.set_title(f"{name}: fuel against arrival time")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with replacing(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def table_cmd(args, out: pathlib.Path) -> int:
    from companion.results import write_text
    from infra.cli import UsageError, load_params
    params = load_params(args.plant_params, "--plant-params")
    names = ["M1", "M2", "M3", "M4", "M5"]
    front_name = (args.mission or "M1").upper()
    if front_name not in names:
        raise UsageError(f"--table: --mission {args.mission}: the front is drawn for M1..M5")

    def progress(m, s):
        if not args.quiet:
            sys.stderr.write(f"companion plan --table: {m} seed {s} done\n")
    try:
        rows = must_show_rows(params, names, progress=progress)
        first = must_show_markdown(rows, f"companion plan --table, params {args.plant_params}")
        if not args.quiet:
            sys.stdout.write(first + "\n")
            sys.stdout.flush()
        front = pareto_rows(ms.get_mission(front_name, args.seed), params)
    except pl.PlanError as exc:
        raise UsageError(f"--table: {exc}") from None
    text = first + "\n" + pareto_markdown(front, front_name)
    plot_pareto(front, out.with_suffix(".png"), front_name)
    write_text(out, text)
    if not args.quiet:
        sys.stdout.write(pareto_markdown(front, front_name))
    return 0
