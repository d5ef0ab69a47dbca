"""Datasets simulated with the corrected hybrid model (sitl.model.hybrid, known truth) for identification tests.

A closed-loop flight: a velocity controller tracks a smooth random velocity reference (|v| ≤ 5 m/s, the linear-drag
range), with a small force dither and a gust force (first-order Gauss-Markov, 0.3 N, 3 s); the battery power follows
a slow EMS-like profile (±500 W). The forces are continuous (first-order hold between 10 Hz controller updates, like
an attitude that cannot jump). The model is integrated with RK4 at 0.05 s through ``sitl.model.hybrid.f``.

Sensor noise as sitl.flightlog writes it (the size real logs show): position 2 cm, velocity 2 cm/s, force from
attitude 0.05 deg (≈ 0.2 N at 20 kg), battery power 5 W, fuel flow 1 %, fuel level 0.1 % of a 4 l tank.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from logtools.dataset import COLUMNS
from sitl.model import hybrid

DENSITY_KG_L = 0.74


def param_sets() -> dict[str, hybrid.HybridModelParams]:
    """Three parameter sets: the plant-derived one and two perturbed ones (drag and fuel map ±20-30 %)."""
    p0 = hybrid.model_params()
    a = dataclasses.replace(p0, b_x_n_s_m=2.5, b_y_n_s_m=1.0, theta0_kg_s=p0.theta0_kg_s * 1.3,
                            theta1_kg_j=p0.gamma_kg_j * 0.8, gamma_kg_j=p0.gamma_kg_j * 0.8,
                            alpha_kg_j=p0.alpha_kg_j * 1.2, beta_kg_j=p0.beta_kg_j * 0.9)
    b = dataclasses.replace(p0, b_x_n_s_m=1.4, b_y_n_s_m=0.55, theta0_kg_s=p0.theta0_kg_s * 0.7,
                            theta1_kg_j=p0.gamma_kg_j * 1.2, gamma_kg_j=p0.gamma_kg_j * 1.2,
                            alpha_kg_j=p0.alpha_kg_j * 0.8, beta_kg_j=p0.beta_kg_j * 1.3, dry_mass_kg=17.0)
    return {"plant": p0, "A": a, "B": b}


def _smooth_random(t, rng, amp, tau_s):
    """A smooth random signal: white noise low-passed twice (time constant tau), scaled to std ``amp``."""
    dt = t[1] - t[0]
    w = rng.normal(0.0, 1.0, t.size)
    k = dt / tau_s
    y = np.zeros_like(w)
    z = np.zeros_like(w)
    for i in range(1, t.size):
        y[i] = y[i - 1] + k * (w[i] - y[i - 1]) * 3.0
        z[i] = z[i - 1] + k * (y[i] - z[i - 1])
    s = np.std(z)
    return amp * z / s if s > 0 else z


def hybrid_dataset(p: hybrid.HybridModelParams, seed=0, duration_s=600.0, dt_log=0.1, fuel_kg0=2.96,
                   flow=True, noise=True) -> pd.DataFrame:
    """Canonical-dataset frame of a flight of the hybrid model (truth ``p``), with the sensor noise above."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_log)) + 1
    t = np.arange(n) * dt_log
    vref = np.column_stack([_smooth_random(t, rng, 2.5, 15.0), _smooth_random(t, rng, 2.5, 15.0)])
    vref = np.clip(vref, -5.0, 5.0)
    pb = np.clip(_smooth_random(t, rng, 350.0, 30.0), -600.0, 600.0)
    gust = np.column_stack([_smooth_random(t, rng, 0.3, 3.0), _smooth_random(t, rng, 0.3, 3.0)])
    dither = rng.normal(0.0, 1.5, (n, 2))
    sub = max(1, int(round(dt_log / 0.05)))
    h = dt_log / sub
    x = np.array([0.0, 0.0, 0.0, 0.0, fuel_kg0, 5e5])
    states = np.empty((n, 6))
    forces = np.empty((n, 2))
    b_nom = np.array([p.b_x_n_s_m, p.b_y_n_s_m]) * 0.8       # the controller's feed-forward is off by 20 %
    f_prev = None
    for k in range(n):
        states[k] = x
        m = p.dry_mass_kg + x[4]
        f_cmd = b_nom * vref[k] + m * 0.6 * (vref[k] - x[2:4]) + dither[k]
        f_prev = f_cmd if f_prev is None else f_prev
        forces[k] = f_prev
        if k == n - 1:
            break
        for j in range(sub):                                   # first-order hold from f_prev to f_cmd
            def u_at(s):
                fr = f_prev + (f_cmd - f_prev) * s + gust[k]
                return np.array([fr[0], fr[1], pb[k] + (pb[k + 1] - pb[k]) * s])
            s0, s1 = j / sub, (j + 1) / sub
            u0, um, u1 = u_at(s0), u_at(0.5 * (s0 + s1)), u_at(s1)
            k1 = hybrid.f(x, u0, p)
            k2 = hybrid.f(x + 0.5 * h * k1, um, p)
            k3 = hybrid.f(x + 0.5 * h * k2, um, p)
            k4 = hybrid.f(x + h * k3, u1, p)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        f_prev = f_cmd
    burn = np.array([-hybrid.f(states[k], [forces[k, 0] + gust[k, 0], forces[k, 1] + gust[k, 1], pb[k]], p)[4]
                     for k in range(n)])
    g = (lambda s, size: rng.normal(0.0, s, size)) if noise else (lambda s, size: np.zeros(size))
    cols = {c: np.full(n, np.nan) for c in COLUMNS}
    cols["time_s"] = t + 50.0
    cols["x_m"] = states[:, 0] + g(0.02, n)
    cols["y_m"] = states[:, 1] + g(0.02, n)
    cols["z_m"] = np.full(n, -10.0) + g(0.02, n)
    cols["vx_m_s"] = states[:, 2] + g(0.02, n)
    cols["vy_m_s"] = states[:, 3] + g(0.02, n)
    cols["fx_n"] = forces[:, 0] + g(0.2, n)        # the gust is not in the force channel: it is a disturbance
    cols["fy_n"] = forces[:, 1] + g(0.2, n)
    cols["batt_power_w"] = pb + g(5.0, n)
    if flow:
        cols["fuel_flow_l_h"] = burn / DENSITY_KG_L * 3600.0 * (1.0 + g(0.01, n))
    cols["fuel_l"] = states[:, 4] / DENSITY_KG_L + g(0.004, n)
    return pd.DataFrame(cols)
