"""The companion's online state estimator: the identification EKF of :mod:`infra.ekf` in filtering form.

One predict + update per control period on the corrected model :mod:`sitl.model.hybrid` (``f`` and ``jacobians``
are called, never re-derived; coefficients from :func:`sitl.model.hybrid.model_params`), state
``x = [x, y, v_x, v_y, m_f, E_b]`` (:data:`sitl.model.state.HYBRID`), input ``u = [F_x, F_y, P_b]``:

* prediction: the Heun (2nd order) step of :func:`infra.ekf.ekf_rts` over the interval with the inputs at both
  ends, transition Jacobian ``I + dt A + dt² A²/2`` (the same step as ``ekf_rts``; it has no per-step entry point, so
  the three lines are repeated here and nowhere else);
* update: filterpy's ``update`` (Joseph form), as ``ekf_rts`` uses it, on whichever of the measured states arrived:
  position (2), velocity (2), fuel mass (1, from the EFI's fuel used, when available). The battery energy is not
  measured: it is the integral of the battery power through the model's ``Ė_b`` row, with its variance growing.
* no smoothing, no parameter augmentation (the model's coefficients are the plant-derived prior).

Noise, by the rules of :mod:`logtools.identify.common`: R = var(Δ²y)/6 per measured state (identify's
``noise_var``), here a running estimate over the last ``r_window_s`` of measurements (``r_var=None``; each Δ²
clipped at 4 σ of the present estimate, so an outlier barely moves it), floored at ``r_floor``; or fixed (``r_var`` given). Q per step: position ``r·1e-4`` (identify's rule) plus the
position part of the unmodelled acceleration; velocity ``(σ_a dt)²`` with σ_a = ``accel_noise_m_s2``, the model's
one-step velocity residual (drag applied in the heading frame by the plant, attitude lag, the vertical coupling);
fuel ``(σ_ṁ dt)²``; battery energy ``(σ_P dt)²`` (the input's own noise). σ_a is matched to the vehicle: an
airframe the model fits only roughly (ArduCopter's own, flown on the model identified from its log) makes the
velocity innovations larger than P⁻ + R says, and a fixed σ_a would gate most of them; so the velocity rows' process
variance grows by ``dt / r_window_s`` of that excess each step and falls back (never below ``accel_noise_m_s2``)
when the innovations shrink (covariance matching; the fuel row's σ_ṁ likewise, for a fuel model that fits the
engine only roughly; ``match_accel_noise=False`` keeps both fixed).

Robustness: a non-finite or missing measurement group is left out of the update (all missing: predict only); a
non-finite input is replaced by the last good one. Each group's innovation is gated by its Mahalanobis distance
against the chi-square 99.9 % quantile for its dimension; a gated group is left out and counted (``outliers``).
After ``max_gated`` consecutive gated updates of one group the filter takes it anyway with its covariance
re-initialised (``gate_resets``): a real jump (a GPS reset) must not lock the filter out for ever.

Pure numpy (filterpy's update is numpy); a step costs ~0.1 ms.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from infra.ekf import heun_predict
from sitl.model import hybrid
from sitl.model.airframe import horizontal_force_from_attitude
from sitl.model.params import HybridParams

__all__ = ["OnlineEstimator", "Estimate", "CHI2_999", "force_from_attitude"]

#: chi-square 99.9 % quantiles for 1..5 degrees of freedom (scipy.stats.chi2.ppf(0.999, k))
CHI2_999 = (10.827566170662733, 13.815510557964274, 16.26623619623813, 18.46682695290317, 20.515005652432873)
#: the measured groups: name -> indexes in the state
GROUPS = (("pos", [0, 1]), ("vel", [2, 3]), ("fuel", [4]))
#: default measurement variances before the running rule has data (GNSS-like position 0.3 m, velocity 0.1 m/s,
#: fuel 5 g) and floors of the running rule (float32 telemetry is this clean)
DEFAULT_R_VAR = (0.3 ** 2, 0.3 ** 2, 0.1 ** 2, 0.1 ** 2, 0.005 ** 2)
DEFAULT_R_FLOOR = (1e-3 ** 2, 1e-3 ** 2, 1e-3 ** 2, 1e-3 ** 2, 1e-4 ** 2)


def force_from_attitude(mass_kg: float, roll_rad: float, pitch_rad: float, yaw_rad: float,
                        accel_down_m_s2: float = 0.0) -> np.ndarray:
    """The model's horizontal force input (N, NED) from attitude and mass:
    :func:`sitl.model.airframe.horizontal_force_from_attitude` (NaN where it is undefined)."""
    fx, fy = horizontal_force_from_attitude(mass_kg, roll_rad, pitch_rad, yaw_rad, accel_down_m_s2)
    return np.array([float(fx), float(fy)])


@dataclass
class Estimate:
    """One period's filtered state (state.HYBRID layout) and covariance."""

    x: np.ndarray              # (6,) [x, y, vx, vy, m_f, E_b]
    P: np.ndarray              # (6, 6)
    used: tuple                # names of the measurement groups taken this step
    gated: tuple               # names of the groups rejected by the gate this step

    @property
    def pos_m(self) -> np.ndarray:
        return self.x[0:2]

    @property
    def vel_m_s(self) -> np.ndarray:
        return self.x[2:4]

    @property
    def fuel_kg(self) -> float:
        return float(self.x[4])

    @property
    def batt_energy_j(self) -> float:
        return float(self.x[5])

    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))


class _RunningNoise:
    """R = var(Δ²y)/6 per channel (logtools.identify.common.noise_var), over an exponential window of the samples."""

    CLIP = 4.0

    def __init__(self, r0, floor, alpha):
        self.r0 = np.asarray(r0, float)
        self.floor = np.asarray(floor, float)
        self.alpha = float(alpha)
        n = self.r0.size
        self.hist = np.full((2, n), np.nan)    # the last two accepted samples per channel
        self.mean = np.zeros(n)
        self.sq = np.zeros(n)
        self.w = np.zeros(n)                   # weight of data in the window (0..1)

    def add(self, ch: int, y: float, r_now: float) -> None:
        """Take a sample; its Δ² is clipped at ``CLIP`` standard deviations of the present estimate (var Δ² = 6 R),
        so one gross outlier moves R by a bounded amount while a real rise of the noise still grows R
        geometrically (by up to CLIP² per window)."""
        h = self.hist
        if math.isfinite(h[0, ch]) and math.isfinite(h[1, ch]):
            d2 = y - 2.0 * h[1, ch] + h[0, ch]
            lim = self.CLIP * math.sqrt(6.0 * r_now)
            m0 = self.mean[ch] / self.w[ch] if self.w[ch] > 0 else 0.0
            d2 = min(max(d2, m0 - lim), m0 + lim)
            a = self.alpha
            self.mean[ch] += a * (d2 - self.mean[ch])
            self.sq[ch] += a * (d2 * d2 - self.sq[ch])
            self.w[ch] += a * (1.0 - self.w[ch])
        h[0, ch], h[1, ch] = h[1, ch], y

    def forget(self, ch: int) -> None:
        """A gap: the next Δ² needs three fresh consecutive samples."""
        self.hist[:, ch] = np.nan

    def var(self) -> np.ndarray:
        w = np.maximum(self.w, 1e-12)
        m = self.mean / w
        data = np.maximum(self.sq / w - m * m, 0.0) / 6.0
        # until the window has filled, blend the prior with the data (w → 1 after ~1/alpha samples)
        r = self.w * data + (1.0 - self.w) * self.r0
        return np.maximum(r, self.floor)


class OnlineEstimator:
    """EKF (filtering form of :mod:`infra.ekf`) on :mod:`sitl.model.hybrid`, one :meth:`step` per period.

    Parameters
    ----------
    params : plant parameters; the model is ``sitl.model.hybrid.model_params(params)`` (or ``model`` if given).
    dt_s : nominal period, s (a step may pass its own ``dt_s``, e.g. the telemetry time difference).
    r_var : (5,) fixed measurement variances [x, y, vx, vy, m_f] (SI); None: the running Δ² rule, starting from
        ``DEFAULT_R_VAR`` (or ``r_var0``).
    accel_noise_m_s2 : σ of the model's unmodelled horizontal acceleration (process noise of the velocity rows): the
        floor of the matched σ (``match_accel_noise``).
    match_accel_noise : raise σ_a (and σ_ṁ) while the velocity (fuel) innovations are larger than the filter
        predicts (module docstring); False: both fixed at ``accel_noise_m_s2`` and ``fuel_rate_noise_kg_s``.
    fuel_rate_noise_kg_s, batt_power_noise_w : σ of the fuel row's and the battery-power input's errors.
    wind_ned_m_s : mean wind the model's drag sees (default: the params' mean wind).
    gate : chi-square probability of the innovation gate (0.999); None disables gating.
    max_gated : consecutive gated updates of a group after which it is taken with a re-initialised covariance.
    power_is_period_mean : the battery power given to a step is its mean over the interval that just ended (as the
        plant and GENERATOR_STATUS report it): the prediction integrates it as such. False: a sample at the step's
        time, integrated with the trapezoid of both ends like the force (``ekf_rts``'s convention).
    """

    def __init__(self, params: HybridParams, dt_s: float, *, model: hybrid.HybridModelParams | None = None,
                 r_var=None, r_var0=DEFAULT_R_VAR, r_floor=DEFAULT_R_FLOOR, r_window_s: float = 20.0,
                 accel_noise_m_s2: float = 0.3, fuel_rate_noise_kg_s: float = 1e-4, batt_power_noise_w: float = 5.0,
                 wind_ned_m_s=None, gate: float | None = 0.999, max_gated: int = 10,
                 power_is_period_mean: bool = True, match_accel_noise: bool = True):
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.params = params
        self.dt = float(dt_s)
        p = hybrid.model_params(params) if model is None else model
        if wind_ned_m_s is not None:
            p = dataclasses.replace(p, wind_x_m_s=float(wind_ned_m_s[0]), wind_y_m_s=float(wind_ned_m_s[1]))
        self.model = p
        self.fixed_r = None if r_var is None else np.asarray(r_var, float).copy()
        self.noise = _RunningNoise(r_var0 if r_var is None else r_var, r_floor,
                                   min(1.0, self.dt / max(r_window_s, self.dt)))
        self.sigma_a0 = float(accel_noise_m_s2)
        self.match_accel_noise = bool(match_accel_noise)
        self._q_match = {"vel": 0.0, "fuel": 0.0}   # process variance added per nominal step, (m/s)², kg²
        self._match_rate = min(1.0, self.dt / max(r_window_s, self.dt))
        self.sigma_mdot0 = float(fuel_rate_noise_kg_s)
        self.sigma_pb = float(batt_power_noise_w)
        if gate is not None and gate != 0.999:
            raise ValueError("only the 99.9 % gate is tabulated (CHI2_999)")
        self.gate = gate
        self.max_gated = int(max_gated)
        self.power_is_period_mean = bool(power_is_period_mean)
        self._r = self.r_var()
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.u_prev: np.ndarray | None = None
        self.outliers = 0                       # measurement groups rejected by the gate
        self.outliers_by_group = {g: 0 for g, _ in GROUPS}
        self.missing = 0                        # measurement groups missing or non-finite
        self.predict_only = 0                   # steps with no measurement taken
        self.gate_resets = 0
        self.bad_inputs = 0                     # steps whose input had to be held
        self.steps = 0
        self._gated_run = {g: 0 for g, _ in GROUPS}
        self.step_s: list[float] = []
        from filterpy.kalman import update as kf_update   # infra.ekf's update (Joseph form)
        self._kf_update = kf_update

    # ---------------------------------------------------------------------------------------------- state
    @property
    def initialised(self) -> bool:
        return self.x is not None

    def reset(self, pos_m, vel_m_s, fuel_kg: float | None = None, batt_energy_j: float = 0.0,
              fuel_var_kg2: float | None = None) -> None:
        """Start from a measurement: P as ``ekf_rts`` starts (4 R on the measured states), fuel from ``fuel_kg``
        (default the full tank, variance ``(0.05 kg)²`` then), battery energy from ``batt_energy_j`` (exact)."""
        r = self.r_var()
        full = self.params.fuel.tank_l * self.params.fuel.density_kg_l
        fuel_ok = fuel_kg is not None and math.isfinite(fuel_kg)
        meas = np.r_[_vec(pos_m, 2), _vec(vel_m_s, 2)]
        self.x = np.r_[np.where(np.isfinite(meas), meas, 0.0), fuel_kg if fuel_ok else full, float(batt_energy_j)]
        fv = (4.0 * r[4] if fuel_ok else 0.05 ** 2) if fuel_var_kg2 is None else fuel_var_kg2
        meas = np.r_[_vec(pos_m, 2), _vec(vel_m_s, 2)]
        pv = [4.0 * r[i] if math.isfinite(meas[i]) else 1e4 for i in range(4)]
        self.P = np.diag(np.array(pv + [fv, 0.0]))
        self.u_prev = None
        self._gated_run = {g: 0 for g, _ in GROUPS}

    def set_dry_mass(self, dry_mass_kg: float) -> None:
        """Everything but fuel changed (a payload released): the model's m = m_dry + m_f follows."""
        self.model = dataclasses.replace(self.model, dry_mass_kg=float(dry_mass_kg))

    def r_var(self) -> np.ndarray:
        return self.fixed_r if self.fixed_r is not None else self.noise.var()

    @property
    def sigma_a(self) -> float:
        """σ of the unmodelled horizontal acceleration now, m/s²: the floor plus what the innovations asked for."""
        return math.sqrt(self.sigma_a0 ** 2 + self._q_match["vel"] / (self.dt * self.dt))

    @property
    def sigma_mdot(self) -> float:
        """σ of the fuel row's error now, kg/s: the floor plus what the fuel innovations asked for."""
        return math.sqrt(self.sigma_mdot0 ** 2 + self._q_match["fuel"] / (self.dt * self.dt))

    def q_var(self, dt: float, r=None) -> np.ndarray:
        """Process noise variances per step of ``dt``."""
        r = self.r_var() if r is None else r
        sa = self.sigma_a
        return np.array([r[0] * 1e-4 + (0.5 * sa * dt * dt) ** 2, r[1] * 1e-4 + (0.5 * sa * dt * dt) ** 2,
                         (sa * dt) ** 2, (sa * dt) ** 2, (self.sigma_mdot * dt) ** 2, (self.sigma_pb * dt) ** 2])

    # ----------------------------------------------------------------------------------------------- step
    def step(self, pos_m, vel_m_s, force_n, batt_power_w: float, fuel_kg: float | None = None,
             dt_s: float | None = None) -> Estimate:
        """One period: predict over ``dt_s`` (default the nominal period) with the inputs of the previous and this
        step, then update with what was measured. ``pos_m``, ``vel_m_s``: NED north/east (None or NaN = missing);
        ``force_n``: horizontal force (N, NED) now, e.g. :func:`force_from_attitude`; ``batt_power_w`` > 0 discharge;
        ``fuel_kg``: measured fuel mass on board (None = not measured this step)."""
        t0 = time.perf_counter()
        pos = _vec(pos_m, 2)
        vel = _vec(vel_m_s, 2)
        u = np.array([*_vec(force_n, 2), float(batt_power_w) if batt_power_w is not None else math.nan])
        fuel = math.nan if fuel_kg is None else float(fuel_kg)
        if not np.all(np.isfinite(u)):
            self.bad_inputs += 1
            held = self.u_prev if self.u_prev is not None else np.zeros(3)
            u = np.where(np.isfinite(u), u, held)
        if self.x is None:
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
                # nothing to start from yet: an estimate made of the measurement, flagged missing
                self.missing += 1
                self.steps += 1
                self.step_s.append(time.perf_counter() - t0)
                return Estimate(np.r_[pos, vel, fuel, 0.0], np.diag(np.full(6, np.inf)), (), ())
            self.reset(pos, vel, fuel if math.isfinite(fuel) else None)
            self.u_prev = u
            self._learn_noise(pos, vel, fuel, ("pos", "vel", "fuel"))
            self.steps += 1
            self.step_s.append(time.perf_counter() - t0)
            return Estimate(self.x.copy(), self.P.copy(), ("pos", "vel") + (("fuel",) if math.isfinite(fuel)
                                                                             else ()), ())
        dt = self.dt if dt_s is None or not (math.isfinite(dt_s) and dt_s > 0) else float(dt_s)
        self._r = self.r_var()
        self._predict(u, dt)
        used, gated = self._update(pos, vel, fuel)
        self._learn_noise(pos, vel, fuel, used)
        self.u_prev = u
        self.steps += 1
        if not used:
            self.predict_only += 1
        self.step_s.append(time.perf_counter() - t0)
        return Estimate(self.x.copy(), self.P.copy(), used, gated)

    def _predict(self, u: np.ndarray, dt: float) -> None:
        # the prediction of infra.ekf (Heun over one sample, inputs at both ends)
        p, s = self.model, self.x
        u0 = self.u_prev if self.u_prev is not None else u
        if self.power_is_period_mean:
            u0 = np.array([u0[0], u0[1], u[2]])        # P_b is the mean over the interval that just ended
        self.x, d_f = heun_predict(hybrid.f, hybrid.jacobians, s, u0, u, p, dt)
        F = np.eye(6) + d_f
        self.P = F @ self.P @ F.T + np.diag(self.q_var(dt, self._r))

    def _update(self, pos, vel, fuel):
        z_all = np.array([pos[0], pos[1], vel[0], vel[1], fuel])
        r = self._r
        rows: list[int] = []
        used, gated = [], []
        for name, ii in GROUPS:
            zi = z_all[ii[0]:ii[-1] + 1]
            if not np.all(np.isfinite(zi)):
                if name != "fuel" or np.any(np.isfinite(zi)):
                    self.missing += 1          # (no fuel measurement at all this step is not an error)
                continue
            if name in self._q_match and self.match_accel_noise:
                self._match(name, zi - self.x[ii[0]:ii[-1] + 1], r, ii)
            if self.gate is not None:
                d2 = _mahalanobis2(zi - self.x[ii[0]:ii[-1] + 1], self.P, r, ii)
                if not d2 <= CHI2_999[len(ii) - 1]:
                    self._gated_run[name] += 1
                    if self._gated_run[name] < self.max_gated:
                        self.outliers += 1
                        self.outliers_by_group[name] += 1
                        gated.append(name)
                        continue
                    # the measurement has stayed away: believe it (re-initialise this group's covariance)
                    self.gate_resets += 1
                    for i in ii:
                        y_i = z_all[i] - self.x[i]
                        self.P[i, :] = 0.0
                        self.P[:, i] = 0.0
                        self.P[i, i] = 4.0 * r[i] + y_i * y_i
                self._gated_run[name] = 0
            rows += ii
            used.append(name)
        if rows:
            H = np.zeros((len(rows), 6))
            H[np.arange(len(rows)), rows] = 1.0
            self.x, self.P = self._kf_update(self.x, self.P, z_all[rows], np.diag(r[rows]), H)
        return tuple(used), tuple(gated)

    def _match(self, name: str, nu, r, ii) -> None:
        """Covariance matching on a group's innovations (velocity or fuel, gated or not): the added process variance
        moves by ``dt / r_window_s`` of the excess of ν² (at most the 1-dof 99.9 % gate's multiple of its variance)
        over its predicted variance P⁻ + R (mean over the group's rows), never below zero; it settles where the
        innovations are as large as the filter says."""
        excess = 0.0
        for j, i in enumerate(ii):
            s_ii = self.P[i, i] + r[i]
            # one gross outlier counts no more than the gate's edge (a glitch must not open the filter for long)
            excess += (min(float(nu[j]) ** 2, CHI2_999[0] * s_ii) - s_ii) / len(ii)
        self._q_match[name] = max(0.0, self._q_match[name] + self._match_rate * excess)

    def _learn_noise(self, pos, vel, fuel, used) -> None:
        if self.fixed_r is not None:
            return
        z = (pos[0], pos[1], vel[0], vel[1], fuel)
        r = self._r
        for i in range(5):
            # every finite sample, gated or not (clipped inside): a noise that grew must not lock the gate shut
            if math.isfinite(z[i]):
                self.noise.add(i, float(z[i]), float(r[i]))
            else:
                self.noise.forget(i)

    # --------------------------------------------------------------------------------------------- report
    def step_ms_percentile(self, q: float = 99.0) -> float:
        return float(np.percentile(self.step_s, q) * 1e3) if self.step_s else math.nan

    def counters(self) -> dict:
        return dict(estimator_outliers=self.outliers, estimator_outliers_by_group=dict(self.outliers_by_group),
                    estimator_missing=self.missing, estimator_predict_only=self.predict_only,
                    estimator_gate_resets=self.gate_resets, estimator_bad_inputs=self.bad_inputs,
                    estimator_steps=self.steps, estimator_step_ms_p50=self.step_ms_percentile(50.0),
                    estimator_step_ms_p99=self.step_ms_percentile(99.0))


def _mahalanobis2(y, P, r, ii) -> float:
    """yᵀ S⁻¹ y with S = P[ii, ii] + diag(r[ii]), for a group of 1 or 2 (closed form: no LAPACK call per step)."""
    if len(ii) == 1:
        s = P[ii[0], ii[0]] + r[ii[0]]
        return float(y[0] * y[0] / s) if s > 0 else math.inf
    i, j = ii
    a, b, d = P[i, i] + r[i], P[i, j], P[j, j] + r[j]
    det = a * d - b * b
    if not det > 0:
        return math.inf
    return float((d * y[0] * y[0] - 2.0 * b * y[0] * y[1] + a * y[1] * y[1]) / det)


def _vec(v, n: int) -> np.ndarray:
    if v is None:
        return np.full(n, math.nan)
    a = np.asarray(v, float).ravel()
    if a.size < n:
        return np.full(n, math.nan)
    return a[:n].astype(float)
