"""The figures of ``logtools report``, one PNG each: trajectory, the time series of :data:`TIME_FIGURES`, the
volatility of the model states and, with an identified model, its parameters, its open-loop fit on the log's inputs
(:func:`simulate_open_loop`) and its time scales. Each returns the PNG's path, or None when it has nothing to draw.
"""

from __future__ import annotations

import math
import os

import numpy as np

#: Most points drawn per line; longer channels are reduced to a min/max envelope (spikes survive, see envelope).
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


def has_data(df, col) -> bool:
    return bool(np.isfinite(df[col].to_numpy(np.float64)).any())


def envelope(t, y, max_points=MAX_POINTS):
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


def unwrap_measured(y):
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


def time_figure(df, title, panels, folder, stem):
    """Draw the panels that have data; None when none has (the caller notes it)."""
    live = [(lab, [(c, leg, s) for c, leg, s in chans if has_data(df, c)]) for lab, chans in panels]
    live = [(lab, chans) for lab, chans in live if chans]
    if not live:
        return None
    t = df["time_s"].to_numpy(np.float64)
    fig, axes = _figure(len(live))
    for ax, (lab, chans) in zip(axes[:, 0], live):
        for c, leg, s in chans:
            y = df[c].to_numpy(np.float64)
            if c in _ANGLE_COLUMNS:
                y = unwrap_measured(y)
            tt, yy = envelope(t, y * s)
            ax.plot(tt, yy, lw=0.9, label=leg)
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time since boot (s)")
    fig.suptitle(title)
    return _save(fig, folder, stem)


def trajectory_figure(df, folder):
    has_xy = has_data(df, "x_m") and has_data(df, "y_m")
    has_z = has_data(df, "z_m")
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
        tt, zz = envelope(df["time_s"].to_numpy(np.float64), -df["z_m"].to_numpy(np.float64))
        ax.plot(tt, zz, lw=0.9)
        ax.set_xlabel("time since boot (s)")
        ax.set_ylabel("altitude above origin, −z (m)")
        ax.set_title("altitude")
        ax.grid(True, alpha=0.3)
    fig.suptitle("Trajectory")
    return _save(fig, folder, "trajectory")


def volatility_figure(vol, folder):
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


def params_figure(res, folder):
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


def fit_figure(run, folder):
    t, meas, sim = run
    labels = [("x (m)", 0), ("y (m)", 1), ("v_x (m/s)", 2), ("v_y (m/s)", 3), ("fuel", 4)]
    fig, axes = _figure(5, row_h_in=2.0)
    for ax, (lab, k) in zip(axes[:, 0], labels):
        tt, mm = envelope(t, meas[:, k])
        ax.plot(tt, mm, lw=0.8, color="tab:blue", label="measured")
        tt, ss = envelope(t, sim[:, k])
        ax.plot(tt, ss, lw=0.9, color="tab:red", ls="--", label="model, open loop")
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time since boot (s)")
    fig.suptitle("Identified thesis model on the log's inputs vs the measured states")
    return _save(fig, folder, "fit")


def timescale_figure(ts, folder):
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
