"""What both identifications share: the data-selection rule, the measurement-noise rule and the held-back
validation (an open-loop simulation of the model over the part of the log the fit did not see).

Noise rule (documented, from the data): the measurement noise variance of a measured state is var(Δ²y)/6, the
variance of the second difference of the signal over 6 (for white noise n on a smooth signal, Δ²n has variance
6σ²).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from infra.errors import LogError

VALIDATION_FRAC = 0.2  # the last fifth of the log is held back for the validation
MIN_SAMPLES = 300  # 30 s at 10 Hz: below that no time constant of ~10 s can be told apart
STATE_NAMES = ("x_m", "y_m", "vx_m_s", "vy_m_s", "fuel_l")


def noise_var(y: np.ndarray) -> float:
    """Measurement noise variance from the data: var(second difference) / 6 (module docstring)."""
    d2 = np.diff(y, 2)
    return float(np.var(d2) / 6.0) if d2.size > 3 else 0.0


def dataset_digest(columns: dict) -> str:
    """sha256 of the arrays a fit used, by column name in sorted order (the ``dataset_sha256`` of params.json)."""
    import hashlib

    h = hashlib.sha256()
    for c in sorted(columns):
        h.update(c.encode())
        h.update(np.ascontiguousarray(columns[c]).tobytes())
    return h.hexdigest()


def select_columns(df, segment, cols, missing=()):
    """The rows of ``segment`` (t0, t1 in s) as float arrays of ``cols``, their all-finite mask, and the frame.

    LogError naming the missing columns (``cols`` absent from ``df`` plus the caller's own ``missing``)."""
    missing = [c for c in cols if c not in df.columns] + list(missing)
    if missing:
        raise LogError(None, "dataset lacks the columns " + ", ".join(missing))
    d = df
    if segment is not None:
        t0, t1 = segment
        d = df[(df["time_s"] >= t0) & (df["time_s"] <= t1)]
    arr = {c: d[c].to_numpy(np.float64) for c in cols}
    ok = np.all([np.isfinite(arr[c]) for c in cols], axis=0)
    return arr, ok, d


def simulate(x0, u, dt, p, model):
    """Open-loop Heun simulation of ``model.f`` from ``x0`` on the inputs ``u`` (one row per sample), (samples,
    states). Several at once where ``model.f`` takes array-valued parameters (:mod:`sitl.model.thesis`): ``x0`` of
    shape (states, runs) and ``p`` holding one value per run, the result (samples, states, runs), each run the same
    numbers as alone (elementwise arithmetic)."""
    x = np.array(x0, float)
    out = np.empty((u.shape[0],) + x.shape)
    out[0] = x
    for k in range(u.shape[0] - 1):
        k1 = model.f(x, u[k], p)
        x = x + 0.5 * dt * (k1 + model.f(x + dt * k1, u[k + 1], p))
        out[k + 1] = x
    return out


def validate_held_back(meas, u, dt, k_split, p_train, model, x0=None, names=STATE_NAMES) -> dict:
    """NRMSE and fit % (as system-identification tools report them) of the held-back part, per measured state.

    ``meas`` holds the measured states (the first columns of the model's state); ``x0`` the full initial state
    where the model has unmeasured ones (default: the measured states at the split)."""
    x_start = meas[k_split] if x0 is None else x0
    sim = simulate(x_start, u[k_split:], dt, p_train, model)
    y = meas[k_split:]
    out = {"held_back_s": float((y.shape[0] - 1) * dt), "from_sample": int(k_split), "states": {}}
    for j, name in enumerate(names):
        err = sim[:, j] - y[:, j]
        spread = float(np.std(y[:, j]))
        rmse = float(np.sqrt(np.mean(err ** 2)))
        fit = 100.0 * (1.0 - np.linalg.norm(err) / max(np.linalg.norm(y[:, j] - y[:, j].mean()), 1e-300))
        out["states"][name] = {"rmse": rmse, "nrmse": rmse / spread if spread > 0 else None, "fit_percent": fit}
    return out


# ---- the parameter table and the least-squares covariance both fits use ---------------------------------------
FIELD = {"m_dry": "dry_mass_kg", "b_x": "b_x_n_s_m", "b_y": "b_y_n_s_m", "cda_x": "cda_x_m2", "cda_y": "cda_y_m2",
          "wind_x": "wind_x_m_s", "wind_y": "wind_y_m_s", "theta0": "theta0_kg_s", "theta1": "theta1_kg_j",
          "alpha": "alpha_kg_j", "beta": "beta_kg_j", "gamma": "gamma_kg_j", "inv_T_f": "inv_t_f_1_s"}
UNITS = {"m_dry": "kg", "b_x": "N s/m", "b_y": "N s/m", "cda_x": "m^2", "cda_y": "m^2", "wind_x": "m/s",
          "wind_y": "m/s", "theta0": "kg/s", "theta1": "kg/J", "alpha": "kg/J", "beta": "kg/J", "gamma": "kg/J",
          "inv_T_f": "1/s"}


def replace_params(base, names, theta):
    vals = {FIELD[n]: float(v) for n, v in zip(names, theta)}
    if "gamma_kg_j" in vals:                                 # θ1 tied to γ (module docstring)
        vals["theta1_kg_j"] = vals["gamma_kg_j"]
    return dataclasses.replace(base, **vals)


def rows_of(f, X, U, p):
    """f at every sample, (n, 6)."""
    return np.array([f(X[k], U[k], p) for k in range(X.shape[0])])


def hac(scores, lag):
    """Newey-West long-run covariance of per-observation scores (n, k), Bartlett weights up to ``lag``."""
    s = scores                      # scores of an LS fit sum to ~0 at the optimum: no centring needed
    out = s.T @ s
    for l in range(1, lag + 1):
        w = 1.0 - l / (lag + 1.0)
        g = s[l:].T @ s[:-l]
        out += w * (g + g.T)
    return out


def sandwich(J, r, lag):
    """(cov, s2): HAC sandwich covariance of the LS estimate with Jacobian J (n, k) and residuals r (n,)."""
    H = J.T @ J
    Hi = np.linalg.pinv(H)
    S = hac(J * r[:, None], lag)
    cov = Hi @ S @ Hi
    # Small-sample correction n/(n-k).
    n, k = J.shape
    return cov * n / max(n - k, 1)


def force_source(df, mass_known_kg):
    """(reconstructed, mass M): whether fx_n/fy_n came from attitude with an assumed mass, and that mass."""
    if mass_known_kg is not None:
        return True, float(mass_known_kg)
    meta = getattr(df, "attrs", {}).get("hybrid_uav", {}) if hasattr(df, "attrs") else {}
    src = str((meta.get("sources") or {}).get("fx_n", ""))
    if "thrust from attitude" in src and meta.get("mass_kg"):
        return True, float(meta["mass_kg"])
    return False, None
