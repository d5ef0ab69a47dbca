"""``logtools identify --model hybrid``: the corrected, physically signed flight + energy model (CAM §2.4).

The model is :mod:`sitl.model.hybrid` and is never re-derived here: every prediction is a call of
:func:`sitl.model.hybrid.f`, and the parameter Jacobians are finite differences through it. Two fits share it:

1. **Velocity rows** (``m v̇ = F − D(v − w)``, fitted in :mod:`logtools.identify.lateral`) by integral equation
   error: over non-overlapping windows of
   ``WINDOW_S`` the measured change of velocity is compared with the trapezoidal integral of ``f`` along the
   measured states and inputs. The trapezoid weights a window's two end samples by ½ each, so the measurement noise
   of those samples cancels in the covariance between the regressor and the residual (cov(e₁ − e₀, e₀ + e₁) = 0):
   no errors-in-variables bias from white velocity noise, unlike a plain derivative fit. Gauss-Newton on
   b_x, b_y, the mean wind w_x, w_y, C_D·A per axis when the log flies above the linear-drag range, and the dry mass
   when the force channel is a measured thrust (not reconstructed with an assumed mass).
2. **Fuel row** (``−ṁ_f = θ0 + θ1 P_hov(m) + α F_x v_ax + β F_y v_ay − γ P_b + m_f/T_f``), linear in its
   parameters: on the measured fuel flow (``fuel_flow_l_h``, EFI) sample by sample when the log has it, otherwise
   on the fuel level as an output-error fit of its cumulative integral (never by differentiating a coarse level).
   θ1 is tied to γ (both are dṁ_f/dP_g: a watt of hover power and a watt the battery does not deliver are the same
   watt of generator power; ``sitl.model.hybrid.model_params`` derives them so): within one flight P_hov(m) changes
   by ~1 % and cannot be told from the intercept θ0. 1/T_f is identified only on logs longer than ``LONG_LOG_S``
   (jointly with θ0); on shorter ones it is fixed at its physical value 0 (CAM §2.3.3).

Cross-check: where the log has ``gen_power_w``, γ (= θ1 = dṁ_f/dP_g) is estimated a second way, as the slope of the
fuel flow against the generator power; a disagreement flags the fuel map (``disagrees_with_generator_slope`` and a
note), as does a battery power that follows the load (a passive bus, where P_b is not an independent input).

Uncertainties are heteroscedasticity- and autocorrelation-consistent (Newey-West, Bartlett weights) sandwich
covariances of the least-squares estimates, so coloured residuals (turbulence, engine lag) widen the bands rather
than make them lie.

Mass: with force inputs reconstructed from attitude with an assumed mass M (``mass_known_kg``, or the dataset's
``attrs`` saying so), F/M is what the log really holds; the mass cancels and is not identifiable. The dry mass is
then ``dry_mass_kg`` or, failing that, M minus the fuel at the log's first sample, and F is rescaled to the model's
m(t) = m_dry + m_f(t). Drag coefficients are then in units of that mass: b is right only if M is.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from infra.errors import LogError
from logtools.identify.common import (FIELD, MIN_SAMPLES, UNITS, VALIDATION_FRAC, dataset_digest, force_source,
                                     noise_var, replace_params, rows_of, sandwich, select_columns,
                                     validate_held_back)
from logtools.identify.lateral import fit_velocity_rows

LONG_LOG_S = 3600.0     # 1/T_f is identified only on logs longer than this (CAM §2.4)
AIRBORNE_M = 1.0        # samples below this height (−z_m) are on the ground: not the flight model
DEFAULT_DENSITY_KG_L = 0.74

BASE_NEEDED = ("time_s", "x_m", "y_m", "vx_m_s", "vy_m_s", "fx_n", "fy_n", "batt_power_w")

PARAMS = ("m_dry", "b_x", "b_y", "cda_x", "cda_y", "wind_x", "wind_y", "theta0", "theta1", "alpha", "beta",
          "gamma", "inv_T_f")
def _prepare(df, segment):
    has_flow = "fuel_flow_l_h" in df.columns and np.isfinite(df["fuel_flow_l_h"].to_numpy(float)).mean() > 0.5
    has_level = "fuel_l" in df.columns and np.isfinite(df["fuel_l"].to_numpy(float)).mean() > 0.5
    cols = list(BASE_NEEDED) + (["fuel_flow_l_h"] if has_flow else []) + (["fuel_l"] if has_level else [])
    arr, ok, d = select_columns(df, segment, cols, () if (has_flow or has_level) else ("fuel_flow_l_h or fuel_l",))
    if "z_m" in d.columns:
        z = d["z_m"].to_numpy(np.float64)
        ok &= np.isfinite(z) & (-z > AIRBORNE_M)
    if ok.sum() < MIN_SAMPLES:
        raise LogError(None, f"too few complete airborne samples to identify ({int(ok.sum())}; at least "
                             f"{MIN_SAMPLES} with every needed column present)")
    t = arr["time_s"]
    dtm = float(np.median(np.diff(t[ok]))) if ok.sum() > 1 else 0.0
    # A time jump of more than 1.5 sampling intervals breaks a run as a missing sample does.
    brk = np.concatenate([[False], np.diff(t) > 1.5 * dtm])
    runs, start = [], None
    for k in range(t.size):
        if ok[k] and start is not None and brk[k]:
            runs.append((start, k))
            start = k
        elif ok[k] and start is None:
            start = k
        elif not ok[k] and start is not None:
            runs.append((start, k))
            start = None
    if start is not None:
        runs.append((start, t.size))
    a, b = max(runs, key=lambda r: r[1] - r[0])
    if b - a < MIN_SAMPLES:
        raise LogError(None, f"no gap-free stretch of {MIN_SAMPLES} samples (longest is {b - a})")
    arr = {c: v[a:b] for c, v in arr.items()}
    for c in ("gen_power_w", "load_power_w"):      # optional, for the cross-checks
        if c in d.columns:
            arr[c] = d[c].to_numpy(np.float64)[a:b]
    for c in ("fx_n", "fy_n", "batt_power_w"):
        if np.std(arr[c]) < 1e-6 * max(1.0, np.abs(arr[c]).mean()):
            raise LogError(None, f"input {c} is constant: not persistently exciting, nothing to identify from")
    for c in ("vx_m_s", "vy_m_s"):
        if np.std(arr[c]) < 1e-3:
            raise LogError(None, f"{c} is constant: the drag is not excited, nothing to identify from")
    return arr, (float(arr["time_s"][0]), float(arr["time_s"][-1])), (b - a) < ok.sum(), has_flow


def _generator_cross_check(d, has_flow, rho_f, dt, gamma, gamma_sd, notes) -> dict:
    """γ = θ1 = dṁ_f/dP_g, estimated a second way where the log has the generator's power: the slope of the
    measured fuel flow against gen_power_w (intercept free, Newey-West std). A disagreement beyond 3 sigma means
    the model's fuel row does not hold on this log (typically: a passive bus, where P_b follows the load, so
    the rotor-power changes the model lacks (translational lift) are confounded with γ) and is said so."""
    out: dict = {"gamma_from_gen_power": None}
    if has_flow and "load_power_w" in d and "batt_power_w" in d:
        pl, pb = d["load_power_w"], d["batt_power_w"]
        ok = np.isfinite(pl) & np.isfinite(pb)
        if ok.mean() > 0.9 and np.std(pl[ok]) > 0 and np.std(pb[ok]) > 0:
            c = float(np.corrcoef(pl[ok], pb[ok])[0, 1])
            out["corr_batt_power_load_power"] = c
            if abs(c) > 0.5:
                notes.append(f"batt_power_w follows the load (correlation {c:.2f}): a passive bus, where P_b is "
                             "not an independent input; γ is then confounded with the load changes the model does "
                             "not explain. An identification flight steps the DC-DC battery setpoint instead")
    if not has_flow or "gen_power_w" not in d:
        return out
    pg = d["gen_power_w"]
    ok = np.isfinite(pg) & np.isfinite(d["fuel_flow_l_h"])
    if ok.sum() < MIN_SAMPLES or np.std(pg[ok]) <= 1e-6 * max(1.0, abs(np.mean(pg[ok]))):
        return out
    y = d["fuel_flow_l_h"][ok] * rho_f / 3600.0
    A = np.column_stack([np.ones(int(ok.sum())), pg[ok]])
    sol = np.linalg.lstsq(A, y, rcond=None)[0]
    cov = sandwich(A, y - A @ sol, max(1, int(round(5.0 / dt))))
    g, sd = float(sol[1]), float(math.sqrt(max(cov[1, 1], 0.0)))
    out["gamma_from_gen_power"] = {"value": g, "std": sd, "unit": "kg/J",
                                   "method": "fuel flow vs gen_power_w, linear least squares"}
    # The two estimates see the same flow noise but different regressors; a 3-sigma gap (plus a 10 % allowance
    # for the fuel map's curvature between the two operating ranges) is a model failure, not noise.
    gap = abs(g - gamma)
    out["gamma_disagrees"] = bool(gap > 3.0 * math.hypot(sd, gamma_sd) + 0.1 * abs(g))
    if out["gamma_disagrees"]:
        notes.append(f"γ from the fuel row ({gamma:.3g} kg/J) disagrees with the slope of fuel flow against the "
                     f"generator power ({g:.3g} ± {sd:.2g} kg/J): the fuel-map parameters of this log are not "
                     "trustworthy (see gamma_from_gen_power)")
    return out


def _held_back_validation(df, d, X, U, dt, span, mass_known_kg, dry_mass_kg, rho_f, hybrid) -> dict | None:
    """Fit on the first 80 % of the stretch, simulate the model open loop over the last 20 %: NRMSE per state."""
    n = X.shape[0]
    k_split = int(round(n * (1.0 - VALIDATION_FRAC)))
    t_split = float(d["time_s"][k_split])
    try:
        train = identify_hybrid(df, segment=(span[0], t_split), mass_known_kg=mass_known_kg, dry_mass_kg=dry_mass_kg,
                                fuel_density_kg_l=rho_f, _with_checks=False)
    except LogError as e:
        return {"skipped": f"training part not identifiable: {e.problem}"}
    p_train = hybrid.HybridModelParams(**train["hybrid_model_params"])
    names = ("x_m", "y_m", "vx_m_s", "vy_m_s", "fuel_kg")
    return validate_held_back(X[:, :5], U, dt, k_split, p_train, hybrid, x0=X[k_split], names=names)


_LOG_EKF = {"b_x", "b_y", "cda_x", "cda_y", "m_dry"}  # estimated as logarithms in the filter (positive)


def _ekf_estimate(hybrid, base, d, X, U, dt, names, r_vel, nw, L, r_fuel, has_flow):
    """The EKF/RTS estimate of ``names`` (value, std in the parameters' own units), or None if it fails.

    Noise from the data, by the rule of :mod:`logtools.identify.common`: R = var(Δ²y)/6 per measured state; Q from the
    least-squares residuals (velocity: the window residual variance spread over the window's steps; fuel mass: the
    fuel-row residual variance × dt²).
    """
    from infra.ekf import ekf_rts

    prior = hybrid.model_params()
    th0 = []
    sd0 = []
    for nm in names:
        v = getattr(prior, FIELD[nm]) if nm != "m_dry" else base.dry_mass_kg
        if nm in _LOG_EKF:
            th0.append(math.log(max(v, 1e-6)))
            sd0.append(1.0)
        elif nm.startswith("wind"):
            th0.append(0.0)
            sd0.append(5.0)
        else:
            th0.append(v)
            sd0.append(max(abs(v), 1e-9) * 2.0)
    th0, sd0 = np.array(th0), np.array(sd0)

    def params_of(th):
        vals = [math.exp(v) if nm in _LOG_EKF else v for nm, v in zip(names, th)]
        return replace_params(base, names, vals)

    meas = X[:, :5]
    r_var = np.array([max(noise_var(meas[:, k]), 1e-14) for k in range(5)])
    q_v = np.var(r_vel[:nw]) / L, np.var(r_vel[nw:]) / L
    q = np.concatenate([[r_var[0] * 1e-4, r_var[1] * 1e-4, max(q_v[0], r_var[2] * 1e-4),
                         max(q_v[1], r_var[3] * 1e-4), max(np.var(r_fuel) * dt * dt if has_flow else 0.0,
                                                           r_var[4] * 1e-4), 1.0], (sd0 * 1e-6) ** 2])
    try:
        res = ekf_rts(meas, U, dt, hybrid.f, hybrid.jacobians, params_of, th0, sd0 ** 2, r_var, q, 6)
    except (np.linalg.LinAlgError, ValueError, OverflowError):
        return None
    th = res.smoothed[0, 6:]
    cov = res.smoothed_cov[0, 6:, 6:]
    val, sd = [], []
    for j, nm in enumerate(names):
        s_j = math.sqrt(max(cov[j, j], 0.0))
        if nm in _LOG_EKF:
            val.append(math.exp(th[j]))
            sd.append(math.exp(th[j]) * s_j)
        else:
            val.append(float(th[j]))
            sd.append(s_j)
    if not np.all(np.isfinite(val)):
        return None
    return {"value": np.array(val), "std": np.array(sd)}


def identify_hybrid(df, segment=None, mass_known_kg: float | None = None, dry_mass_kg: float | None = None,
                    fuel_density_kg_l: float | None = None, _with_checks: bool = True) -> dict:
    """Identify the corrected hybrid model (:mod:`sitl.model.hybrid`) from a canonical dataset.

    Parameters
    ----------
    df : pandas.DataFrame with the canonical columns (``logtools.ingest``): time_s, x_m, y_m, vx_m_s, vy_m_s,
        fx_n, fy_n, batt_power_w (> 0 discharge), and fuel_flow_l_h (preferred) or fuel_l; z_m, when present,
        keeps the airborne samples only.
    segment : optional (t0_s, t1_s).
    mass_known_kg : the mass with which fx_n/fy_n were reconstructed from attitude (``ingest(mass_kg=...)``); the
        mass is then not identifiable (it cancels). Read from ``df.attrs`` when the dataset says so.
    dry_mass_kg : everything but fuel, when known; otherwise identified (measured thrust) or taken as
        ``mass_known_kg`` minus the fuel at the log's first sample.
    fuel_density_kg_l : fuel density (default 0.74, gasoline, the sitl plant's).

    Returns
    -------
    dict: ``params`` (per parameter ``{"value", "std", "unit", "identifiable", ...}``; a parameter that is not
    identifiable has ``value`` None and says why), ``model``, ``hybrid_model_params`` (the fields of
    :class:`sitl.model.hybrid.HybridModelParams` as identified, for ``companion``), ``dataset_sha256``, ``fit``
    metrics and ``notes``.
    """
    from sitl.model import hybrid

    rho_f = DEFAULT_DENSITY_KG_L if fuel_density_kg_l is None else float(fuel_density_kg_l)
    d, span, trimmed, has_flow = _prepare(df, segment)
    t = d["time_s"]
    n = t.size
    dt = float(np.median(np.diff(t)))
    duration = float(t[-1] - t[0])
    notes = []
    reconstructed, M = force_source(df, mass_known_kg)

    # Fuel mass along the log (kg): the level when there is one, else the integral of the flow (relative to 0).
    if "fuel_l" in d:
        m_f = d["fuel_l"] * rho_f
        if has_flow:     # the level's noise/quantisation is not needed: integrate the flow, anchored on the level
            burnt = np.concatenate([[0.0], np.cumsum(0.5 * (d["fuel_flow_l_h"][1:] + d["fuel_flow_l_h"][:-1])
                                                      * np.diff(t))]) / 3600.0 * rho_f
            m_f = float(np.mean(m_f + burnt)) - burnt
    else:
        burnt = np.concatenate([[0.0], np.cumsum(0.5 * (d["fuel_flow_l_h"][1:] + d["fuel_flow_l_h"][:-1])
                                                  * np.diff(t))]) / 3600.0 * rho_f
        m_f = -burnt
        notes.append("no fuel level: the fuel mass is the integrated flow from 0 at the first sample, so the dry "
                     "mass carries the (unknown) fuel on board")

    fx, fy = d["fx_n"].copy(), d["fy_n"].copy()
    fixed_mass = None
    if reconstructed:
        if dry_mass_kg is not None:
            m_dry = float(dry_mass_kg)
            why = f"dry mass given ({m_dry} kg)"
        else:
            f0 = df["fuel_l"].to_numpy(float) if "fuel_l" in df.columns else np.array([np.nan])
            f0 = f0[np.isfinite(f0)]
            m_f_first = float(f0[0]) * rho_f if f0.size else float(m_f[0])
            m_dry = M - m_f_first
            why = f"M = {M} kg taken as the take-off mass, minus the fuel at the log's first sample"
        scale = (m_dry + m_f) / M
        fx, fy = fx * scale, fy * scale
        fixed_mass = m_dry
        notes.append(f"m is not identifiable: fx_n/fy_n were reconstructed from attitude with m = {M} kg, so the "
                     f"mass cancels; the dry mass is fixed to {m_dry:.3f} kg ({why}) and the forces rescaled to "
                     "m(t) = m_dry + m_f(t); b and C_D·A are in units of that mass")
    elif dry_mass_kg is not None:
        m_dry = float(dry_mass_kg)
        fixed_mass = m_dry
        notes.append(f"dry mass given ({m_dry} kg), not identified")
    else:
        m_dry = None

    base = hybrid.model_params()
    base = dataclasses.replace(base, inv_t_f_1_s=0.0)
    X = np.column_stack([d["x_m"], d["y_m"], d["vx_m_s"], d["vy_m_s"], m_f, np.zeros(n)])
    U = np.column_stack([fx, fy, d["batt_power_w"]])

    # ---- 1. velocity rows (logtools.identify.lateral) ---------------------------------------------------
    vs = fit_velocity_rows(hybrid, base, X, U, t, dt, m_dry, m_f)
    vel_names, theta_v, cov_v, p, r = vs["names"], vs["theta"], vs["cov"], vs["params"], vs["residual"]
    nw, L, vel_fit, speed_hi, base = vs["windows"], vs["window_samples"], vs["fit"], vs["speed_hi"], vs["base"]
    tw = np.diff(t)  # trapezoid weights per interval

    # ---- 2. fuel row ----------------------------------------------------------------------------------------
    long_log = duration > LONG_LOG_S
    fuel_names = ["theta0", "alpha", "beta", "gamma"] + (["inv_T_f"] if long_log else [])
    def fuel_fit(pv):
        """Linear LS of the fuel row with the velocity-stage parameters ``pv``: (sol, cov, residual, rhs, burn)."""
        theta_f0 = np.array([getattr(pv, FIELD[k]) for k in fuel_names])
        burn0 = -rows_of(hybrid.f, X, U, replace_params(pv, fuel_names, theta_f0))[:, 4]
        G = np.empty((n, len(fuel_names)))
        for j in range(len(fuel_names)):
            th = theta_f0.copy()
            h = max(abs(th[j]), 1e-9) * 1e-3
            th[j] += h
            G[:, j] = (-rows_of(hybrid.f, X, U, replace_params(pv, fuel_names, th))[:, 4] - burn0) / h
        # burn = burn0 + G (θ − θ_f0): exact, the fuel row is linear in its parameters.
        if has_flow:
            y = d["fuel_flow_l_h"] * rho_f / 3600.0
            A, rhs = G, y - burn0 + G @ theta_f0
            lag = max(1, int(round(5.0 / dt)))
        else:
            # m_f(t) = c − ∫ burn: output error on the level, linear in (c, θ).
            cum = lambda v: np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * tw)])  # noqa: E731
            lev = d["fuel_l"] * rho_f
            Gc = np.column_stack([cum(G[:, j]) for j in range(G.shape[1])])
            A = np.column_stack([np.ones(n), -Gc])
            rhs = lev + cum(burn0) - Gc @ theta_f0
            lag = max(1, int(round(60.0 / dt)))
        colscale = np.maximum(np.abs(A).max(axis=0), 1e-300)
        sol = np.linalg.lstsq(A / colscale, rhs, rcond=None)[0] / colscale
        rf = rhs - A @ sol
        cov = sandwich(A, rf, lag)
        if not has_flow:
            cov, sol = cov[1:, 1:], sol[1:]
        return sol, cov, rf, rhs, burn0 + G @ (sol - theta_f0)

    pv = p
    sol, cov_f, rf, rhs, burn_fit = fuel_fit(pv)
    # The fuel row depends on the velocity stage through the mass (P_hov(m)) and the wind (v_a): propagate those
    # estimates' covariance into the fuel parameters (first order, the two fits' noises taken as independent).
    coupled = [j for j, nm in enumerate(vel_names) if nm in ("m_dry", "wind_x", "wind_y")]
    if coupled:
        D = np.zeros((len(fuel_names), len(vel_names)))
        for j in coupled:
            hj = max(math.sqrt(max(cov_v[j, j], 0.0)), 1e-6)
            th = theta_v.copy()
            th[j] += hj
            D[:, j] = (fuel_fit(replace_params(base, vel_names, th))[0] - sol) / hj
        cov_f = cov_f + D @ cov_v @ D.T
    cross = _generator_cross_check(d, has_flow, rho_f, dt, sol[fuel_names.index("gamma")],
                                   math.sqrt(max(cov_f[fuel_names.index("gamma"), fuel_names.index("gamma")], 0.0)),
                                   notes)
    src = "fuel_flow_l_h (measured flow)" if has_flow else \
        "fuel_l (level; output error on its integral, no fuel-flow channel)"
    if not has_flow:
        notes.append("no fuel-flow channel: the fuel map is fitted to the fuel level (output error), which is "
                     "coarser than a measured flow")
    p_final = replace_params(pv, fuel_names, sol)
    fuel_fit = {"source": src,
                "rms_residual": float(np.sqrt(np.mean(rf ** 2))),
                "r2": float(1.0 - np.var(rf) / max(np.var(rhs), 1e-300)),
                "mean_burn_kg_s": float(np.mean(burn_fit))}

    # ---- 3. extended Kalman filter + RTS (infra.ekf), started from the model's physical prior --------------
    ekf_names = list(vel_names) + list(fuel_names)
    ekf = _ekf_estimate(hybrid, base, d, X, U, dt, ekf_names, r, nw, L, rf, has_flow) if _with_checks else None

    # ---- report ---------------------------------------------------------------------------------------------
    params = {}
    for names, theta, cov in ((vel_names, theta_v, cov_v), (fuel_names, sol, cov_f)):
        for j, nm in enumerate(names):
            params[nm] = {"value": float(theta[j]), "std": float(math.sqrt(max(cov[j, j], 0.0))),
                          "unit": UNITS[nm], "identifiable": True}
    params["theta1"] = dict(params["gamma"], tied_to="gamma",
                            note="θ1 = γ = dṁ_f/dP_g (hover power and battery power both displace generator "
                                 "power); P_hov(m) varies too little within a flight to separate θ1 from θ0")
    if "m_dry" not in params:
        params["m_dry"] = {"value": None, "std": None, "unit": "kg", "identifiable": False, "fixed_to": fixed_mass,
                           "reason": ("force inputs reconstructed from attitude with an assumed mass: the mass "
                                      "cancels" if reconstructed else "dry mass given")}
    for nm in ("cda_x", "cda_y"):
        if nm not in params:
            params[nm] = {"value": None, "std": None, "unit": "m^2", "identifiable": False,
                          "fixed_to": getattr(base, FIELD[nm]),
                          "reason": f"{100 * speed_hi[nm[-1]]:.1f} % of samples above the linear-drag range "
                                    f"({base.blend_lo_m_s} m/s airspeed): quadratic drag not excited; prior kept"}
    if "inv_T_f" not in params:
        params["inv_T_f"] = {"value": None, "std": None, "unit": "1/s", "identifiable": False, "fixed_to": 0.0,
                             "reason": f"log of {duration:.0f} s: 1/T_f is identified jointly with θ0 only on "
                                       f"logs longer than {LONG_LOG_S:.0f} s; fixed at its physical value 0"}
    if ekf is not None:
        for j, nm in enumerate(ekf_names):
            params[nm]["value_ekf"] = float(ekf["value"][j])
            params[nm]["std_ekf"] = float(ekf["std"][j])
        disagree = [nm for j, nm in enumerate(ekf_names)
                    if abs(ekf["value"][j] - params[nm]["value"]) > 3.0 * math.hypot(ekf["std"][j], params[nm]["std"])]
    else:
        disagree = []
    if cross.get("gamma_disagrees"):
        params["gamma"]["disagrees_with_generator_slope"] = True
        params["theta1"]["disagrees_with_generator_slope"] = True
    for k, v in params.items():
        if v.get("value") is not None and v["std"] is not None and k not in ("wind_x", "wind_y", "inv_T_f"):
            v["relative_std"] = v["std"] / abs(v["value"]) if v["value"] else None
    identifiable = [k for k in PARAMS if params[k]["identifiable"]]
    out = {
        "model": "hybrid",
        "equations": "CONTROL_AND_MODEL §2.4, sitl.model.hybrid.f (corrected, physically signed)",
        "params": {k: params[k] for k in PARAMS},
        "identifiable": identifiable,
        "not_identifiable": [k for k in PARAMS if k not in identifiable],
        "hybrid_model_params": dataclasses.asdict(p_final),
        "force_inputs": ("reconstructed from attitude with m = %g kg" % M) if reconstructed else "measured",
        "fuel_density_kg_l": rho_f,
        "notes": notes,
        "segment_s": list(span), "samples": int(n), "dt_s": dt, "duration_s": duration,
        "trimmed_to_longest_gap_free_stretch": bool(trimmed),
        "cross_check": cross,
        "ekf_vs_least_squares_disagree": disagree,
        "fit": {"velocity": vel_fit, "fuel": fuel_fit,
                "measurement_noise_var": {c: noise_var(d[c]) for c in ("vx_m_s", "vy_m_s")}},
        "method": "velocity: integral equation error (trapezoid windows) + Gauss-Newton through sitl.model.hybrid.f; "
                  "fuel: linear least squares on the fuel row of f; std: Newey-West sandwich. Cross-check: an EKF "
                  "on the augmented state with an RTS pass (infra.ekf), started from the model's physical "
                  "prior (value_ekf, std_ekf)",
    }
    if trimmed:
        notes.append("the log has gaps (NaN or time jumps): only its longest gap-free airborne stretch was used")
    if _with_checks:
        out["validation"] = _held_back_validation(df, d, X, U, dt, span, mass_known_kg, dry_mass_kg, rho_f, hybrid)
        from logtools.timescale import timescale_analysis

        # Slow/fast split of the lateral dynamics: m/b against the position time scale (1/T_f is 0 here).
        mass = float(p_final.dry_mass_kg + np.mean(m_f))
        seg = df[(df["time_s"] >= span[0]) & (df["time_s"] <= span[1])]
        out["timescale"] = timescale_analysis(seg, {"m": mass, "b_x": params["b_x"]["value"],
                                                    "b_y": params["b_y"]["value"]})
    out["dataset_sha256"] = dataset_digest(d)
    return out
