"""``logtools report``: the figures of one flight as PNG files and one HTML page that shows them.

From a canonical dataset alone: trajectory (map and altitude), velocity, attitude, force inputs, generator /
battery / load power, currents, voltages and generator speed, state of charge, fuel (level, flow, used) and the
volatility of the model states. With the ``params.json`` of ``logtools identify`` as well: the parameter table with
2σ bands (filter and output-error estimates side by side), an open-loop simulation of the identified thesis model
on the log's own inputs against the measured states, and the time-scale analysis of :mod:`logtools.timescale`
(eigenvalues, ε, verdict) with the list of parameters on which the two estimators disagree.

A channel the log has no data for (an all-NaN column) gets no empty plot: it is listed under "Channels without data"
on the page. The output folder appears complete or not at all: everything is written into a temporary folder
beside it and renamed into place at the end.
"""

from __future__ import annotations

import html
import json
import math
import os
import shutil
import sys
import tempfile
import time

import numpy as np

from infra.errors import LogError
from infra.files import shareable

__all__ = ["render_report", "Progress"]

#: Most points drawn per line; longer channels are reduced to a min/max envelope (spikes survive, see _envelope).
MAX_POINTS = 4000

_RAD2DEG = 180.0 / math.pi

#: Time-series figures: (file stem, title, panels); a panel is (y label, [(column, legend, scale)]).
TIME_FIGURES = [
    ("velocity", "Velocity (NED)", [("m/s", [("vx_m_s", "v_x north", 1.0), ("vy_m_s", "v_y east", 1.0),
                                             ("vz_m_s", "v_z down", 1.0)])]),
    ("attitude", "Attitude", [("deg", [("roll_rad", "roll", _RAD2DEG), ("pitch_rad", "pitch", _RAD2DEG)]),
                              ("deg", [("yaw_rad", "yaw", _RAD2DEG)])]),
    ("forces", "Horizontal force input (thesis model)", [("N", [("fx_n", "F_x north", 1.0),
                                                               ("fy_n", "F_y east", 1.0)])]),
    ("power", "Generator, battery and load power", [("W", [("gen_power_w", "generator", 1.0),
                                                          ("batt_power_w", "battery (> 0 discharging)", 1.0),
                                                          ("load_power_w", "load", 1.0)])]),
    ("current", "Battery and generator current", [("A", [("batt_current_a", "battery (> 0 discharging)", 1.0),
                                                        ("gen_current_a", "generator", 1.0)])]),
    ("voltage", "Voltages and generator speed", [("V", [("batt_voltage_v", "battery", 1.0),
                                                        ("gen_voltage_v", "generator", 1.0)]),
                                                 ("rpm", [("gen_rpm", "generator speed", 1.0)])]),
    ("soc", "Battery state of charge", [("%", [("batt_soc", "SOC", 100.0)])]),
    ("fuel", "Fuel", [("l", [("fuel_l", "level", 1.0)]), ("l/h", [("fuel_flow_l_h", "flow", 1.0)]),
                      ("l", [("fuel_used_l", "used since start", 1.0)])]),
]


class Progress:
    """A progress bar on a terminal, plain lines otherwise (a log file or a pipe gets no carriage returns).

    Parameters
    ----------
    total : number of steps.
    label : what is in progress, printed first.
    stream : where to write (default sys.stderr, so stdout stays clean for output a script may parse).
    enabled : False writes nothing.
    """

    def __init__(self, total: int, label: str = "report", stream=None, enabled: bool = True):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.done_steps = 0
        self._t0 = time.monotonic()

    def step(self, what: str) -> None:
        """Record that the step named ``what`` is starting."""
        self.done_steps = min(self.done_steps + 1, self.total)
        if not self.enabled:
            return
        k, n = self.done_steps, self.total
        if self.tty:
            width = 24
            fill = int(round(width * (k - 1) / n))
            bar = "#" * fill + "-" * (width - fill)
            self.stream.write(f"\r{self.label} [{bar}] {k}/{n} {what:<24.24}")
        else:
            self.stream.write(f"{self.label}: {k}/{n} {what}\n")
        self.stream.flush()

    def close(self) -> None:
        """Finish the bar (a full bar and a newline on a terminal, one closing line otherwise)."""
        if not self.enabled:
            return
        dt = time.monotonic() - self._t0
        if self.tty:
            self.stream.write(f"\r{self.label} [{'#' * 24}] {self.total}/{self.total} done in {dt:.1f} s"
                              + " " * 12 + "\n")
        else:
            self.stream.write(f"{self.label}: done in {dt:.1f} s\n")
        self.stream.flush()


# --------------------------------------------------------------------------------------------------- inputs
def _load_dataset(path):
    from logtools.dataset import COLUMNS, DATA_COLUMNS, read_parquet

    if not os.path.isfile(path):
        raise LogError(path, "no such file")
    df, meta = read_parquet(path)
    if "time_s" not in df.columns:
        raise LogError(path, "not a hybrid-uav dataset (no time_s column; write one with logtools ingest)")
    known = [c for c in DATA_COLUMNS if c in df.columns]
    if not known:
        raise LogError(path, "not a hybrid-uav dataset (none of the canonical columns)")
    if len(df) < 2:
        raise LogError(path, f"the dataset has {len(df)} rows; a report needs at least 2")
    notes = []
    absent = [c for c in DATA_COLUMNS if c not in df.columns]
    if absent:
        notes.append("columns not in the file (treated as no data): " + ", ".join(absent))
        for c in absent:
            df[c] = np.nan
    t = df["time_s"].to_numpy(np.float64)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise LogError(path, "time_s is not finite and strictly increasing: not a canonical dataset")
    return df[list(COLUMNS)], meta, notes


def _load_params(path):
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(path, f"cannot read ({type(e).__name__})") from None
    try:
        res = json.loads(text)
    except json.JSONDecodeError as e:
        raise LogError(path, f"not JSON (line {e.lineno}): not a params.json from logtools identify") from None
    table = res.get("params") if isinstance(res, dict) else None
    if not isinstance(table, dict) or not table or not all(
            isinstance(v, dict) and "value" in v and "unit" in v for v in table.values()):
        raise LogError(path, "not a params.json from logtools identify (no table of parameters with value and unit)")
    model = res.get("model")
    if model != "thesis":
        raise LogError(path, f"parameters of model {model!r}: the report can simulate only the 'thesis' model")
    return res


# --------------------------------------------------------------------------------------------------- helpers
def _has_data(df, col) -> bool:
    return bool(np.isfinite(df[col].to_numpy(np.float64)).any())


def _envelope(t, y, max_points=MAX_POINTS):
    """At most ``max_points`` points that keep each bucket's minimum and maximum (a plain stride would drop spikes,
    which are what a user looks for). NaN stays NaN, so gaps still break the line."""
    n = t.size
    if n <= max_points:
        return t, y
    buckets = max_points // 2
    size = int(math.ceil(n / buckets))
    pad = buckets * size - n
    yp = np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size)
    lo = np.where(np.isfinite(yp), yp, np.inf).argmin(axis=1)
    hi = np.where(np.isfinite(yp), yp, -np.inf).argmax(axis=1)
    base = np.arange(buckets) * size
    # unique() also sorts, and drops the repeat where a bucket's min and max are one sample (or a gap's all-NaN).
    idx = np.unique(np.concatenate([base + lo, base + hi]))
    idx = idx[idx < n]
    return t[idx], y[idx]


#: Angles stored wrapped to (−π, π]: unwrapped for plotting, or a heading through south draws a ±360° wall.
_ANGLE_COLUMNS = {"yaw_rad"}


def _unwrap(y):
    ok = np.isfinite(y)
    out = y.copy()
    if ok.any():
        out[ok] = np.unwrap(y[ok])  # NaN would poison np.unwrap's running sum: unwrap the measured samples only
    return out


def _figure(rows, width_in=10.0, row_h_in=2.6, cols=1):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, max(row_h_in * rows, 3.0)), dpi=100, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig, folder, stem) -> str:
    path = os.path.join(folder, stem + ".png")
    fig.savefig(path, format="png")
    return path


def _time_figure(df, title, panels, folder, stem):
    """Draw the panels that have data; None when none has (the caller notes it)."""
    live = [(lab, [(c, leg, s) for c, leg, s in chans if _has_data(df, c)]) for lab, chans in panels]
    live = [(lab, chans) for lab, chans in live if chans]
    if not live:
        return None
    t = df["time_s"].to_numpy(np.float64)
    fig, axes = _figure(len(live))
    for ax, (lab, chans) in zip(axes[:, 0], live):
        for c, leg, s in chans:
            y = df[c].to_numpy(np.float64)
            if c in _ANGLE_COLUMNS:
                y = _unwrap(y)
            tt, yy = _envelope(t, y * s)
            ax.plot(tt, yy, lw=0.9, label=leg)
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time since boot (s)")
    fig.suptitle(title)
    return _save(fig, folder, stem)


def _trajectory_figure(df, folder):
    has_xy = _has_data(df, "x_m") and _has_data(df, "y_m")
    has_z = _has_data(df, "z_m")
    if not (has_xy or has_z):
        return None
    fig, axes = _figure(1, row_h_in=4.5, cols=int(has_xy) + int(has_z))
    k = 0
    if has_xy:
        ax = axes[0, k]
        k += 1
        x, y = df["x_m"].to_numpy(np.float64), df["y_m"].to_numpy(np.float64)
        # North up, east right: the map a pilot reads (NED x is north, so it goes on the vertical axis). One stride
        # for both coordinates: a per-signal envelope would pair x and y from different samples.
        stride = max(1, int(math.ceil(x.size / MAX_POINTS)))
        ax.plot(y[::stride], x[::stride], lw=0.9)
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            i0, i1 = np.flatnonzero(ok)[[0, -1]]
            ax.plot(y[i0], x[i0], "o", color="tab:green", label="start")
            ax.plot(y[i1], x[i1], "s", color="tab:red", label="end")
            ax.legend(loc="best", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east y (m)")
        ax.set_ylabel("north x (m)")
        ax.set_title("horizontal track")
        ax.grid(True, alpha=0.3)
    if has_z:
        ax = axes[0, k]
        tt, zz = _envelope(df["time_s"].to_numpy(np.float64), -df["z_m"].to_numpy(np.float64))
        ax.plot(tt, zz, lw=0.9)
        ax.set_xlabel("time since boot (s)")
        ax.set_ylabel("altitude above origin, −z (m)")
        ax.set_title("altitude")
        ax.grid(True, alpha=0.3)
    fig.suptitle("Trajectory")
    return _save(fig, folder, "trajectory")


def _volatility_figure(vol, folder):
    names = [k for k, v in vol.items() if v["per_s"] is not None]
    if not names:
        return None
    fig, axes = _figure(1, row_h_in=3.8, cols=2)
    per_s = {"m": "m/s", "m/s": "m/s²"}
    labels = [f"{k}\n[{per_s.get(vol[k]['unit'], vol[k]['unit'] + '/s')}]" for k in names]
    ax = axes[0, 0]
    vals = [max(vol[k]["per_s"], 1e-300) for k in names]
    ax.bar(labels, vals, color="tab:blue")
    ax.set_yscale("log")
    ax.set_ylabel("rms first difference / dt")
    ax.set_title("volatility (own units, per second)")
    ax.grid(True, axis="y", alpha=0.3)
    ax = axes[0, 1]
    rel = [vol[k]["relative_per_s"] or 0.0 for k in names]
    ax.bar([k for k in names], rel, color="tab:orange")
    ax.set_ylabel("1/s")
    ax.set_title("relative to each state's spread")
    ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Volatility of the model states (thesis §4.1, fig. 4.2)")
    return _save(fig, folder, "volatility")


def _params_figure(res, folder):
    names = [k for k, v in res["params"].items() if v.get("value") is not None and v.get("std") is not None]
    if not names:
        return None
    fig, axes = _figure(1, row_h_in=0.45 * len(names) + 1.5)
    ax = axes[0, 0]
    ys = np.arange(len(names))[::-1]
    for y, k in zip(ys, names):
        v = res["params"][k]
        ref = v["value"] if v["value"] != 0 else 1.0
        ax.errorbar(v["value"] / ref, y + 0.12, xerr=2 * v["std"] / abs(ref), fmt="o", color="tab:blue",
                    capsize=3, label="EKF + RTS" if y == ys[0] else None)
        oe, oe_sd = v.get("value_output_error"), v.get("std_output_error")
        if oe is not None:
            ax.errorbar(oe / ref, y - 0.12, xerr=2 * (oe_sd or 0.0) / abs(ref), fmt="s", color="tab:orange",
                        capsize=3, label="output error" if y == ys[0] else None)
    ax.set_yticks(ys, [f"{k} = {res['params'][k]['value']:.4g}" for k in names])
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("estimate / filter estimate (bars: ±2σ)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.suptitle("Identified parameters with 2σ bands")
    return _save(fig, folder, "params")


def _segment(df, res):
    """The rows of the span the parameters were identified on (identify's ``segment_s``), else all of them: the
    time-scale analysis then describes the same data as the parameters (as identify's own result does)."""
    seg = res.get("segment_s")
    if not (isinstance(seg, (list, tuple)) and len(seg) == 2 and all(isinstance(s, (int, float)) for s in seg)):
        return df
    t = df["time_s"].to_numpy(np.float64)
    sel = (t >= seg[0] - 1e-9) & (t <= seg[1] + 1e-9)
    return df[sel] if sel.sum() >= 2 else df


def _longest_run(ok):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    if edges.size == 0:
        return 0, 0
    runs = list(zip(edges[::2], edges[1::2]))
    return max(runs, key=lambda r: r[1] - r[0])


def simulate_open_loop(df, res):
    """The identified thesis model run open loop on the log's inputs from the first measured state.

    Parameters
    ----------
    df : canonical dataset (fx_n, fy_n N; batt_power_w W; states x_m, y_m m, vx_m_s, vy_m_s m/s, fuel_l).
    res : identify result (its ``segment_s``, when present, limits the span to the identified one).

    Returns
    -------
    (t_s, measured (n, 5), simulated (n, 5)) on the longest stretch where inputs and initial state are finite, or
    None when there is no such stretch of two samples. Heun steps at the log's rate, as the identification uses.
    """
    from logtools.timescale import INPUT_COLUMNS, STATE_COLUMNS, thesis_params
    from sitl.model import thesis

    t = df["time_s"].to_numpy(np.float64)
    sel = np.ones(t.size, bool)
    seg = res.get("segment_s")
    if isinstance(seg, (list, tuple)) and len(seg) == 2 and all(isinstance(s, (int, float)) for s in seg):
        sel = (t >= seg[0] - 1e-9) & (t <= seg[1] + 1e-9)
    u_all = np.column_stack([df[c].to_numpy(np.float64) for c in INPUT_COLUMNS])
    meas_all = np.column_stack([df[c].to_numpy(np.float64) for c in STATE_COLUMNS])
    ok = sel & np.all(np.isfinite(u_all), axis=1)
    a, b = _longest_run(ok)
    # The simulation starts from the first sample whose five states are all measured.
    start = a + int(np.argmax(np.all(np.isfinite(meas_all[a:b]), axis=1))) if b > a else a
    if b - start < 2 or not np.all(np.isfinite(meas_all[start])):
        return None
    p = thesis_params(res)
    t, u, meas = t[start:b], u_all[start:b], meas_all[start:b]
    n = t.size
    sim = np.empty((n, 5))
    x = meas[0].copy()
    sim[0] = x
    for k in range(n - 1):
        h = t[k + 1] - t[k]
        k1 = thesis.f(x, u[k], p)
        x = x + 0.5 * h * (k1 + thesis.f(x + h * k1, u[k + 1], p))
        sim[k + 1] = x
    return t, meas, sim


def _fit_figure(run, folder):
    t, meas, sim = run
    labels = [("x (m)", 0), ("y (m)", 1), ("v_x (m/s)", 2), ("v_y (m/s)", 3), ("fuel", 4)]
    fig, axes = _figure(5, row_h_in=2.0)
    for ax, (lab, k) in zip(axes[:, 0], labels):
        tt, mm = _envelope(t, meas[:, k])
        ax.plot(tt, mm, lw=0.8, color="tab:blue", label="measured")
        tt, ss = _envelope(t, sim[:, k])
        ax.plot(tt, ss, lw=0.9, color="tab:red", ls="--", label="model, open loop")
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time since boot (s)")
    fig.suptitle("Identified thesis model on the log's inputs vs the measured states")
    return _save(fig, folder, "fit")


def _timescale_figure(ts, folder):
    eig = [e for e in ts["eigenvalues"] if e["time_constant_s"] is not None]
    eps = {k: v for k, v in ts["epsilon"].items() if v is not None}
    if not eig and not eps:
        return None
    fig, axes = _figure(1, row_h_in=3.8, cols=2)
    ax = axes[0, 0]
    if eig:
        ax.bar([e["mode"] for e in eig], [e["time_constant_s"] for e in eig], color="tab:blue")
        ax.set_yscale("log")
        for tsl in set(ts["t_slow_s"].values()):
            if tsl:
                ax.axhline(tsl, color="tab:red", ls="--", lw=0.8)
        ax.set_ylabel("time constant −1/Re λ (s)")
        ax.set_title(f"linearised modes (dashed: T_slow, from {ts['t_slow_source']})", fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
    ax = axes[0, 1]
    if eps:
        colors = ["tab:green" if v < ts["threshold"] else "tab:red" for v in eps.values()]
        ax.bar([f"ε_{k}" for k in eps], list(eps.values()), color=colors)
        ax.axhline(ts["threshold"], color="black", ls="--", lw=0.8, label=f"threshold {ts['threshold']:g}")
        ax.set_ylabel("(m/b) / T_slow")
        ax.set_title(f"ε: {ts['verdict']}", fontsize=10)
        ax.legend(loc="best", fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Time-scale separation")
    return _save(fig, folder, "timescales")


# --------------------------------------------------------------------------------------------------- page
def _fmt(v, spec=".4g"):
    if v is None:
        return "–"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return format(v, spec) if isinstance(v, (int, float)) else html.escape(str(v))


def _rows(pairs):
    return "\n".join(f"<tr><th>{html.escape(str(k))}</th><td>{v}</td></tr>" for k, v in pairs)


def _img(stem, caption):
    return (f'<figure><img src="{stem}.png" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


_CSS = """body{font-family:system-ui,sans-serif;max-width:1060px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}th,td{border:1px solid #ccc;padding:3px 8px;text-align:left}
th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%}
figure{margin:1em 0}figcaption{color:#555;font-size:0.9em}.bad{color:#b00}.good{color:#070}"""


def _page(title, summary, skipped, notes, sections):
    parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>", "<h2>Summary</h2>", f"<table>{_rows(summary)}</table>"]
    if skipped:
        parts.append("<h2>Channels without data</h2><p>These columns are all NaN in this dataset, so they have no "
                     "plot:</p><ul>" + "".join(f"<li><code>{html.escape(c)}</code> ({html.escape(why)})</li>"
                                               for c, why in skipped) + "</ul>")
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    parts.extend(sections)
    parts.append("</body></html>")
    return "\n".join(parts)


def _params_section(res, ts, run, have):
    out = ["<h2>Identification</h2>",
           f"<p>Model: {html.escape(str(res.get('equations', res.get('model'))))}; "
           f"{_fmt(res.get('samples'), 'd')} samples, segment {html.escape(str(res.get('segment_s')))} s.</p>"]
    head = ("<tr><th>parameter</th><th>filter (EKF + RTS)</th><th>±2σ</th><th>output error</th><th>±2σ</th>"
            "<th>unit</th><th>agree?</th></tr>")
    dis = set(res.get("filter_vs_output_error_disagree") or [])
    rows = []
    for k, v in res["params"].items():
        if v.get("value") is None:
            rows.append(f"<tr><td>{html.escape(k)}</td><td colspan=4>not identifiable, fixed to "
                        f"{_fmt(v.get('fixed_to'))}</td><td>{html.escape(str(v.get('unit')))}</td><td></td></tr>")
            continue
        two = lambda s: None if s is None else 2 * s  # noqa: E731
        flag = '<span class="bad">disagree</span>' if k in dis else "yes"
        rows.append(f"<tr><td>{html.escape(k)}</td><td class=num>{_fmt(v['value'])}</td>"
                    f"<td class=num>{_fmt(two(v.get('std')), '.2g')}</td>"
                    f"<td class=num>{_fmt(v.get('value_output_error'))}</td>"
                    f"<td class=num>{_fmt(two(v.get('std_output_error')), '.2g')}</td>"
                    f"<td>{html.escape(str(v.get('unit')))}</td><td>{flag}</td></tr>")
    out.append(f"<table>{head}{''.join(rows)}</table>")
    if dis:
        out.append("<p class=bad>The filter and the output-error fit disagree (by more than 3 combined σ) on: "
                   + ", ".join(f"<b>{html.escape(k)}</b>" for k in sorted(dis))
                   + ". Treat these values with care: the model may be missing an effect the two estimators "
                     "absorb differently.</p>")
    else:
        out.append("<p>The filter and the output-error fit agree on every parameter (within 3 combined σ).</p>")
    if "params" in have:
        out.append(_img("params", "Parameters relative to the filter estimate, with 2σ bands."))
    if "fit" in have and run is not None:
        t, meas, sim = run
        rms = np.sqrt(np.nanmean((sim - meas) ** 2, axis=0))
        cells = "".join(f"<td class=num>{_fmt(float(r), '.3g')}</td>" for r in rms)
        out.append(_img("fit", "Open-loop simulation of the identified model on the log's inputs (dashed) against "
                               "the measured states. Position drifts by construction: it integrates velocity error."))
        out.append("<table><tr><th></th><th>x m</th><th>y m</th><th>v_x m/s</th><th>v_y m/s</th><th>fuel</th></tr>"
                   f"<tr><th>rms(model − measured)</th>{cells}</tr></table>")
    if ts is not None:
        cls = "good" if ts["verdict"] == "justified" else "bad"
        out.append(f"<h2>Time scales</h2><p class={cls}>{html.escape(ts['summary'])}</p>")
        rows = "".join(f"<tr><td>{html.escape(e['mode'])}</td><td class=num>{_fmt(e['re'], '.4g')}</td>"
                       f"<td class=num>{_fmt(e['time_constant_s'])}</td></tr>" for e in ts["eigenvalues"])
        out.append("<table><tr><th>mode</th><th>Re λ (1/s)</th><th>time constant (s)</th></tr>" + rows + "</table>")
        out.append("<table>" + _rows([
            ("T_slow x, y (s)", f"{_fmt(ts['t_slow_s']['x'])}, {_fmt(ts['t_slow_s']['y'])} "
                                f"(from {html.escape(ts['t_slow_source'])})"),
            ("position time scale x, y (s)", f"{_fmt(ts['t_position_s']['x'])}, {_fmt(ts['t_position_s']['y'])}"),
            ("ε_x, ε_y", f"{_fmt(ts['epsilon']['x'], '.3g')}, {_fmt(ts['epsilon']['y'], '.3g')}"),
            ("verdict", f"{html.escape(ts['verdict'])} (threshold ε < {ts['threshold']:g})")]) + "</table>")
        if "timescales" in have:
            out.append(_img("timescales", "Time constants of the linearised model and ε against the threshold."))
    return "\n".join(out)


def _volatility_section(vol, have, span):
    if "volatility" not in have:
        return ""
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td class=num>{_fmt(v['per_sample'], '.3g')}</td>"
                   f"<td class=num>{_fmt(v['per_s'], '.3g')}</td><td class=num>"
                   f"{_fmt(v['centred_std_per_sample'], '.3g')}</td><td class=num>{_fmt(v['relative_per_s'], '.3g')}"
                   f"</td><td>{html.escape(v['unit'])}</td></tr>" for k, v in vol.items() if v["pairs"])
    return ("<h2>Volatility</h2><p>Size of the sample-to-sample changes of each model state (thesis §4.1): the rms "
            "of the first differences, per sample and per second, the centred standard deviation the thesis "
            "prints, and the per-second figure over the state's own spread (unit-free, comparable across states)"
            f", over {html.escape(span)}.</p><table><tr><th>state</th><th>per sample</th><th>per s</th>"
            f"<th>centred std</th><th>relative (1/s)</th><th>unit</th></tr>{rows}</table>" + _img("volatility", "Volatility of the model states."))


# --------------------------------------------------------------------------------------------------- main
def _prepare_out_dir(dataset_path, out_dir):
    if out_dir is None:
        stem = os.path.splitext(os.path.abspath(dataset_path))[0]
        out_dir = stem + "_report"
    out_dir = os.path.abspath(out_dir)
    parent = os.path.dirname(out_dir)
    if not os.path.isdir(parent):
        raise LogError(out_dir, "output folder's parent does not exist")
    if os.path.exists(out_dir):
        if not os.path.isdir(out_dir):
            raise LogError(out_dir, "exists and is not a folder")
        # Only an empty folder or an earlier report is replaced: never a folder holding someone's other files.
        entries = os.listdir(out_dir)
        if entries and "report.html" not in entries:
            raise LogError(out_dir, "exists and is not a report folder (no report.html); choose another output")
    return out_dir, parent


def _install(tmp, out_dir, parent):
    """Move the finished folder into place; an earlier report there is replaced only once the new one is whole."""
    old = None
    if os.path.exists(out_dir):
        old = tempfile.mkdtemp(prefix=".old-report-", dir=parent)
        os.rmdir(old)
        os.rename(out_dir, old)
    try:
        os.rename(tmp, out_dir)
    except BaseException:
        if old is not None:
            os.rename(old, out_dir)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def render_report(dataset_path, params_path=None, out_dir=None, progress=True) -> dict:
    """Render the figures of a dataset (and of its identified model) as PNG files and a ``report.html``.

    Parameters
    ----------
    dataset_path : a canonical dataset (``logtools ingest``'s Parquet file).
    params_path : optional ``params.json`` of ``logtools identify`` (thesis model) for the identification, fit and
        time-scale figures.
    out_dir : the folder to write (default: the dataset's path without suffix plus ``_report``). Replaced if it
        holds an earlier report; refused if it holds anything else.
    progress : show progress on stderr (a bar on a terminal, plain lines otherwise).

    Returns
    -------
    dict with ``out_dir``, ``html`` (the page's path), ``figures`` ({stem: PNG path}), ``skipped_channels``
    ([(column, reason)]), ``notes`` and, with params, ``timescale`` (the :func:`logtools.timescale.timescale_analysis`
    result).

    Raises
    ------
    LogError : the dataset is not one (not Parquet, no time_s, no canonical column), the params file is not ours,
        or the output folder cannot be used. One line, naming the file.
    """
    from logtools.dataset import DATA_COLUMNS
    from logtools.timescale import state_volatility, timescale_analysis

    df, meta, notes = _load_dataset(dataset_path)
    res = _load_params(params_path) if params_path is not None else None
    out_dir, parent = _prepare_out_dir(dataset_path, out_dir)

    ts = None
    if res is not None:
        try:
            ts = timescale_analysis(_segment(df, res), res, model=res["model"])
        except LogError as e:
            raise LogError(params_path, e.problem) from None
    skipped = [(c, "no data in this log") for c in DATA_COLUMNS if not _has_data(df, c)]

    steps = 1 + len(TIME_FIGURES) + 1 + (3 if res is not None else 0) + 1
    bar = Progress(steps, label="report", enabled=progress)
    tmp = tempfile.mkdtemp(prefix=".tmp-report-", dir=parent)
    # mkdtemp makes the folder private (0700); a report is meant to be shared like any file the user writes.
    shareable(tmp)
    try:
        have = {}
        bar.step("trajectory")
        p = _trajectory_figure(df, tmp)
        if p:
            have["trajectory"] = p
        captions = {"trajectory": "Horizontal track (north up) and altitude."}
        for stem, title, panels in TIME_FIGURES:
            bar.step(stem)
            p = _time_figure(df, title, panels, tmp, stem)
            if p:
                have[stem] = p
                captions[stem] = title + "."
            else:
                notes.append(f"no {stem} figure: none of its channels has data")
        bar.step("volatility")
        vol = ts["volatility"] if ts is not None else state_volatility(df)
        p = _volatility_figure(vol, tmp)
        if p:
            have["volatility"] = p
        run = None
        if res is not None:
            bar.step("parameters")
            p = _params_figure(res, tmp)
            if p:
                have["params"] = p
            bar.step("open-loop fit")
            run = simulate_open_loop(df, res)
            if run is not None:
                have["fit"] = _fit_figure(run, tmp)
            else:
                notes.append("no fit figure: the log has no stretch where the force inputs fx_n, fy_n, "
                             "batt_power_w and the five states are all measured")
            bar.step("time scales")
            p = _timescale_figure(ts, tmp)
            if p:
                have["timescales"] = p
        bar.step("page")
        t = df["time_s"].to_numpy(np.float64)
        with_data = len(DATA_COLUMNS) - len(skipped)
        summary = [
            ("dataset", html.escape(os.path.basename(dataset_path))),
            ("source log", html.escape(str(meta.get("source_file") or meta.get("source") or "–"))),
            ("vendor / vehicle / firmware", html.escape(" / ".join(str(meta.get(k) or "–")
                                                                for k in ("vendor", "vehicle", "firmware")))),
            ("time since boot (s)", f"{t[0]:.1f} – {t[-1]:.1f}"),
            ("duration", f"{t[-1] - t[0]:.1f} s ({(t[-1] - t[0]) / 60:.1f} min)"),
            ("samples", f"{len(df)} at {1.0 / float(np.median(np.diff(t))):.3g} Hz"),
            ("channels with data", f"{with_data} of {len(DATA_COLUMNS)}"),
        ]
        if res is not None:
            summary.append(("parameters", html.escape(os.path.basename(params_path))))
            summary.append(("time-scale verdict", html.escape(ts["verdict"])))
        sections = []
        for stem in ["trajectory"] + [s for s, _, _ in TIME_FIGURES]:
            if stem in have:
                sections.append(f"<h2>{html.escape(stem.capitalize())}</h2>" + _img(stem, captions[stem]))
        span = ("the identified segment " + str(res.get("segment_s")) + " s"
                if res is not None and res.get("segment_s") else "the whole log")
        sections.append(_volatility_section(vol, have, span))
        if res is not None:
            sections.append(_params_section(res, ts, run, have))
        title = f"Flight report: {os.path.basename(dataset_path)}"
        page = _page(title, summary, skipped, notes, sections)
        with open(os.path.join(tmp, "report.html"), "w", encoding="utf-8") as f:
            f.write(page)
        _install(tmp, out_dir, parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    bar.close()
    figures = {k: os.path.join(out_dir, os.path.basename(v)) for k, v in have.items()}
    out = {"out_dir": out_dir, "html": os.path.join(out_dir, "report.html"), "figures": figures,
           "skipped_channels": skipped, "notes": notes}
    if ts is not None:
        out["timescale"] = ts
    return out
