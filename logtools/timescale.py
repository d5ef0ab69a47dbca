"""Time-scale analysis of a log under an identified model: is the slow/fast split of the composite LQR justified?

Three pieces of evidence, from weakest to strongest:

1. **Volatility** of each state (thesis §4.1, fig. 4.1-4.2): how large the sample-to-sample changes of x, y, v_x,
   v_y and f are. The thesis defines it as "the standard deviation of the first difference"; we report the root mean
   square of the first differences (the spread about zero) as ``per_sample``, because the question is how fast a
   state moves, and a state that drifts steadily (fuel) moves although its differences do not fluctuate (a pure ramp
   has centred standard deviation 0 but volatility slope × dt). The centred figure, the thesis's literal wording, is
   kept as ``centred_std_per_sample``. Both are in the state's own unit, so they compare speeds of one state across
   logs, not of two states with each other; ``relative_per_s`` (volatility per second over the state's spread) is
   the unit-free version.
2. **Eigenvalues** of the model linearised at the log's mean operating point, with the identified parameters
   (:func:`sitl.model.thesis.jacobians`; nothing is re-derived here), and the time constants −1/Re λ they imply.
3. The dimensionless **ε = (m/b)/T_slow** for each lateral axis (CONTROL_AND_MODEL §2.3.1: time scaled by the slow
   constant, not the thesis's ε = m, which has units of mass).

Choice of T_slow (documented because ε depends on it): the thesis decomposes velocity (fast) against the fuel lag,
so T_slow = T_f when T_f is identified, finite and at most :data:`T_F_MAX_LOG_SPANS` times the log's duration. A
larger T_f (the physical value is ~10⁴–10⁵ s, CAM §2.3.3) is a mode the log cannot show, and the slow loop a
controller then closes is position tracking (CAM §2.5): T_slow is then the **position time scale** of each axis,
std(position) / rms(velocity), which is 1/ω for a sinusoidal excursion of angular frequency ω, i.e. the time the
vehicle takes to cover its typical excursion at its typical speed.

Verdict: ``"justified"`` when every ε < :data:`EPSILON_JUSTIFIED` (0.1). Composite (Chow-Kokotović) control is
near-optimal in ε: its gains and trajectories differ from the optimal ones by O(ε) and its cost by O(ε²) (CAM §2.1,
verified numerically in §2.2). At ε = 0.1 that is a gain error of the order of 10 % and a cost excess of the order
of 1 %, the point beyond which "near-optimal" stops being a useful promise, so we draw the line there.
``"not justified"`` otherwise (or when a velocity mode is not stable, b ≤ 0, so there is no fast subsystem to
design against); ``"undetermined"`` when no slow time scale can be had from the parameters or the log.
"""

from __future__ import annotations

import math

import numpy as np

from infra.errors import LogError

__all__ = ["timescale_analysis", "volatility", "state_volatility", "thesis_params", "EPSILON_JUSTIFIED",
           "T_F_MAX_LOG_SPANS"]

#: States of the thesis model and the dataset column each is measured in (sitl.model.thesis state order).
STATE_COLUMNS = ("x_m", "y_m", "vx_m_s", "vy_m_s", "fuel_l")
STATE_NAMES = ("x", "y", "vx", "vy", "fuel")
STATE_UNITS = ("m", "m", "m/s", "m/s", "fuel unit")
INPUT_COLUMNS = ("fx_n", "fy_n", "batt_power_w")

#: ε below this is "justified" (module docstring: composite gains O(ε), cost O(ε²) from optimal).
EPSILON_JUSTIFIED = 0.1

#: T_f is the slow time scale only while it is at most this many log durations (module docstring).
T_F_MAX_LOG_SPANS = 10.0

_FIELD = {"m": "m_kg", "b_x": "b_x_n_s_m", "b_y": "b_y_n_s_m", "alpha": "alpha", "beta": "beta", "gamma": "gamma",
          "T_f": "t_f_s"}


def _finite(x) -> float | None:
    """A float for JSON, or None for inf/NaN (json would write the non-standard 'Infinity')."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _dt(t: np.ndarray) -> float:
    d = np.diff(t[np.isfinite(t)])
    d = d[d > 0]
    if d.size == 0:
        raise LogError(None, "the dataset has fewer than two distinct sample times")
    return float(np.median(d))


def volatility(values, dt_s: float) -> dict:
    """Volatility of one signal: size of its sample-to-sample changes (thesis §4.1, fig. 4.2).

    Parameters
    ----------
    values : (n,) array, the signal in its own unit (NaN where not measured; only pairs of consecutive finite
        samples count).
    dt_s : sample interval, s.

    Returns
    -------
    dict with ``per_sample`` (rms of the first differences, unit), ``per_s`` (that over dt, unit/s),
    ``centred_std_per_sample`` (the thesis's literal standard deviation of the differences, unit),
    ``relative_per_s`` (``per_s`` over the signal's standard deviation, 1/s; None for a constant signal) and
    ``pairs`` (how many differences were used). All None when there are no pairs.
    """
    v = np.asarray(values, dtype=np.float64)
    d = np.diff(v)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"per_sample": None, "per_s": None, "centred_std_per_sample": None, "relative_per_s": None,
                "pairs": 0}
    rms = float(np.sqrt(np.mean(d * d)))
    spread = float(np.nanstd(v))
    return {"per_sample": rms, "per_s": rms / dt_s, "centred_std_per_sample": float(np.std(d)),
            "relative_per_s": (rms / dt_s) / spread if spread > 0 else None, "pairs": int(d.size)}


def state_volatility(df) -> dict:
    """:func:`volatility` of each thesis-model state column present in ``df`` (``{state name: dict}``)."""
    t = df["time_s"].to_numpy(np.float64)
    dt = _dt(t)
    out = {}
    for name, col, unit in zip(STATE_NAMES, STATE_COLUMNS, STATE_UNITS):
        if col in df.columns:
            v = volatility(df[col].to_numpy(np.float64), dt)
            v["unit"] = unit
            v["column"] = col
            out[name] = v
    return out


def _param_values(params) -> dict:
    """Plain {name: float} from an identify result, its ``params`` table, a {name: value} dict or ThesisParams."""
    if hasattr(params, "m_kg"):
        params = {k: getattr(params, f) for k, f in _FIELD.items()}
    if not isinstance(params, dict):
        raise LogError(None, "parameters must be an identify result or a dict of parameter values")
    table = params.get("params", params)
    if not isinstance(table, dict):
        raise LogError(None, "the parameters' 'params' entry is not a table")
    out = {}
    for k in _FIELD:
        v = table.get(k)
        if isinstance(v, dict):
            # A parameter that was not identifiable (mass fixed by the force reconstruction) carries its value there.
            v = v.get("value") if v.get("value") is not None else v.get("fixed_to")
        if v is not None:
            try:
                out[k] = float(v)
            except (TypeError, ValueError):
                raise LogError(None, f"parameter {k} is not a number ({v!r})") from None
    missing = [k for k in ("m", "b_x", "b_y") if k not in out or not math.isfinite(out[k])]
    if missing:
        raise LogError(None, "the parameters lack " + ", ".join(missing) + " (needed for the velocity time constants)")
    if out["m"] <= 0:
        raise LogError(None, f"mass must be positive, got {out['m']} kg")
    return out


def thesis_params(params):
    """:class:`sitl.model.params.ThesisParams` from an identify result (or the other forms :func:`_param_values`
    takes). Absent α, β, γ are 0 and an absent T_f is infinite (no fuel lag), so the model still runs."""
    from sitl.model import thesis

    pv = _param_values(params)
    t_f = pv.get("T_f", math.inf)
    return thesis.ThesisParams(m_kg=pv["m"], b_x_n_s_m=pv["b_x"], b_y_n_s_m=pv["b_y"], alpha=pv.get("alpha", 0.0),
                               beta=pv.get("beta", 0.0), gamma=pv.get("gamma", 0.0),
                               # 1/T_f = 0 exactly for an infinite constant; T_f = 0 would divide by zero.
                               t_f_s=t_f if t_f != 0 else math.inf)


def _mean(df, col) -> float:
    if col not in df.columns:
        return 0.0
    v = df[col].to_numpy(np.float64)
    v = v[np.isfinite(v)]
    # An unmeasured channel sits at 0 in the operating point: in the thesis model it moves only off-diagonal terms
    # of A (fuel coupling), never an eigenvalue.
    return float(v.mean()) if v.size else 0.0


def _position_time_scale(df, pos_col, vel_col) -> float | None:
    """std(position) / rms(velocity) on the samples where both are finite, s (module docstring)."""
    if pos_col not in df.columns or vel_col not in df.columns:
        return None
    p = df[pos_col].to_numpy(np.float64)
    v = df[vel_col].to_numpy(np.float64)
    ok = np.isfinite(p) & np.isfinite(v)
    if ok.sum() < 3:
        return None
    rms_v = float(np.sqrt(np.mean(v[ok] ** 2)))
    sd_p = float(np.std(p[ok]))
    return sd_p / rms_v if rms_v > 0 and sd_p > 0 else None


def timescale_analysis(df, params, model: str = "thesis", t_slow_s: float | None = None) -> dict:
    """Volatility, linearised eigenvalues, ε = (m/b)/T_slow and a verdict on time-scale separation.

    Parameters
    ----------
    df : pandas.DataFrame with the canonical columns (``time_s``, x_m, y_m, vx_m_s, vy_m_s, fuel_l, fx_n, fy_n,
        batt_power_w; missing or all-NaN ones are tolerated).
    params : the result of :func:`logtools.identify.identify` (or its ``params`` table, or {name: value}, or a
        :class:`sitl.model.params.ThesisParams`); m, b_x, b_y are required, T_f, α, β, γ optional.
    model : "thesis" (eq. 2.26-2.30, :mod:`sitl.model.thesis`).
    t_slow_s : override of the slow time scale, s (default: the rule in the module docstring).

    Returns
    -------
    dict, JSON-serialisable (infinite time constants are None):

    - ``volatility``: {state: :func:`volatility` dict with ``unit`` and ``column``};
    - ``operating_point``: {"x": [5 states], "u": [F_x N, F_y N, P_b W]}, the log's means;
    - ``A``: the 5×5 Jacobian there; ``eigenvalues``: [{"re", "im" (1/s), "time_constant_s", "mode"}], slowest
      first, ``mode`` the state whose diagonal entry of A the eigenvalue is (A is triangular up to a permutation);
    - ``time_constants_s``: {"vx": m/b_x, "vy": m/b_y, "fuel": T_f} (None for absent or unstable modes);
    - ``t_position_s``: {"x", "y"}: position time scales; ``t_slow_s``: {"x", "y"}; ``t_slow_source``:
      "T_f", "position" or "given";
    - ``epsilon``: {"x", "y"}, dimensionless; ``threshold``; ``verdict``; ``summary``: the numbers in a sentence.
    """
    if model != "thesis":
        raise LogError(None, f"time-scale analysis for model {model!r} is not available (only 'thesis')")
    if "time_s" not in df.columns:
        raise LogError(None, "dataset lacks the column time_s")
    from sitl.model import thesis

    pv = _param_values(params)
    t = df["time_s"].to_numpy(np.float64)
    dt = _dt(t)
    tt = t[np.isfinite(t)]
    duration = float(tt[-1] - tt[0])

    vol = state_volatility(df)

    p = thesis_params(pv)
    x0 = np.array([_mean(df, c) for c in STATE_COLUMNS])
    u0 = np.array([_mean(df, c) for c in INPUT_COLUMNS])
    a, _ = thesis.jacobians(x0, u0, p)
    lam = np.linalg.eigvals(a)
    diag = np.diag(a)
    eig = []
    free = list(range(diag.size))
    for lv in sorted(lam, key=lambda z: -abs(z.real)):
        # Greedy, fastest first, each diagonal entry used once (the two position integrators share λ = 0).
        j = min(free, key=lambda i: abs(diag[i] - lv))
        free.remove(j)
        tc = -1.0 / lv.real if lv.real < 0 else math.inf
        eig.append({"re": float(lv.real), "im": float(lv.imag), "time_constant_s": _finite(tc),
                    "mode": STATE_NAMES[j]})
    eig.sort(key=lambda e: abs(e["re"]))

    def tau(rate):
        return rate if rate > 0 and math.isfinite(rate) else None

    tc = {"vx": tau(pv["m"] / pv["b_x"]) if pv["b_x"] > 0 else None,
          "vy": tau(pv["m"] / pv["b_y"]) if pv["b_y"] > 0 else None,
          "fuel": tau(pv["T_f"]) if "T_f" in pv else None}
    t_pos = {"x": _position_time_scale(df, "x_m", "vx_m_s"), "y": _position_time_scale(df, "y_m", "vy_m_s")}

    if t_slow_s is not None:
        t_slow = {"x": float(t_slow_s), "y": float(t_slow_s)}
        source = "given"
    elif tc["fuel"] is not None and tc["fuel"] <= T_F_MAX_LOG_SPANS * max(duration, dt):
        t_slow = {"x": tc["fuel"], "y": tc["fuel"]}
        source = "T_f"
    else:
        t_slow = dict(t_pos)
        source = "position"

    eps = {}
    for ax, v in (("x", "vx"), ("y", "vy")):
        eps[ax] = tc[v] / t_slow[ax] if tc[v] is not None and t_slow[ax] else None

    unstable = [ax for ax, v in (("x", "vx"), ("y", "vy")) if tc[v] is None]
    if unstable:
        verdict = "not justified"
    elif any(e is None for e in eps.values()):
        verdict = "undetermined"
    else:
        verdict = "justified" if max(eps.values()) < EPSILON_JUSTIFIED else "not justified"

    out = {
        "model": model,
        "samples": int(t.size), "dt_s": dt, "duration_s": duration,
        "volatility": vol,
        "volatility_rule": "rms of first differences (per sample, unit) and over dt (per s); centred std kept",
        "operating_point": {"x": x0.tolist(), "u": u0.tolist(), "states": list(STATE_NAMES),
                            "inputs": ["fx_n", "fy_n", "batt_power_w"]},
        "A": a.tolist(),
        "eigenvalues": eig,
        "time_constants_s": tc,
        "t_position_s": t_pos,
        "t_slow_s": t_slow,
        "t_slow_source": source,
        "epsilon": eps,
        "threshold": EPSILON_JUSTIFIED,
        "verdict": verdict,
    }
    out["summary"] = _sentence(out, unstable)
    return out


def _sentence(r: dict, unstable: list) -> str:
    tc, eps, ts = r["time_constants_s"], r["epsilon"], r["t_slow_s"]
    if unstable:
        return ("Time-scale separation is not justified: the velocity mode of axis " + " and ".join(unstable)
                + " is not stable (b ≤ 0), so there is no fast subsystem to design the composite LQR against.")
    if r["verdict"] == "undetermined":
        return ("Time-scale separation is undetermined: no slow time scale (T_f or a position time scale) could be "
                "had from the parameters or the log.")
    if r["t_slow_source"] == "T_f":
        slow = f"the fuel lag T_f = {ts['x']:.4g} s"
    elif r["t_slow_source"] == "given":
        slow = f"the given slow time scale {ts['x']:.4g} s"
    else:
        slow = f"the position time scales {ts['x']:.4g} s (x) and {ts['y']:.4g} s (y)"
    head = "justified" if r["verdict"] == "justified" else "not justified"
    cmp = "<" if r["verdict"] == "justified" else "≥"
    worst = max(eps.values())
    tail = ("so a composite slow/fast LQR is within O(ε) of the optimal gains and O(ε²) of the optimal cost"
            if r["verdict"] == "justified" else
            "so the composite slow/fast LQR's O(ε) gain error is not small; design the full-order LQR instead")
    return (f"Time-scale separation is {head}: the velocity time constants m/b_x = {tc['vx']:.3g} s and "
            f"m/b_y = {tc['vy']:.3g} s against {slow} give ε_x = {eps['x']:.3g} and ε_y = {eps['y']:.3g} "
            f"(largest {worst:.3g} {cmp} {r['threshold']:g}), {tail}.")
