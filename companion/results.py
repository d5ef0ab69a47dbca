"""Writing what ``companion evaluate`` measured: the CSV, the markdown table and the per-policy plots.

Every file is written under a temporary name and renamed into place, so an interrupted run leaves no partial output.
"""

from __future__ import annotations

import csv
import math
import pathlib
from collections import defaultdict

import numpy as np

from companion.evaluate import ROW_FIELDS
from infra.files import replacing

#: the columns ``companion evaluate --plan`` adds (a ``flight`` column first)
PLAN_FIELDS = ("path_time_s", "saving_vs_nominal_pct", "plan_fuel_l", "plan_seed_fuel_l", "plan_bound_l",
               "gap_to_plan_bound_pct")

__all__ = ["write_csv", "read_csv", "summarise", "markdown_table", "write_text", "plot_group",
           "lateral_energy_table", "fuel_per_km_markdown"]


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def write_text(path, text: str) -> None:
    with replacing(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)


def write_csv(path, rows: list[dict], with_params: bool = False) -> None:
    """One row per (mission, seed, policy), columns :data:`companion.evaluate.ROW_FIELDS` (after a ``params`` column,
    the parameter set's name, for a sweep)."""
    import io
    fields = (("params",) if with_params else ()) + tuple(ROW_FIELDS)
    if any("flight" in r for r in rows):          # companion evaluate --plan
        fields = ("flight",) + fields + PLAN_FIELDS
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(fields)
    for r in rows:
        w.writerow([r.get("params", "") if k == "params" else _fmt(r.get(k, float("nan"))) for k in fields])
    write_text(path, buf.getvalue())


def read_csv(path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        out = []
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = int(v) if k in ("seed", "restarts") else (
                        v if k in ("mission", "policy", "execution", "params", "flight") else float(v))
                except ValueError:
                    row[k] = v
            out.append(row)
        return out


def summarise(rows: list[dict]) -> list[dict]:
    """Mean and sample std over seeds per (mission, policy), in first-seen order."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["mission"], r["policy"])].append(r)
    out = []
    for (mission, policy), rs in groups.items():
        s = dict(mission=mission, policy=policy, n=len(rs))
        for k in ROW_FIELDS[3:]:
            if k == "execution":
                continue
            v = np.array([float(r[k]) for r in rs], float)
            s[k] = float(np.mean(v))
            s[k + "_sd"] = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
        out.append(s)
    return out


def _pm(s: dict, k: str, fmt: str) -> str:
    v, sd = s[k], s[k + "_sd"]
    if not math.isfinite(v):
        return "–"
    return (fmt.format(v) + (" ± " + fmt.format(sd) if s["n"] > 1 else ""))


def _ml(s: dict, k: str) -> dict:
    return {"n": s["n"], "v": s[k] * 1e3, "v_sd": s[k + "_sd"] * 1e3}


def markdown_table(rows: list[dict], title: str | None = None) -> str:
    """The results table (docs/companion.md): corrected fuel, savings, gap to optimal, end SOC, tracking, violations per policy."""
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines += ["| mission | policy | seeds | fuel mL (raw) | fuel mL (corrected) | saving vs passive % | "
              "saving vs gen-only % | gap to optimal % | end SOC | tracking RMS m | violations s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summarise(rows):
        lines.append("| " + " | ".join([
            s["mission"], s["policy"], str(s["n"]), _pm(_ml(s, "fuel_used_l"), "v", "{:.1f}"),
            _pm(_ml(s, "fuel_used_corrected_l"), "v", "{:.2f}"),
            _pm(s, "saving_vs_passive_pct", "{:+.3f}"), _pm(s, "saving_vs_gen_only_pct", "{:+.3f}"),
            _pm(s, "gap_to_optimal_pct", "{:+.3f}"), _pm(s, "soc_end", "{:.3f}"),
            _pm(s, "tracking_rms_m", "{:.2f}"), _pm(s, "violations_s", "{:.1f}")]) + " |")
    return "\n".join(lines) + "\n"


def lateral_energy_table(rows: list[dict]) -> str:
    """Same path, same arrival times, battery passive: what the lateral law alone does to the electrical energy, the
    corrected fuel and the tracking (mean over seeds), relative to the baseline autopilot (the ``passive`` row)."""
    summ = {(s["mission"], s["policy"]): s for s in summarise(rows)}
    missions = list(dict.fromkeys(s[0] for s in summ))
    lines = ["| mission | lateral law | electrical energy Wh | vs baseline % | corrected fuel mL | vs baseline % | "
             "tracking RMS m |", "|---|---|---|---|---|---|---|"]
    any_row = False
    for m in missions:
        base = summ.get((m, "passive"))
        if base is None:
            continue
        for name, label in (("passive", "baseline autopilot"), ("lqr-blind", "lqr-blind"),
                            ("lqr-aware", "lqr-aware")):
            s = summ.get((m, name))
            if s is None:
                continue
            any_row = any_row or name != "passive"
            de = 100.0 * (s["load_energy_wh"] - base["load_energy_wh"]) / base["load_energy_wh"]
            df = 100.0 * (s["fuel_used_corrected_l"] - base["fuel_used_corrected_l"]) / base["fuel_used_corrected_l"]
            lines.append(f"| {m} | {label} | {s['load_energy_wh']:.1f} | {de:+.2f} | "
                         f"{1e3 * s['fuel_used_corrected_l']:.2f} | {df:+.2f} | {s['tracking_rms_m']:.2f} |")
    return "\n".join(lines) + "\n" if any_row else ""


def fuel_per_km_markdown(params) -> str:
    from companion import lateral
    speeds = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0]
    rows = lateral.fuel_per_km_table(params, speeds)
    lines = ["| airspeed m/s | electrical power W | fuel L/h | fuel g/km |", "|---|---|---|---|"]
    for r in rows:
        g = r["fuel_per_km_g"]
        lines.append(f"| {r['speed_m_s']:.0f} | {r['electrical_power_w']:.0f} | {r['fuel_rate_l_h']:.3f} | "
                     + ("–" if not math.isfinite(g) else f"{g:.1f}") + " |")
    lines.append("")
    lines.append(f"Minimum power (endurance) {lateral.min_power_speed_m_s(params):.1f} m/s; minimum fuel per km "
                 f"(range) {lateral.min_fuel_per_km_speed_m_s(params):.1f} m/s (level, calm, generator only).")
    return "\n".join(lines) + "\n"


def plot_group(rows: list[dict], path) -> None:
    """Fuel used, SOC, generator and battery power per policy for one (mission, seed) (rows carry ``_trace``)."""
    # a Figure on its own Agg canvas: no pyplot, so the caller's matplotlib backend and figure list stay untouched
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    path = pathlib.Path(path)
    fig = Figure(figsize=(10, 11))
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    for r in rows:
        tr = r.get("_trace")
        if not tr:
            continue
        t = tr["t_s"] / 60.0
        axes[0].plot(t, np.asarray(tr["fuel_used_l"]) * 1e3, label=r["policy"], lw=1)
        axes[1].plot(t, tr["soc"], lw=1)
        axes[2].plot(t, tr["gen_w"], lw=0.8)
        axes[3].plot(t, tr["batt_w"], lw=0.8)
    for ax, lab in zip(axes, ("fuel used, mL", "SOC", "generator power, W", "battery power, W (> 0 discharge)")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time, min")
    if rows:
        axes[0].set_title(f"{rows[0]['mission']} seed {rows[0]['seed']}")
    axes[0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    with replacing(path, ".png") as tmp:
        fig.savefig(tmp, dpi=90)
