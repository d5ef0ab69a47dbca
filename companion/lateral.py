"""Horizontal (north/east) tracking laws for the benchmark harness, and the level-flight fuel-per-km table.

The harness calls a :class:`LateralLaw` once per control period in place of the baseline autopilot's horizontal
output; the vertical axis stays with the autopilot.

Composite LQR per axis (CONTROL_AND_MODEL §2.1, §2.5)
-----------------------------------------------------
Per NED axis, with the reference (p_r, v_r) from :func:`sitl.model.missions.reference`, the slow state is the
position error x1 = p − p_r and the fast state the velocity error x2 = v − v_r. The drag D(v_a) of
:func:`sitl.model.airframe.drag_axis_n` (air-relative v_a = v − w) is linearised about the reference airspeed,
D(v_a) ≈ D(v_r − w) + b (v − v_r), b = :func:`~sitl.model.airframe.drag_axis_derivative` there (floored at the
secant D/v where the model's drag falls with speed, :func:`design_drag_slope`), so that with the commanded force
F = F_ff + u::

    ẋ1 = x2
    m ẋ2 = −b x2 + u + [F_ff − D(v_r − w)] − m a_r          (the bracket and a_r are the disturbance)

In the singularly perturbed form (time in units of T_slow): ẋ1 = T_slow x2, ε ẋ2 = −x2 + u/b with
ε = (m/b)/T_slow (:func:`companion.design.epsilon_from_drag`). The slow model (velocity at its quasi-steady
value u/b) is ε-free, so T_slow is taken from it: the time constant of the slow closed loop. The mass is the plant
state's (fuel burn, payload drop); b and m are quantised so the design is redone only when they move.

Cost per axis, in units of (position error / position_scale_m)² per second::

    (x1/σ_p)² + (x2/σ_v)² + (u/(m σ_a))² + λ α u²/b

The last term is the economic one: on a linear-drag airframe a steady force F holds v = F/b, whose translational
fuel rate is α F v = α F²/b (CAM §2.3.6; α from :func:`sitl.model.hybrid.model_params`, kg of fuel per J of F·v),
priced at λ = ``fuel_weight_per_g`` per gram. Its linear part about cruise (2αv̄u) is left out: in steady tracking
the velocity error is zero, so it could only buy a constant position lag and no fuel.

The composite gain is designed in discrete time at the control period (companion.design.composite_lqr_discrete,
ZOH) and checked on the full sampled axis (spectral radius < 1, else ValueError).

Blind versus aware
------------------
* ``lqr-blind`` (certainty equivalent): F_ff = D(v_r(t)) with zero wind: the drag of the current reference
  velocity, which it knows; wind and the reference's future changes are not measured, so they are not compensated.
* ``lqr-aware``: F_ff = D(v_r(t) − w(t)) with the measured wind ``state.wind_ned_m_s``, plus the k-step preview
  feed-forward of :func:`companion.preview.preview_gain` (CAM §1.3) over the known disturbances: the reference's
  future motion (from missions.reference at t + i·dt) and the wind drag, the wind forecast relaxing from the
  measured value to the mission's mean wind with ``gust_memory_s`` (inf: held). The disturbance of step i enters
  the sampled error dynamics as w_i = A_d s_r,i − s_r,i+1 + B_d (F_ff + b v_r,i − D(v_r,i − w_i)), which is
  zero when the reference is steady and the model exact.

Both send ``(F_ff − G x − Σ_i G_i w_i)/m`` (the sum for the aware law only) clipped in norm to the autopilot's
horizontal acceleration limit (AutopilotParams.accel_xy_max_m_s2) and the airframe's tilt limit g·tan(max_tilt).
That is the force per unit mass: what a vehicle that turns the acceleration target into a lean angle flies (ours,
the harness's plant). ArduCopter's GUIDED acceleration target is a motion instead: the firmware integrates it into
velocity and position targets and holds the vehicle on them with its own loops, which add the drag's thrust
themselves (ArduCopter/mode_guided.cpp accel_control_run, AC_PosControl::input_accel_NE_cm). So with
``output = "motion"`` the law sends the acceleration its force gives against the model's drag at the measured
velocity, ``(F − D(v − w))/m``, clipped to the autopilot's limit: the same closed loop on the model. Sent as force
per unit mass, the cruise drag feed-forward is integrated as motion and pushes the firmware's targets ahead, held
back only by the position gain (M1 on ArduCopter's physics: 2.1 m ahead on average, 2.45 m RMS; as motion 0.78 m).
G is the composite gain; the preview gains G_i are those of the full-order sampled LQR on the same axis
(companion.preview.preview_gain, period cost sampled exactly but without its small state-input cross term), so
the feed-forward is the optimal one for the optimal feedback, applied next to the composite feedback.

The per-axis drag uses the airframe's body-axis coefficients rotated by the state's yaw (the diagonal of the
rotated drag Jacobian); at yaw 0 (the harness default) north is body x and east body y exactly.

Pure computation; no I/O except :func:`plot_fuel_per_km`, which writes the one file it is asked for.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.optimize

from companion.design import (CompositeDesign, composite_lqr, composite_lqr_discrete, epsilon_from_drag,
                              sampled_lqr_weights, zoh)
from companion.preview import PreviewGain, preview_gain
from infra.files import replacing
from sitl.autopilot import AutopilotParams
from sitl.model.airframe import drag_axis_derivative, drag_axis_n, drag_axis_n_array
from sitl.model.constants import GRAVITY_M_S2
from sitl.model.hybrid import model_params
from sitl.model.missions import Mission, reference
from sitl.model.params import AirframeParams, HybridParams
from sitl.model.powertrain import fuel_rate_l_h, steady_fuel_power_w
from sitl.model.rotor import level_flight_electrical_power_w

__all__ = ["LateralLaw", "LateralWeights", "AxisDesign", "LateralDesign", "CompositeLqrLateral", "LAW_NAMES",
           "make_lateral_law", "design_axis", "design_drag_slope", "fuel_per_km_table", "min_power_speed_m_s",
           "min_fuel_per_km_speed_m_s", "max_level_speed_m_s", "plot_fuel_per_km"]


@runtime_checkable
class LateralLaw(Protocol):
    """What the harness calls every control period instead of the autopilot's horizontal output."""

    name: str

    def reset(self, mission, params: HybridParams, dt_s: float) -> None: ...

    def accel_xy(self, state, t_s: float) -> np.ndarray: ...


@dataclass(frozen=True)
class LateralWeights:
    """Bryson-style scales of the tracking cost and the fuel price (module docstring)."""

    position_scale_m: float = 2.0       # σ_p: a position error of this size costs 1 per second
    velocity_scale_m_s: float = 1.0     # σ_v
    accel_scale_m_s2: float = 2.0       # σ_a: force scale m·σ_a
    fuel_weight_per_g: float = 2.0      # λ: a gram of translational fuel costs this much


# ------------------------------------------------------------------------------------------------------ design
@dataclass(frozen=True)
class AxisDesign:
    """One axis's composite design and the numbers it was made from (time in seconds, force in N)."""

    mass_kg: float
    b_n_s_m: float
    t_slow_s: float                 # slow closed-loop time constant (position)
    epsilon: float                  # (m/b)/T_slow
    fast_time_constant_s: float     # closed-loop velocity time constant −dt/ln|z_fast|
    epsilon_closed_loop: float      # fast_time_constant_s / t_slow_s
    dt_s: float
    q_pos: float                    # 1/(m² s)
    q_vel: float                    # 1/((m/s)² s)
    r_force: float                  # 1/(N² s), economic part included
    r_fuel: float                   # the economic part λα/b of r_force
    composite: CompositeDesign      # discrete, in slow time units; its gain acts on [x1 m, x2 m/s] → N
    ad: np.ndarray                  # sampled axis, seconds: s_{k+1} = ad s_k + bd F_k  (s = [p, v])
    bd: np.ndarray
    preview: PreviewGain | None     # aware law only

    @property
    def gain(self) -> np.ndarray:
        """(1, 2) composite gain, N per [m, m/s]."""
        return self.composite.gain

    @property
    def spectral_radius(self) -> float:
        return self.composite.spectral_radius


@dataclass(frozen=True)
class LateralDesign:
    north: AxisDesign
    east: AxisDesign

    @property
    def spectral_radius(self) -> float:
        """Largest closed-loop spectral radius of the two sampled axes (< 1: stable)."""
        return max(self.north.spectral_radius, self.east.spectral_radius)

    @property
    def epsilon(self) -> tuple[float, float]:
        return (self.north.epsilon, self.east.epsilon)


def design_axis(mass_kg: float, b_n_s_m: float, dt_s: float, weights: LateralWeights, alpha_kg_j: float,
                horizon_k: int = 0) -> AxisDesign:
    """Composite discrete LQR of one lateral axis (module docstring); a preview gain if ``horizon_k > 0``."""
    if not (mass_kg > 0.0 and b_n_s_m > 0.0 and dt_s > 0.0):
        raise ValueError(f"design_axis needs m, b, dt > 0 (m={mass_kg!r}, b={b_n_s_m!r}, dt={dt_s!r})")
    m, b = float(mass_kg), float(b_n_s_m)
    q_p = 1.0 / weights.position_scale_m ** 2
    q_v = 1.0 / weights.velocity_scale_m_s ** 2
    r_fuel = weights.fuel_weight_per_g * 1e3 * alpha_kg_j / b
    r = 1.0 / (m * weights.accel_scale_m_s2) ** 2 + r_fuel
    C1 = np.array([[math.sqrt(q_p)], [0.0]])
    C2 = np.array([[0.0], [math.sqrt(q_v)]])
    R = np.array([[r]])
    # The slow closed loop is ε-free (ẋ1 = u/b at ε = 0): its time constant is T_slow. Read it off a continuous
    # design in seconds (there the ε slot holds the dimensional m/b; the slow poles do not depend on it).
    seconds = composite_lqr(np.zeros((1, 1)), np.ones((1, 1)), np.zeros((1, 1)), np.array([[-1.0]]),
                            np.zeros((1, 1)), np.array([[1.0 / b]]), C1, C2, R, m / b)
    t_slow = -1.0 / float(np.max(seconds.slow_poles.real))
    eps = epsilon_from_drag(m, b, t_slow)
    # standard form in units of T_slow: dx1/dτ = T_slow x2, ε dx2/dτ = −x2 + u/b
    comp = composite_lqr_discrete(np.zeros((1, 1)), np.array([[t_slow]]), np.zeros((1, 1)), np.array([[-1.0]]),
                                  np.zeros((1, 1)), np.array([[1.0 / b]]), C1, C2, R, eps, dt_s / t_slow)
    z_fast = abs(complex(comp.fast_poles[0]))
    tau_fast = -dt_s / math.log(z_fast) if 0.0 < z_fast < 1.0 else 0.0
    a_c = np.array([[0.0, 1.0], [0.0, -b / m]])
    b_c = np.array([[0.0], [1.0 / m]])
    ad, bd = zoh(a_c, b_c, dt_s)
    preview = None
    if horizon_k > 0:
        _, _, qd, rd, _ = sampled_lqr_weights(a_c, b_c, np.diag([q_p, q_v]), R, None, dt_s)
        preview = preview_gain(ad, bd, qd, rd, int(horizon_k))
    return AxisDesign(mass_kg=m, b_n_s_m=b, t_slow_s=t_slow, epsilon=eps, fast_time_constant_s=tau_fast,
                      epsilon_closed_loop=tau_fast / t_slow, dt_s=float(dt_s), q_pos=q_p, q_vel=q_v, r_force=r,
                      r_fuel=r_fuel, composite=comp, ad=ad, bd=bd, preview=preview)


# -------------------------------------------------------------------------------------------------------- drag
def design_drag_slope(v_air_m_s: float, b_lin_n_s_m: float, cda_m2: float, rho_kg_m3: float, v_lo_m_s: float,
                      v_hi_m_s: float) -> float:
    """Drag slope the lateral design linearises with, N·s/m: the local dD/dv of sitl.model.airframe, floored at the
    secant D(v)/v (the linear b at v = 0).

    The floor matters on the default x axis: the linear fit (b = 1.9) lies above the quadratic law (C_D·A = 0.25)
    below 12.4 m/s, so the 6-8 m/s blend makes drag *fall* with speed (dD/dv ≈ −2.3 N·s/m at 7 m/s). A negative
    slope would make A22 unstable (no fast subsystem); the secant is positive wherever drag opposes the airspeed."""
    slope = drag_axis_derivative(v_air_m_s, b_lin_n_s_m, cda_m2, rho_kg_m3, v_lo_m_s, v_hi_m_s)
    if abs(v_air_m_s) < 1e-9:
        return max(slope, b_lin_n_s_m)
    secant = drag_axis_n(v_air_m_s, b_lin_n_s_m, cda_m2, rho_kg_m3, v_lo_m_s, v_hi_m_s) / v_air_m_s
    return slope if slope > secant else secant


def _drag_ned(v_air_ne, yaw_rad: float, a: AirframeParams) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal drag (N, NED) at an air-relative velocity and its per-axis design slopes (diagonal of the rotated
    Jacobian, each body-axis slope from :func:`design_drag_slope`), with the body-axis drag of sitl.model.airframe in
    the heading frame (as the plant applies it)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    vn, ve = float(v_air_ne[0]), float(v_air_ne[1])
    vf, vr = c * vn + s * ve, -s * vn + c * ve
    args_x = (a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
    args_y = (a.drag_b_y_n_s_m, a.drag_cda_y_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
    df, dr = drag_axis_n(vf, *args_x), drag_axis_n(vr, *args_y)
    kf, kr = design_drag_slope(vf, *args_x), design_drag_slope(vr, *args_y)
    force = np.array([c * df - s * dr, s * df + c * dr])
    slope = np.array([c * c * kf + s * s * kr, s * s * kf + c * c * kr])
    return force, slope


# ------------------------------------------------------------------------------------------------------- laws
class CompositeLqrLateral:
    """Composite slow/fast LQR lateral law, blind (``aware=False``) or with disturbance preview (``aware=True``).

    Attributes after the first :meth:`accel_xy`: ``design`` (the :class:`LateralDesign` in use), ``epsilon``
    ((north, east) ε = (m/b)/T_slow of that design), ``last_feedforward_n`` (the preview part of the force, N) and
    ``last_air_velocity_m_s`` (the reference airspeed the drag was linearised at: v_r − w, w = 0 for the blind
    law)."""

    #: relative step of the b and mass grids on which designs are cached
    B_STEP = 0.03
    MASS_STEP_KG = 0.1

    def __init__(self, aware: bool, horizon_s: float = 12.0, weights: LateralWeights | None = None,
                 gust_memory_s: float = math.inf, autopilot_params: AutopilotParams | None = None):
        if horizon_s < 0.0:
            raise ValueError(f"horizon_s must be >= 0, not {horizon_s!r}")
        if not gust_memory_s > 0.0:
            raise ValueError(f"gust_memory_s must be > 0 (inf: hold the measured wind), not {gust_memory_s!r}")
        self.aware = bool(aware)
        self.name = "lqr-aware" if self.aware else "lqr-blind"
        self.horizon_s = float(horizon_s)
        self.weights = weights or LateralWeights()
        self.gust_memory_s = float(gust_memory_s)
        self.autopilot_params = autopilot_params or AutopilotParams()
        self.mission: Mission | None = None
        self.params: HybridParams | None = None
        self.dt_s = 0.1
        self.design: LateralDesign | None = None
        self.last_feedforward_n = np.zeros(2)
        self.last_air_velocity_m_s = np.zeros(2)
        self._cache: dict = {}
        self._ref_cache: dict = {}
        self._alpha = 0.0
        self._a_max = 0.0
        self._k = 0
        #: "thrust" (default): the commanded force per unit mass, as a vehicle that turns acceleration into lean
        #: angles flies it (our vehicle, the harness); "motion": the acceleration that force gives against the
        #: model's drag at the present velocity, (F − D(v − w))/m, for a vehicle that integrates acceleration
        #: targets into a trajectory it holds with its own loops (ArduCopter's GUIDED; module docstring)
        self.output = "thrust"

    @property
    def epsilon(self) -> tuple[float, float] | None:
        return None if self.design is None else self.design.epsilon

    def reset(self, mission, params: HybridParams, dt_s: float) -> None:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, not {dt_s!r}")
        self.mission, self.params, self.dt_s = mission, params, float(dt_s)
        self._alpha = model_params(params).alpha_kg_j
        a = params.airframe
        self._a_max = min(self.autopilot_params.accel_xy_max_m_s2, GRAVITY_M_S2 * math.tan(a.max_tilt_rad))
        self._k = int(round(self.horizon_s / self.dt_s)) if self.aware else 0
        self._cache = {}
        self._ref_cache = {}
        # the reference on the control grid over the mission plus one horizon, for the preview
        n_grid = int(math.ceil((mission.duration_s + self.horizon_s) / self.dt_s)) + 2 if self._k > 0 else 0
        self._grid_p = np.empty((n_grid, 2))
        self._grid_v = np.empty((n_grid, 2))
        for i in range(n_grid):
            p, v = reference(mission, i * self.dt_s)
            self._grid_p[i], self._grid_v[i] = p[:2], v[:2]
        self.design = None
        self.last_feedforward_n = np.zeros(2)

    # -------------------------------------------------------------------------------------------- internals
    def _axis(self, mass_kg: float, b_n_s_m: float) -> AxisDesign:
        km = int(round(mass_kg / self.MASS_STEP_KG))
        kb = int(round(math.log(max(b_n_s_m, 1e-6)) / self.B_STEP))
        key = (km, kb)
        d = self._cache.get(key)
        if d is None:
            d = design_axis(km * self.MASS_STEP_KG, math.exp(kb * self.B_STEP), self.dt_s, self.weights,
                            self._alpha, self._k)
            self._cache[key] = d
        return d

    def _reference(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal reference at t_s, memoised on the control grid: the harness asks for t, t + dt, ... every
        step, so each step needs one new sample (missions.reference hashes the whole waypoint tuple per call)."""
        key = int(round(t_s / self.dt_s * 1000.0))
        hit = self._ref_cache.get(key)
        if hit is None:
            p, v = reference(self.mission, t_s)
            hit = (p[:2].copy(), v[:2].copy())
            if len(self._ref_cache) > 4 * (self._k + 2):
                low = key - 2000 * (self._k + 2)
                self._ref_cache = {q: r for q, r in self._ref_cache.items() if q >= low}
            self._ref_cache[key] = hit
        return hit

    def _wind_forecast(self, w_now: np.ndarray, n: int) -> np.ndarray:
        mean = np.asarray(self.mission.wind.mean_ned_m_s[:2], float)
        if math.isinf(self.gust_memory_s):
            return np.broadcast_to(w_now, (n, 2))
        decay = np.exp(-np.arange(n) * self.dt_s / self.gust_memory_s)[:, None]
        return mean + (w_now - mean) * decay

    def accel_xy(self, state, t_s: float) -> np.ndarray:
        if self.mission is None:
            raise RuntimeError("call reset(mission, params, dt_s) before accel_xy")
        a = self.params.airframe
        m = float(state.mass_kg)
        yaw = float(state.yaw_rad)
        p_r, v_r = self._reference(t_s)
        w_now = np.asarray(state.wind_ned_m_s, float)[:2] if self.aware else np.zeros(2)
        self.last_air_velocity_m_s = v_r - w_now
        f_ff, b = _drag_ned(self.last_air_velocity_m_s, yaw, a)
        axes = (self._axis(m, b[0]), self._axis(m, b[1]))
        self.design = LateralDesign(*axes)
        x = np.stack([np.asarray(state.pos_ned_m, float)[:2] - p_r, np.asarray(state.vel_ned_m_s, float)[:2] - v_r],
                     axis=1)                                             # (axis, [x1, x2])
        force = np.array([f_ff[j] - float(axes[j].gain[0] @ x[j]) for j in range(2)])
        ff = np.zeros(2)
        if self._k > 0:
            ff = self._preview_force(t_s, p_r, v_r, w_now, f_ff, yaw, axes, a)
            force = force + ff
        self.last_feedforward_n = ff
        if self.output == "motion":
            d_now, _ = _drag_ned(np.asarray(state.vel_ned_m_s, float)[:2] - w_now, yaw, a)
            acc = (force - d_now) / m
            a_max = self.autopilot_params.accel_xy_max_m_s2
        else:
            acc = force / m
            a_max = self._a_max
        n = float(np.hypot(acc[0], acc[1]))
        if n > a_max:
            acc = acc * (a_max / n)
        return acc

    def _preview_force(self, t_s, p_r0, v_r0, w_now, f_ff, yaw, axes, a) -> np.ndarray:
        k, dt = self._k, self.dt_s
        sref = np.empty((k + 1, 2, 2))                                   # (step, axis, [p, v])
        i0 = t_s / dt
        j0 = int(round(i0))
        if abs(i0 - j0) < 1e-6 and j0 + k < self._grid_p.shape[0]:   # on the control grid: slice the table
            sref[:, :, 0] = self._grid_p[j0:j0 + k + 1]
            sref[:, :, 1] = self._grid_v[j0:j0 + k + 1]
        else:
            sref[0, :, 0], sref[0, :, 1] = p_r0, v_r0
            for i in range(1, k + 1):
                p, v = self._reference(t_s + i * dt)
                sref[i, :, 0], sref[i, :, 1] = p, v
        winds = self._wind_forecast(w_now, k)
        # drag along the horizon, the whole horizon at once (k is 690 steps at 50 Hz)
        c, s = math.cos(yaw), math.sin(yaw)
        args_x = (a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
        args_y = (a.drag_b_y_n_s_m, a.drag_cda_y_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
        van = sref[:k, 0, 1] - winds[:, 0]
        vae = sref[:k, 1, 1] - winds[:, 1]
        df = drag_axis_n_array(c * van + s * vae, *args_x)
        dr = drag_axis_n_array(-s * van + c * vae, *args_y)
        drag = np.stack([c * df - s * dr, s * df + c * dr], axis=1)
        ff = np.zeros(2)
        for j in range(2):
            d = axes[j]
            # drag residual of the linearised model along the horizon: b v_r − D(v_r − w)
            resid = d.b_n_s_m * sref[:-1, j, 1] - drag[:, j]
            w_seq = (sref[:-1, j, :] @ d.ad.T - sref[1:, j, :]
                     + (f_ff[j] + resid)[:, None] * d.bd[:, 0][None, :])   # (k, 2), row i enters x_{i+1}
            ff[j] = -float(np.einsum("imn,in->m", d.preview.G, w_seq)[0])
        return ff


LAW_NAMES = ("lqr-blind", "lqr-aware")


def make_lateral_law(name: str) -> LateralLaw:
    """A fresh law by name: "lqr-blind" or "lqr-aware" (ValueError otherwise, listing the known names)."""
    if name == "lqr-blind":
        return CompositeLqrLateral(aware=False)
    if name == "lqr-aware":
        return CompositeLqrLateral(aware=True)
    raise ValueError(f"unknown lateral law {name!r} (known: {', '.join(LAW_NAMES)})")


# ---------------------------------------------------------------------------------------------- fuel per km
def _full_mass_kg(params: HybridParams) -> float:
    # AirframeParams.take_off_mass_kg is dry + payload (fuel excluded); the vehicle takes off with a full tank
    return params.airframe.take_off_mass_kg + params.fuel.tank_l * params.fuel.density_kg_l


def max_level_speed_m_s(params: HybridParams, mass_kg: float | None = None) -> float:
    """Fastest steady level airspeed along body x inside the tilt limit (drag = W tan(max_tilt)), m/s."""
    a = params.airframe
    m = _full_mass_kg(params) if mass_kg is None else float(mass_kg)
    limit = m * GRAVITY_M_S2 * math.tan(a.max_tilt_rad)

    def excess(v):
        return drag_axis_n(v, a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s,
                           a.drag_blend_hi_m_s) - limit

    hi = 10.0
    while excess(hi) < 0.0:
        hi *= 2.0
    return float(scipy.optimize.brentq(excess, 0.0, hi, xtol=1e-9))


def fuel_per_km_table(params: HybridParams, speeds_m_s, mass_kg: float | None = None) -> list[dict]:
    """Steady level flight at each airspeed (body x, calm), generator supplying all of it.

    Row keys: ``speed_m_s``, ``electrical_power_w`` (sitl.model.rotor.level_flight_electrical_power_w, at the full-
    tank take-off mass unless given), ``fuel_power_w`` (steady_fuel_power_w), ``fuel_rate_g_s`` (fuel power / LHV),
    ``fuel_rate_l_h``, ``fuel_per_km_g`` (inf at 0 m/s), ``within_generator_rating`` and ``within_tilt_limit``."""
    a, fp = params.airframe, params.fuel
    m = _full_mass_kg(params) if mass_kg is None else float(mass_kg)
    v_max = max_level_speed_m_s(params, m)
    rows = []
    for v in speeds_m_s:
        v = float(v)
        if v < 0.0:
            raise ValueError(f"airspeed must be >= 0, not {v}")
        p_el = level_flight_electrical_power_w(m, v, a)
        p_fuel = steady_fuel_power_w(p_el, params)
        rate_g_s = p_fuel / fp.lhv_j_kg * 1e3
        rows.append({"speed_m_s": v, "mass_kg": m, "electrical_power_w": p_el, "fuel_power_w": p_fuel,
                     "fuel_rate_g_s": rate_g_s, "fuel_rate_l_h": fuel_rate_l_h(p_fuel, fp),
                     "fuel_per_km_g": rate_g_s / (v / 1e3) if v > 0.0 else math.inf,
                     "within_generator_rating": p_el <= params.generator.rated_power_w,
                     "within_tilt_limit": v <= v_max})
    return rows


def _argmin_speed(fun, lo: float, hi: float) -> float:
    grid = np.linspace(lo, hi, 401)
    vals = np.array([fun(v) for v in grid])
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = scipy.optimize.minimize_scalar(fun, bounds=(a, b), method="bounded", options={"xatol": 1e-6})
    return float(res.x)


def min_power_speed_m_s(params: HybridParams, mass_kg: float | None = None) -> float:
    """Airspeed of least level-flight electrical power (maximum endurance), m/s, searched up to the tilt limit."""
    m = _full_mass_kg(params) if mass_kg is None else float(mass_kg)
    return _argmin_speed(lambda v: level_flight_electrical_power_w(m, float(v), params.airframe), 0.0,
                         max_level_speed_m_s(params, m))


def min_fuel_per_km_speed_m_s(params: HybridParams, mass_kg: float | None = None) -> float:
    """Airspeed of least fuel per distance (maximum range, calm air, generator only), m/s."""
    m = _full_mass_kg(params) if mass_kg is None else float(mass_kg)

    def per_m(v):
        v = float(v)
        return steady_fuel_power_w(level_flight_electrical_power_w(m, v, params.airframe), params) / v

    return _argmin_speed(per_m, 0.5, max_level_speed_m_s(params, m))


def plot_fuel_per_km(rows: list[dict], path) -> None:
    """Electrical power and fuel per km against airspeed (matplotlib Agg), written atomically to ``path``."""
    from matplotlib.figure import Figure          # no pyplot: renders with Agg, leaves the global backend alone

    path = os.fspath(path)
    v = np.array([r["speed_m_s"] for r in rows])
    p = np.array([r["electrical_power_w"] for r in rows])
    g = np.array([r["fuel_per_km_g"] for r in rows])
    fig = Figure(figsize=(7.0, 6.0))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(v, p, "o-")
    ax1.set_ylabel("electrical power, W")
    ax1.grid(True)
    ok = np.isfinite(g)
    ax2.plot(v[ok], g[ok], "o-", color="tab:red")
    ax2.set_ylabel("fuel per km, g/km")
    ax2.set_xlabel("airspeed, m/s")
    ax2.grid(True)
    fig.suptitle("Level flight, generator only")
    suffix = os.path.splitext(path)[1] or ".png"
    with replacing(path, suffix) as tmp:
        fig.savefig(tmp, format=suffix.lstrip(".") or "png")
