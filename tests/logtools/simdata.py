"""Datasets simulated with the thesis model (known truth) for identification tests."""

from __future__ import annotations

import numpy as np
import pandas as pd

from logtools.dataset import COLUMNS
from sitl.model import thesis


def multisine(t, rng, amp, n=6, f_lo=0.005, f_hi=0.2):
    freqs = np.exp(rng.uniform(np.log(f_lo), np.log(f_hi), n))
    ph = rng.uniform(0, 2 * np.pi, n)
    return amp * np.sum(np.sin(2 * np.pi * freqs[:, None] * t[None, :] + ph[:, None]), axis=0) / np.sqrt(n / 2)


def thesis_dataset(p: thesis.ThesisParams, seed=0, duration_s=900.0, f0=100.0,
                   noise=(0.02, 0.02, 0.02), force_amp_n=15.0, pb_amp_w=300.0):
    """Canonical-dataset frame of a flight of the thesis model with noisy states (pos m, vel m/s, fuel units)."""
    rng = np.random.default_rng(seed)
    fine = 0.01
    tf = np.arange(0.0, duration_s + 1e-9, fine)
    fx = multisine(tf, rng, force_amp_n)
    fy = multisine(tf, rng, force_amp_n)
    pb = multisine(tf, rng, pb_amp_w, n=4)
    x = np.array([0.0, 0.0, 0.0, 0.0, f0])
    states = np.empty((tf.size, 5))
    for k in range(tf.size):
        states[k] = x
        u0 = np.array([fx[k], fy[k], pb[k]])
        u1 = np.array([fx[min(k + 1, tf.size - 1)], fy[min(k + 1, tf.size - 1)], pb[min(k + 1, tf.size - 1)]])
        um = 0.5 * (u0 + u1)
        k1 = thesis.f(x, u0, p)
        k2 = thesis.f(x + 0.5 * fine * k1, um, p)
        k3 = thesis.f(x + 0.5 * fine * k2, um, p)
        k4 = thesis.f(x + fine * k3, u1, p)
        x = x + fine / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    idx = np.arange(0, tf.size, 10)
    s = states[idx]
    n = idx.size
    sp, sv, sf = noise
    cols = {c: np.full(n, np.nan) for c in COLUMNS}
    cols["time_s"] = tf[idx] + 100.0
    cols["x_m"] = s[:, 0] + rng.normal(0, sp, n)
    cols["y_m"] = s[:, 1] + rng.normal(0, sp, n)
    cols["vx_m_s"] = s[:, 2] + rng.normal(0, sv, n)
    cols["vy_m_s"] = s[:, 3] + rng.normal(0, sv, n)
    cols["fuel_l"] = s[:, 4] + rng.normal(0, sf, n)
    cols["fx_n"] = fx[idx]
    cols["fy_n"] = fy[idx]
    cols["batt_power_w"] = pb[idx]
    return pd.DataFrame(cols)
