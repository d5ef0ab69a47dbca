"""``logtools identify --model thesis``: joint state-parameter estimation of the thesis flight-and-fuel model
(eq. 2.26-2.30, f = ``fuel_l``) from a canonical dataset.

Work in progress (issue 4): the thesis model is identified here by

1. an equation-error least-squares fit on differenced data, to start the filter near the answer;
2. an extended Kalman filter (:mod:`infra.ekf`, filterpy's update) on the augmented state ``[x, y, vx, vy, f, log m, log b_x, log b_y, α, β,
   γ, log T_f]`` (thesis eq. 3.18-3.20; positive parameters in log space, constant parameters with a small random
   walk), followed by a Rauch-Tung-Striebel pass, so the estimate uses the whole log;
3. an output-error fit (scipy.optimize.least_squares, simulating the model on the log's inputs) as an independent
   cross-check, reported next to the filter's figures.

The model itself is not written here: every prediction calls :func:`sitl.model.thesis.f` and its Jacobians.

Noise: the measurement noise by the rule of :mod:`logtools.identify.common` (var(Δ²y)/6); the process noise of
each state is the variance of the equation-error residual of step 1 per sample.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np

from infra.ekf import ekf_rts
from infra.errors import LogError
from logtools.identify.common import (MIN_SAMPLES, VALIDATION_FRAC, noise_var, select_columns, simulate,
                                     validate_held_back)

THESIS_PARAMS = ("m", "b_x", "b_y", "alpha", "beta", "gamma", "T_f")
_FIELD = {"m": "m_kg", "b_x": "b_x_n_s_m", "b_y": "b_y_n_s_m", "alpha": "alpha", "beta": "beta", "gamma": "gamma",
          "T_f": "t_f_s"}
_UNITS = {"m": "kg", "b_x": "N s/m", "b_y": "N s/m", "alpha": "(fuel unit)/(N m)", "beta": "(fuel unit)/(N m)",
          "gamma": "(fuel unit)/J", "T_f": "s"}
_LOG = {"m", "b_x", "b_y"}  # kept positive by estimating their logarithm
# T_f enters eq. 2.30 as 1/T_f: estimating its inverse keeps that equation linear in every parameter, which the
# EKF's linearisation needs (in log space its estimate locked in a bias while the fuel state was still uncertain).
_INV = {"T_f"}
NEEDED = ("time_s", "x_m", "y_m", "vx_m_s", "vy_m_s", "fuel_l", "fx_n", "fy_n", "batt_power_w")


def _prepare(df, segment):
    arr, ok, _ = select_columns(df, segment, NEEDED)
    if ok.sum() < MIN_SAMPLES:
        raise LogError(None, f"too few complete samples to identify ({int(ok.sum())}; at least {MIN_SAMPLES} "
                             "with every needed column present)")
    # The longest run of complete samples: the filter needs a continuous record.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    runs = list(zip(edges[::2], edges[1::2]))
    a, b = max(runs, key=lambda r: r[1] - r[0])
    if b - a < MIN_SAMPLES:
        raise LogError(None, f"no gap-free stretch of {MIN_SAMPLES} samples (longest is {b - a})")
    arr = {c: v[a:b] for c, v in arr.items()}
    for c in ("fx_n", "fy_n"):
        if np.std(arr[c]) < 1e-6 * max(1.0, np.abs(arr[c]).mean()):
            raise LogError(None, f"input {c} is constant: not persistently exciting, nothing to identify from")
    return arr, (float(arr["time_s"][0]), float(arr["time_s"][-1])), (b - a) < ok.sum()


def _params_from_vector(base, names, theta):
    vals = {}
    for n, v in zip(names, theta):
        if n in _LOG:
            vals[_FIELD[n]] = np.exp(v)
        elif n in _INV:
            vals[_FIELD[n]] = 1.0 / v  # v is 1/T_f, never 0 here: the prior starts it at a finite T_f
        else:
            vals[_FIELD[n]] = v
    return dataclasses.replace(base, **vals)


def _nudged(th, h):
    """(npar, npar + 1): column 0 the parameters ``th``, column j + 1 with parameter j moved by ``h[j]`` (forward
    differences of the model in one call: thesis.f takes array-valued parameters)."""
    cols = np.repeat(th[:, None], th.size + 1, axis=1)
    cols[np.arange(th.size), np.arange(th.size) + 1] += h
    return cols


def _equation_error_fit(d, dt):
    """Least squares on differenced data (a starting point, and the process-noise rule)."""
    vx, vy, f = d["vx_m_s"], d["vy_m_s"], d["fuel_l"]
    fx, fy, pb = d["fx_n"], d["fy_n"], d["batt_power_w"]
    ax = np.gradient(vx, dt)
    ay = np.gradient(vy, dt)
    df = np.gradient(f, dt)
    # ax = fx/m - (b_x/m) vx
    cx, rx = np.linalg.lstsq(np.column_stack([fx, -vx]), ax, rcond=None)[:2]
    cy, ry = np.linalg.lstsq(np.column_stack([fy, -vy]), ay, rcond=None)[:2]
    m_x = 1.0 / cx[0] if cx[0] > 0 else np.nan
    m_y = 1.0 / cy[0] if cy[0] > 0 else np.nan
    m = np.nanmean([m_x, m_y])
    bx = cx[1] * m
    by = cy[1] * m
    # df = -alpha fx vx - beta fy vy - gamma pb - f / T_f
    cf = np.linalg.lstsq(np.column_stack([-fx * vx, -fy * vy, -pb, -f]), df, rcond=None)[0]
    tf = 1.0 / cf[3] if cf[3] > 0 else 1e4
    res = {"vx": ax - (fx / m - bx / m * vx), "vy": ay - (fy / m - by / m * vy),
           "f": df - (-cf[0] * fx * vx - cf[1] * fy * vy - cf[2] * pb - f / tf)}
    return {"m": m, "b_x": max(bx, 1e-3), "b_y": max(by, 1e-3), "alpha": cf[0], "beta": cf[1], "gamma": cf[2],
            "T_f": tf}, res


def identify_thesis(df, segment=None, mass_known_kg: float | None = None) -> dict:
    """Identify the thesis model's parameters (eq. 2.26-2.30 as printed, f = ``fuel_l``) from a canonical dataset.

    Parameters
    ----------
    df : pandas.DataFrame with the canonical columns (``logtools.ingest``).
    segment : optional (t0_s, t1_s) to use only part of the log.
    mass_known_kg : when the force inputs were reconstructed from attitude with an assumed mass, that mass; m is then
        fixed to it and reported as not identifiable.

    Returns
    -------
    dict with, per parameter, ``{"value", "std", "std_output_error", "value_output_error", "unit"}``, plus the model
    name, the dataset hash, fit metrics and the identifiability notes.
    """
    from sitl.model import thesis

    d, span, trimmed = _prepare(df, segment)
    t = d["time_s"]
    dt = float(np.median(np.diff(t)))
    n = t.size
    # The last VALIDATION_FRAC of the log is held back: the filter's estimate just before it (first pass, started
    # from an equation-error fit of the training part only) is simulated open loop over it.
    k_split = int(round(n * (1.0 - VALIDATION_FRAC)))
    train = {c: v[:k_split] for c, v in d.items()}
    init, res = _equation_error_fit(train, dt)
    names = list(THESIS_PARAMS)
    notes = []
    if mass_known_kg is not None:
        names.remove("m")
        notes.append(f"m is not identifiable: the force inputs were reconstructed with m = {mass_known_kg} kg, "
                     "so the mass cancels; it is fixed to that value")
    if not np.isfinite(init["m"]) or init["m"] <= 0:
        init["m"] = mass_known_kg or 10.0
    base = thesis.ThesisParams(m_kg=mass_known_kg or init["m"], b_x_n_s_m=init["b_x"], b_y_n_s_m=init["b_y"],
                               alpha=init["alpha"], beta=init["beta"], gamma=init["gamma"], t_f_s=init["T_f"])
    theta0 = np.array([math.log(init[k]) if k in _LOG else 1.0 / init[k] if k in _INV else init[k] for k in names])
    ns, npar = 5, len(names)
    meas = np.column_stack([d["x_m"], d["y_m"], d["vx_m_s"], d["vy_m_s"], d["fuel_l"]])
    u = np.column_stack([d["fx_n"], d["fy_n"], d["batt_power_w"]])
    r_var = np.array([max(noise_var(meas[:k_split, k]), 1e-12) for k in range(ns)])
    # Process noise: what the equation-error residual holds beyond the measurement noise's own share (a central
    # difference of white noise of variance r has variance r / (2 dt^2)), per step. An excess smaller than four
    # standard errors of the variance estimate (sqrt(2/N) of it) is indistinguishable from none: the floor, 1e-4 R.
    q_rate = np.zeros(ns)
    for k, key in ((2, "vx"), (3, "vy"), (4, "f")):
        v_res = float(np.var(res[key]))
        excess = v_res - r_var[k] / (2 * dt * dt)
        if excess > 4.0 * math.sqrt(2.0 / k_split) * v_res:
            q_rate[k] = excess
    q_state = np.maximum(q_rate * dt * dt, r_var * 1e-4)
    # Parameters: constant in the model; a tiny random walk (1e-6 of the prior spread per step) keeps P regular.
    prior_sd = np.array([1.0 if k in _LOG else 2.0 / abs(init[k]) if k in _INV else max(abs(init[k]), 1e-9) * 2.0
                         for k in names])
    q = np.concatenate([q_state, (prior_sd * 1e-6) ** 2])

    def param_jac(x, um, th):
        # ∂f/∂θ by forward differences through the model, in one call: thesis.f takes array-valued parameters, so
        # column 0 is the nominal point and column j+1 has parameter j nudged.
        h = 1e-6 * np.maximum(1.0, np.abs(th))
        cols = _nudged(th, h)
        fv = thesis.f(np.repeat(x[:, None], npar + 1, axis=1), np.repeat(um[:, None], npar + 1, axis=1),
                      _params_from_vector(base, names, cols))
        return (fv[:, 1:] - fv[:, :1]) / h

    res_ekf = ekf_rts(meas, u, dt, thesis.f, thesis.jacobians, lambda th: _params_from_vector(base, names, th),
                      theta0, prior_sd ** 2, r_var, q, ns, keep_at=(k_split - 1,), param_jac=param_jac)
    xsm, psm = res_ekf.smoothed, res_ekf.smoothed_cov
    theta_train = res_ekf.theta_before[k_split - 1]
    theta = xsm[0, ns:]
    cov = psm[0, ns:, ns:]
    out = {"model": "thesis", "equations": "thesis eq. 2.26-2.30 (sitl.model.thesis)", "notes": notes,
           "segment_s": list(span), "samples": int(n), "dt_s": dt, "trimmed_to_longest_gap_free_stretch": trimmed,
           "noise": {"measurement_var": r_var.tolist(), "process_var": q_state.tolist(),
                     "rule": "R: var(second difference)/6; Q: equation-error residual variance x dt^2"}}
    oe_val, oe_sd = _output_error(d, dt, base, names, theta, thesis)
    params = {}
    for j, name in enumerate(names):
        v, sd = theta[j], math.sqrt(max(cov[j, j], 0.0))
        if name in _LOG:
            val, std = math.exp(v), math.exp(v) * sd  # delta method
        elif name in _INV:
            val, std = 1.0 / v, sd / (v * v)
        else:
            val, std = v, sd
        params[name] = {"value": val, "std": std, "value_output_error": oe_val[j], "std_output_error": oe_sd[j],
                        "unit": _UNITS[name], "identifiable": True}
    if mass_known_kg is not None:
        params["m"] = {"value": None, "std": None, "unit": "kg", "identifiable": False, "fixed_to": mass_known_kg}
    out["params"] = {k: params[k] for k in THESIS_PARAMS}
    disagree = [k for k in names if params[k]["std"] and params[k]["std_output_error"] is not None
                and abs(params[k]["value"] - params[k]["value_output_error"])
                > 3.0 * math.hypot(params[k]["std"], params[k]["std_output_error"])]
    out["filter_vs_output_error_disagree"] = disagree
    out["validation"] = validate_held_back(meas, u, dt, k_split, _params_from_vector(base, names, theta_train), thesis)
    innov = meas - xsm[:, :ns]
    out["fit"] = {"rms_residual": np.sqrt(np.mean(innov ** 2, axis=0)).tolist(),
                  "states": ["x_m", "y_m", "vx_m_s", "vy_m_s", "fuel_l"]}
    h = hashlib.sha256()
    for c in NEEDED:
        h.update(np.ascontiguousarray(d[c]).tobytes())
    out["dataset_sha256"] = h.hexdigest()
    from logtools.timescale import timescale_analysis

    out["timescale"] = timescale_analysis(df[(df["time_s"] >= span[0]) & (df["time_s"] <= span[1])], out)
    return out


def _output_error(d, dt, base, names, theta, thesis):
    """Output-error fit: simulate velocity and fuel on the log's inputs; returns (values, stds) per parameter."""
    from scipy.optimize import least_squares

    meas = np.column_stack([d["x_m"], d["y_m"], d["vx_m_s"], d["vy_m_s"], d["fuel_l"]])
    u = np.column_stack([d["fx_n"], d["fy_n"], d["batt_power_w"]])
    scale = np.array([max(np.std(meas[:, k]), 1e-9) for k in range(5)])

    def resid(th):
        sim = simulate(meas[0], u, dt, _params_from_vector(base, names, th), thesis)
        return ((sim[:, 2:] - meas[:, 2:]) / scale[2:]).ravel()

    def jac(th):
        # least_squares' own forward differences (scipy.optimize._numdiff, "2-point": step √eps·max(1, |θ|) signed,
        # divided by the step as represented), with the nominal run and the nudged ones simulated in one pass
        # (thesis.f takes array-valued parameters): the same Jacobian for a seventh of the loop's time
        npar = th.size
        h = np.finfo(float).eps ** 0.5 * np.where(th >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(th))
        cols = _nudged(th, h)
        sim = simulate(np.repeat(meas[0][:, None], npar + 1, axis=1), u, dt, _params_from_vector(base, names, cols),
                       thesis)
        r = ((sim[:, 2:, :] - meas[:, 2:, None]) / scale[2:, None]).reshape(-1, npar + 1)
        return (r[:, 1:] - r[:, :1]) / ((th + h) - th)

    try:
        sol = least_squares(resid, theta, jac=jac, method="lm", x_scale="jac", max_nfev=200)
    except Exception:
        return [None] * len(names), [None] * len(names)
    r = sol.fun
    dof = max(r.size - len(names), 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
    except np.linalg.LinAlgError:
        return [float(v) for v in sol.x], [None] * len(names)
    vals, sds = [], []
    for j, name in enumerate(names):
        v, sd = sol.x[j], math.sqrt(max(cov[j, j], 0.0))
        if name in _LOG:
            vals.append(math.exp(v))
            sds.append(math.exp(v) * sd)
        elif name in _INV:
            vals.append(1.0 / v)
            sds.append(sd / (v * v))
        else:
            vals.append(float(v))
            sds.append(sd)
    return vals, sds
