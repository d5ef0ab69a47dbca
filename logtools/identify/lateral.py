"""The lateral (velocity) rows of the corrected model, ``m v̇ = F − D(v − w)`` (CAM §2.4, :func:`sitl.model.hybrid.f`),
fitted by integral equation error: shared by the hybrid fit (with fuel) and the fit of a log without fuel.

Over non-overlapping windows of ``WINDOW_S`` the measured change of velocity is compared with the trapezoidal
integral of ``f`` along the measured states and inputs. The trapezoid weights a window's two end samples by ½ each,
so the measurement noise of those samples cancels in the covariance between the regressor and the residual
(cov(e₁ − e₀, e₀ + e₁) = 0): no errors-in-variables bias from white velocity noise, unlike a plain derivative fit.
Gauss-Newton on b_x, b_y, the mean wind w_x, w_y, C_D·A per axis when the log flies above the linear-drag range,
and the dry mass when the force channel is a measured thrust (``m_dry`` None). Uncertainty: Newey-West sandwich
over the windows.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from logtools.identify.common import FIELD, hac, replace_params, rows_of

WINDOW_S = 1.0          # integral-equation-error window


def fit_velocity_rows(hybrid, base, X, U, t, dt, m_dry, m_f) -> dict:
    """Fit the velocity rows of ``hybrid.f`` (the module :mod:`sitl.model.hybrid`) from ``base`` (its parameters).

    X (n, 6) the measured states (fuel mass ``m_f`` in column 4), U (n, 3) the inputs, t the times, dt the sampling
    interval, m_dry the fixed dry mass or None to identify it. Returns a dict: ``names`` (identified), ``theta``,
    ``cov``, ``params`` (the fitted model parameters), ``residual`` (window residuals, x windows then y), ``windows``,
    ``window_samples``, ``fit`` (metrics), ``speed_hi`` (fraction of samples above the linear-drag range per axis)
    and ``base`` (the base parameters with the dry mass used)."""
    n = X.shape[0]
    L = max(2, int(round(WINDOW_S / dt)))
    idx0 = np.arange(0, n - L, L)
    dv = np.concatenate([X[idx0 + L, 2] - X[idx0, 2], X[idx0 + L, 3] - X[idx0, 3]])
    tw = np.diff(t)  # trapezoid weights per interval

    def window_integrals(rows):
        """∫ f over each window, trapezoid, for rows 2 and 3: (2 nw,)."""
        seg = 0.5 * (rows[1:, 2:4] + rows[:-1, 2:4]) * tw[:, None]
        c = np.vstack([np.zeros((1, 2)), np.cumsum(seg, axis=0)])
        return np.concatenate([c[idx0 + L, 0] - c[idx0, 0], c[idx0 + L, 1] - c[idx0, 1]])

    # Initial guesses: a linear regression of the window change on ∫F/m and ∫v/m.
    m_guess = (m_dry if m_dry is not None else 18.0) + m_f
    cF = np.vstack([np.zeros((1, 2)), np.cumsum(0.5 * ((U[1:, :2] / m_guess[1:, None]) + (U[:-1, :2]
                                                                                         / m_guess[:-1, None]))
                                                 * tw[:, None], axis=0)])
    cV = np.vstack([np.zeros((1, 2)), np.cumsum(0.5 * ((X[1:, 2:4] / m_guess[1:, None]) + (X[:-1, 2:4]
                                                                                          / m_guess[:-1, None]))
                                                 * tw[:, None], axis=0)])
    init = {}
    for ax, nm in ((0, "x"), (1, "y")):
        A = np.column_stack([cF[idx0 + L, ax] - cF[idx0, ax], -(cV[idx0 + L, ax] - cV[idx0, ax]),
                             (idx0 * 0 + L * dt) / m_guess[idx0]])
        sol = np.linalg.lstsq(A, X[idx0 + L, 2 + ax] - X[idx0, 2 + ax], rcond=None)[0]
        b0 = float(sol[1] / sol[0]) if sol[0] > 0 else 1.0
        init["b_" + nm] = max(b0, 0.05)
        init["wind_" + nm] = float(sol[2] / sol[0] / max(b0, 0.05)) if sol[0] > 0 else 0.0
        if m_dry is None:
            init.setdefault("m_dry_list", []).append(float(m_guess.mean() / sol[0])
                                                     if sol[0] > 0 else np.nan)
    vel_names = ["b_x", "b_y", "wind_x", "wind_y"]
    speed_hi = {}
    for ax, nm in ((2, "x"), (3, "y")):
        frac = float(np.mean(np.abs(X[:, ax] - init["wind_" + nm]) > base.blend_lo_m_s))
        speed_hi[nm] = frac
        if frac >= 0.05:
            vel_names.append("cda_" + nm)
    if m_dry is None:
        vel_names.append("m_dry")
        mg = np.nanmean(init.pop("m_dry_list"))
        init["m_dry"] = float(mg - np.mean(m_f)) if np.isfinite(mg) and mg > np.mean(m_f) + 1 else 15.0
    else:
        init.pop("m_dry_list", None)
    base = dataclasses.replace(base, dry_mass_kg=m_dry if m_dry is not None else init["m_dry"])
    theta_v = np.array([init[k] if k in init else getattr(base, FIELD[k]) for k in vel_names])
    wts = np.ones(dv.size)
    nw = idx0.size
    for it in range(6):
        p = replace_params(base, vel_names, theta_v)
        r = dv - window_integrals(rows_of(hybrid.f, X, U, p))
        J = np.empty((dv.size, len(vel_names)))
        for j, nm in enumerate(vel_names):
            h = 1e-5 * max(abs(theta_v[j]), 0.1 if nm.startswith(("b_", "cda", "wind")) else 1.0)
            th = theta_v.copy()
            th[j] += h
            J[:, j] = window_integrals(rows_of(hybrid.f, X, U, replace_params(base, vel_names, th))) - (dv - r)
            J[:, j] /= h
        # Weights: each axis by its own residual spread (after the first pass).
        if it >= 1:
            sx, sy = np.std(r[:nw]), np.std(r[nw:])
            wts = np.concatenate([np.full(nw, 1.0 / max(sx, 1e-12)), np.full(nw, 1.0 / max(sy, 1e-12))])
        step = np.linalg.lstsq(J * wts[:, None], r * wts, rcond=None)[0]
        theta_v = theta_v + step
        for j, nm in enumerate(vel_names):
            if nm.startswith(("b_", "cda")) or nm == "m_dry":
                theta_v[j] = max(theta_v[j], 1e-3)
        if np.all(np.abs(step) <= 1e-7 * np.maximum(np.abs(theta_v), 1e-3)) and it >= 1:
            break
    p = replace_params(base, vel_names, theta_v)
    r = dv - window_integrals(rows_of(hybrid.f, X, U, p))
    # Scores per window: the x and y windows of one time interval together (they are correlated through the wind
    # and the mass), Newey-West over 3 windows (adjacent windows share an end sample, turbulence lasts seconds).
    Jw, rw = J * wts[:, None], r * wts
    sc = Jw[:nw] * rw[:nw, None] + Jw[nw:] * rw[nw:, None]
    Hi = np.linalg.pinv(Jw.T @ Jw)
    cov_v = Hi @ hac(sc, 3) @ Hi * (2 * nw) / max(2 * nw - len(vel_names), 1)
    vel_fit = {"rms_window_residual_m_s": [float(np.sqrt(np.mean(r[:nw] ** 2))), float(np.sqrt(np.mean(r[nw:] ** 2)))],
               "window_s": L * dt, "windows": int(nw)}
    return {"names": vel_names, "theta": theta_v, "cov": cov_v, "params": p, "residual": r, "windows": nw,
            "window_samples": L, "fit": vel_fit, "speed_hi": speed_hi, "base": base}
