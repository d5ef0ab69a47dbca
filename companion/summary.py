"""What a flight over the link reports: :class:`FlightStats` (what the control loop accumulates each period),
:func:`flight_summary` (the summary of one flight, :attr:`companion.loop.FlightResult.summary`),
:func:`download_failure_summary` (the short one when the vehicle's mission could not be downloaded) and
:func:`write_summary` (``companion run``'s stdout and ``--summary`` file).

Keys of :func:`flight_summary`: fuel_used_l (EFI_STATUS, from the mission start: the takeoff command with --takeoff),
fuel_used_corrected_l (:func:`companion.optimal.corrected_fuel_kg` at the plan's end-energy prices, ``lambda`` /
``lambda_surplus``), soc_start/soc_end (the loop's estimate), soc_reported_end (the pack's own), tracking_rms_m
(position after each period against the reference the setpoint was made for, as the harness scores it),
tracking_along_mean_m / tracking_along_rms_m / tracking_cross_rms_m (its horizontal part along the reference's travel, >
0 ahead, and across it, over the periods the reference moves faster than 0.5 m/s: a mean along-track error is a lag),
wind_mean_ne_m_s (the mean of the WIND the vehicle sent, north/east: what the aware law's preview was given),
violations_s (the harness's flags that telemetry can see: thrust saturation it cannot) and violations (each flag),
loop_overruns (a period whose work ended after the next period's deadline) and overruns (the first
:data:`OVERRUN_LOG_MAX` of them: reference time, the monotonic deadline, how late the work ended, how late the loop
woke, the work's wall time), plan_late, control_period_s, deaf_count / deaf_max_ms (the companion's own stalls,
:meth:`companion.link.Link.poll`), latency_p50/p99_ms (telemetry complete or wake-up → setpoints sent), rtt_p50/p99_ms
(lockstep: tick sent → its LOCAL_POSITION_NED), jitter_p50/p99_ms (real time), wall_s / setup_s / loop_wall_s,
speed_x_real_time (reference seconds flown per wall second of the loop, set-up excluded), policy, lateral, mission,
seed, run, exit_code, reason, lockstep, duration_s, flown_s (reference seconds, the --takeoff climb included), takeoff_s
(that climb, as the vehicle flew it; None without --takeoff), steps, link_counters (stale/duplicate packets dropped,
...), estimator_outliers (measurement groups the estimator's chi-square gate rejected), estimator_step_ms_p99 (its step
time), estimator (its other counters, and the process noise its innovations matched at the end), lateral_state,
lateral_design_model ("identified" / "plant", None without a lateral law), lateral_design_source, dispatch_plan_load
("plant" / "identified": what the dispatch's load forecast came from), mission_source, mission_duration_s,
setpoints_sent, battery_setpoints_sent and generator_setpoints_sent (HBS_GEN), vehicle_clock_ratio (vehicle seconds per
wall second the loop was paced by in the set-up: a SITL's speed-up, 1 in real time), vehicle_pace_ratio (the same over
the flight's last 5 s of the vehicle's clock: a SITL faster than real time is paced again as its speed changes),
battery_transport / engine_transport (how the setpoints travelled), generator_fields (how the vehicle's
GENERATOR_STATUS was read: companion.telemetry's GENERATOR_FIELDS, from its GEN_TYPE), battery_echo_count /
battery_echo_last_w (the ArduPilot script's HBS_W reports of the setpoint it applied, None passive), plan_* (a
--plan flight: plan_prediction and plan_prediction_lateral say which of the plan's predictions it is compared with:
the genset's side and the lateral law's). A value that is not finite is None (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field

import numpy as np

from companion import optimal as opt
from companion.mission_plan import VEHICLE_MISSION
from infra.files import replacing

__all__ = ["FlightStats", "flight_summary", "download_failure_summary", "write_summary", "OVERRUN_LOG_MAX"]

OVERRUN_LOG_MAX = 100


@dataclass
class FlightStats:
    """What the loop accumulates over a flight, for the summary."""

    err2: float = 0.0                 # sum of squared tracking errors, m^2
    n_err: int = 0
    along_sum: float = 0.0            # horizontal error along the reference's travel (> 0: ahead), m, moving only
    along2: float = 0.0
    cross2: float = 0.0               # and across it, squared, m^2
    n_moving: int = 0                 # periods with a reference ground speed above 0.5 m/s
    wind_sum_ne: np.ndarray = field(default_factory=lambda: np.zeros(2))   # the WIND the aware law was given
    latencies_ms: list = field(default_factory=list)
    rtts_ms: list = field(default_factory=list)
    jitter_ms: list = field(default_factory=list)
    overruns: int = 0
    overrun_log: list = field(default_factory=list)     # the first OVERRUN_LOG_MAX overruns
    plan_late: int = 0
    steps: int = 0
    viol: dict = field(default_factory=lambda: dict(undervoltage_s=0.0, gen_overcurrent_s=0.0,
                                                     charge_overcurrent_s=0.0, discharge_overcurrent_s=0.0,
                                                     soc_low_s=0.0, violations_s=0.0))
    batt_sent_w: list = field(default_factory=list)

    def record_overrun(self, **entry) -> None:
        """Count an overrun; keep its ``entry`` if it is among the first :data:`OVERRUN_LOG_MAX`."""
        self.overruns += 1
        if len(self.overrun_log) < OVERRUN_LOG_MAX:
            self.overrun_log.append(entry)


def percentile(values, q: float) -> float:
    """The ``q``-th percentile of ``values``; NaN for none."""
    return float(np.percentile(values, q)) if len(values) else math.nan


def _json_ready(out: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def _plan_keys(plan: dict | None, corrected_l: float, speed_commanded: bool = True,
               lateral: str = "vehicle") -> dict:
    """A flight of ``companion run --plan``: what the plan predicted (SOC-corrected fuel, path time) and how far the
    flown corrected fuel is from it, %. ``speed_commanded`` False (the link carried no speed set point): a
    variable-speed plan's prediction on the engine's own governor schedule (``fuel_corrected_own_governor_l``);
    ``lateral`` the law flown: for the one the plan also predicts (``companion.planner.PREDICTED_LAW``) its
    prediction (``fuel_corrected_lqr_aware_l``, ...), else the cascade's (the vehicle's own position controller, as
    ``companion evaluate`` flies it). ``plan_prediction`` names the genset's side, ``plan_prediction_lateral`` the
    motion's ("cascade" also for a plan written before the law was predicted)."""
    if plan is None:
        return {}
    pred = (plan.get("predicted") or {}).get("planned") or {}
    which = "scheduled"
    want = pred.get("fuel_corrected_l")
    own = pred.get("fuel_corrected_own_governor_l")
    if not speed_commanded and isinstance(own, (int, float)):
        want, which = own, "own-governor"
    motion = "cascade"
    key = lateral.replace("-", "_")
    law_key = f"fuel_corrected_{key}_l" if which == "scheduled" else f"fuel_corrected_own_governor_{key}_l"
    if lateral != "vehicle" and isinstance(pred.get(law_key), (int, float)):
        want, motion = pred[law_key], lateral
    want = float(want) if isinstance(want, (int, float)) else math.nan
    off = 100.0 * (corrected_l - want) / want if math.isfinite(corrected_l) and want > 0 else math.nan
    return dict(plan_predicted_fuel_corrected_l=want, plan_prediction=which, plan_prediction_lateral=motion,
                plan_path_time_s=pred.get("path_time_s"), plan_flown_vs_predicted_pct=off,
                plan_time_rule=(plan.get("time_rule") or {}).get("kind"))


def flight_summary(*, cfg, mission, label: str, lateral: str, exit_code: int, reason: str, duration_s: float, period_s: float,
                   stats: FlightStats, link, estimator, params, fuel0_l: float, soc_start: float, soc_end: float,
                   prices: tuple[float, float] | None, lateral_law_flown: bool, flown_s: float, wall_s: float,
                   setup_s: float, clock_ratio: float = 1.0, takeoff_s: float | None = None,
                   pace_ratio: float = 1.0) -> dict:
    """The summary of one flight (the keys in the module docstring).

    ``cfg``: the flight's :class:`companion.loop.RunConfig`; ``mission`` the mission flown; ``label`` the run's
    name; ``lateral`` the lateral law flown (``"vehicle"``: the vehicle's own controller); ``link`` the
    :class:`companion.link.Link` it was flown over (its telemetry, counters and what it sent); ``estimator`` the
    :class:`companion.estimator.OnlineEstimator`; ``fuel0_l`` the EFI fuel used at the mission start, l;
    ``prices`` (deficit, surplus) end-energy prices of the plan, None when no plan was made (the flight ended in
    its set-up); ``lateral_law_flown`` whether a lateral law (lqr-*) was made for the flight; ``flown_s`` reference
    seconds flown (from the takeoff command with --takeoff); ``takeoff_s`` the part of them the vehicle's own
    takeoff climbed (None without one); ``wall_s`` / ``setup_s`` the flight's wall time and the part of it before
    the first period, s.
    """
    s, tel, est = stats, link.tel, estimator
    rho = params.fuel.density_kg_l
    fuel_l = tel.fuel_used_l - fuel0_l if math.isfinite(fuel0_l) else math.nan
    lam, lam_surplus = prices if prices is not None else (math.nan, math.nan)
    corrected = math.nan
    if math.isfinite(fuel_l) and math.isfinite(soc_end) and math.isfinite(soc_start) and prices is not None:
        corrected = opt.corrected_fuel_kg(fuel_l * rho, soc_start, soc_end, params, lam, lam_surplus) / rho
    loop_wall = max(wall_s - setup_s, 1e-9)
    out = dict(policy=cfg.policy, lateral=lateral,
               mission=mission.name, seed=cfg.seed, run=label,
               exit_code=exit_code, reason=reason, lockstep=cfg.lockstep,
               duration_s=duration_s, flown_s=flown_s, takeoff_s=takeoff_s, steps=s.steps,
               fuel_used_l=fuel_l, fuel_used_corrected_l=corrected,
               soc_start=soc_start, soc_end=soc_end, soc_reported_end=tel.batt_remaining,
               tracking_rms_m=math.sqrt(s.err2 / s.n_err) if s.n_err else math.nan,
               tracking_along_mean_m=s.along_sum / s.n_moving if s.n_moving else math.nan,
               tracking_along_rms_m=math.sqrt(s.along2 / s.n_moving) if s.n_moving else math.nan,
               tracking_cross_rms_m=math.sqrt(s.cross2 / s.n_moving) if s.n_moving else math.nan,
               wind_mean_ne_m_s=[float(w) for w in s.wind_sum_ne / s.n_err] if s.n_err else None,
               violations_s=s.viol["violations_s"], violations=dict(s.viol),
               loop_overruns=s.overruns, overruns=s.overrun_log, plan_late=s.plan_late,
               control_period_s=period_s, deaf_count=link.counters.get("deaf", 0),
               deaf_max_ms=1e3 * link.deaf_max_s,
               latency_p50_ms=percentile(s.latencies_ms, 50), latency_p99_ms=percentile(s.latencies_ms, 99),
               rtt_p50_ms=percentile(s.rtts_ms, 50), rtt_p99_ms=percentile(s.rtts_ms, 99),
               jitter_p50_ms=percentile(s.jitter_ms, 50), jitter_p99_ms=percentile(s.jitter_ms, 99),
               wall_s=wall_s, setup_s=setup_s, loop_wall_s=loop_wall,
               speed_x_real_time=max(flown_s - (takeoff_s or 0.0), 0.0) / loop_wall,
               **{"lambda": lam}, lambda_surplus=lam_surplus,
               estimator_outliers=est.outliers,
               estimator_step_ms_p99=est.step_ms_percentile(99.0), lateral_state=cfg.lateral_state,
               estimator=dict(steps=est.steps, missing=est.missing,
                              predict_only=est.predict_only, gate_resets=est.gate_resets,
                              bad_inputs=est.bad_inputs, outliers_by_group=dict(est.outliers_by_group),
                              accel_noise_m_s2=est.sigma_a, fuel_rate_noise_kg_s=est.sigma_mdot),
               lateral_design_model=(("identified" if cfg.design_params is not None else "plant")
                                     if lateral_law_flown else None),
               lateral_design_source=cfg.design_source,
               dispatch_plan_load=cfg.plan_load,
               yaw="travel" if getattr(cfg, "yaw_deg", None) is None else float(cfg.yaw_deg),
               mission_source=("vehicle" if mission.name == VEHICLE_MISSION
                               else "plan" if getattr(cfg, "plan", None) is not None else "named"),
               **_plan_keys(getattr(cfg, "plan", None), corrected, link.carries_engine_speed, lateral),
               mission_duration_s=mission.duration_s,
               setpoints_sent=link.sent_setpoints, battery_setpoints_sent=link.sent_battery,
               generator_setpoints_sent=link.sent_generator,
               vehicle_clock_ratio=clock_ratio, vehicle_pace_ratio=pace_ratio,
               battery_transport=link.battery_transport,
               engine_transport=link.engine_transport, generator_fields=link.tel.generator_fields,
               battery_echo_count=link.echo_count,
               battery_echo_last_w=link.echo_w,
               link_counters=dict(link.counters))
    return _json_ready(out)


def download_failure_summary(cfg, link, exit_code: int, reason: str) -> dict:
    """The summary of a flight that never started because the vehicle's mission could not be downloaded."""
    return dict(policy=cfg.policy, mission=VEHICLE_MISSION, mission_source="vehicle", run=cfg.label or cfg.policy,
                exit_code=exit_code, reason=reason, lockstep=cfg.lockstep, steps=0, flown_s=0.0,
                link_counters=dict(link.counters))


def write_summary(path: str | None, summary: dict) -> None:
    """Print ``summary`` as JSON on stdout and, with a ``path``, write it there (atomically: all or nothing)."""
    text = json.dumps(summary, indent=2, sort_keys=True, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
    if path:
        with replacing(path, ".json") as tmp, open(tmp, "w", encoding="utf-8") as f:
            f.write(text + "\n")
