"""Mean wind plus Dryden low-altitude turbulence (MIL-F-8785C / MIL-HDBK-1797; CONTROL_AND_MODEL §3.6).

Scales (h in ft): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, σ_w = 0.1 W20,
σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4. The longitudinal component is an exact AR(1),
u ← a u + σ_u sqrt(1 − a²) η with a = exp(−V Δt / L_u); v and w use the 2nd-order Dryden filter
(1 + √3 (L/V) s) / (1 + (L/V) s)², realised as two unit-variance lags in series (so a change of V does not rescale the
state) and scaled so that the discrete process has exactly the variance σ² (discrete Lyapunov equation). Frozen turbulence fails near hover, so
V = max(|v_a|, |w̄|, 1 m/s). u is along the mean wind (north if calm), v across it, w down.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from sitl.model.params import KT_TO_M_S, WindParams

FT = 0.3048
MIN_ALTITUDE_M = 10.0 * FT      # the low-altitude model is stated for h ≥ 10 ft


def dryden_scales(altitude_m: float, w20_kt: float) -> tuple[float, float, float, float, float, float]:
    """(L_u, L_v, L_w) in m and (σ_u, σ_v, σ_w) in m/s at an altitude (CAM §3.6; 10 m, light: 67 m, 1.46 m/s)."""
    h = max(altitude_m, MIN_ALTITUDE_M) / FT
    d = 0.177 + 0.000823 * h
    l_u = h / d ** 1.2 * FT
    l_w = h * FT
    s_w = 0.1 * w20_kt * KT_TO_M_S
    s_u = s_w / d ** 0.4
    return l_u, l_u, l_w, s_u, s_u, s_w


def second_order_filter(length_m: float, sigma_m_s: float, airspeed_m_s: float, dt_s: float):
    """Discrete (Ad, Bd, Cd) of the Dryden v/w shaping filter for a unit-variance white input, with the output
    variance exactly σ² (CAM §3.6).

    H(s) = (1 + √3 τ s) / (1 + τ s)², τ = L/V, is realised as two unit lags in series, x1 = n/(1 + τs),
    x2 = x1/(1 + τs), with y = √3 x1 + (1 − √3) x2 (which is exactly H). Each lag is stepped as an AR(1) whose
    input is scaled to keep x1's variance at 1 whatever τ is, so when V (hence τ) changes from one step to the next
    the state keeps its meaning and scale: a canonical-form state computed for one τ and read through another τ's
    output matrix gives gusts of tens of m/s (seen at the end of a hover in M3 before this realisation).
    """
    tau = length_m / airspeed_m_s
    a = math.exp(-dt_s / tau)
    ad = np.array([[a, 0.0], [1.0 - a, a]])
    bd = np.array([[math.sqrt(1.0 - a * a)], [0.0]])
    cd = np.array([[math.sqrt(3.0), 1.0 - math.sqrt(3.0)]])
    p = solve_discrete_lyapunov(ad, bd @ bd.T)
    var = (cd @ p @ cd.T).item()
    return ad, bd[:, 0], cd[0] * (sigma_m_s / math.sqrt(var) if var > 0 else 0.0)


class DrydenWind:
    """Stateful shell: ``step(dt_s, airspeed_m_s, altitude_m) -> wind_ned (3,)`` (mean + turbulence), m/s.

    The random generator is passed in (seeded by the caller); filter coefficients are cached per
    (V rounded to 0.25 m/s, h rounded to 1 m, Δt), so a plant run costs one Lyapunov solve per new key."""

    def __init__(self, params: WindParams, rng: np.random.Generator):
        self.params = params
        self.rng = rng
        self.mean = np.asarray(params.mean_ned_m_s, float)
        horiz = math.hypot(self.mean[0], self.mean[1])
        self._dir = (self.mean[0] / horiz, self.mean[1] / horiz) if horiz > 1e-9 else (1.0, 0.0)
        self._mean_speed = float(np.linalg.norm(self.mean))
        self.u = 0.0
        self.xv = (0.0, 0.0)
        self.xw = (0.0, 0.0)
        self._cache: dict = {}
        self.turbulence = np.zeros(3)       # (u, v, w) in wind axes

    def _coeffs(self, airspeed_m_s: float, altitude_m: float, dt_s: float):
        key = (round(airspeed_m_s * 4.0), round(altitude_m), dt_s)
        c = self._cache.get(key)
        if c is None:
            v = key[0] / 4.0
            l_u, l_v, l_w, s_u, s_v, s_w = dryden_scales(float(key[1]), self.params.w20_kt)
            a_u = math.exp(-v * dt_s / l_u)
            # plain floats: the plant calls step() every control tick
            c = (a_u, s_u * math.sqrt(1.0 - a_u * a_u),
                 tuple(float(z) for m in second_order_filter(l_v, s_v, v, dt_s) for z in np.ravel(m)),
                 tuple(float(z) for m in second_order_filter(l_w, s_w, v, dt_s) for z in np.ravel(m)))
            self._cache[key] = c
        return c

    def step(self, dt_s: float, airspeed_m_s: float, altitude_m: float) -> np.ndarray:
        if self.params.w20_kt <= 0.0:
            return self.mean.copy()
        v = max(airspeed_m_s, self._mean_speed, self.params.min_airspeed_m_s)
        a_u, g_u, fv, fw = self._coeffs(v, max(altitude_m, MIN_ALTITUDE_M), dt_s)
        e0, e1, e2 = self.rng.standard_normal(3).tolist()
        self.u = a_u * self.u + g_u * e0                     # exact AR(1), CAM §3.6
        self.xv, tv = _filter_step(fv, self.xv, e1)
        self.xw, tw = _filter_step(fw, self.xw, e2)
        tu = self.u
        self.turbulence[:] = (tu, tv, tw)
        cx, cy = self._dir
        m = self.mean
        return np.array([m[0] + cx * tu - cy * tv, m[1] + cy * tu + cx * tv, m[2] + tw])


def _filter_step(c, x, e):
    """x ← Ad x + Bd e; returns (x, y = Cd x) with the output taken after the update."""
    a00, a01, a10, a11, b0, b1, c0, c1 = c
    x0 = a00 * x[0] + a01 * x[1] + b0 * e
    x1 = a10 * x[0] + a11 * x[1] + b1 * e
    return (x0, x1), c0 * x0 + c1 * x1
