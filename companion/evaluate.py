"""The benchmark harness: every (mission, seed, policy) flown on the in-process plant, scored by the fair rules.

Rules (CONTROL_AND_MODEL §4.5, §6; LIMITS): the same mission, reference, lateral law and wind seed for every dispatch
policy (the lateral-law rows keep the battery passive); the same initial SOC; fuel corrected for the battery's end
energy at λ, the dual of the clairvoyant optimum's charge-sustaining bound (``companion.optimal``), so a policy that
empties the pack pays for it; the gap to the clairvoyant optimum of the same mission and seed.

One *group* is a (mission, seed): it flies the mission-plan forecast once (the mean wind only, no turbulence, the
generator following the load: what a planner can know), the generator-only flight on the real wind (its 1-s load is
the clairvoyant profile the optimum plans on: dispatch does not change the load except through the fuel mass), then
each policy. Groups run in parallel (Dask, :mod:`infra.cluster`). Nothing here talks to a network but Dask's own.

The flight: the baseline lateral law is ``sitl.autopilot.Autopilot.position_control`` on the time-parameterised mission
reference with its velocity as feed-forward (same path, same arrival times for every policy); yaw faces the
reference velocity. ``lqr-blind`` / ``lqr-aware`` replace the horizontal acceleration by :mod:`companion.lateral`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from companion import dispatch as dp
from companion import optimal as opt
from sitl.autopilot import Autopilot
from sitl.model import missions as ms
from sitl.model.params import HybridParams, WindParams
from sitl.model.rotor import hover_electrical_power_w
from sitl.plant import Command, Plant

__all__ = ["Flight", "fly", "evaluate_group", "evaluate", "evaluate_plan", "evaluate_sets", "ROW_FIELDS",
           "check_feasible", "EvaluationError",
           "design_params_from_identified", "has_load_model", "forecast_from_load_model"]

CONTROL_DT_S = 0.1
PLAN_DT_S = 1.0
LATERAL_LAWS = ("lqr-blind", "lqr-aware")
ENGINE_OFF_CLASS = ("engine-off", "engine-off-rule", "optimal-engine-off")

ROW_FIELDS = ("mission", "seed", "policy", "fuel_used_l", "fuel_left_pct", "soc_start", "soc_end",
              "fuel_used_corrected_l", "gap_to_optimal_pct", "saving_vs_passive_pct", "saving_vs_gen_only_pct",
              "tracking_rms_m", "violations_s", "undervoltage_s", "gen_overcurrent_s", "charge_overcurrent_s",
              "discharge_overcurrent_s", "soc_low_s", "thrust_saturated_s", "load_energy_wh", "engine_off_s",
              "restarts", "lambda", "lambda_surplus", "wall_ms_per_step", "execution")


class EvaluationError(ValueError):
    """Infeasible or inconsistent benchmark input; the message names the constraint."""


@dataclass
class Flight:
    """One flown mission: summary numbers and 1-s traces for plots."""

    mission: str
    seed: int
    policy: str
    fuel_used_kg: float
    fuel_left_kg: float
    soc_start: float
    soc_end: float
    tracking_rms_m: float
    violations: dict
    load_energy_j: float
    engine_off_s: float
    restarts: int
    wall_s_per_step: float
    trace: dict = field(default_factory=dict)      # t_s, load_w, gen_w, batt_w, soc, fuel_used_l (1 s means)


def check_feasible(params: HybridParams, mission: ms.Mission) -> None:
    """Limits that make a mission impossible before anything flies: the generator below hover power (the battery
    cannot sustain a charge-neutral mission then)."""
    ap = params.airframe
    m0 = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
    p_hover = float(hover_electrical_power_w(m0, ap))
    if params.generator.rated_power_w < p_hover:
        raise EvaluationError(f"generator rating {params.generator.rated_power_w:.0f} W is below the hover power "
                              f"{p_hover:.0f} W at the take-off mass {m0:.1f} kg ({mission.name} cannot be "
                              f"flown charge-sustaining)")
    if not params.battery.soc_min < params.battery.soc_max:
        raise EvaluationError(f"battery SOC window [{params.battery.soc_min}, {params.battery.soc_max}] is empty")


def yaw_for(vel_ref, yaw_prev: float) -> float:
    """The flight's yaw: facing the reference velocity when it moves faster than 1 m/s, else held."""
    if math.hypot(vel_ref[0], vel_ref[1]) > 1.0:
        return math.atan2(vel_ref[1], vel_ref[0])
    return yaw_prev


def reference_speed_limit_m_s(mission: ms.Mission) -> float:
    """The horizontal speed the tracking cascade may use: the legs' fastest speed plus room to make up lag."""
    return 1.2 * max(w.speed_m_s for w in mission.waypoints) + 1.0


def fly(mission: ms.Mission, params: HybridParams, policy: dp.DispatchPolicy, soc0: float = 0.8,
        forecast_w: np.ndarray | None = None, lateral=None, wind: WindParams | None = None,
        duration_s: float | None = None, label: str | None = None,
        design_params: HybridParams | None = None) -> Flight:
    """Fly ``mission`` on a fresh :class:`sitl.plant.Plant` with ``policy`` dispatching the battery every 0.1 s.
    ``design_params`` (default ``params``) is the model the lateral law is designed on (an identified one)."""
    wind = mission.wind if wind is None else wind
    plant = Plant(params, seed=mission.seed, wind=wind, soc0=soc0)
    ap = Autopilot()
    duration = mission.duration_s if duration_s is None else float(duration_s)
    policy.reset(params, soc0, forecast_w, PLAN_DT_S, duration)
    if lateral is not None:
        lateral.reset(mission, params if design_params is None else design_params, CONTROL_DT_S)
    speed_limit = reference_speed_limit_m_s(mission)
    release_t = ms.payload_release_time_s(mission)
    released = False
    bp, gp, ap_p = params.battery, params.generator, params.airframe
    v_min = bp.undervoltage_cell_v * bp.n_series
    n = int(round(duration / CONTROL_DT_S))
    per = int(round(PLAN_DT_S / CONTROL_DT_S))
    viol = dict(undervoltage_s=0.0, gen_overcurrent_s=0.0, charge_overcurrent_s=0.0, discharge_overcurrent_s=0.0,
                soc_low_s=0.0, thrust_saturated_s=0.0, violations_s=0.0)
    load_fine = np.zeros(n)
    tr = {k: np.zeros(int(math.ceil(n / per))) for k in ("load_w", "gen_w", "batt_w", "soc", "fuel_used_l",
                                                              "engine_rpm", "fuel_flow_l_h")}
    err2 = 0.0
    load_j = 0.0
    off_s = 0.0
    restarts = 0
    was_on = True
    yaw = 0.0
    state = plant.state
    wall = 0.0
    for k in range(n):
        t = k * CONTROL_DT_S
        pos_ref, vel_ref = ms.reference(mission, t)
        acc = ap.position_control(state, pos_ref, vel_ff_m_s=vel_ref, dt_s=CONTROL_DT_S, speed_xy_m_s=speed_limit)
        if lateral is not None and not state.on_ground:
            acc[:2] = lateral.accel_xy(state, t)
        yaw = yaw_for(vel_ref, yaw)
        obs = dp.Observation(t, CONTROL_DT_S, state.load_power_w, state.gen_power_w, state.batt_power_w, state.soc,
                             state.batt_voltage_v, state.bus_voltage_v, state.engine_rpm, state.engine_on,
                             plant.fuel_kg, state.mass_kg)
        w0 = time.perf_counter()
        engine, rpm = policy.engine_command(obs)
        setpoint = policy.dispatch(obs)
        gen = policy.generator_setpoint(obs)
        wall += time.perf_counter() - w0
        release = False
        if release_t is not None and not released and t >= release_t:
            release = released = True
        state = plant.step(Command(acc, yaw, setpoint, engine, rpm, release, gen), CONTROL_DT_S)
        e = state.pos_ned_m - pos_ref
        err2 += float(e @ e)
        load_j += state.load_power_w * CONTROL_DT_S
        load_fine[k] = state.load_power_w
        if not state.engine_on:
            off_s += CONTROL_DT_S
        if state.engine_on and not was_on:
            restarts += 1
        was_on = state.engine_on
        flags = (state.bus_voltage_v < v_min and not state.on_ground,
                 state.gen_current_a > gp.max_current_a + 0.5,
                 state.batt_current_a < -bp.max_charge_a * 1.01,
                 state.batt_current_a > bp.max_discharge_a * 1.01,
                 state.soc < bp.soc_min,
                 state.thrust_n >= ap_p.max_thrust_n * 0.999)
        for name, bad in zip(("undervoltage_s", "gen_overcurrent_s", "charge_overcurrent_s",
                              "discharge_overcurrent_s", "soc_low_s", "thrust_saturated_s"), flags):
            if bad:
                viol[name] += CONTROL_DT_S
        if any(flags):
            viol["violations_s"] += CONTROL_DT_S
        j = k // per
        tr["load_w"][j] += state.load_power_w / per
        tr["gen_w"][j] += state.gen_power_w / per
        tr["batt_w"][j] += state.batt_power_w / per
        tr["engine_rpm"][j] += state.engine_rpm / per
        tr["fuel_flow_l_h"][j] += state.fuel_flow_l_h / per
        tr["soc"][j] = state.soc
        tr["fuel_used_l"][j] = state.fuel_used_l
    tr["t_s"] = np.arange(tr["soc"].size) * PLAN_DT_S
    tr["load_fine_w"] = load_fine
    return Flight(mission.name, mission.seed, label or policy.name, plant.fuel_used_kg, plant.fuel_kg, soc0,
                  state.soc, math.sqrt(err2 / max(n, 1)), viol, load_j, off_s, restarts, wall / max(n, 1), tr)


def forecast_load(mission: ms.Mission, params: HybridParams, soc0: float = 0.8) -> np.ndarray:
    """The mission-plan load forecast, W per second: the mission flown with the mean wind only (no turbulence),
    generator following the load."""
    calm = WindParams(mission.wind.mean_ned_m_s, 0.0, mission.wind.min_airspeed_m_s)
    f = fly(mission, params, dp.GenOnly(), soc0, None, wind=calm)
    return f.trace["load_w"]


def _lateral(name: str):
    from companion.lateral import make_lateral_law
    return make_lateral_law(name)


def evaluate_group(mission_name: str, seed: int, policies: tuple[str, ...], params: HybridParams,
                   soc0: float = 0.8, traces: bool = False, design_params: HybridParams | None = None,
                   plan_load: str = "plant", mission: ms.Mission | None = None) -> list[dict]:
    """All ``policies`` on one (mission, seed); returns CSV rows (and traces under key ``_trace`` if asked).

    ``plan_load``: what the policies' mission-plan load forecast comes from: ``"plant"`` (the plant flown in the
    mean wind, :func:`forecast_load`) or ``"identified"`` (the identified load model in ``design_params``,
    :func:`forecast_from_load_model`). The clairvoyant bound always plans on the plant's real load. ``mission``
    replaces the named one (a planned flight, :func:`evaluate_plan`)."""
    mission = ms.get_mission(mission_name, seed) if mission is None else mission
    check_feasible(params, mission)
    if plan_load == "identified":
        if design_params is None:
            raise EvaluationError("plan_load 'identified' needs the identified model (design_params)")
        forecast = forecast_from_load_model(mission, design_params)
    elif plan_load == "plant":
        forecast = forecast_load(mission, params, soc0)
    else:
        raise EvaluationError(f"plan_load must be 'plant' or 'identified', got {plan_load!r}")
    flights: dict[str, Flight] = {}
    ref = fly(mission, params, dp.GenOnly(), soc0, forecast)
    flights["gen-only"] = ref
    clair = ref.trace["load_w"]
    try:
        lp = opt.optimal_dispatch_lp(clair, PLAN_DT_S, params, soc0)
    except ValueError as exc:
        raise EvaluationError(f"{mission.name} seed {seed}: {exc}") from None
    try:
        lam, lam_surplus = opt.end_energy_prices(clair, PLAN_DT_S, params, soc0, base=lp)
    except ValueError:                                  # soc0 at a window edge: the dual is all there is
        lam = lam_surplus = lp.lam if math.isfinite(lp.lam) else opt.default_equivalence(params, soc_ref=soc0)
    executions: dict[str, str] = {}
    for name in policies:
        if name in flights:
            continue
        if name == "optimal":
            # the clairvoyant LP optimum executed two ways (three on a variable-speed genset), the best one kept: its
            # generator-power plan (the engine sees the planned power, the battery takes the rest) and its co-state
            # through the Hamiltonian each period (PMP: the sub-second load is dispatched too). Which one wins
            # depends on the genset: a variable-speed engine prefers the smooth plan, a fixed-speed one the co-state.
            a = fly(mission, params, dp.Planned(lp.generator_power_w, lp.soc, PLAN_DT_S, "optimal"), soc0, forecast)
            b = fly(mission, params, dp.PlannedCostate(lp.costate, lp.soc, PLAN_DT_S, "optimal"), soc0, forecast)
            runs = {"plan": a, "costate": b}
            if params.engine.speed_mode == "variable":
                # on a variable-speed genset also the LP's plan with the engine-speed set points that spare the
                # governor's transients (companion.genset_plan, made on the same clairvoyant load)
                runs["genset-plan"] = fly(mission, params, dp.make_policy("genset-plan"), soc0, clair,
                                          label="optimal")
            cost = {k: opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, params, lam, lam_surplus)
                    for k, f in runs.items()}
            best = min(cost, key=cost.get)
            flights[name] = runs[best]
            executions[name] = best
        elif name == "optimal-engine-off":
            try:
                r = opt.optimal_dispatch_dp_onoff(clair, PLAN_DT_S, params, soc0)
            except ValueError as exc:
                raise EvaluationError(f"{mission.name} seed {seed}: {exc}") from None
            pol = dp.PlannedOnOff(r, PLAN_DT_S)
            flights[name] = fly(mission, params, pol, soc0, forecast)
        elif name in LATERAL_LAWS:
            flights[name] = fly(mission, params, dp.Passive(), soc0, forecast, lateral=_lateral(name), label=name,
                                design_params=design_params)
        else:
            flights[name] = fly(mission, params, dp.make_policy(name), soc0, forecast)
    rows = []
    corr = {k: opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, params, lam, lam_surplus)
            for k, f in flights.items()}
    if "optimal-engine-off" in corr and "optimal" in corr and corr["optimal"] < corr["optimal-engine-off"]:
        # never stopping is one of the on/off plans: the on/off bound is the better of the two clairvoyant flights
        # (the DP plans on the plant's map on a grid, the LP on PWL lines: either may come out ahead by ~0.1 %)
        flights["optimal-engine-off"] = flights["optimal"]
        corr["optimal-engine-off"] = corr["optimal"]
        executions["optimal-engine-off"] = "engine-on " + executions.get("optimal", "")
    executions.setdefault("optimal-engine-off", "dp")
    rho = params.fuel.density_kg_l
    tank_kg = params.fuel.tank_l * rho
    for name in policies:
        f = flights[name]
        c = corr[name]
        bound = corr.get("optimal-engine-off") if name in ENGINE_OFF_CLASS else corr.get("optimal")
        row = dict(mission=mission.name, seed=seed, policy=name, fuel_used_l=f.fuel_used_kg / rho,
                   fuel_left_pct=100.0 * f.fuel_left_kg / tank_kg, soc_start=f.soc_start, soc_end=f.soc_end,
                   fuel_used_corrected_l=c / rho,
                   gap_to_optimal_pct=(100.0 * (c - bound) / bound) if bound else float("nan"),
                   saving_vs_passive_pct=(100.0 * (corr["passive"] - c) / corr["passive"])
                   if "passive" in corr else float("nan"),
                   saving_vs_gen_only_pct=100.0 * (corr["gen-only"] - c) / corr["gen-only"],
                   tracking_rms_m=f.tracking_rms_m, load_energy_wh=f.load_energy_j / 3600.0,
                   engine_off_s=f.engine_off_s, restarts=f.restarts, **{"lambda": lam},
                   lambda_surplus=lam_surplus,
                   wall_ms_per_step=1e3 * f.wall_s_per_step, execution=executions.get(name, ""),
                   **f.violations)
        bad = [k for k in ("fuel_used_l", "soc_end", "fuel_used_corrected_l", "tracking_rms_m")
               if not math.isfinite(row[k])]
        if bad:                                   # never a silent NaN table
            raise EvaluationError(f"{mission.name} seed {seed} {name}: {', '.join(bad)} not finite (the plant or "
                                  f"the policy diverged)")
        if traces:
            row["_trace"] = f.trace
        rows.append(row)
    return rows


def evaluate_plan(nominal: ms.Mission, planned: ms.Mission, policies, params: HybridParams, soc0: float = 0.8,
                  traces: bool = False) -> list[dict]:
    """``companion evaluate --plan``: the nominal and the planned flight of one plan (same path, wind seed and SOC
    rules; each lasting until 10 s after its last waypoint), every policy on each; rows with a ``flight`` column
    (``nominal`` / ``planned``) and the planned flight's saving against the nominal one of the same policy."""
    rows = []
    for flight, m in (("nominal", nominal), ("planned", planned)):
        for r in evaluate_group(m.name, m.seed, tuple(policies), params, soc0, traces, mission=m):
            r["flight"] = flight
            r["path_time_s"] = ms.path_time_s(m)
            rows.append(r)
    nom = {r["policy"]: r["fuel_used_corrected_l"] for r in rows if r["flight"] == "nominal"}
    for r in rows:
        base = nom.get(r["policy"])
        r["saving_vs_nominal_pct"] = 100.0 * (base - r["fuel_used_corrected_l"]) / base if base else float("nan")
    return rows


def evaluate(missions, policies, seeds: int, params: HybridParams, soc0: float = 0.8, workers: int | None = None,
             traces: bool = False, progress=None, design_params: HybridParams | None = None,
             scheduler: str | None = None, cache_dir: str | None = None) -> list[dict]:
    """Every (mission, seed) group of one parameter set (:func:`evaluate_sets` with one set; rows without a
    ``params`` key)."""
    rows = evaluate_sets([(None, params, design_params)], missions, policies, seeds, soc0, workers, traces,
                         progress, scheduler, cache_dir)
    for r in rows:
        r.pop("params", None)
    return rows


def code_digest() -> str:
    """The sources every figure depends on (companion, sitl, logtools): a cached group made by other code is not
    reused."""
    from infra.provenance import tool_build
    return tool_build("companion", "sitl", "infra")


def group_key(mission: str, seed: int, policies, params: HybridParams, soc0: float, traces: bool,
              design_params: HybridParams | None, plan_load: str = "plant") -> str:
    """What a group's rows are a function of, as a digest (dataclass reprs hold every field)."""
    import hashlib
    text = repr((mission, seed, tuple(policies), params, float(soc0), bool(traces), design_params, code_digest())
                + ((plan_load,) if plan_load != "plant" else ()))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def evaluate_sets(sets, missions, policies, seeds: int, soc0: float = 0.8, workers: int | None = None,
                  traces: bool = False, progress=None, scheduler: str | None = None,
                  cache_dir: str | None = None) -> list[dict]:
    """Every (parameter set, mission, seed) group; ``sets`` is a list of ``(name, params, design_params)`` or
    ``(name, params, design_params, plan_load)`` (:func:`evaluate_group`).

    Groups run in this process with ``workers=1`` (and one set, one group per worker otherwise), else as one Dask job
    each on a local cluster of ``workers`` processes (default: the CPU count) or on the cluster at ``scheduler``
    (:class:`infra.cluster.Cluster`). Rows come back in (set, mission, seed) order, each with key ``params`` = the
    set's name, whatever order the groups finish in. With ``cache_dir`` each finished group is kept there (pickled
    rows, written atomically) under :func:`group_key`, and a later call reuses it: a killed sweep resumes where it
    stopped. A group that fails twice raises (a table with a hole would not compare policies fairly).
    ``progress(mission, seed, kept)`` is called as each group is done."""
    import pickle

    from infra.cluster import Cluster, JobFailure

    jobs, names = [], {}
    for name, params, design, *plan in sets:
        for m in missions:
            for s in range(seeds):
                args = (m, s, tuple(policies), params, soc0, traces, design, *plan)
                key = f"{name or 'params'}-{m}-seed{s}"
                jobs.append((key, args))
                names[key] = name
    results: dict[str, list[dict]] = {}
    cached: dict[str, str] = {}
    if cache_dir:
        os.makedirs(cache_dir, exist_ok=True)
        for key, args in jobs:
            path = os.path.join(cache_dir, group_key(*args) + ".pkl")
            cached[key] = path
            try:
                with open(path, "rb") as f:
                    results[key] = pickle.load(f)
            except (OSError, EOFError, pickle.UnpicklingError):
                continue
            if progress:
                progress(args[0], args[1], True)
    todo = [(k, a) for k, a in jobs if k not in results]
    args_of = dict(jobs)

    def done(key, out) -> None:
        if isinstance(out, JobFailure):
            raise EvaluationError(f"evaluate group {key} failed twice: {out.error}")
        results[key] = out
        if key in cached:
            _write_pickle(out, cached[key])
        if progress:
            progress(args_of[key][0], args_of[key][1], False)

    if todo:
        n_workers = max(1, min(len(todo), workers or os.cpu_count() or 1))
        if scheduler is None and n_workers == 1:
            for key, a in todo:
                done(key, evaluate_group(*a))
        else:
            with Cluster(workers=None if scheduler else n_workers, scheduler=scheduler) as cluster:
                cluster.map(evaluate_group, todo, done)
    rows = []
    for key, _ in jobs:
        for r in results[key]:
            rows.append({**r, "params": names[key]})
    return rows


def _write_pickle(obj, path: str) -> None:
    import pickle

    from infra.files import replacing
    with replacing(path, ".pkl") as tmp, open(tmp, "wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)


def thesis_markdown(params: HybridParams, rows: list[dict], mission_name: str = "M1",
                    soc0_values=(0.80, 0.60, 0.40, 0.25)) -> str:
    """``--thesis``: the thesis's dispatch rules (battery allowed to empty, initial-SOC sweep of figs. 6.7-6.12) on
    the load of ``mission_name`` flown generator-only, printed next to the thesis's 34.56 % / 50.05 % and then
    corrected (:mod:`companion.thesis_repro`); and the lateral-law rows of ``rows`` next to its 3.5-4.5 %.

    Savings are given two ways: % of the generator-only fuel of the same flight (the mission's own fuel) and % of
    the initial fuel in the tank (the thesis's wording); the thesis does not state its tank's content, so the
    second is only as meaningful as the tank size. The sweep stops at 0.25, not soc_min: take-off draws above the
    generator rating, which an empty pack cannot cover (the charge-sustaining optimum is then infeasible).
    """
    from companion import thesis_repro as tr
    mission = ms.get_mission(mission_name, 0)
    load = fly(mission, params, dp.GenOnly(), 0.8).trace["load_w"]
    trows = tr.thesis_reproduction(load, PLAN_DT_S, params, soc0_values)
    tank_kg = params.fuel.tank_l * params.fuel.density_kg_l
    out = [f"**Thesis reproduction: dispatch rules on {mission.name} (seed 0), tank {params.fuel.tank_l:.2f} L**", "",
           tr.markdown_table(trows), "",
           "| policy | SOC0 | saved, % of the tank (thesis wording) | saved, λ-corrected, % of the tank |",
           "|---|---|---|---|"]
    for r in trows:
        raw = 100.0 * (r["fuel_gen_only_kg"] - r["fuel_kg"]) / tank_kg
        corr = 100.0 * (r["fuel_gen_only_kg"] - r["fuel_corrected_kg"]) / tank_kg
        out.append(f"| {r['policy']} | {r['soc0']:.2f} | {raw:.2f} | {corr:.2f} |")
    lat = {r["policy"]: r for r in rows if r["mission"] == mission.name and r["seed"] == 0}
    out += ["", f"**Thesis reproduction: lateral laws on {mission.name} (battery passive)**", "",
            "| law | thesis claim % | saving vs baseline autopilot, raw % | corrected % | tracking RMS m |",
            "|---|---|---|---|---|"]
    base = lat.get("passive")
    for name, claim in (("lqr-blind", tr.THESIS_CLAIMS["lqr_blind_pct"]),
                        ("lqr-aware", tr.THESIS_CLAIMS["lqr_aware_pct"])):
        r = lat.get(name)
        if r is None or base is None:
            out.append(f"| {name} | {claim} | – | – | – |")
            continue
        raw = 100.0 * (base["fuel_used_l"] - r["fuel_used_l"]) / base["fuel_used_l"]
        corr = 100.0 * (base["fuel_used_corrected_l"] - r["fuel_used_corrected_l"]) / base["fuel_used_corrected_l"]
        out.append(f"| {name} | {claim} | {raw:+.2f} | {corr:+.2f} | {r['tracking_rms_m']:.2f} |")
    return "\n".join(out) + "\n"


_MODEL_KEYS = ("dry_mass_kg", "b_x_n_s_m", "b_y_n_s_m", "cda_x_m2", "cda_y_m2", "blend_lo_m_s", "blend_hi_m_s")
_FUEL_KEYS = ("alpha_kg_j", "beta_kg_j", "gamma_kg_j")
#: The load equation's airframe fields (sitl.model.rotor.load_power_w) a params.json's ``load_model_params`` sets,
#: with the range each must be in.
_LOAD_KEYS = (("figure_of_merit", lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
              ("eta_motor_esc", lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
              ("avionics_power_w", lambda v: v >= 0.0, "≥ 0"),
              ("rotor_area_total_m2", lambda v: v > 0.0, "> 0"),
              ("induced_kappa", lambda v: v >= 1.0, "≥ 1 (momentum theory is the ideal)"),
              ("tip_speed_m_s", lambda v: v > 0.0, "> 0"),
              ("mass_kg", lambda v: 0.1 <= v <= 500.0, "in [0.1, 500] kg"))


def _number(table: dict, k: str, where: str, name: str) -> float:
    v = table.get(k)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise EvaluationError(f"{where}: {name}.{k} must be a finite number, got {v!r}")
    return float(v)


def design_params_from_identified(model: dict, params: HybridParams, where: str = "params.json") -> HybridParams:
    """The plant parameters with the airframe the lateral laws design on replaced by an identified model
    (``logtools identify --model hybrid`` output: its ``hybrid_model_params``). Inconsistent content raises
    :class:`EvaluationError` naming the field and the constraint it breaks.

    A log without fuel (``"fuel_identified": false``) gives null fuel coefficients (α, β, γ must then all be null)
    and ``load_model_params`` (required then; null when the log had no power channel): the identified load
    equation's fields (figure of merit, η, P_aux, rotor area, κ, tip speed) replace the airframe's too, so
    :func:`forecast_from_load_model` plans the dispatch on it. Use :func:`has_load_model` to tell."""
    if not isinstance(model, dict) or model.get("model") != "hybrid":
        raise EvaluationError(f"{where}: not a hybrid-model identification (\"model\" must be \"hybrid\"; the "
                              f"thesis model's printed equations cannot be linearised for the corrected laws)")
    hmp = model.get("hybrid_model_params")
    if not isinstance(hmp, dict):
        raise EvaluationError(f"{where}: no \"hybrid_model_params\" table")
    fuel = model.get("fuel_identified", True)
    if not isinstance(fuel, bool):
        raise EvaluationError(f"{where}: fuel_identified must be true or false, got {fuel!r}")
    vals = {k: _number(hmp, k, where, "hybrid_model_params") for k in _MODEL_KEYS}
    for k in _FUEL_KEYS:
        if fuel:
            vals[k] = _number(hmp, k, where, "hybrid_model_params")
        elif hmp.get(k) is not None:
            raise EvaluationError(f"{where}: hybrid_model_params.{k} is {hmp.get(k)!r} but fuel_identified is "
                                  f"false (a model without fuel has no fuel coefficients: null)")
    rules = [("dry_mass_kg", 0.5 <= vals["dry_mass_kg"] <= 500.0, "in [0.5, 500] kg"),
             ("b_x_n_s_m", vals["b_x_n_s_m"] > 0.0, "> 0 (drag must damp)"),
             ("b_y_n_s_m", vals["b_y_n_s_m"] > 0.0, "> 0 (drag must damp)"),
             ("cda_x_m2", vals["cda_x_m2"] >= 0.0, "≥ 0"), ("cda_y_m2", vals["cda_y_m2"] >= 0.0, "≥ 0"),
             ("blend_hi_m_s", vals["blend_hi_m_s"] > vals["blend_lo_m_s"] >= 0.0, "> blend_lo_m_s ≥ 0")]
    if fuel:
        # α and β (fuel per unit of thrust work) are often not told from 0 on a short log: a negative estimate
        # within two of its standard deviations of 0 is 0, not an error (the identification's own "params" hold
        # the std); one further below stays an error
        for k, name in (("alpha_kg_j", "alpha"), ("beta_kg_j", "beta")):
            std = ((model.get("params") or {}).get(name) or {}).get("std")
            if vals[k] < 0.0 and isinstance(std, (int, float)) and math.isfinite(std) and vals[k] >= -2.0 * std:
                vals[k] = 0.0
        rules += [("gamma_kg_j", vals["gamma_kg_j"] > 0.0, "> 0 (a discharging battery must reduce fuel flow)"),
                  ("alpha_kg_j", vals["alpha_kg_j"] >= 0.0, "≥ 0 (thrust work cannot make fuel)"),
                  ("beta_kg_j", vals["beta_kg_j"] >= 0.0, "≥ 0 (thrust work cannot make fuel)")]
    for k, ok, what in rules:
        if not ok:
            raise EvaluationError(f"{where}: hybrid_model_params.{k} = {vals[k]:g} must be {what}")
    lmp = model.get("load_model_params")
    load = {}
    if "load_model_params" not in model and not fuel:
        raise EvaluationError(f"{where}: no \"load_model_params\" (a model without fuel carries its load model "
                              f"there, or null when the log had none)")
    if lmp is not None:
        if not isinstance(lmp, dict):
            raise EvaluationError(f"{where}: load_model_params must be a table, got {type(lmp).__name__}")
        for k, ok, what in _LOAD_KEYS:
            load[k] = _number(lmp, k, where, "load_model_params")
            if not ok(load[k]):
                raise EvaluationError(f"{where}: load_model_params.{k} = {load[k]:g} must be {what}")
    a = params.airframe
    fuel_kg = params.fuel.tank_l * params.fuel.density_kg_l
    # without fuel the identified mass is the whole vehicle's (fuel included, whatever it was)
    ident_mass = vals["dry_mass_kg"] + (fuel_kg if fuel else 0.0)
    plant_mass = a.dry_mass_kg + a.payload_kg + fuel_kg
    if not 0.5 * plant_mass <= ident_mass <= 2.0 * plant_mass:
        raise EvaluationError(f"{where}: identified take-off mass {ident_mass:.1f} kg is not within a factor 2 of "
                              f"the plant's {plant_mass:.1f} kg (a model of another aircraft?)")
    air = dataclasses.replace(a, drag_b_x_n_s_m=vals["b_x_n_s_m"], drag_b_y_n_s_m=vals["b_y_n_s_m"],
                              drag_cda_x_m2=vals["cda_x_m2"], drag_cda_y_m2=vals["cda_y_m2"],
                              drag_blend_lo_m_s=vals["blend_lo_m_s"], drag_blend_hi_m_s=vals["blend_hi_m_s"])
    if load:
        air = dataclasses.replace(air, **{k: v for k, v in load.items() if k != "mass_kg"})
    return dataclasses.replace(params, airframe=air)


def has_load_model(model: dict) -> bool:
    """Whether a params.json carries an identified load model (``load_model_params``)."""
    return isinstance(model, dict) and isinstance(model.get("load_model_params"), dict)


def forecast_from_load_model(mission: ms.Mission, params: HybridParams, dt_s: float = PLAN_DT_S,
                             response_s: float = 2.0) -> np.ndarray:
    """The mission-plan load forecast, W per ``dt_s``, from the load equation (:func:`sitl.model.rotor.load_power_w`)
    of ``params.airframe`` (an identified load model, :func:`design_params_from_identified`) along the mission
    reference: its velocity, the mean wind, the take-off mass with a full tank (the payload dropped when the mission
    drops it) and an acceleration that is the reference's smoothed over ``response_s`` (the position cascade does
    not follow a step in the reference velocity at once)."""
    from sitl.model.rotor import load_power_w

    ap = params.airframe
    fine = CONTROL_DT_S
    vel, acc = ms.reference_motion(mission, fine, response_s)
    n = len(vel)
    wind = np.asarray(mission.wind.mean_ned_m_s, float)
    m0 = ap.dry_mass_kg + ap.payload_kg + params.fuel.tank_l * params.fuel.density_kg_l
    release = ms.payload_release_time_s(mission)
    load = np.empty(n)
    for i in range(n):
        m = m0 - (ap.payload_kg if release is not None and i * fine >= release else 0.0)
        load[i] = load_power_w(m, vel[i] - wind, acc[i], ap)
    per = max(1, int(round(dt_s / fine)))
    n_out = int(math.ceil(n / per))
    return np.array([load[j * per:(j + 1) * per].mean() for j in range(n_out)])
