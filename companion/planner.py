"""Fuel-optimal speed planning along a mission's fixed path, the genset schedule that goes with it, and a bound.

Pure functions (numpy/scipy, no I/O): :mod:`companion.cli` reads and writes the files (``companion plan``).

**What is planned.** The path is the user's: its waypoints, holds and payload drop stay. What is planned is how it
is flown: one ground speed per leg (what a DO_CHANGE_SPEED before each waypoint, or the time-parameterised
reference of :mod:`sitl.model.missions`, expresses), and on the speed profile that results the generator and
battery schedule (generator power, battery power, SOC; on a variable-speed genset the engine speed and torque its
governor schedule gives for that power).

**The model (one model, nothing re-derived).** A leg flown at ground speed v along its unit direction u in a mean
wind w has the air velocity v u − w; its electrical load is :func:`sitl.model.rotor.load_power_w` at the mass then
(full tank at take-off, the fuel burnt so far, the payload gone after the drop), in the heading frame (the plant
turns its drag with the nose, which faces the leg: :mod:`companion.evaluate`'s yaw rule), with the mean centripetal
acceleration of the leg's end turns. Fuel power is :func:`sitl.model.powertrain.steady_fuel_power_w` of that load
(generator follows the load: the battery idles in the speed plan). A change of speed at a waypoint costs (or, when
slowing, returns) the kinetic energy ½m(v₂² − v₁²) through the motors (η_motor+ESC): the rotor model's thrust-work
term T⃗·v⃗ (CAM §3.2) above the shaft floor. It is bought at the dearer of the two pieces' marginal fuel prices F' and
sold back at the cheaper one: the load while speeding up lies above both pieces' steady loads and while slowing
below both, so on a convex map that is the side the true price lies on. Priced at one piece's own F' (as before),
a speed cycle over pieces of different load stored energy between them for free, a lossless battery the leg model
does not have: on a variable-speed genset (its map is more curved) M4's plan after the drop alternated 14.3 / 14.6
/ 13.2 m/s piece by piece, ±500 W of load, and its predicted fuel was 3 % above the smooth plan's. In turbulence
the load is the mean over six Dryden gust points (:func:`gust_points_ned`).

**The prediction** (:func:`predict_profile`) takes the same load on the motion the vehicle makes: ArduCopter's
cascade flying the planned reference on the plant's translational dynamics (:func:`tracked_motion`), whose lag,
catch-up and overshoot the reference's own motion misses (M3's calm flight drew 1.9 % more than that). Above the
generator's rating the battery gives the rest (:func:`_fuel_table`). One flight in turbulence is a random draw
about the prediction; :func:`turbulence_fuel_sd_kg` estimates its spread (M2: 1.3-1.6 %), and
:func:`gust_replay_load` replays the in-process plant's own draw for the mission's wind seed (plan.json
``fuel_seed_corrected_l``: M2's five seeds flown within -0.64 to -0.43 % of it). On a variable-speed genset the
expectation in turbulence adds the governor's cost of the load inside the second, from three other draws.

**Method: dynamic programming over legs × speed.** The decision is one speed per piece from a grid (0.1 m/s, plus
each piece's fastest allowed speed and the kept speeds), the stage is the leg, the state the speed the previous leg was flown at: the coupling
between legs (kinetic energy, the acceleration limit between consecutive speeds) is first order in the previous
speed, so the layered shortest path over (leg, speed) is the exact optimum on the grid, O(legs × grid²)
(Bellman; the per-leg structure is why DP and not a generic NLP: the constraint set is a chain, the cost
separable up to neighbours). The SOC does not enter the speed DP: with the engine always on and a convex fuel map,
the charge-sustaining battery's best use is smoothing (LIMITS: 0.02-0.5 %), which the genset schedule does
afterwards on the 1-s profile with the clairvoyant LP (:func:`companion.optimal.optimal_dispatch_lp`, the exact
optimum for a convex map, CAM §5.5).

Limits: ground speed within [min, max] (max WPNAV_SPEED's 20 m/s); the acceleration between consecutive legs
|v₂² − v₁²| ≤ 2 a L over the leg it happens on (a = the autopilot's WPNAV_ACCEL, 2.5 m/s²); in the turns the
centripetal v²θ/L ≤ a fraction of it; steady tilt at the airspeed plus a gust margin (k σ_u of the Dryden model
at the mission's altitude and turbulence) within a fraction of the airframe's tilt limit; climb and descent rates
of the autopilot; the leg's load at the mean airspeed within the generator rating and at the gust airspeed within
rating plus battery discharge power; SOC window and C-rates in the genset LP. A leg's nominal speed is always
allowed (the plan can always fly the mission as given). Vertical legs (more climb than run) keep their speed.

Time rule: free (minimum fuel), a price of time (fuel + μ·time, μ in litres per hour), or a deadline (the smallest
price whose plan arrives in time, by bisection: the plan's duration is monotone in μ; Lagrangian relaxation of the
duration constraint, exact up to the duality gap of the grid, which shows as a plan that arrives a little early).

**The bound.** A lower bound on the fuel of any flight over the same decisions, by a second method: a finer speed
DP (0.05 m/s) on the same leg model (its flight counted over the plan's own time window, :func:`same_window`),
then on its 1-s load profile the LP with (a) the lower envelope of the engine's fuel over every speed the genset can
run at (fixed: rated only; variable: floor..rated), as the supporting lines of its convex hull, on or below it
everywhere (:func:`companion.genset_plan.lower_envelope_pwl`), (b) a lossless battery (converter and cell
efficiency 1).
Why it bounds: at a steady speed the plant burns ``engine_fuel_power_w(T, ω)`` ≥ the envelope at the shaft power
Tω; the envelope is convex, so the 1-s means the LP plans on understate the fuel (Jensen); the lossless battery makes
every dispatch cheaper than the plant's. In a transient a decelerating engine lends the generator kinetic energy and
burns less enrichment than at steady torque, which that argument does not cover on a variable-speed genset:
:mod:`companion.genset_bound` proves a bound with the transients (a DP over time × engine speed on the Lagrangian
dual of the end SOC, plan.json ``bound.dp_*``); it lands 0.1-0.2 % below this one (the flywheel is worth ≈ 0.2 %:
the engine crosses its speed band in ≈ 0.3 s at full throttle). What it is not: a bound over load models other than this one (it is the same
load model as the planner's: the load of the cascade flying the fine DP's reference, so a bound for flights of this
cascade, with the turbulence as its expectation, which one gusty flight can land below), nor jointly over
speed and dispatch (the speeds are the fine DP's). The gap = planner's predicted fuel over the bound − 1; on a
variable-speed genset the predicted fuel is the plan flown through the plant's powertrain with the governor's
planned set points (:mod:`companion.genset_plan`), not the static map.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from companion import genset_bound as gsb
from companion import genset_plan as gsp
from companion import optimal as opt
from sitl.autopilot import Autopilot
from sitl.model import missions as ms
from sitl.model import powertrain as pt
from sitl.model.airframe import drag_axis_n
from sitl.model.constants import GRAVITY_M_S2
from sitl.model.params import HybridParams
from sitl.model.rotor import load_power_w
from sitl.model.tracking import follow_reference
from sitl.model.wind import DrydenWind, dryden_scales

__all__ = ["PlanLimits", "PlanError", "Leg", "legs_of", "SpeedPlan", "plan_speeds", "predict_profile",
           "Profile", "genset_schedule", "plan", "Plan", "planned_mission", "plan_to_dict",
           "plan_from_dict", "nominal_mission", "PLAN_FORMAT", "gust_margin_m_s", "mean_wind_from_log",
           "gust_points_ned", "waypoint_sources", "tracked_motion", "reference_speed_limit_m_s",
           "turbulence_fuel_sd_kg", "same_window", "gust_replay_load"]

PLAN_FORMAT = "hybrid-uav-plan/1"
PROFILE_DT_S = 1.0
FINE_DT_S = 0.1
TRACK_SUBSTEP_S = 0.05      # the tracked motion's integration step; at the plant's 0.01 s the predicted fuel
                            # moves 0.02 % on M1 and M3, 0.12 % on M5, and M3's profile costs 0.5 s more
REPLAY_SUBSTEP_S = 0.01     # gust_replay_load's: the plant's own (sitl.plant.Plant.internal_dt_s)
GUST_DRAWS = 3              # turbulence draws the variable-speed expectation takes the governor's gust cost over
END_HOVER_S = 10.0          # as sitl.model.missions: the flight ends 10 s after its last waypoint
L_H_PER_KG_S = 3600.0


class PlanError(ValueError):
    """The plan cannot be made (an impossible deadline, limits that forbid every speed); the message says why."""


@dataclass(frozen=True)
class PlanLimits:
    """The planner's limits (defaults: ArduCopter's waypoint navigation as :mod:`sitl.autopilot` models it)."""

    min_speed_m_s: float = 0.5
    max_speed_m_s: float = 20.0          # WPNAV_SPEED's upper end (2000 cm/s)
    accel_m_s2: float = 2.5              # WPNAV_ACCEL 250 cm/s², the autopilot's target shaping
    turn_accel_frac: float = 0.8         # centripetal ≤ this × accel_m_s2 (room for the tracking loop)
    tilt_frac: float = 0.8               # steady tilt at the gust airspeed ≤ this × the airframe's max tilt
    gust_sigma: float = 2.0              # gust margin, in σ_u of the Dryden model
    climb_m_s: float = 2.5               # WPNAV_SPEED_UP
    descent_m_s: float = 1.5             # WPNAV_SPEED_DN
    speed_step_m_s: float = 0.1          # the planner's grid
    segment_m: float = 10.0              # distance step: legs longer than this get a speed per step
    step_dv_m_s: float = 4.0             # largest step of the reference velocity (a vector) between pieces
    track_accel_frac: float = 0.8        # speed changes at ≤ this × accel_m_s2 (the cascade keeps up)
    bound_step_m_s: float = 0.05         # the bound's (finer) grid


class Leg(NamedTuple):
    """A piece of the path flown at one speed: a whole leg of the mission, or a distance step of a long one."""

    length_m: float
    horizontal_m: float
    climb_m: float              # up > 0
    unit_ned: tuple             # (3,) direction
    heading_rad: float          # the leg's horizontal direction (the nose faces it)
    hold_s: float               # hover at the piece's end (the mission leg's hold, on its last piece)
    nominal_m_s: float
    fixed: bool                 # the speed is kept (vertical legs, zero-length legs)
    turn_in_rad: float          # horizontal direction change at the mission leg's start (0 after a hold)
    turn_out_rad: float         # at its end (0 before a hold or at the end)
    leg_length_m: float         # the mission leg's length (turn radius and mean centripetal acceleration)
    end_ned: tuple              # the piece's end point
    source: int                 # the mission waypoint the piece's leg ends at
    first: bool                 # the first piece of its leg (a turn comes before it)
    last: bool                  # the last piece (a turn or hold comes after it)
    turn_len_in_m: float        # the shorter of the two legs meeting at the turn before / after (its radius scale)
    turn_len_out_m: float


def legs_of(mission: ms.Mission, segment_m: float | None = None, limits: PlanLimits | None = None) -> list[Leg]:
    """The mission's legs (leg k ends at waypoint k; leg 0 starts at the origin on the ground), each free leg longer
    than ``segment_m`` cut into equal distance steps no longer than it (the planner's speed profile along a leg).
    With ``limits``, a vertical leg's kept speed is within the climb / descent rate (the autopilot's)."""
    pts = [np.zeros(3)] + [np.array([w.north_m, w.east_m, w.down_m]) for w in mission.waypoints]
    raw = []
    for k, w in enumerate(mission.waypoints):
        d = pts[k + 1] - pts[k]
        length = float(np.linalg.norm(d))
        horiz = float(math.hypot(d[0], d[1]))
        u = d / length if length > 0 else np.zeros(3)
        raw.append((length, horiz, float(-d[2]), tuple(float(x) for x in u),
                    math.atan2(d[1], d[0]) if horiz > 1e-9 else float("nan"), float(w.hold_s), float(w.speed_m_s)))

    def turn(a, b):
        if not (math.isfinite(a) and math.isfinite(b)):
            return 0.0
        return abs((b - a + math.pi) % (2.0 * math.pi) - math.pi)
    legs = []
    for k, (length, horiz, climb, u, hdg, hold, v) in enumerate(raw):
        t_in = 0.0 if k == 0 or raw[k - 1][5] > 0.0 else turn(raw[k - 1][4], hdg)
        t_out = 0.0 if k + 1 >= len(raw) or hold > 0.0 else turn(hdg, raw[k + 1][4])
        l_in = min(length, raw[k - 1][0]) if k > 0 else length
        l_out = min(length, raw[k + 1][0]) if k + 1 < len(raw) else length
        fixed = length <= 1e-9 or abs(climb) > horiz
        if fixed and limits is not None and length > 1e-9 and abs(climb) > 1e-9:
            rate = limits.climb_m_s if climb > 0 else limits.descent_m_s
            v = min(v, rate * length / abs(climb))
        n_pieces = 1
        if segment_m is not None and not fixed and length > segment_m:
            n_pieces = int(math.ceil(length / segment_m))
        for j in range(n_pieces):
            end = pts[k] + (pts[k + 1] - pts[k]) * (j + 1) / n_pieces
            legs.append(Leg(length / n_pieces, horiz / n_pieces, climb / n_pieces, u, hdg,
                            hold if j == n_pieces - 1 else 0.0, v, fixed, t_in, t_out, length,
                            tuple(float(x) for x in end), k, j == 0, j == n_pieces - 1, l_in, l_out))
    return legs


def gust_margin_m_s(mission: ms.Mission, limits: PlanLimits) -> float:
    """k σ_u of the Dryden model at the mission's altitude and turbulence (CAM §3.6), m/s."""
    if mission.wind.w20_kt <= 0.0:
        return 0.0
    return limits.gust_sigma * dryden_scales(mission.altitude_m, mission.wind.w20_kt)[3]


# ------------------------------------------------------------------------------------------------- leg model
def _fuel_table(params: HybridParams, p_max_w: float, n: int = 601):
    """Fuel power against the bus load, W, up to ``p_max_w``: the plant's steady map (generator following the load)
    up to the generator's rating; above it the generator stays at its rating and the battery gives the rest, which
    the generator puts back later at the map's marginal price at the rating through the planning battery's round
    trip (:func:`companion.optimal.planning_battery`): F(P_r) + F'(P_r) (P − P_r) / (η_dis η_chg). The steady map
    itself runs the engine past its rating there (its slope jumps from 5.5 to 14.5 W/W at 2.5 kW), which no flight
    does: on the passive bus the battery takes a peak."""
    xs = np.linspace(0.0, p_max_w, n)
    rating = params.generator.rated_power_w
    f_r = pt.steady_fuel_power_w(rating, params)
    slope = (f_r - pt.steady_fuel_power_w(rating - 10.0, params)) / 10.0
    bat = opt.planning_battery(params, 0.8)
    fs = np.array([pt.steady_fuel_power_w(float(x), params) if x <= rating
                   else f_r + slope * (float(x) - rating) / (bat.eta_dis * bat.eta_chg) for x in xs])
    return xs, fs


def _leg_power_w(leg: Leg, v, mass_kg: float, wind, params: HybridParams, extra_air_m_s: float = 0.0):
    """The leg's electrical load at ground speed v (heading frame, mean centripetal acceleration), W, and the
    air-relative speed. ``v`` a float or an array of speeds (both results then arrays)."""
    many = isinstance(v, np.ndarray)
    u = leg.unit_ned
    va = [v * float(u[i]) - float(wind[i]) for i in range(3)]
    c, s = (math.cos(leg.heading_rad), math.sin(leg.heading_rad)) if math.isfinite(leg.heading_rad) else (1.0, 0.0)
    vb = [c * va[0] + s * va[1], -s * va[0] + c * va[1], va[2]]
    air_h = np.hypot(vb[0], vb[1]) if many else math.hypot(vb[0], vb[1])
    if extra_air_m_s > 0.0 and many:
        moving = air_h > 1e-9
        scale = np.where(moving, (air_h + extra_air_m_s) / np.where(moving, air_h, 1.0), 1.0)
        vb[0] = np.where(moving, vb[0] * scale, extra_air_m_s)
        vb[1] = np.where(moving, vb[1] * scale, vb[1])
    elif extra_air_m_s > 0.0 and air_h > 1e-9:
        scale = (air_h + extra_air_m_s) / air_h
        vb[0], vb[1] = vb[0] * scale, vb[1] * scale
    elif extra_air_m_s > 0.0:
        vb[0] = extra_air_m_s
    a_c = v * v * (leg.turn_in_rad + leg.turn_out_rad) / (2.0 * leg.leg_length_m) if leg.length_m > 0 else 0.0 * v
    p = load_power_w(mass_kg, vb, (0.0 * v, a_c, 0.0 * v), params.airframe)
    return p, (np.hypot(vb[0], vb[1]) if many else math.hypot(vb[0], vb[1]))


class _Tables(NamedTuple):
    grid: np.ndarray          # speeds, m/s
    fuel_kg: np.ndarray       # (legs, grid): fuel of the leg incl. its hold; inf where not allowed
    time_s: np.ndarray        # (legs, grid): incl. the hold
    slope: np.ndarray         # (legs, grid): F'/LHV at the leg's load, kg/J of fuel per J electrical
    mass_kg: np.ndarray       # (legs,)


def _geometry_key(leg: Leg, mass_kg: float, windy: bool):
    """What a piece's load and limits depend on (pieces alike in it share one computation): its turns, lengths,
    slope, place in its leg, the mass to 0.05 kg and, in a wind, its heading."""
    return (round(leg.turn_in_rad, 5), round(leg.turn_out_rad, 5), round(leg.length_m, 3),
            round(leg.leg_length_m, 3), round(leg.turn_len_in_m, 3), round(leg.turn_len_out_m, 3),
            round(leg.climb_m / leg.length_m if leg.length_m > 0 else 0.0, 5), leg.first, leg.last, leg.fixed,
            round(leg.nominal_m_s, 6) if leg.fixed else None, round(mass_kg * 20.0),
            round(leg.heading_rad, 4) if windy and math.isfinite(leg.heading_rad) else None)


def _tables(legs, params, wind, limits, gust, masses, step, gust_pts=None, memo=None):
    """The DP's per-piece fuel, time and marginal price at every grid speed. ``memo``: a dict shared by calls on the
    same mission, parameters and limits (:func:`plan`'s planner and its bound's finer DP), keyed by the piece's
    geometry, its mass and the speed: both DPs start from the nominal flight's masses, so a speed on both grids is
    computed once there."""
    memo = {} if memo is None else memo
    ap = params.airframe
    bat = opt.planning_battery(params, 0.8)
    rating = params.generator.rated_power_w
    xs, fs = _fuel_table(params, 2.0 * rating)
    dfs = np.gradient(fs, xs)
    lhv = params.fuel.lhv_j_kg
    tan_max = math.tan(limits.tilt_frac * ap.max_tilt_rad)
    nominal = sorted({round(l.nominal_m_s, 6) for l in legs if l.fixed})
    # each free piece's fastest allowed speed joins the grid (rounded down to 0.01 m/s): where a limit binds the
    # optimum sits on it, and a grid step below it would cost up to a step's worth of speed
    # (pieces of one leg share its geometry: computed once per leg and end-piece kind, at the leg's first mass)
    windy = bool(np.any(np.abs(wind) > 0.0))
    tops = set()
    seen = set()
    for k, leg in enumerate(legs):
        key = _geometry_key(leg, masses[k], windy)
        if leg.fixed or leg.length_m <= 1e-9 or key in seen:
            continue
        seen.add(key)
        top_key = ("top", key, round(masses[k], 9))
        if top_key not in memo:
            ok = lambda v: _allowed(leg, v, masses[k], wind, params, limits, gust, tan_max,
                                    _leg_power_w(leg, v, masses[k], wind, params)[0], bat)
            lo, hi = limits.min_speed_m_s, limits.max_speed_m_s
            top = None
            if not ok(hi) and ok(lo):
                for _ in range(14):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if ok(mid) else (lo, mid)
                top = math.floor(lo * 100.0) / 100.0
            memo[top_key] = top
        if memo[top_key] is not None:
            tops.add(memo[top_key])
    grid = np.unique(np.concatenate([np.arange(limits.min_speed_m_s, limits.max_speed_m_s + 1e-9, step),
                                     np.array(nominal), np.array(sorted(tops))]))
    n, g = len(legs), grid.size
    fuel = np.full((n, g), np.inf)
    time_s = np.full((n, g), np.inf)
    slope = np.zeros((n, g))
    cache: dict = {}
    for k, leg in enumerate(legs):
        m = masses[k]
        hover = pt.steady_fuel_power_w(float(_hover_w(m, params)), params) * leg.hold_s / lhv
        if leg.length_m <= 1e-9:
            j = int(np.argmin(np.abs(grid - leg.nominal_m_s)))
            fuel[k, j], time_s[k, j] = hover, leg.hold_s
            continue
        key = _geometry_key(leg, m, windy)
        if key not in cache:
            idx = [int(np.argmin(np.abs(grid - leg.nominal_m_s)))] if leg.fixed else range(g)
            p = np.full(g, np.nan)
            mks = {j: (key, round(m, 9), round(float(grid[j]), 9)) for j in idx}
            todo = np.array([j for j in idx if mks[j] not in memo], int)
            if todo.size:                            # every speed not yet known, at once
                vs = grid[todo]
                pw, _ = _leg_power_w(leg, vs, m, wind, params)
                if gust_pts is not None:             # the expected load in the turbulence (gust_points_ned)
                    pw_mean = np.mean([_leg_power_w(leg, vs, m, wind + gp, params)[0] for gp in gust_pts], axis=0)
                else:
                    pw_mean = pw
                allowed = (np.ones(todo.size, bool) if leg.fixed
                           else _allowed(leg, vs, m, wind, params, limits, gust, tan_max, pw, bat))
                for j, pm, ok in zip(todo.tolist(), pw_mean.tolist(), allowed.tolist()):
                    memo[mks[j]] = pm if ok else np.nan
            for j in idx:
                p[j] = memo[mks[j]]
            cache[key] = p
        p = cache[key]
        good = np.isfinite(p)
        dt = leg.length_m / grid[good]
        fuel[k, good] = np.interp(p[good], xs, fs) * dt / lhv + hover
        time_s[k, good] = dt + leg.hold_s
        slope[k, good] = np.interp(p[good], xs, dfs) / lhv
    return _Tables(grid, fuel, time_s, slope, np.asarray(masses, float))


def _hover_w(mass_kg, params):
    from sitl.model.rotor import hover_electrical_power_w
    return hover_electrical_power_w(mass_kg, params.airframe)


def _allowed(leg, v, m, wind, params, limits, gust, tan_max, p_mean, bat):
    """Whether the piece at speed ``v`` (``p_mean`` its load there) keeps within the limits: speed, climb and descent,
    the end turns, the tilt at the gust airspeed, the generator and battery. ``v`` a float (a bool back) or an array
    of speeds with their loads (a bool array)."""
    ap = params.airframe
    ok = (v >= limits.min_speed_m_s - 1e-9) & (v <= limits.max_speed_m_s + 1e-9)
    rate = v * leg.climb_m / leg.length_m
    ok &= (rate <= limits.climb_m_s + 1e-9) & (-rate <= limits.descent_m_s + 1e-9)
    # the turn at each end of the leg as an arc of radius (shorter leg)/θ, flown at the pieces' speeds there
    turn_r = 0.0 * v
    if leg.first and leg.turn_in_rad > 0.0:
        turn_r = v * v * leg.turn_in_rad / max(leg.turn_len_in_m, 1e-6)
    if leg.last and leg.turn_out_rad > 0.0:
        turn_r = np.maximum(turn_r, v * v * leg.turn_out_rad / max(leg.turn_len_out_m, 1e-6))
    ok &= turn_r <= limits.turn_accel_frac * limits.accel_m_s2
    p_gust, air_g = _leg_power_w(leg, v, m, wind, params, gust)
    drag = drag_axis_n(air_g, ap.drag_b_x_n_s_m, ap.drag_cda_x_m2, ap.air_density_kg_m3, ap.drag_blend_lo_m_s,
                       ap.drag_blend_hi_m_s)
    ok &= np.hypot(drag, m * turn_r) <= tan_max * m * GRAVITY_M_S2
    ok &= (p_mean <= params.generator.rated_power_w) & (p_gust <= params.generator.rated_power_w + bat.pd_max_bus_w)
    return ok if isinstance(v, np.ndarray) else bool(ok)


def _feasible_step(v1, v2, l1, l2, a):
    """Kinematic: accelerate over the next leg, brake over the previous one."""
    d = v2 * v2 - v1 * v1
    return np.where(d >= 0.0, d <= 2.0 * a * l2 + 1e-9, -d <= 2.0 * a * l1 + 1e-9)


def _dp(legs, tab: _Tables, price_kg_s: float, limits: PlanLimits, eta_motor: float):
    """Layered shortest path over (leg, speed): returns the grid index per leg and the plan's fuel (kg, with the
    kinetic terms) and time (s)."""
    grid = tab.grid
    n, g = tab.fuel_kg.shape
    ke = 0.5 * grid * grid                     # per kg
    t_finite = np.where(np.isfinite(tab.time_s), tab.time_s, 0.0)
    cost = np.where(np.isfinite(tab.fuel_kg), tab.fuel_kg + price_kg_s * t_finite, np.inf)
    # start from rest: the first leg pays its kinetic energy at its own marginal price
    val = cost[0] + tab.slope[0] * tab.mass_kg[0] * ke / eta_motor
    back = np.zeros((n, g), dtype=np.int32)
    vg, vh = grid[:, None], grid[None, :]
    dke = 0.5 * (vh * vh - vg * vg)            # per kg, from the previous piece's speed (rows) to this one's
    speeding_up = dke >= 0.0
    ok_cache: dict = {}                        # the step limits depend on the two pieces' lengths and turn only
    for k in range(1, n):
        prev, leg = legs[k - 1], legs[k]
        m = tab.mass_kg[k]
        if prev.hold_s > 0.0 or prev.length_m <= 1e-9 or leg.length_m <= 1e-9:
            # a stop between: slow to 0 on the previous leg, accelerate from 0 on this one (separable)
            trans = (-tab.slope[k - 1][:, None] * ke[:, None] + tab.slope[k][None, :] * ke[None, :]) * m / eta_motor
            # brake to the stop and start from it within the same limits as between pieces
            a_t = limits.track_accel_frac * limits.accel_m_s2
            stop_ok = lambda v, l: (v <= limits.step_dv_m_s + 1e-9) & (v * v <= 2.0 * a_t * l + 1e-9)
            ok = ((stop_ok(vg, prev.length_m) | prev.fixed) & (stop_ok(vh, leg.length_m) | leg.fixed))
        else:
            # bought at the dearer of the two pieces' marginal prices, sold back at the cheaper one (module
            # docstring): a speed cycle can then not store energy between pieces of different load for free
            s_prev, s_this = tab.slope[k - 1][:, None], tab.slope[k][None, :]
            trans = np.where(speeding_up, np.maximum(s_prev, s_this), np.minimum(s_prev, s_this)) * dke
            trans *= m / eta_motor
            theta = prev.turn_out_rad if prev.last else 0.0
            key = (prev.length_m, leg.length_m, theta, prev.fixed, leg.fixed)
            ok = ok_cache.get(key)
            if ok is None:
                ok = _feasible_step(vg, vh, prev.length_m, leg.length_m,
                                    limits.track_accel_frac * limits.accel_m_s2)
                # the reference velocity (a vector) never jumps by more than step_dv: at a turn of θ the step is
                # |v₂u₂ − v₁u₁|² = v₁² + v₂² − 2v₁v₂cos θ (the position cascade then lags by ≈ step²/(2a) only)
                ok &= vg * vg + vh * vh - 2.0 * vg * vh * math.cos(theta) <= limits.step_dv_m_s ** 2 + 1e-9
                ok |= prev.fixed | leg.fixed
                ok_cache[key] = ok
        total = val[:, None] + np.where(ok, trans, np.inf)
        total[~np.isfinite(val), :] = np.inf
        arg = np.argmin(total, axis=0)
        val = total[arg, np.arange(g)] + cost[k]
        back[k] = arg
    # end: hover after the last waypoint (a stop, within the same limits), kinetic energy returned on the last leg
    val = val - tab.slope[-1] * tab.mass_kg[-1] * ke / eta_motor
    last = legs[-1]
    if not last.fixed and last.length_m > 1e-9:
        a_t = limits.track_accel_frac * limits.accel_m_s2
        val = np.where((grid <= limits.step_dv_m_s + 1e-9) & (grid * grid <= 2.0 * a_t * last.length_m + 1e-9),
                       val, np.inf)
    j = int(np.argmin(val))
    if not math.isfinite(val[j]):
        raise PlanError("no speed profile satisfies the limits (every speed of some leg is forbidden, or the "
                        "acceleration limit cannot join two legs)")
    idx = np.zeros(n, dtype=np.int32)
    idx[-1] = j
    for k in range(n - 1, 0, -1):
        idx[k - 1] = back[k][idx[k]]
    fuel = float(np.sum(tab.fuel_kg[np.arange(n), idx]))
    time_s = float(np.sum(tab.time_s[np.arange(n), idx]))
    return idx, fuel, time_s


class SpeedPlan(NamedTuple):
    legs: list                  # the pieces (:class:`Leg`)
    speeds_m_s: np.ndarray      # per piece
    fuel_kg: float              # the leg model's fuel (generator follows the load)
    path_time_s: float          # arrival at the last waypoint, holds included
    time_price_l_per_h: float   # the price the plan was made at (the deadline's multiplier)


def _masses(legs, mission, params, speeds):
    """Mass at the start of each leg: full tank, the leg model's fuel burnt so far, the payload gone after the drop."""
    ap = params.airframe
    m = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
    wind = np.asarray(mission.wind.mean_ned_m_s, float)
    lhv = params.fuel.lhv_j_kg
    out = []
    drop = mission.payload_drop
    for k, leg in enumerate(legs):
        out.append(m)
        v = speeds[k]
        burn = 0.0
        if leg.length_m > 0:
            p, _ = _leg_power_w(leg, v, m, wind, params)
            burn += pt.steady_fuel_power_w(p, params) * leg.length_m / v / lhv
        burn += pt.steady_fuel_power_w(float(_hover_w(m, params)), params) * leg.hold_s / lhv
        m -= burn
        if drop is not None and drop[0] == leg.source and leg.last:
            m -= float(drop[1])
    return out


def plan_speeds(mission: ms.Mission, params: HybridParams, limits: PlanLimits | None = None,
                arrive_by_s: float | None = None, time_price_l_per_h: float | None = None,
                step_m_s: float | None = None, memo: dict | None = None) -> SpeedPlan:
    """The per-leg speeds minimising the leg model's fuel (plus ``time_price_l_per_h`` × time, or within
    ``arrive_by_s`` of path time) by DP over legs × speed. The mission's ``wind.mean_ned_m_s`` is the forecast.
    ``memo``: shared by calls on one mission, parameters and limits (:func:`_tables`)."""
    limits = PlanLimits() if limits is None else limits
    if arrive_by_s is not None and time_price_l_per_h is not None:
        raise PlanError("a deadline or a price of time, not both")
    legs = legs_of(mission, limits.segment_m, limits)
    wind = np.asarray(mission.wind.mean_ned_m_s, float)
    gust = gust_margin_m_s(mission, limits)
    step = limits.speed_step_m_s if step_m_s is None else step_m_s
    eta = params.airframe.eta_motor_esc
    rho = params.fuel.density_kg_l
    speeds = np.array([l.nominal_m_s for l in legs])
    tab = None
    for _ in range(2):                        # masses from the nominal flight, then from the first plan
        tab = _tables(legs, params, wind, limits, gust, _masses(legs, mission, params, speeds), step,
                      gust_points_ned(mission), memo)
        price = 0.0 if time_price_l_per_h is None else time_price_l_per_h * rho / L_H_PER_KG_S
        if time_price_l_per_h is not None and time_price_l_per_h < 0:
            raise PlanError(f"time price {time_price_l_per_h} L/h must be ≥ 0")
        idx, fuel, t = _dp(legs, tab, price, limits, eta)
        if arrive_by_s is not None and t > arrive_by_s:
            lo, hi = 0.0, 1e-4                 # kg/s; 1e-4 kg/s = 486 L/h
            idx_hi, fuel_hi, t_hi = _dp(legs, tab, hi, limits, eta)
            while t_hi > arrive_by_s and hi < 10.0:
                hi *= 4.0
                idx_hi, fuel_hi, t_hi = _dp(legs, tab, hi, limits, eta)
            if t_hi > arrive_by_s:
                raise PlanError(f"arrival by {arrive_by_s:.0f} s is impossible within the limits (fastest "
                                f"{t_hi:.0f} s)")
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                i_m, f_m, t_m = _dp(legs, tab, mid, limits, eta)
                if t_m > arrive_by_s:
                    lo = mid
                else:
                    hi, idx_hi, fuel_hi, t_hi = mid, i_m, f_m, t_m
                if hi - lo < 1e-3 * hi:
                    break
            idx, fuel, t, price = idx_hi, fuel_hi, t_hi, hi
        speeds = tab.grid[idx]
    return SpeedPlan(legs, speeds, fuel, t, price * L_H_PER_KG_S / rho)


# ------------------------------------------------------------------------------------------ the 1-s profile
def planned_mission(mission: ms.Mission, legs, speeds_m_s) -> ms.Mission:
    """The mission flown piece by piece (a waypoint at each piece's end, collinear inside a leg) at the planned
    speeds, the payload drop at its waypoint's last piece, lasting until 10 s after its last waypoint."""
    speeds = [float(v) for v in speeds_m_s]
    if len(speeds) != len(legs):
        raise PlanError(f"{len(speeds)} speeds for {len(legs)} pieces")
    wps, src = [], []
    for leg, v in zip(legs, speeds):
        # pieces of one leg at one speed are one waypoint (the reference is the same; the mission is shorter)
        if wps and src[-1] == leg.source and abs(wps[-1].speed_m_s - v) < 1e-9 and wps[-1].hold_s == 0.0:
            wps.pop()
            src.pop()
        wps.append(ms.Waypoint(leg.end_ned[0], leg.end_ned[1], leg.end_ned[2], v, leg.hold_s))
        src.append(leg.source)
    drop = mission.payload_drop
    if drop is not None:
        k = [i for i, s_ in enumerate(src) if s_ == drop[0]]
        drop = (k[-1], drop[1]) if k else None
    m = dataclasses.replace(mission, waypoints=tuple(wps), cruise_speed_m_s=max(speeds), payload_drop=drop)
    return _until_end(m)


def leg_speed_mission(mission: ms.Mission, planned: ms.Mission) -> ms.Mission:
    """The mission's own waypoints at one speed per leg, its pieces' fastest (the leg's cruise): what a
    DO_CHANGE_SPEED per leg expresses for ArduCopter's AUTO, which ramps between speeds and slows for corners by
    itself (WPNAV_ACCEL, its S-curves). The time-parameterised reference of :mod:`sitl.model.missions` needs the
    pieces (``planned``); an autopilot flying waypoints needs only this, and it fits its mission store."""
    src = waypoint_sources(mission, planned)
    top = [0.0] * len(mission.waypoints)
    for k, w in zip(src, planned.waypoints):
        top[k] = max(top[k], w.speed_m_s)
    wps = tuple(dataclasses.replace(w, speed_m_s=v if v > 0 else w.speed_m_s) for w, v in zip(mission.waypoints, top))
    return _until_end(dataclasses.replace(mission, waypoints=wps, cruise_speed_m_s=max(w.speed_m_s for w in wps)))


def waypoint_sources(mission: ms.Mission, planned: ms.Mission) -> list[int]:
    """Per planned waypoint, the mission waypoint its leg ends at (the planned path is the mission's, cut)."""
    out, k = [], 0
    ends = [np.array([w.north_m, w.east_m, w.down_m]) for w in mission.waypoints]
    for w in planned.waypoints:
        out.append(k)
        if k < len(ends) - 1 and np.linalg.norm(np.array([w.north_m, w.east_m, w.down_m]) - ends[k]) < 1e-6:
            k += 1
    return out


def _until_end(m: ms.Mission) -> ms.Mission:
    return dataclasses.replace(m, duration_s=float(math.ceil(ms.path_time_s(m) + END_HOVER_S)))


def same_window(mission: ms.Mission, other: ms.Mission) -> ms.Mission:
    """``mission`` lasting as long as ``other`` when it arrives at its last waypoint at least ``END_HOVER_S`` − 1 s
    before ``other`` ends (else as it is). Fuel is compared over one time window: each flight lasts until 10 s after
    its arrival rounded up to a whole second, so two flights arriving a fraction of a second apart can differ by a
    whole second of hover (M5: 0.3 mL, 0.24 % of the flight)."""
    if ms.path_time_s(mission) <= other.duration_s - END_HOVER_S + 1.0:
        return dataclasses.replace(mission, duration_s=other.duration_s)
    return mission


def nominal_mission(mission: ms.Mission) -> ms.Mission:
    """The mission as given, lasting until 10 s after its last waypoint (what a plan is compared with)."""
    return _until_end(mission)


class Profile(NamedTuple):
    t_s: np.ndarray             # start of each 1-s step
    load_w: np.ndarray          # 1-s mean electrical load, W
    speed_m_s: np.ndarray       # reference ground speed (horizontal), 1-s mean
    mass_kg: np.ndarray
    fuel_gen_only_kg: float     # generator following the load, on the plant's steady map
    fuel_sd_kg: float = 0.0     # one flight's spread about it from the turbulence (:func:`turbulence_fuel_sd_kg`)
    fuel_points_kg: float = 0.0  # the same, the fuel averaged over the gust points instead of the load (the map's
                                 # own curvature in the gusts: what a draw burnt on the map sub-step by sub-step has)


def gust_points_ned(mission: ms.Mission):
    """The 6 points ±√3 σ_u, ±√3 σ_v, ±√3 σ_w of the Dryden turbulence at the mission's altitude (u along the mean
    wind, north if calm; CAM §3.6), NED m/s, or None when calm. Their equal-weight mean of a function is the
    expectation over independent Gaussian gust components exactly for its terms up to third order and for each
    component's own fourth-order term (the unscented rule with κ = 0: (√3 σ)⁴ / 3 = E[x⁴] = 3σ⁴): the convexity of
    the rotor power in the airspeed is what a mean wind misses. Against a 7³-point Gauss-Hermite expectation of
    :func:`sitl.model.rotor.load_power_w` in M2's turbulence (σ_u 2.9, σ_w 1.5 m/s) it is within 3 W from 6 to
    22 m/s airspeed, 10 W at 2 m/s (the ±σ corners it replaces: 20 W at 6 m/s)."""
    if mission.wind.w20_kt <= 0.0:
        return None
    _, _, _, su, sv, sw = dryden_scales(mission.altitude_m, mission.wind.w20_kt)
    w = np.asarray(mission.wind.mean_ned_m_s, float)
    h = math.hypot(w[0], w[1])
    u = np.array([w[0] / h, w[1] / h, 0.0]) if h > 1e-9 else np.array([1.0, 0.0, 0.0])
    v = np.array([-u[1], u[0], 0.0])
    d = np.array([0.0, 0.0, 1.0])
    r3 = math.sqrt(3.0)
    return [sign * r3 * sigma * axis for sigma, axis in ((su, u), (sv, v), (sw, d)) for sign in (-1.0, 1.0)]


def reference_speed_limit_m_s(mission: ms.Mission) -> float:
    """The horizontal speed the tracking cascade may use, as the in-process flight gives it
    (:func:`companion.evaluate.reference_speed_limit_m_s`, a test holds the two equal): the legs' fastest plus room
    to make up lag."""
    return 1.2 * max(w.speed_m_s for w in mission.waypoints) + 1.0


def _cascade(mission: ms.Mission, dt_s: float, on_period=None, law: str | None = None,
             params: HybridParams | None = None):
    """The in-process flight's control law as :func:`sitl.model.tracking.follow_reference` calls it: ArduCopter's
    position cascade (:class:`sitl.autopilot.Autopilot`) on the reference's position and velocity, the yaw facing the
    reference velocity above 1 m/s (:func:`companion.evaluate.yaw_for`). ``law`` ("lqr-aware" / "lqr-blind",
    designed on ``params``) replaces the horizontal acceleration once off the ground, as ``companion evaluate`` and
    ``companion run --lateral`` fly it (the law sees the commanded heading, the full-tank mass and the mean wind).
    ``on_period(t_s, vel_ref)`` is called first in every period."""
    auto = Autopilot()
    speed = reference_speed_limit_m_s(mission)
    state = _Kinematic(np.zeros(3), np.zeros(3))
    yaw = [0.0]
    lateral = None
    if law is not None:
        from companion.lateral import make_lateral_law
        lateral = make_lateral_law(law)
        lateral.reset(mission, params, dt_s)
        ap = params.airframe
        state.mass_kg = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
        state.wind_ned_m_s = np.asarray(mission.wind.mean_ned_m_s, float)

    def control(t, pos, vel):
        pos_ref, vel_ref = ms.reference(mission, t)
        if on_period is not None:
            on_period(t, vel_ref)
        state.pos_ned_m, state.vel_ned_m_s = pos, vel
        acc = auto.position_control(state, pos_ref, vel_ff_m_s=vel_ref, dt_s=dt_s, speed_xy_m_s=speed)
        if math.hypot(vel_ref[0], vel_ref[1]) > 1.0:
            yaw[0] = math.atan2(vel_ref[1], vel_ref[0])
        if lateral is not None and pos[2] < -0.05:
            state.yaw_rad = yaw[0]
            acc[:2] = lateral.accel_xy(state, t)
        return acc, yaw[0]
    return control


def tracked_motion(mission: ms.Mission, params: HybridParams, dt_s: float = FINE_DT_S,
                   substep_s: float = TRACK_SUBSTEP_S, law: str | None = None):
    """The motion the vehicle makes flying the mission's reference in its mean wind: ArduCopter's position cascade
    (:func:`_cascade`, the reference's position and velocity as the in-process flight feeds it; ``law`` a lateral law
    in its place) on the plant's translational dynamics (:func:`sitl.model.tracking.follow_reference`). Returns
    (vel (n, 3), accel (n, 3), yaw (n,), the reference velocity (n, 3)) every ``dt_s``."""
    ap = params.airframe
    refs = []
    control = _cascade(mission, dt_s, lambda t, vel_ref: refs.append(vel_ref), law, params)
    m0 = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
    n = int(round(mission.duration_s / dt_s))
    vel, acc, yaws = follow_reference(control, n, dt_s, ap, m0, mission.wind.mean_ned_m_s, substep_s)
    return vel, acc, yaws, np.array(refs).reshape(n, 3)


@dataclass
class _Kinematic:
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray


class _Burn:
    """:func:`sitl.model.tracking.substeps`' power sink for :func:`gust_replay_load`: keeps each sub-step's rotor
    load; :meth:`period` takes the last period's fuel (the generator following the load on the steady map) off the
    mass, once per period (the mass then lags its fuel by one 0.1-s period: ~1e-6 of it)."""

    __slots__ = ("mass_kg", "xs", "fs", "k", "loads", "i", "done")

    def __init__(self, m0: float, xs, fs, k_kg_per_j: float, n: int):
        self.mass_kg, self.xs, self.fs, self.k = m0, xs, fs, k_kg_per_j
        self.loads = np.zeros(n)
        self.i = self.done = 0

    def send(self, w: float) -> float:
        self.loads[self.i] = w
        self.i += 1
        return self.mass_kg

    def period(self) -> None:
        if self.i > self.done:
            self.mass_kg -= float(np.interp(self.loads[self.done:self.i], self.xs, self.fs).sum()) * self.k
            self.done = self.i


def gust_replay_load(mission: ms.Mission, params: HybridParams, substep_s: float = REPLAY_SUBSTEP_S,
                     seed=None) -> np.ndarray:
    """The load of this mission's flight in the gusts the plant will draw for its wind seed, W per sub-step of
    ``substep_s``: the cascade flies the reference (as :func:`tracked_motion`) through
    :class:`sitl.model.wind.DrydenWind` seeded with ``mission.seed`` (or ``seed``: any seed
    ``numpy.random.default_rng`` takes, for another draw) and stepped once per 0.1-s period as
    :meth:`sitl.plant.Plant.step` steps it (so the draws, the airspeed and altitude they are scaled with, and the
    vehicle's response to them are the flight's), the load each sub-step's rotor power
    (:func:`sitl.model.tracking.substeps`, the plant's step), the mass falling with the fuel and the payload drop.
    Not a forecast: no user knows the gusts ahead. It is the check that the plan's model is the plant's once the
    weather is known: what is left between it and the flight is the model's error, not the draw
    (:func:`predict_profile` gives the expectation over draws that the plan optimises)."""
    ap = params.airframe
    n = int(round(mission.duration_s / FINE_DT_S))
    subs = max(1, int(math.ceil(FINE_DT_S / substep_s - 1e-9)))
    xs, fs = _fuel_table(params, 2.0 * params.generator.rated_power_w)
    burn = _Burn(ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l, xs, fs,
                 FINE_DT_S / subs / params.fuel.lhv_j_kg, n * subs)
    release = ms.payload_release_time_s(mission)
    drop = [release is not None]

    def each_period(t, vel_ref):
        burn.period()
        if drop[0] and t >= release:
            burn.mass_kg -= ap.payload_kg if mission.payload_drop is None else float(mission.payload_drop[1])
            drop[0] = False
    control = _cascade(mission, FINE_DT_S, each_period)
    wind = DrydenWind(mission.wind, np.random.default_rng(mission.seed if seed is None else seed))
    follow_reference(control, n, FINE_DT_S, ap, burn.mass_kg, substep_s=FINE_DT_S / subs, wind=wind, power=burn)
    return burn.loads


def predict_profile(mission: ms.Mission, params: HybridParams, response_s: float = 2.0,
                    accel_limit_m_s2: float = PlanLimits.accel_m_s2, expect_gusts: bool = True,
                    tracked: bool = True, law: str | None = None) -> Profile:
    """The load the mission's flight draws, at 0.1 s and averaged to 1 s. The motion is :func:`tracked_motion`'s
    (the position cascade flying the reference: its lag, catch-up and overshoot, the yaw's lag); with
    ``tracked=False`` it is the reference's own velocity with its acceleration smoothed over ``response_s``, its
    horizontal size within ``accel_limit_m_s2``, the heading facing the reference velocity. The drag is in the
    heading frame, as the plant; the mass falls with the fuel burnt (generator following the load) and the payload
    drop; in turbulence the load is its mean over the gust points of :func:`gust_points_ned`. ``law``: the motion of
    that lateral law flying the reference instead of the cascade (:func:`_cascade`)."""
    ap = params.airframe
    if tracked:
        vel, acc, yaws, vel_ref = tracked_motion(mission, params, FINE_DT_S, law=law)
    else:
        vel, acc = ms.reference_motion(mission, FINE_DT_S, response_s)
        vel_ref = vel
        # the cascade's target shaping limits the horizontal acceleration (WPNAV_ACCEL, sitl.autopilot)
        a_h = np.hypot(acc[:, 0], acc[:, 1])
        over = a_h > accel_limit_m_s2
        acc[over, :2] *= (accel_limit_m_s2 / a_h[over])[:, None]
        yaws = None
    n = len(vel)
    wind = np.asarray(mission.wind.mean_ned_m_s, float)
    gusts = gust_points_ned(mission) if expect_gusts else None
    m = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
    release = ms.payload_release_time_s(mission)
    lhv = params.fuel.lhv_j_kg
    rating = params.generator.rated_power_w
    xs, fs = _fuel_table(params, 2.0 * rating)
    dfs = np.gradient(fs, xs)
    load = np.empty(n)
    mass = np.empty(n)
    sens = np.zeros((3, n))
    airspeed = np.zeros(n)
    pts_w = np.zeros((n, 0 if gusts is None else len(gusts)))
    yaw = 0.0
    fuel = 0.0
    dropped = False
    for i in range(n):
        if release is not None and not dropped and i * FINE_DT_S >= release:
            m -= ap.payload_kg if mission.payload_drop is None else float(mission.payload_drop[1])
            dropped = True
        v = vel[i]
        if yaws is not None:
            yaw = float(yaws[i])
        elif math.hypot(v[0], v[1]) > 1.0:
            yaw = math.atan2(v[1], v[0])
        c, s = math.cos(yaw), math.sin(yaw)
        va = v - wind
        a = acc[i]
        ab = (c * a[0] + s * a[1], -s * a[0] + c * a[1], a[2])
        if gusts is None:
            load[i] = load_power_w(m, (c * va[0] + s * va[1], -s * va[0] + c * va[1], va[2]), ab, ap)
        else:
            pts = [load_power_w(m, (c * vg[0] + s * vg[1], -s * vg[0] + c * vg[1], vg[2]), ab, ap)
                   for vg in (va - g for g in gusts)]
            pts_w[i] = pts
            load[i] = sum(pts) / len(pts)
            airspeed[i] = math.sqrt(va[0] * va[0] + va[1] * va[1] + va[2] * va[2])
        burn = float(np.interp(load[i], xs, fs)) * FINE_DT_S / lhv
        fuel += burn
        m -= burn
        mass[i] = m
    per = int(round(PROFILE_DT_S / FINE_DT_S))
    n_out = int(math.ceil(n / per))
    pad = n_out * per - n

    def mean(x):
        return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]).reshape(n_out, per, *x.shape[1:]).mean(axis=1)
    sd, fuel_pts = 0.0, fuel
    if gusts is not None:
        # the load's slope in each gust component (the points are ∓√3σ along u, v, w), fuel kg per m/s
        f_slope = np.interp(load, xs, dfs) * FINE_DT_S / lhv
        for k in range(3):
            r3_sigma = float(np.linalg.norm(gusts[2 * k + 1]))                     # √3 σ_k
            sens[k] = f_slope * (pts_w[:, 2 * k + 1] - pts_w[:, 2 * k]) / (2.0 * r3_sigma)
        sd = turbulence_fuel_sd_kg(sens, airspeed, mission, FINE_DT_S)
        fuel_pts = float(np.interp(pts_w, xs, fs).mean(axis=1).sum()) * FINE_DT_S / lhv
    return Profile(np.arange(n_out) * PROFILE_DT_S, mean(load), mean(np.hypot(vel_ref[:, 0], vel_ref[:, 1])),
                   mean(mass), fuel, sd, fuel_pts)


def turbulence_fuel_sd_kg(sens_kg_per_m_s, airspeed_m_s, mission: ms.Mission, dt_s: float) -> float:
    """One flight's standard deviation of fuel about the expectation from the turbulence it meets, kg: the first-order
    term Σ_i x_ik g_k(t_i) of the fuel in each gust component k (``sens_kg_per_m_s`` (3, n): the fuel's slope in it
    at each step, :func:`predict_profile`), whose mean over a flight of minutes does not vanish, with the gust's
    correlation of the plant's Dryden process (CAM §3.6, :class:`sitl.model.wind.DrydenWind`): u an AR(1) with
    a_i = exp(−V_i Δt / L_u) at the step's airspeed V_i = max(|v_a|, |w̄|, 1 m/s), Cov(g_i, g_j) = σ² Π a; v and w
    (second-order filters, whose autocorrelation integrates to half of u's for the same scale) as an AR(1) of half
    their scale. Var = σ² (Σ x_i² + 2 Σ_j x_j a_j c_(j−1)), c_j = a_j c_(j−1) + x_j."""
    if mission.wind.w20_kt <= 0.0:
        return 0.0
    l_u, l_v, l_w, su, sv, sw = dryden_scales(mission.altitude_m, mission.wind.w20_kt)
    v = np.maximum(np.asarray(airspeed_m_s, float),
                   max(float(np.linalg.norm(mission.wind.mean_ned_m_s)), mission.wind.min_airspeed_m_s))
    var = 0.0
    for x, sigma, scale in zip(np.asarray(sens_kg_per_m_s, float), (su, sv, sw), (l_u, 0.5 * l_v, 0.5 * l_w)):
        a = np.exp(-v * dt_s / scale)
        c = 0.0
        cross = 0.0
        for xj, aj in zip(x.tolist(), a.tolist()):
            cross += xj * aj * c
            c = aj * c + xj
        var += sigma * sigma * (float(np.dot(x, x)) + 2.0 * cross)
    return math.sqrt(max(var, 0.0))


# ---------------------------------------------------------------------------------------- genset schedule
def genset_schedule(profile: Profile, params: HybridParams, soc0: float) -> dict:
    """On the 1-s load: the clairvoyant LP's generator and battery power and SOC (charge sustaining), and the
    engine speed and torque: the governor's own schedule for that generator power on a fixed-speed genset, the
    planned set points of :mod:`companion.genset_plan` on a variable-speed one, whose fuel is then also predicted
    through the plant's powertrain (``fuel_dynamic_corrected_kg``: the governor's transients included)."""
    try:
        lp = gsp.genset_plan(profile.load_w, params, soc0, PROFILE_DT_S)
    except ValueError as exc:
        raise PlanError(f"genset schedule: {exc}") from None
    ep = params.engine
    rpm, torque = [], []
    for k, p_g in enumerate(lp.generator_w):
        if lp.rpm is None:
            w = ep.rated_rad_s
            for _ in range(3):                   # P_0g ∝ ω: the schedule's fixed point, as steady_fuel_power_w
                w = pt.speed_schedule_rad_s(gsp.generator_shaft_w(float(p_g), w, params), ep)
        else:
            w = float(lp.rpm[k]) * 2.0 * math.pi / 60.0
        rpm.append(w * 60.0 / (2.0 * math.pi))
        torque.append(gsp.generator_shaft_w(float(p_g), w, params) / w)
    gen_only = opt.generator_only_fuel_kg(profile.load_w, PROFILE_DT_S, params)
    out = dict(generator_w=lp.generator_w, battery_w=lp.battery_w, soc=lp.soc[1:],
               engine_rpm=np.array(rpm), engine_torque_nm=np.array(torque), fuel_kg=lp.fuel_lp_kg,
               fuel_gen_only_pwl_kg=gen_only, lam=lp.lam)
    if lp.rpm is not None:
        pred = gsp.predict(profile.load_w, lp, params, soc0)
        # the same plan where the engine keeps its own governor's schedule (a link without a speed set point)
        own = gsp.predict(profile.load_w, lp, params, soc0, speed_commanded=False)
        out.update(fuel_dynamic_corrected_kg=pred.fuel_corrected_kg, enrichment_kg=pred.enrichment_kg, plan=lp,
                   fuel_own_governor_corrected_kg=own.fuel_corrected_kg)
    return out


# ------------------------------------------------------------------------------------------------ the bound
def bound_fuel_kg(profile: Profile, params: HybridParams, soc0: float) -> float:
    """The LP on ``profile`` with :func:`companion.genset_plan.lower_envelope_pwl` (the envelope's supporting lines)
    and a lossless battery: below the fuel of any dispatch and governor on that load (module docstring), kg."""
    lossless = dataclasses.replace(params, bus=dataclasses.replace(params.bus, converter_eff=1.0))
    try:
        pwl = gsp.lower_envelope_pwl(params)
        r = opt.optimal_dispatch_lp(profile.load_w, PROFILE_DT_S, lossless, soc0, pwl=pwl, eta_batt=1.0)
    except ValueError as exc:
        raise PlanError(f"bound: {exc}") from None
    return r.fuel_kg


# ------------------------------------------------------------------------------------------------ the plan
@dataclass
class Plan:
    mission: ms.Mission             # as given (nominal speeds), lasting until 10 s after its last waypoint
    planned: ms.Mission             # the pieces at their planned speeds (the reference to fly)
    sources: list                   # per planned waypoint: the mission waypoint its leg ends at
    time_rule: dict
    predicted_nominal: dict         # predicted fuel and duration of the nominal flight
    predicted_planned: dict         # of the plan
    bound: dict
    schedule: dict                  # 1-s arrays
    inputs: dict


#: the lateral law ``companion run`` flies by default: the plan predicts its flight beside the cascade's
PREDICTED_LAW = "lqr-aware"


def _flight_summary(mission: ms.Mission, params, soc0, schedule: bool, law: str | None = None):
    prof = predict_profile(mission, params)
    out = dict(path_time_s=ms.path_time_s(mission), duration_s=mission.duration_s,
               fuel_gen_only_l=prof.fuel_gen_only_kg / params.fuel.density_kg_l,
               fuel_turbulence_sd_l=prof.fuel_sd_kg / params.fuel.density_kg_l,
               load_energy_wh=float(np.sum(prof.load_w) * PROFILE_DT_S / 3600.0))
    sched = None
    if schedule:
        rho = params.fuel.density_kg_l
        sched = genset_schedule(prof, params, soc0)
        # the LP's saving over generator-only on the same PWL map, applied to the 0.1-s prediction
        saving = 1.0 - sched["fuel_kg"] / sched["fuel_gen_only_pwl_kg"]
        out["fuel_corrected_l"] = out["fuel_gen_only_l"] * (1.0 - saving)
        out["genset_saving_pct"] = 100.0 * saving
        lp = sched.get("plan")
        xs, fs = _fuel_table(params, 2.0 * params.generator.rated_power_w)

        def replayed(seed=None):
            """(static, dynamic) corrected fuel of one draw's load, kg: on the steady map less the LP's saving, and
            through the powertrain with the genset-plan commands (variable speed; else the static)."""
            fine = gust_replay_load(mission, params, seed=seed)
            static = float(np.interp(fine, xs, fs).sum()) * REPLAY_SUBSTEP_S / params.fuel.lhv_j_kg * (1.0 - saving)
            return static, (static if lp is None else gsp.predict(prof.load_w, lp, params, soc0, fine).fuel_corrected_kg)
        windy = mission.wind.w20_kt > 0.0
        if windy:
            # this wind seed's own gusts (gust_replay_load): the model's check once the weather is known
            out["fuel_seed_corrected_l"] = replayed()[1] / rho
        if lp is not None:
            # variable speed: the plan flown through the plant's powertrain, its governor transients included
            out["fuel_corrected_static_l"] = out["fuel_corrected_l"]
            dyn_kg = sched["fuel_dynamic_corrected_kg"]
            if windy:
                # in turbulence the governor also pays for the load inside the plan's second, which the 1-s profile
                # smooths away: the expectation is the static map's, sub-step by sub-step (its mean over the gust
                # points: the map's curvature in the gusts), plus that cost, the dynamic less the static fuel of
                # GUST_DRAWS draws of other seeds (a control variate: its spread over draws is a tenth of the fuel's)
                cost = [d - st for st, d in (replayed([mission.seed, k + 1]) for k in range(GUST_DRAWS))]
                out["gust_governor_l"] = float(np.mean(cost)) / rho
                dyn_kg = prof.fuel_points_kg * (1.0 - saving) + float(np.mean(cost))
            out["fuel_corrected_l"] = dyn_kg / rho
            out["enrichment_l"] = sched["enrichment_kg"] / rho
            # flown on the engine's own speed schedule (companion run over ArduPilot's generator aux function):
            # the prediction less what the set points save on the calm profile
            out["fuel_corrected_own_governor_l"] = (dyn_kg + sched["fuel_own_governor_corrected_kg"]
                                                    - sched["fuel_dynamic_corrected_kg"]) / rho
        if law is not None:
            # flown with the lateral law instead of the cascade (companion run's default): the predictions plus the
            # difference of the two motions' steady fuel (the expectation over the gust points), less the genset's
            # saving. The law tracks the reference's speed steps with its preview where the cascade lags and
            # overshoots: M3's plan -2.2 % (flown in process and over MAVLink -2.0 %)
            law_prof = predict_profile(mission, params, law=law)
            delta = (law_prof.fuel_points_kg - prof.fuel_points_kg) * (1.0 - saving) / rho
            key = law.replace("-", "_")
            out[f"{key}_delta_l"] = delta
            out[f"fuel_corrected_{key}_l"] = out["fuel_corrected_l"] + delta
            if "fuel_corrected_own_governor_l" in out:
                out[f"fuel_corrected_own_governor_{key}_l"] = out["fuel_corrected_own_governor_l"] + delta
    return out, prof, sched


def plan(mission: ms.Mission, params: HybridParams, soc0: float = 0.8, limits: PlanLimits | None = None,
         arrive_by_s: float | None = None, time_price_l_per_h: float | None = None, inputs: dict | None = None,
         with_bound: bool = True) -> Plan:
    """Everything ``companion plan`` writes: the speeds, the genset schedule, predicted fuel and duration of the
    plan and of the nominal flight, and the bound with the planner's gap to it."""
    limits = PlanLimits() if limits is None else limits
    memo: dict = {}                  # the pieces' loads at a speed, shared by the planner's DP and the bound's finer one
    sp = plan_speeds(mission, params, limits, arrive_by_s, time_price_l_per_h, memo=memo)
    nom_m = nominal_mission(mission)
    pl_m = planned_mission(mission, sp.legs, sp.speeds_m_s)
    # on a variable-speed genset the nominal flight is predicted as the plan is (its governor's cost included), so that
    # the two compare; on a fixed-speed one its generator following the load is the comparison (≤ 0.03 % apart)
    nominal, _, _ = _flight_summary(nom_m, params, soc0, params.engine.speed_mode != "fixed")
    planned, prof, sched = _flight_summary(pl_m, params, soc0, True, PREDICTED_LAW)
    rho = params.fuel.density_kg_l
    bound = {}
    if with_bound:
        fine = plan_speeds(mission, params, limits, arrive_by_s, time_price_l_per_h, step_m_s=limits.bound_step_m_s,
                           memo=memo)
        b_prof = predict_profile(same_window(planned_mission(mission, fine.legs, fine.speeds_m_s), pl_m), params)
        b = bound_fuel_kg(b_prof, params, soc0)
        b_own = bound_fuel_kg(prof, params, soc0)     # the planner's own speeds, as a check of the fine DP
        b_kg = min(b, b_own)
        bound = dict(fuel_l=b_kg / rho, fuel_fine_dp_l=b / rho, fuel_on_plan_speeds_l=b_own / rho,
                     fine_dp_path_time_s=fine.path_time_s, fine_dp_leg_fuel_l=fine.fuel_kg / rho,
                     planner_leg_fuel_l=sp.fuel_kg / rho,
                     gap_pct=100.0 * (planned["fuel_corrected_l"] * rho - b_kg) / b_kg
                     if "fuel_dynamic_corrected_kg" in sched else 100.0 * (sched["fuel_kg"] - b_kg) / b_kg)
        if params.engine.speed_mode != "fixed":
            # the DP bound over time × engine speed (companion.genset_bound) on the plan's own load, beside the LP's
            try:
                d = gsb.dual_bound(prof.load_w, params, PROFILE_DT_S)
            except ValueError as exc:
                raise PlanError(f"genset bound: {exc}") from None
            # the same bound for the flights that command the battery through the DC-DC (every policy but the
            # passive bus; genset-plan among them): the converter's losses priced, a tighter bound for that class
            a = gsb.dual_bound(prof.load_w, params, PROFILE_DT_S, converter=True)
            # the plan's flight need not end at its start SOC (M1: 0.785), and its fuel is corrected at the plan's
            # own price λ_f: max over λ of g bounds charge-sustaining flights, g(λ_f) bounds this one, so the gaps
            # are taken against g(λ_f) (against max g they read 0.03 % smaller on M1, up to 0.22 % on M2 in gusts)
            lam_f = float(sched["lam"])
            d_f = gsb.bound_at_price(prof.load_w, params, lam_f, PROFILE_DT_S)
            a_f = gsb.bound_at_price(prof.load_w, params, lam_f, PROFILE_DT_S, converter=True)
            f_kg = planned["fuel_corrected_l"] * rho
            bound.update(dp_fuel_l=d.fuel_kg / rho, dp_lam=d.lam, dp_flywheel_l=d.flywheel_kg / rho,
                         dp_dcdc_fuel_l=a.fuel_kg / rho, dp_dcdc_lam=a.lam, plan_lam=lam_f,
                         dp_fuel_at_plan_lam_l=d_f / rho, dp_dcdc_fuel_at_plan_lam_l=a_f / rho,
                         dp_gap_pct=100.0 * (f_kg - d_f) / d_f, dp_dcdc_gap_pct=100.0 * (f_kg - a_f) / a_f)
    rule = dict(kind="deadline" if arrive_by_s is not None else ("price" if time_price_l_per_h is not None else "free"),
                arrive_by_s=arrive_by_s, time_price_l_per_h=time_price_l_per_h,
                multiplier_l_per_h=sp.time_price_l_per_h)
    schedule = dict(t_s=prof.t_s, speed_m_s=prof.speed_m_s, load_w=prof.load_w, mass_kg=prof.mass_kg,
                    generator_w=sched["generator_w"], battery_w=sched["battery_w"], soc=sched["soc"],
                    engine_rpm=sched["engine_rpm"], engine_torque_nm=sched["engine_torque_nm"])
    return Plan(nom_m, pl_m, waypoint_sources(nom_m, pl_m), rule, nominal, planned, bound, schedule,
                dict(inputs or {}))


# --------------------------------------------------------------------------------------- plan.json content
def _r(x, nd=7):
    """A plan.json number of the predictions and the bound, to ``nd`` decimals: litres to 0.0001 mL (a 0.01 %
    difference of a 100-mL flight is 0.01 mL). None for a non-finite one."""
    if x is None or isinstance(x, str):
        return x
    return round(float(x), nd) if math.isfinite(float(x)) else None


def _wps(m: ms.Mission, sources=None) -> list:
    out = []
    for k, w in enumerate(m.waypoints):
        d = dict(north_m=round(w.north_m, 4), east_m=round(w.east_m, 4), down_m=round(w.down_m, 4),
                 speed_m_s=round(w.speed_m_s, 4), hold_s=w.hold_s)
        if sources is not None:
            d["leg"] = int(sources[k])
        out.append(d)
    return out


def _mission_dict(m: ms.Mission, sources=None) -> dict:
    return dict(name=m.name, seed=m.seed, altitude_m=m.altitude_m, duration_s=m.duration_s,
                wind_mean_ned_m_s=list(m.wind.mean_ned_m_s), w20_kt=m.wind.w20_kt,
                payload_drop=list(m.payload_drop) if m.payload_drop else None, waypoints=_wps(m, sources))


def plan_to_dict(p: Plan) -> dict:
    """The plan as JSON-ready data (``companion plan``'s plan.json): the mission as given, the planned one (a
    waypoint per piece with its speed and the mission leg it belongs to), the time rule, the predictions, the
    bound, the 1-s schedule and the inputs."""
    sched = {k: [_r(x, 3) for x in np.asarray(v)] for k, v in p.schedule.items()}
    return {"format": PLAN_FORMAT,
            "mission": _mission_dict(p.mission),
            "planned_mission": _mission_dict(p.planned, p.sources),
            "leg_speeds_m_s": [round(w.speed_m_s, 4) for w in leg_speed_mission(p.mission, p.planned).waypoints],
            "time_rule": p.time_rule,
            "predicted": {"nominal": {k: _r(v) for k, v in p.predicted_nominal.items()},
                          "planned": {k: _r(v) for k, v in p.predicted_planned.items()}},
            "bound": {k: _r(v) for k, v in p.bound.items()},
            "schedule": sched,
            "inputs": p.inputs}


def _mission_of(mi, where: str, key: str) -> ms.Mission:
    from sitl.model.params import WindParams
    if not isinstance(mi, dict) or not isinstance(mi.get("waypoints"), list) or not mi["waypoints"]:
        raise PlanError(f"{where}: no {key}.waypoints list")
    wps = []
    for k, w in enumerate(mi["waypoints"]):
        try:
            vals = [float(w[f]) for f in ("north_m", "east_m", "down_m", "speed_m_s", "hold_s")]
        except (TypeError, KeyError, ValueError):
            raise PlanError(f"{where}: {key}.waypoints[{k}] needs numbers north_m, east_m, down_m, speed_m_s, "
                            f"hold_s") from None
        if not all(math.isfinite(v) for v in vals) or vals[3] <= 0 or vals[4] < 0:
            raise PlanError(f"{where}: {key}.waypoints[{k}]: speed must be > 0, hold ≥ 0, all finite")
        wps.append(ms.Waypoint(*vals))
    try:
        wind_v = tuple(float(x) for x in mi.get("wind_mean_ned_m_s", (0.0, 0.0, 0.0)))
        w20 = float(mi.get("w20_kt", 0.0))
        seed = int(mi.get("seed", 0))
        alt = float(mi.get("altitude_m", -wps[0].down_m))
        drop = mi.get("payload_drop")
        drop = None if drop is None else (int(drop[0]), float(drop[1]))
    except (TypeError, ValueError, IndexError):
        raise PlanError(f"{where}: {key}: wind, seed, altitude or payload_drop malformed") from None
    if len(wind_v) != 3 or not all(math.isfinite(v) for v in wind_v) or not math.isfinite(w20) or w20 < 0:
        raise PlanError(f"{where}: {key}.wind_mean_ned_m_s needs 3 finite numbers, w20_kt ≥ 0")
    if drop is not None and not 0 <= drop[0] < len(wps):
        raise PlanError(f"{where}: {key}.payload_drop names waypoint {drop[0]} of {len(wps)}")
    m = ms.Mission(str(mi.get("name", "plan")), 0.0, tuple(wps), alt, WindParams(wind_v, w20), drop,
                   max(w.speed_m_s for w in wps), seed)
    return _until_end(m)


def plan_from_dict(d: dict, where: str = "plan.json") -> tuple[ms.Mission, ms.Mission]:
    """(nominal, planned) missions of a plan.json: the mission as given and the one to fly (its pieces at their
    speeds, lasting until 10 s after the last waypoint), the reference ``companion evaluate --plan`` and
    ``companion run --plan`` fly. PlanError naming the field if the content is not a plan."""
    if not isinstance(d, dict) or d.get("format") != PLAN_FORMAT:
        raise PlanError(f"{where}: not a plan (\"format\" must be \"{PLAN_FORMAT}\")")
    nominal = _mission_of(d.get("mission"), where, "mission")
    planned = _mission_of(d.get("planned_mission"), where, "planned_mission")
    return nominal, planned


# ------------------------------------------------------------------------------------------- wind from a log
def mean_wind_from_log(time_s, vel_ned_m_s, roll_rad, pitch_rad, yaw_rad, params: HybridParams,
                       max_accel_m_s2: float = 0.5) -> tuple[float, float, int]:
    """The mean horizontal wind (north, east, m/s) a flown log implies, and the samples used: where the vehicle
    flies steadily (horizontal acceleration below ``max_accel_m_s2``), the thrust's horizontal part (its attitude,
    the vertical balance at the take-off mass) equals the airframe's drag at the air velocity
    (:func:`sitl.model.airframe.drag_axis_n` in the heading frame, as the plant); inverting the drag per axis gives
    the air velocity, and the wind is the ground velocity minus it, averaged. ValueError if no sample qualifies."""
    from sitl.model.airframe import drag_axis_n_array
    ap = params.airframe
    t = np.asarray(time_s, float)
    v = np.asarray(vel_ned_m_s, float)
    r, p, y = (np.asarray(a, float) for a in (roll_rad, pitch_rad, yaw_rad))
    good = np.isfinite(t) & np.all(np.isfinite(v), axis=1) & np.isfinite(r) & np.isfinite(p) & np.isfinite(y)
    t, v, r, p, y = t[good], v[good], r[good], p[good], y[good]
    if t.size < 3:
        raise ValueError("fewer than 3 samples with velocity and attitude")
    acc = np.gradient(v, t, axis=0)
    m = ap.take_off_mass_kg + params.fuel.tank_l * params.fuel.density_kg_l
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    zx, zy, zz = cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr       # body z in NED
    thrust = m * (GRAVITY_M_S2 - acc[:, 2]) / zz
    drag_n = -thrust * zx - m * acc[:, 0]                                      # T_h − m a_h = D_h(v_air)
    drag_e = -thrust * zy - m * acc[:, 1]
    d_f, d_r = cy * drag_n + sy * drag_e, -sy * drag_n + cy * drag_e           # heading frame
    steady = (np.hypot(acc[:, 0], acc[:, 1]) < max_accel_m_s2) & (zz > 0.5)
    if not np.any(steady):
        raise ValueError(f"no steady sample (horizontal acceleration < {max_accel_m_s2} m/s²)")
    grid = np.linspace(-40.0, 40.0, 8001)                                      # the drag is odd and increasing
    f_x = drag_axis_n_array(grid, ap.drag_b_x_n_s_m, ap.drag_cda_x_m2, ap.air_density_kg_m3, ap.drag_blend_lo_m_s,
                            ap.drag_blend_hi_m_s)
    f_y = drag_axis_n_array(grid, ap.drag_b_y_n_s_m, ap.drag_cda_y_m2, ap.air_density_kg_m3, ap.drag_blend_lo_m_s,
                            ap.drag_blend_hi_m_s)
    va_f = np.interp(d_f[steady], f_x, grid)
    va_r = np.interp(d_r[steady], f_y, grid)
    c, s = cy[steady], sy[steady]
    va_n, va_e = c * va_f - s * va_r, s * va_f + c * va_r
    w_n = v[steady, 0] - va_n
    w_e = v[steady, 1] - va_e
    return float(np.mean(w_n)), float(np.mean(w_e)), int(np.count_nonzero(steady))
