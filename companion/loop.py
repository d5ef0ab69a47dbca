"""The companion's control loop over MAVLink: telemetry → Observation → dispatch policy → setpoints, every period.

Over 600 lines (90 of them this docstring) on purpose: one flight's period, in both clockings, reads top to
bottom in one class (:class:`_Flight`); what is not the loop has its own module (the link, the telemetry, the
limits, the mission conversion, the summary).

It mirrors :func:`companion.evaluate.fly` so that a flight over the link and the in-process benchmark are the same
experiment: the mission reference :func:`sitl.model.missions.reference` (time since the flight started), yaw facing
the reference velocity, the mission-plan load forecast (:func:`companion.evaluate.forecast_load`) and the end-energy
prices of the charge-sustaining optimum on it (:func:`companion.optimal.end_energy_prices`) for the corrected fuel,
and the policy reset once with the measured initial SOC.

Lateral law
    ``baseline`` (every dispatch policy): a position + velocity target from the reference each period, so the
    vehicle's own cascade (``sitl.autopilot.Autopilot.position_control``, the harness's baseline) tracks it; its
    speed limit is set to the harness's ``1.2 × max leg speed + 1`` through WPNAV_SPEED once at the start.
    ``lqr-blind`` / ``lqr-aware`` (battery passive): an acceleration target, north/east from
    :mod:`companion.lateral`, down from the companion's own copy of the baseline cascade (the vertical axis stays
    with the baseline, as in the harness). Differences to the harness: the vehicle jerk-limits the whole acceleration
    target, and the wind the aware law sees is the vehicle's WIND message (zero when it sends none).

Clocking
    *Lockstep* (``lockstep=True``): each period the battery setpoint, then the SET_POSITION_TARGET_LOCAL_NED that
    advances the vehicle exactly one period, then a wait for that period's LOCAL_POSITION_NED (and ATTITUDE,
    BATTERY_STATUS, GENERATOR_STATUS, EFI_STATUS, requested every period). The SOC is coulomb-counted from
    GENERATOR_STATUS ``battery_current`` (the plant's mean over the period, float), which is exact up to float32.
    *Real time*: a fixed-rate loop on ``time.monotonic()``; telemetry is requested at twice the control rate; the
    wake-up lateness is the jitter, a period whose work ends after the next deadline an overrun (missed deadlines are
    skipped, not caught up). The policy runs on a worker thread: a result not ready within half a period leaves the
    last good setpoint in force (counted in ``plan_late``). The SOC comes from BATTERY_STATUS ``current_consumed``
    (1 mAh steps), which survives lost packets.

State estimate
    Each period, once the period's telemetry is in and before the policy and the lateral law run, the online EKF
    :class:`companion.estimator.OnlineEstimator` (the identification EKF of :mod:`infra.ekf` in filtering form,
    on the corrected model :mod:`sitl.model.hybrid`, with the identified design model's coefficients and mass when
    one is given: the best model of the vehicle flying) takes the new LOCAL_POSITION_NED (north/east position and
    velocity), the horizontal force from ATTITUDE and the mass (down acceleration from the change of ``vz``), the
    battery power and the EFI fuel used; it steps on the vehicle's clock (no new LOCAL_POSITION_NED: no step).
    The lateral law (``lqr-*``) gets the raw telemetry (``RunConfig.lateral_state`` ``"raw"``, the default;
    ``"filtered-velocity"``, the estimator's north/east velocity with the raw position, and ``"filtered"``, both,
    are there to compare). Measured: in process on 300 s of M1 with lqr-aware the filtered velocity tracked as well
    as the raw one (0.8855 against 0.8860 m clean; 0.884 against 0.887 m with 0.5 m / 0.1 m/s of white noise), the
    filtered position worse (0.887 clean, 0.892 noisy: its lag is not white); on ArduCopter's own physics, whose
    airframe our plant's model fits badly, the estimator (then on that model, with a fixed σ_a) gated 83 % of the
    velocity updates and the law, following the model's prediction instead, fell 4.3 m behind on M1 (4.93 m RMS
    against 0.78 m raw). With the estimator on the identified model and its noise matched to the innovations
    (:mod:`companion.estimator`) nothing is gated there and the filtered velocity tracks as the raw one (0.77 m);
    raw stays the default, the choice that needs no model. The vertical
    axis, the vehicle's own cascade (``--lateral vehicle``) and the tracking score stay on the raw telemetry (the
    truth the vehicle reports).

Mission from the vehicle (``RunConfig.mission = "vehicle"``): before anything else the loop waits for the heartbeat,
asks for HOME_POSITION and downloads the vehicle's mission (:meth:`companion.link.Link.download_mission`), and
:func:`companion.mission_plan.mission_from_items` turns it into the :class:`sitl.model.missions.Mission` the
reference is built from (the rules are that module's). A vehicle without a mission (or with one the reference cannot
express) raises :class:`companion.mission_plan.MissionError` (``companion run``: exit 2); a download the vehicle
does not answer is a failsafe (exit 3, a short summary).

Identified design model (``RunConfig.design_params``): the lateral laws are designed on it (their ``reset``), the
estimator runs on it (its force from attitude with the model's mass: the identified drag is per that mass; over
ArduCopter's own airframe, with its noise matched, the velocity outliers went from 4995 of 6000 steps on M1 to 0),
and with ``plan_load="identified"`` the dispatch's mission-plan load forecast comes from its load model, while the
limits, the policy's own physics and the accounting stay on ``RunConfig.params``; the summary's
``lateral_design_model`` ("identified" / "plant", None without a lateral law) and ``dispatch_plan_load`` say which.

Failsafes (exit code 3): no new LOCAL_POSITION_NED for ``stale_periods`` periods (lockstep: ``lockstep_wait_s`` of
wall time after a tick), no HEARTBEAT for ``heartbeat_timeout_s`` (both judged only once this process has listened
for a whole period since its own last stall: when the machine does not run the companion for longer than a period,
it may not have run the vehicle either, so the silence is not the link's yet; :meth:`companion.link.Link.poll` keeps
the account and the summary's ``deaf_count`` / ``deaf_max_ms`` report it; the failsafe comes at most one period
later than without the rule), a vehicle restart (``Link.restart_reason``: its
boot time went back, or its address now speaks as another system; the reason then says so, as it does when a new
vehicle process was seen on the port before the heartbeat or stale rule fired), or a non-finite setpoint. Then
commanding stops, the battery goes back to the passive bus, LOITER is requested once (not waited for), and the loop
returns at once with the summary of what was flown. The mission's end (``duration_s`` of reference time flown) is
exit code 0. With ``takeoff`` the flight starts at the takeoff command: the reference clock, the fuel and the SOC
count from there, the vehicle's own takeoff climbs at the reference's first-leg speed with the policy's powertrain
commands going out, and the reference picks up at the time the climb took (``_Flight._takeoff``), so the flight
covers the window the prediction and ``companion evaluate`` fly, the climb included.

Powertrain commands: the battery setpoint (HYBRID_BATTERY_SETPOINT, NaN = passive) every period; the policy's
engine command only when it changes (MAV_CMD_LOWEHEISER_SET_STATE); the payload release (MAV_CMD_DO_GRIPPER) once
at the harness's release time. The initial SOC is the pack's BATTERY_STATUS ``battery_remaining`` (1 % steps).

Summary (``FlightResult.summary``): what was flown, the fuel (raw and corrected at the plan's end-energy prices), the
SOC, the tracking, the violations, the loop's timing and the link's and the estimator's counters; the keys are
:func:`companion.summary.flight_summary`'s.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from companion import dispatch as dp
from companion.evaluate import reference_speed_limit_m_s, yaw_for
from companion.limits import NonFiniteSetpoint, SetpointLimits
from companion.link import SCRIPT_PARAM, Link, LinkError
from companion.mission_plan import VEHICLE_MISSION, MissionError, mission_from_items
from companion.summary import FlightStats, download_failure_summary, flight_summary
from infra.cli import EXIT_DONE, EXIT_FAILSAFE, Stopped
from infra.mavlink.commands import (AUX_GENERATOR, AUX_GENERATOR_POSITIONS, CMD_DO_AUX_FUNCTION, CMD_DO_SET_MODE,
                                    COPTER_MODES, LOCKSTEP_IGNORED_TEXT, LOCKSTEP_WAITING_TEXT, RESULT_ACCEPTED,
                                    SENSOR_PREARM_CHECK)

__all__ = ["RunConfig", "FlightResult", "fly_link", "LATERAL_LAWS", "known_policies", "fetch_vehicle_mission"]

LATERAL_LAWS = ("lqr-blind", "lqr-aware")
LATERAL_STATES = ("filtered-velocity", "filtered", "raw")
PLAN_DT_S = 1.0
#: what a lockstep period must deliver besides LOCAL_POSITION_NED (BATTERY_STATUS0 = the flight battery)
PERIOD_MESSAGES = ("ATTITUDE", "BATTERY_STATUS0", "GENERATOR_STATUS", "EFI_STATUS")
STREAMS = ("LOCAL_POSITION_NED", "ATTITUDE", "BATTERY_STATUS", "GENERATOR_STATUS", "EFI_STATUS", "WIND")
#: the vertical loop on a vehicle that holds its own acceleration targets (see _Flight._lateral_target): 1/s, 1/s^2
VERTICAL_HOLD_KV, VERTICAL_HOLD_KP = 1.0, 0.25
#: ArduCopter's GUIDED options parameter: a vehicle that has it treats acceleration targets as ArduCopter does
GUIDED_OPTIONS_PARAM = "GUID_OPTIONS"
#: the generator driver's type (ArduPilot's GEN_TYPE; ours answers 6): how its GENERATOR_STATUS reads
GEN_TYPE_PARAM = "GEN_TYPE"
#: the climb speed of a GUIDED takeoff, cm/s (ArduCopter's and ours): set to the reference's for --takeoff
CLIMB_SPEED_PARAM = "WPNAV_SPEED_UP"
#: streams the loop does not use, stopped to save both ends the encoding and decoding
UNUSED_STREAMS = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME", "HOME_POSITION")
#: a SITL run faster than real time is paced again on every this many of its seconds (its positions' time against
#: ours): a lockstep physics backend's pace is the machine's, and it changes with the machine's load
PACE_WINDOW_S = 5.0
#: (mission, seed, params, soc0) -> (forecast W per s, deficit price, surplus price): a --compare flight reuses it
_PLANS: dict = {}


def known_policies() -> tuple[str, ...]:
    return tuple(dp.DISPATCH_POLICIES) + LATERAL_LAWS


def fetch_vehicle_mission(link: Link, cfg: "RunConfig"):
    """Wait for the vehicle, download its mission and convert it (:func:`mission_from_items`). LinkError when the
    vehicle does not answer; MissionError when it has nothing to fly."""
    if not link.wait_heartbeat(cfg.connect_timeout_s):
        raise LinkError(f"no heartbeat from the vehicle on {link.connect} within {cfg.connect_timeout_s:g} s")
    if link.home is None:
        link.request_message("HOME_POSITION")
        link.wait_for(lambda: link.home is not None, 1.0)
    items = link.download_mission()
    if not items:
        raise MissionError("the vehicle has no mission (MISSION_COUNT 0)")
    wpnav = link.params.get("WPNAV_SPEED")
    return mission_from_items(items, link.home, seed=cfg.seed,
                              default_speed_m_s=wpnav / 100.0 if wpnav and wpnav > 0 else 10.0,
                              payload_kg=float(cfg.params.airframe.payload_kg))


@dataclass
class RunConfig:
    """One flight. ``params`` are the plant parameters the policy and the limits are built on (HybridParams).
    ``mission``: a name M1..M5, a :class:`sitl.model.missions.Mission`, or ``"vehicle"`` (downloaded first).
    ``design_params``: the parameters the lateral laws are designed on (an identified model), default ``params``;
    ``design_source`` names where they came from, for the summary."""

    policy: str
    params: object
    mission: object = "M1"
    seed: int = 0
    rate_hz: float = 10.0
    lockstep: bool = False
    takeoff: bool = False
    duration_s: float | None = None      # reference time to fly; default the mission's duration
    stale_periods: int = 3
    heartbeat_timeout_s: float = 2.0
    lockstep_wait_s: float = 1.0         # wall time a lockstep tick may take before the link counts as lost
    connect_timeout_s: float = 30.0
    label: str | None = None             # the run's name for the dashboard and the summary (default: the policy)
    lateral: str | None = None           # "lqr-blind" / "lqr-aware": the lateral law beside a dispatch policy;
    #                                      None: the vehicle's own position controller tracks the reference
    lateral_state: str = "raw"           # what the lqr-* law sees: the raw telemetry, "filtered-velocity" (the
    #                                      estimator's velocity + raw position) or "filtered" (both estimated)
    design_params: object | None = None
    design_source: str | None = None
    plan_load: str = "plant"             # "identified": the dispatch's load forecast from design_params' load
    #                                      model (companion.evaluate.forecast_from_load_model), as evaluate does
    plan: dict | None = None             # companion plan's plan.json: cfg.mission is then its planned mission
    #                                      (the reference the loop flies) and the summary compares its prediction
    yaw_deg: float | None = None         # the heading to hold, degrees from north; None: face the reference's
    #                                      travel (as companion evaluate flies). A fixed heading keeps the airframe's
    #                                      drag axes on north/east: an identification flight (docs/logtools.md)


@dataclass
class FlightResult:
    exit_code: int
    summary: dict
    reason: str = ""


@dataclass
class _State:
    """A PlantState-like view of the telemetry for the lateral laws and the companion's own cascade."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    yaw_rad: float
    mass_kg: float
    wind_ned_m_s: np.ndarray
    on_ground: bool
    time_s: float = 0.0


class _Flight:
    def __init__(self, link: Link, cfg: RunConfig, dashboard=None):
        from sitl.model import missions as ms
        self.ms = ms
        self.link, self.cfg, self.dash = link, cfg, dashboard
        self.params = cfg.params
        self.mission = cfg.mission if isinstance(cfg.mission, ms.Mission) else ms.get_mission(cfg.mission, cfg.seed)
        self.duration = float(self.mission.duration_s if cfg.duration_s is None else cfg.duration_s)
        self.period = 1.0 / cfg.rate_hz
        self.speed_limit = reference_speed_limit_m_s(self.mission)
        self.label = cfg.label or cfg.policy
        self.stats = FlightStats()
        self.reason = ""
        self.soc = math.nan
        self.soc_start = self.soc_initial = math.nan
        self.fuel0 = math.nan
        self.consumed0 = math.nan
        self.t0 = 0.0                  # vehicle time of reference time 0
        self.t_offset = 0.0            # reference time when the loop starts (a --takeoff's climb, on the
        #                                vehicle's clock from the takeoff command; 0 without one)
        self.climb_speed_cm_s = None   # the vehicle's WPNAV_SPEED_UP
        self.released = False
        self.engine_sent = ("run", None)
        self.gen_sent = None
        self.yaw = 0.0
        self.wall0 = time.monotonic()
        self.last_t = 0.0
        self.setup_s = 0.0
        self.clock_ratio = 1.0         # vehicle seconds per wall second, measured in the set-up (SITL --speedup)
        self._clock_mark = None        # (wall, vehicle time) when the vehicle's positions first came
        self.pace_ratio = 1.0          # the clock ratio the loop paces on now (_repace; the set-up's, then measured)
        self._pace_mark = None         # (wall, vehicle time) of _repace's window start
        self.vehicle_holds_accel = False   # the vehicle has ArduCopter's GUID_OPTIONS (see _lateral_target)
        self.took_over = False         # commanding the vehicle (after --takeoff's GUIDED, or the operator's)
        if cfg.lateral_state not in LATERAL_STATES:
            raise ValueError(f"lateral_state must be one of {LATERAL_STATES}, got {cfg.lateral_state!r}")
        from companion.estimator import OnlineEstimator
        # the estimator runs on the best model of the vehicle flying: the identified one when there is one
        self.est = OnlineEstimator(self.params if cfg.design_params is None else cfg.design_params, self.period,
                                   wind_ned_m_s=self.mission.wind.mean_ned_m_s[:2])
        self.estimate = None           # the last companion.estimator.Estimate
        self._est_t = math.nan         # vehicle time of the last LOCAL_POSITION_NED the estimator took
        self._est_vd = math.nan
        self._texts_seen = 0           # STATUSTEXTs looked at for a lockstep mismatch

    # -------------------------------------------------------------------------------------------------- setup
    def setup(self) -> None:
        link, cfg = self.link, self.cfg
        if not link.wait_heartbeat(cfg.connect_timeout_s):
            raise _Failsafe(f"no heartbeat from the vehicle on {link.connect} within {cfg.connect_timeout_s:g} s")
        rate = cfg.rate_hz if cfg.lockstep else 2.0 * cfg.rate_hz
        rates = {n: rate for n in STREAMS}
        if cfg.lockstep:
            rates.update({n: 0.0 for n in UNUSED_STREAMS})     # less to encode and decode every period
        else:
            # 4 Hz: on a lossy link a couple of lost 1-Hz heartbeats must not look like a dead vehicle
            rates["HEARTBEAT"] = 4.0
            rates["SYS_STATUS"] = 2.0     # its pre-arm bit (ArduCopter streams nothing until asked)
        link.request_message_intervals(rates)
        if cfg.lockstep:
            for name in STREAMS:      # a snapshot now: in lockstep nothing is due until the clock moves
                link.request_message(name)
        def have_all():
            return all(k in link.tel.last_seen for k in ("LOCAL_POSITION_NED", "BATTERY_STATUS0", "GENERATOR_STATUS",
                                                          "EFI_STATUS"))

        waits = (lambda: not cfg.lockstep and _said(link, LOCKSTEP_WAITING_TEXT))
        # a lockstep vehicle answers at once; a free-running one may still be settling its EKF (ArduCopter sends no
        # LOCAL_POSITION_NED before its origin is set, ~18 s of its time after boot)
        streams_wait_s = 5.0 if cfg.lockstep else cfg.connect_timeout_s
        if not link.wait_for(lambda: have_all() or waits(), streams_wait_s) or not have_all():
            if waits():               # nobody ticks its clock: the real cause, named
                raise _Failsafe("the vehicle waits for lockstep ticks: add --lockstep")
            if cfg.lockstep:          # a lockstep vehicle's ATTITUDE stands still untouched; a free-running one's not
                before = link.tel.attitude_time_s
                link.poll(0.3)
                if link.tel.attitude_time_s > before:
                    raise _Failsafe(OWN_CLOCK)
            missing = [k for k in ("LOCAL_POSITION_NED", "BATTERY_STATUS0", "GENERATOR_STATUS", "EFI_STATUS")
                       if k not in link.tel.last_seen]
            raise _Failsafe(f"the vehicle sent no {'/'.join(missing)} within {streams_wait_s:g} s"
                            + _last_text(link))
        tel = link.tel
        self._clock_mark = (time.monotonic(), tel.time_boot_s)
        # one wait for all three (ours has neither of the first two)
        found = link.read_params((SCRIPT_PARAM, GUIDED_OPTIONS_PARAM, GEN_TYPE_PARAM, CLIMB_SPEED_PARAM))
        self.climb_speed_cm_s = found.get(CLIMB_SPEED_PARAM)
        link.resolve_battery_transport(SCRIPT_PARAM in found)
        # what GENERATOR_STATUS's currents mean on this vehicle (companion.telemetry: ArduPilot's drivers differ)
        link.set_generator_type(found.get(GEN_TYPE_PARAM))
        self.vehicle_holds_accel = GUIDED_OPTIONS_PARAM in found
        t_still = tel.time_boot_s
        # the pack's own 1 % SOC once, then coulomb counting from here (see the module docstring)
        self.soc_initial = self.soc_start = self.soc = tel.batt_remaining
        self.consumed0 = tel.batt_consumed_ah
        self._make_policy()           # the forecast flight takes a second or two: before the vehicle is armed
        if self.lateral is not None and self.vehicle_holds_accel:
            self.lateral.output = "motion"
        if cfg.lockstep:
            link.poll(0.05)
            if tel.time_boot_s > t_still + 1e-6:  # a lockstep vehicle's clock stands still until it is ticked
                link.send_tick()      # ignored there, and it makes the vehicle name the mismatch on its side too
                raise _Failsafe(OWN_CLOCK)
        # the harness's cascade speed limit, in WPNAV_SPEED's cm/s (clamped to the parameter's range)
        if not link.set_param("WPNAV_SPEED", float(min(max(round(self.speed_limit * 100.0), 20), 2000))):
            link.count("param_refused")
        if self.vehicle_holds_accel and (cfg.lateral in LATERAL_LAWS or cfg.policy in LATERAL_LAWS):
            # its acceleration limit for GUIDED targets (WPNAV_ACCEL, cm/s^2, at most 500) up to the law's own
            lim = float(min(max(round(link.limits.accel_xy_m_s2 * 100.0), 50), 500))
            if not link.set_param("WPNAV_ACCEL", lim):
                link.count("param_refused")
        self._start_generator()
        if cfg.takeoff:               # asked to: GUIDED, arm, and the vehicle's own takeoff
            self.took_over = True
            self._guided_and_armed()
            self._mark_start()        # the climb is the reference's first leg (as the prediction flies it)
            self._takeoff()
        elif not link.wait_for(lambda: link.tel.armed and link.tel.mode == "GUIDED", cfg.connect_timeout_s):
            # not asked to: the operator arms and selects GUIDED; the companion never does it on its own
            raise _Failsafe(f"the vehicle was not armed in GUIDED within {cfg.connect_timeout_s:g} s (mode "
                            f"{link.tel.mode or '?'}, {'armed' if link.tel.armed else 'disarmed'}): the operator "
                            f"arms it and selects GUIDED, or --takeoff has the companion do both and take off")
        else:
            self.took_over = True
            link.poll(0.0)
            self._mark_start()
        self.setup_s = time.monotonic() - self.wall0

    def _mark_start(self) -> None:
        """Reference time 0 here: the vehicle's clock (measured against ours in real time), its fuel and the SOC
        the flight is counted from (not the set-up's idling)."""
        tel = self.link.tel
        if not self.cfg.lockstep:
            self._measure_clock()
            self._soc_realtime()
        self.t0, self.fuel0, self.soc_start = tel.time_boot_s, tel.fuel_used_l, self.soc

    def _start_generator(self) -> None:
        """The generator to "run" with ArduPilot's generator aux function (what its generator drivers obey; their
        pre-arm checks want it running): accepted, and the policy's engine commands go that way too; refused or
        unknown (our vehicle), they stay MAV_CMD_LOWEHEISER_SET_STATE."""
        link = self.link
        r = link.command(CMD_DO_AUX_FUNCTION, (AUX_GENERATOR, AUX_GENERATOR_POSITIONS["run"]), retries=2)
        link.engine_transport = "aux" if r == RESULT_ACCEPTED else "loweheiser"
        # the aux function carries no speed: the engine keeps its governor's own schedule
        self.policy.speed_commanded = link.carries_engine_speed

    def _guided_and_armed(self) -> None:
        """GUIDED and armed, retried until the vehicle takes them or ``connect_timeout_s`` (wall) runs out: an
        ArduCopter refuses GUIDED without a position estimate and arming until its pre-arm checks pass (the EKF
        using GPS, the generator warmed up), which its SYS_STATUS pre-arm bit tells; our vehicle takes both at once."""
        link, cfg = self.link, self.cfg
        end = time.monotonic() + cfg.connect_timeout_s

        def prearm_ok() -> bool:
            if link.sensors is None:
                return True
            present, _, health = link.sensors
            return not (present & SENSOR_PREARM_CHECK) or bool(health & SENSOR_PREARM_CHECK)

        def generator_ok() -> bool:
            # ArduPilot's generator drivers change their run state only while disarmed (AP_Generator_Loweheiser::
            # update_runstate returns when armed), and its Loweheiser pre-arm check passes in IDLE: armed within a
            # few frames of the "run" request, before the driver had moved from IDLE to RUN, the engine stayed at
            # idle speed, ungoverned, all flight (a flight through ArduCopter on our plant: 4800 rpm, the
            # generator at its current limit, SOC 0.80 -> 0.67). So the companion arms once GENERATOR_STATUS says
            # GENERATING, which both drivers say in their run states
            return link.tel.generating or link.tel.armed

        while not (link.tel.mode == "GUIDED" and link.tel.armed):
            if time.monotonic() > end:
                what = ("GUIDED" if link.tel.mode != "GUIDED" else
                        "arming" if generator_ok() else "arming: its generator never reported GENERATING")
                raise _Failsafe(f"the vehicle refused {what} for {cfg.connect_timeout_s:g} s" + _last_text(link))
            if not prearm_ok() or not generator_ok():
                link.poll(0.2)
                continue
            if link.tel.mode != "GUIDED" and not link.set_mode("GUIDED"):
                link.poll(1.0)
                continue
            if not link.tel.armed and not link.arm(True):
                link.poll(1.0)
                continue
            link.wait_for(lambda: link.tel.mode == "GUIDED" and link.tel.armed, 1.0)

    def _measure_clock(self) -> None:
        """The vehicle's clock against ours, from its positions since the set-up began (at least a wall second):
        a SITL run faster than real time (``--speedup``) is flown at its own pace, the period in its time; within
        10 % of 1 it is taken as real time."""
        link = self.link
        wall0, t0 = self._clock_mark
        link.wait_for(lambda: time.monotonic() - wall0 >= 1.0, 1.0)
        dw, dt = time.monotonic() - wall0, link.tel.time_boot_s - t0
        ratio = dt / dw if dw > 0 and math.isfinite(dt) and dt > 0 else 1.0
        self.clock_ratio = 1.0 if abs(ratio - 1.0) < 0.1 else ratio
        self.pace_ratio = self.clock_ratio

    def _repace(self, wake: float, t_ref: float) -> None:
        """A SITL run faster than real time, paced again: every :data:`PACE_WINDOW_S` of its clock the ratio is
        measured anew over that window and the period in our seconds follows it. The set-up's one measurement held
        while a lockstep backend (ArduCopter on our plant: the frames are its clock) slowed or sped up with the
        machine's load, so the policy's period on the vehicle's clock drifted with it. A vehicle whose positions
        stopped (dead, or a lost link) completes no window: the ratio stays, and the staleness checks act."""
        mark = self._pace_mark
        if mark is None or not math.isfinite(t_ref) or t_ref < mark[1]:
            self._pace_mark = (wake, t_ref)
            return
        dw, dt = wake - mark[0], t_ref - mark[1]
        if dt < PACE_WINDOW_S or dw <= 0.0:
            return
        self._pace_mark = (wake, t_ref)
        ratio = dt / dw
        if 0.2 <= ratio <= 200.0:
            self.pace_ratio = ratio

    @property
    def wall_period(self) -> float:
        """The loop's period in wall seconds: the period on the vehicle's clock over the ratio it is paced on."""
        return self.period / self.pace_ratio

    def _takeoff(self) -> None:
        """The vehicle's own takeoff to the mission's altitude, climbing at the reference's first-leg speed (the
        vehicle's WPNAV_SPEED_UP for the climb, then back as it was), the policy's powertrain commands going out
        every period of it as in the rest of the flight: the climb is the flight's, as the prediction and
        ``companion evaluate`` fly it. The reference picks up at the time it has reached when the climb settles
        (the first waypoint's hold absorbs the vehicle's spool-up and settling)."""
        link, cfg = self.link, self.cfg
        alt = float(self.mission.altitude_m)
        climb = abs(float(self.ms._timeline(self.mission.waypoints)[3][0][2]))
        restore = None
        if self.climb_speed_cm_s is not None and climb > 0.0:
            want = float(min(max(round(100.0 * climb), 10), 1000))
            if abs(want - self.climb_speed_cm_s) >= 0.5:
                if link.set_param(CLIMB_SPEED_PARAM, want):
                    restore = self.climb_speed_cm_s
                else:
                    link.count("param_refused")
        if not link.takeoff(alt):
            raise _Failsafe("the vehicle refused the takeoff")
        end = time.monotonic() + 120.0
        t_sent = settle_end = -math.inf

        def commands() -> None:         # this period's powertrain commands, on the vehicle's clock
            nonlocal t_sent
            t_ref = link.tel.time_boot_s - self.t0
            if t_ref >= t_sent + self.period - 1e-6:
                obs = self._observation(t_ref)
                if not all(math.isfinite(v) for v in (obs.load_w, obs.soc, obs.bus_voltage_v)):
                    # an ArduCopter's generator reports no power until it spins up: a policy's state (a filter
                    # started from the first load) must not start from a NaN; it starts when the telemetry does
                    link.count("takeoff_telemetry_incomplete")
                    return
                (engine, rpm), setpoint, gen = self._policy_step(obs)
                self._powertrain(engine, rpm, setpoint, gen)
                t_sent = t_ref

        def climbing() -> bool:
            return link.tel.pos_ned_m[2] > -(alt - 0.3)

        while climbing() or (abs(link.tel.vel_ned_m_s[2]) > 0.1 and time.monotonic() < settle_end):
            if time.monotonic() > end:
                raise _Failsafe("takeoff did not reach its altitude within 120 s")
            commands()
            if cfg.lockstep:
                t_prev = link.tel.time_boot_s
                link.send_tick()
                if not self._await_lockstep(t_prev):
                    raise _Failsafe("link lost during the takeoff")
                self._soc_lockstep()
            else:
                link.poll(0.02)
                self._soc_realtime()
            if climbing():
                # and then the climb settled (an ArduCopter's accel targets start from the velocity it has)
                settle_end = time.monotonic() + (0.0 if cfg.lockstep else 10.0)
        if restore is not None and not link.set_param(CLIMB_SPEED_PARAM, restore):
            link.count("param_refused")
        # the reference time the climb took (from the takeoff command): where the reference picks up
        self.t_offset = float(link.tel.time_boot_s - self.t0)

    def _make_policy(self) -> None:
        from companion import evaluate as ev
        from companion import optimal as opt
        cfg, p = self.cfg, self.params
        soc0 = self.soc_start
        downloaded = self.mission.name == VEHICLE_MISSION
        identified = cfg.plan_load == "identified"
        if identified and cfg.design_params is None:
            raise ValueError("plan_load 'identified' needs the identified model (design_params)")
        key = (self.mission.name, self.mission.seed, self.mission.waypoints if downloaded else None, p, round(soc0, 6),
               cfg.design_params if identified else None)
        plan = _PLANS.get(key)
        if plan is None:
            forecast = (ev.forecast_from_load_model(self.mission, cfg.design_params) if identified
                        else ev.forecast_load(self.mission, p, soc0))
            try:
                lp = opt.optimal_dispatch_lp(forecast, PLAN_DT_S, p, soc0)
                try:
                    lam, lam_s = opt.end_energy_prices(forecast, PLAN_DT_S, p, soc0, base=lp)
                except ValueError:      # soc0 at a window edge: the dual is all there is (as the harness does)
                    lam = lam_s = lp.lam if math.isfinite(lp.lam) else opt.default_equivalence(p, soc_ref=soc0)
            except ValueError:
                lam = lam_s = opt.default_equivalence(p, soc_ref=soc0)
            plan = _PLANS[key] = (forecast, lam, lam_s)
            del_keys = list(_PLANS)[:-4]
            for k in del_keys:
                del _PLANS[k]
        self.forecast, self.lam, self.lam_surplus = plan[0].copy(), plan[1], plan[2]
        law = cfg.policy if cfg.policy in LATERAL_LAWS else cfg.lateral
        if law is not None:
            if law not in LATERAL_LAWS:
                raise ValueError(f"unknown lateral law {law!r} (known: {', '.join(LATERAL_LAWS)})")
            from companion.lateral import make_lateral_law
            from sitl.autopilot import Autopilot
            self.lateral = make_lateral_law(law)
            self.lateral.reset(self.mission, p if cfg.design_params is None else cfg.design_params, self.period)
            self.vertical = Autopilot()
        else:
            self.lateral = None
        self.policy = dp.Passive() if cfg.policy in LATERAL_LAWS else dp.make_policy(cfg.policy)
        self.policy.reset(p, soc0, self.forecast, PLAN_DT_S, self.duration)
        self.release_t = self.ms.payload_release_time_s(self.mission)
        if self.dash is not None:
            ts = np.arange(0.0, self.duration + 1e-9, 1.0)
            self.dash.log_reference(np.array([self.ms.reference(self.mission, t)[0] for t in ts]))

    # -------------------------------------------------------------------------------------------- per period
    def _fuel_kg(self) -> float:
        """The fuel left as the vehicle reports it (its EFI's fuel used, from the plant's tank)."""
        p = self.params
        return max(p.fuel.tank_l - self.link.tel.fuel_used_l, 0.0) * p.fuel.density_kg_l

    def _mass_kg(self) -> float:
        a = self.params.airframe
        return a.dry_mass_kg + (0.0 if self.released else a.payload_kg) + self._fuel_kg()

    def _observation(self, t: float) -> dp.Observation:
        tel, p = self.link.tel, self.params
        fuel_kg = max(p.fuel.tank_l - tel.fuel_used_l, 0.0) * p.fuel.density_kg_l
        return dp.Observation(t, self.period, tel.load_power_w, tel.gen_power_w, tel.batt_power_w, self.soc,
                              tel.batt_voltage_v, tel.bus_voltage_v, tel.engine_rpm, tel.engine_on, fuel_kg,
                              self._mass_kg())

    def _estimate_step(self) -> None:
        """Feed the estimator this period's telemetry (once per new LOCAL_POSITION_NED)."""
        tel, p = self.link.tel, self.params
        t = tel.time_boot_s
        if not math.isfinite(t) or (math.isfinite(self._est_t) and t <= self._est_t):
            return
        dt = t - self._est_t if math.isfinite(self._est_t) else self.period
        vd = float(tel.vel_ned_m_s[2])
        a_d = (vd - self._est_vd) / dt if math.isfinite(self._est_vd) and math.isfinite(vd) else 0.0
        self._est_t, self._est_vd = t, vd
        from companion.estimator import force_from_attitude
        # the force from attitude with the estimator's own mass (the identified model's: its drag is per that mass)
        force = force_from_attitude(self.est.model.dry_mass_kg + self._fuel_kg(),
                                    tel.roll_rad, tel.pitch_rad, tel.yaw_rad, a_d if math.isfinite(a_d) else 0.0)
        fuel_kg = (p.fuel.tank_l - tel.fuel_used_l) * p.fuel.density_kg_l if math.isfinite(tel.fuel_used_l) \
            else None
        self.estimate = self.est.step(tel.pos_ned_m[:2], tel.vel_ned_m_s[:2], force, tel.batt_power_w, fuel_kg,
                                      dt_s=dt)

    def _lateral_view(self, st: "_State") -> "_State":
        """What the lateral law sees (``RunConfig.lateral_state``): the filtered north/east velocity, and position
        with "filtered"; the down axis raw."""
        e, mode = self.estimate, self.cfg.lateral_state
        if mode == "raw" or e is None or not np.all(np.isfinite(e.x[:4])):
            return st
        pos, vel = st.pos_ned_m.copy(), st.vel_ned_m_s.copy()
        vel[:2] = e.x[2:4]
        if mode == "filtered":
            pos[:2] = e.x[0:2]
        return _State(pos, vel, st.yaw_rad, st.mass_kg, st.wind_ned_m_s, st.on_ground, st.time_s)

    def _on_ground(self) -> bool:
        tel = self.link.tel
        return bool(tel.pos_ned_m[2] > -0.05 and float(np.linalg.norm(tel.vel_ned_m_s)) < 0.1)

    def _lateral_target(self, t: float, pos_ref, vel_ref):
        """Send this period's lateral setpoint (the lockstep tick); returns what was sent."""
        link = self.link
        cfg_yaw = self.cfg.yaw_deg
        self.yaw = yaw_for(vel_ref, self.yaw) if cfg_yaw is None else math.radians(cfg_yaw)
        if self.lateral is None or self._on_ground():
            return link.send_position_target(pos_ref, vel_ref, None, self.yaw)
        tel = link.tel
        st = _State(tel.pos_ned_m, tel.vel_ned_m_s, tel.yaw_rad, self._mass_kg(), tel.wind_ned_m_s, False, t)
        acc = self.vertical.position_control(st, pos_ref, vel_ff_m_s=vel_ref, dt_s=self.period,
                                             speed_xy_m_s=self.speed_limit)
        acc[:2] = self.lateral.accel_xy(self._lateral_view(st), t)
        if self.vehicle_holds_accel:
            # the vehicle integrates the acceleration into position/velocity targets it holds itself (ArduCopter's
            # GUIDED accel submode, AC_PosControl::input_accel_U_cm): the vertical command is a soft loop on top
            # (desired vertical velocity' = a: critically damped at 0.5 rad/s), not a second cascade fighting it
            e_d = tel.pos_ned_m[2] - pos_ref[2]
            acc[2] = -VERTICAL_HOLD_KV * (tel.vel_ned_m_s[2] - vel_ref[2]) - VERTICAL_HOLD_KP * e_d
        return None, None, link.send_accel_target(acc, self.yaw)

    def _powertrain(self, engine, rpm, setpoint, gen=None) -> float:
        link = self.link
        if (engine, rpm) != self.engine_sent and not (
                engine == self.engine_sent[0] and rpm is not None and self.engine_sent[1] is not None
                and abs(rpm - self.engine_sent[1]) < 0.5):
            link.send_engine(engine, rpm)
            self.engine_sent = (engine, rpm)
        sent = link.send_battery_setpoint(setpoint, self.soc)
        if setpoint is None:
            gen = None                # a passive bus holds no generator power
        if gen is not None or self.gen_sent is not None:
            # the generator's power for the DC-DC to hold (after the battery's, which a vehicle without it flies);
            # None once to hand the converter back to the battery setpoint
            link.send_generator_setpoint(gen)
            self.gen_sent = gen
        return sent

    def _account(self, t_ref: float, pos_ref, sent_batt: float, latency_ms: float, vel_ref=None) -> None:
        """Score the period that ended (tracking error against the reference the setpoint was made for, and its
        horizontal part along and across the reference's travel; violations) and feed the dashboard."""
        tel, p, s = self.link.tel, self.params, self.stats
        e = tel.pos_ned_m - pos_ref
        s.err2 += float(e @ e)
        s.n_err += 1
        if vel_ref is not None:
            speed = math.hypot(float(vel_ref[0]), float(vel_ref[1]))
            if speed > 0.5:
                along = (float(e[0]) * float(vel_ref[0]) + float(e[1]) * float(vel_ref[1])) / speed
                cross = (float(e[1]) * float(vel_ref[0]) - float(e[0]) * float(vel_ref[1])) / speed
                s.along_sum += along
                s.along2 += along * along
                s.cross2 += cross * cross
                s.n_moving += 1
        s.wind_sum_ne += tel.wind_ned_m_s[:2]
        bp, gp = p.battery, p.generator
        on_ground = self._on_ground()
        gen_a = tel.gen_power_w / tel.bus_voltage_v if tel.bus_voltage_v > 1.0 else 0.0
        flags = (tel.bus_voltage_v < bp.undervoltage_cell_v * bp.n_series and not on_ground,
                 gen_a > gp.max_current_a + 0.5,
                 tel.batt_current_a < -bp.max_charge_a * 1.01,
                 tel.batt_current_a > bp.max_discharge_a * 1.01,
                 self.soc < bp.soc_min)
        for name, bad in zip(("undervoltage_s", "gen_overcurrent_s", "charge_overcurrent_s",
                              "discharge_overcurrent_s", "soc_low_s"), flags):
            if bad:
                s.viol[name] += self.period
        if any(flags):
            s.viol["violations_s"] += self.period
        if self.dash is not None:
            sample = dict(pos_n_m=tel.pos_ned_m[0], pos_e_m=tel.pos_ned_m[1], pos_d_m=tel.pos_ned_m[2],
                          ref_n_m=pos_ref[0], ref_e_m=pos_ref[1], ref_d_m=pos_ref[2],
                          vn_m_s=tel.vel_ned_m_s[0], ve_m_s=tel.vel_ned_m_s[1], vd_m_s=tel.vel_ned_m_s[2],
                          gen_power_w=tel.gen_power_w, batt_power_w=tel.batt_power_w,
                          load_power_w=tel.load_power_w, bus_voltage_v=tel.bus_voltage_v, soc=self.soc,
                          fuel_l=p.fuel.tank_l - tel.fuel_used_l, engine_rpm=tel.engine_rpm,
                          batt_setpoint_w=sent_batt, loop_latency_ms=latency_ms)
            self.dash.log_step(float(t_ref), {k: float(v) for k, v in sample.items()}, self.label)

    def _check_link(self, now: float) -> None:
        link, cfg = self.link, self.cfg
        tel = link.tel
        if link.restart_reason is not None:
            raise _Failsafe(f"vehicle restarted: {link.restart_reason}")
        # a silence is the link's only once we have listened a period since our own last stall (Link.poll)
        if link.listened_s(now) < self.period:
            return
        if tel.age_s("HEARTBEAT", now) > cfg.heartbeat_timeout_s:
            raise _Failsafe(f"no HEARTBEAT for {cfg.heartbeat_timeout_s:g} s{self._new_vehicle_note()}")
        if not cfg.lockstep and tel.age_s("LOCAL_POSITION_NED", now) > cfg.stale_periods * self.period:
            raise _Failsafe(f"LOCAL_POSITION_NED stale for {cfg.stale_periods} periods{self._new_vehicle_note()}")

    def _new_vehicle_note(self) -> str:
        nv = self.link.new_vehicle
        if nv is None:
            return ""
        return f" (a new vehicle process at {nv[0][0]}:{nv[0][1]}: the vehicle restarted?)"

    # --------------------------------------------------------------------------------------------- lockstep
    def _await_lockstep(self, t_prev: float) -> bool:
        """After a tick: wait for the new period's LOCAL_POSITION_NED and the rest of its burst; False = lost."""
        link, tel = self.link, self.link.tel
        c0 = {n: tel.counts.get(n, 0) for n in PERIOD_MESSAGES}
        start = time.monotonic()
        deadline = start + self.cfg.lockstep_wait_s
        lpn_at = None
        while True:
            if tel.counts.get("STATUSTEXT", 0) != self._texts_seen:  # a vehicle on its own clock says so
                self._texts_seen = tel.counts.get("STATUSTEXT", 0)
                if _said(link, LOCKSTEP_IGNORED_TEXT):
                    raise _Failsafe(OWN_CLOCK)
            now = time.monotonic()
            if tel.time_boot_s > t_prev + 1e-6:
                if lpn_at is None:
                    lpn_at = now
                    self.stats.rtts_ms.append(1e3 * (now - start))
                if all(tel.counts.get(n, 0) > c0[n] for n in PERIOD_MESSAGES):
                    return True
                if now - lpn_at > 0.05:          # a part of the burst is missing: go on with what came
                    link.count("incomplete_period")
                    return True
            elif now > deadline:
                return False
            link.poll(0.005 if lpn_at is not None else min(0.02, max(deadline - now, 0.0)))

    def _soc_lockstep(self) -> None:
        bp = self.params.battery
        self.soc -= self.link.tel.batt_current_a * self.period / (3600.0 * bp.capacity_ah)

    def _soc_realtime(self) -> None:
        tel, bp = self.link.tel, self.params.battery
        if not math.isfinite(self.consumed0):      # no count at set-up (-1: not provided yet): count from the first
            self.consumed0 = tel.batt_consumed_ah
        if math.isfinite(tel.batt_consumed_ah) and math.isfinite(self.consumed0):
            self.soc = self.soc_initial - (tel.batt_consumed_ah - self.consumed0) / bp.capacity_ah

    def _release(self, t: float) -> None:
        if self.release_t is not None and not self.released and t >= self.release_t:
            self.link.release_payload()
            self.released = True
            self.est.set_dry_mass(self.est.model.dry_mass_kg - self.params.airframe.payload_kg)

    def run_lockstep(self) -> None:
        link, s = self.link, self.stats
        for k in range(max(int(round((self.duration - self.t_offset) / self.period)), 0)):
            t_ref = self.t_offset + k * self.period
            t_prev = link.tel.time_boot_s
            w0 = time.perf_counter()
            self._estimate_step()
            pos_ref, vel_ref = self.ms.reference(self.mission, t_ref)
            obs = self._observation(t_ref)
            engine, rpm = self.policy.engine_command(obs)
            setpoint = self.policy.dispatch(obs)
            gen = self._generator_setpoint(obs)
            self._release(t_ref)
            sent_batt = self._powertrain(engine, rpm, setpoint, gen)
            self._lateral_target(t_ref, pos_ref, vel_ref)     # the tick
            latency_ms = 1e3 * (time.perf_counter() - w0)
            s.latencies_ms.append(latency_ms)
            s.batt_sent_w.append(sent_batt)
            if not self._await_lockstep(t_prev):
                if link.restart_reason is not None:
                    raise _Failsafe(f"vehicle restarted: {link.restart_reason}")
                raise _Failsafe(f"no LOCAL_POSITION_NED within {self.cfg.lockstep_wait_s:g} s of a lockstep tick"
                                f"{self._new_vehicle_note()}")
            self._check_link(time.monotonic())
            self._soc_lockstep()
            s.steps += 1
            self.last_t = t_ref + self.period
            self._account(t_ref, pos_ref, sent_batt, latency_ms, vel_ref)

    # -------------------------------------------------------------------------------------------- real time
    def run_realtime(self) -> None:
        link, s, period = self.link, self.stats, self.period
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        fut = None
        good = (("run", None), None, None)  # last good (engine command, battery setpoint, generator setpoint)
        link.poll(0.0)
        link.deaf_threshold_s = period      # a stall of ours longer than a period defers the staleness checks
        wall_period = self.wall_period      # the period on the vehicle's clock, in our seconds (_measure_clock)
        t_next = time.monotonic()
        t_end_ref = self.duration
        try:
            while True:
                t_next += wall_period
                while True:
                    left = t_next - time.monotonic()
                    if left <= 0:
                        break
                    link.poll(min(left, 0.02))
                wake = time.monotonic()
                s.jitter_ms.append(1e3 * (wake - t_next))
                link.poll(0.0)
                self._check_link(wake)
                self._soc_realtime()
                t_ref = link.tel.time_boot_s - self.t0
                if self.clock_ratio != 1.0:         # faster than real time: on the vehicle's pace as it is now
                    self._repace(wake, t_ref)
                    wall_period = self.wall_period
                if t_ref >= t_end_ref - 1e-9:
                    self.last_t = t_ref
                    return
                self._estimate_step()
                pos_ref, vel_ref = self.ms.reference(self.mission, t_ref)
                obs = self._observation(t_ref)
                if fut is not None and fut.done():
                    good = fut.result()
                    fut = None
                if fut is None:
                    fut = pool.submit(self._policy_step, obs)
                    try:
                        good = fut.result(timeout=0.5 * wall_period)
                        fut = None
                    except concurrent.futures.TimeoutError:
                        s.plan_late += 1
                else:
                    s.plan_late += 1
                (engine, rpm), setpoint, gen = good
                self._release(t_ref)
                sent_batt = self._powertrain(engine, rpm, setpoint, gen)
                self._lateral_target(t_ref, pos_ref, vel_ref)
                done = time.monotonic()
                latency_ms = 1e3 * (done - wake)
                s.latencies_ms.append(latency_ms)
                s.batt_sent_w.append(sent_batt)
                s.steps += 1
                self.last_t = t_ref
                self._account(t_ref, pos_ref, sent_batt, latency_ms, vel_ref)
                end = time.monotonic()
                if end > t_next + wall_period:
                    s.record_overrun(t_s=round(t_ref, 4), monotonic_s=round(t_next, 4),
                                     late_ms=round(1e3 * (end - t_next - wall_period), 2),
                                     wake_late_ms=round(1e3 * (wake - t_next), 2), work_ms=round(1e3 * (end - wake), 2))
                    t_next = end                    # skip what was missed; no burst to catch up
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    def _policy_step(self, obs):
        return self.policy.engine_command(obs), self.policy.dispatch(obs), self._generator_setpoint(obs)

    def _generator_setpoint(self, obs):
        """The policy's generator setpoint (:meth:`companion.dispatch.DispatchPolicy.generator_setpoint`); None for a
        policy without one (a policy need only have reset / engine_command / dispatch)."""
        f = getattr(self.policy, "generator_setpoint", None)
        return None if f is None else f(obs)

    # ------------------------------------------------------------------------------------------------ ending
    def failsafe(self) -> None:
        """Stop commanding; the battery back to passive; LOITER requested once (not waited for)."""
        link = self.link
        if link.conn is None or link.vehicle_addr is None or not self.took_over:
            return                    # a vehicle never taken over is left as it is
        try:
            link.send_battery_setpoint(None)
            if self.gen_sent is not None:
                link.send_generator_setpoint(None)
            link.command_nowait(CMD_DO_SET_MODE, (1, COPTER_MODES["LOITER"]))
        except OSError:
            pass

    def summary(self, exit_code: int) -> dict:
        """This flight's summary so far (:func:`companion.summary.flight_summary`)."""
        cfg = self.cfg
        planned = hasattr(self, "lam")                  # the plan (and the lateral law) are made in the set-up
        return flight_summary(
            cfg=cfg, mission=self.mission, label=self.label,
            lateral=cfg.lateral or (cfg.policy if cfg.policy in LATERAL_LAWS else "vehicle"),
            exit_code=exit_code, reason=self.reason, duration_s=self.duration, period_s=self.period,
            stats=self.stats, link=self.link, estimator=self.est, params=self.params, fuel0_l=self.fuel0,
            soc_start=self.soc_start, soc_end=self.soc, prices=(self.lam, self.lam_surplus) if planned else None,
            lateral_law_flown=getattr(self, "lateral", None) is not None, flown_s=self.last_t,
            takeoff_s=self.t_offset if cfg.takeoff else None,
            wall_s=time.monotonic() - self.wall0, setup_s=self.setup_s, clock_ratio=self.clock_ratio,
            pace_ratio=self.pace_ratio)


class _Failsafe(Exception):
    pass


#: A --lockstep companion on a vehicle that runs on its own clock (seen in the set-up, or said by the vehicle).
OWN_CLOCK = "the vehicle runs on its own clock, not in lockstep: drop --lockstep (or start the vehicle with --lockstep)"


def _last_text(link: Link) -> str:
    """``: <the vehicle's last STATUSTEXT>`` (e.g. its PreArm reason), or nothing."""
    return f" (the vehicle's last text: {link.statustext[-1][1]!r})" if link.statustext else ""


def _said(link: Link, text: str) -> bool:
    """Whether the vehicle sent a STATUSTEXT starting with ``text`` (of the last ones the link keeps)."""
    return any(t.startswith(text) for _, t in link.statustext)


def fly_link(link: Link, cfg: RunConfig, dashboard=None, on_start=None) -> FlightResult:
    """Fly ``cfg`` over an opened :class:`~companion.link.Link`; returns the exit code and the summary.

    The link's :class:`~companion.link.SetpointLimits` are replaced by the vehicle's (plant tilt, the mission's
    speed limit, the battery window of ``cfg.params``). Exit code 0 when the reference time has been flown, 3 on a
    failsafe (``FlightResult.reason`` says which). KeyboardInterrupt is a failsafe too; a stop signal
    (:class:`infra.cli.Stopped`, under :func:`infra.cli.stop_signals`) ends the flight the same way with its own
    exit code, 128 + the signal's number. ``on_start()`` is called
    once the vehicle is armed in GUIDED and the first setpoint is about to go.

    ``cfg.mission == "vehicle"``: the mission is downloaded first (:func:`fetch_vehicle_mission`); no answer is exit
    3 with a short summary, no mission raises :class:`MissionError`.
    """
    if isinstance(cfg.mission, str) and cfg.mission.lower() == VEHICLE_MISSION:
        try:
            mission = fetch_vehicle_mission(link, cfg)
        except LinkError as exc:
            reason = f"mission download: {exc}"
            return FlightResult(EXIT_FAILSAFE, download_failure_summary(cfg, link, EXIT_FAILSAFE, reason), reason)
        cfg = dataclasses.replace(cfg, mission=mission)
    f = _Flight(link, cfg, dashboard)
    link.limits = SetpointLimits.for_vehicle(cfg.params, f.speed_limit)
    code = EXIT_DONE
    try:
        f.setup()
        if on_start is not None:
            on_start()
        if cfg.lockstep:
            f.run_lockstep()
        else:
            f.run_realtime()
        f.reason = "mission complete"
    except _Failsafe as exc:
        code, f.reason = EXIT_FAILSAFE, str(exc)
    except NonFiniteSetpoint as exc:
        code, f.reason = EXIT_FAILSAFE, f"non-finite setpoint ({exc})"
    except KeyboardInterrupt:
        code, f.reason = EXIT_FAILSAFE, "interrupted"
    except Stopped as exc:       # SIGINT, SIGTERM, SIGHUP under infra.cli.stop_signals: the same hand-back
        code = exc.exit_code
        f.reason = f"stopped by {exc}: " + ("battery back to passive, LOITER asked" if f.took_over
                                             else "the vehicle was not taken over, left as it was")
    except BaseException:
        f.failsafe()               # a bug: leave the vehicle holding on the passive bus, then let it surface
        raise
    if code != EXIT_DONE:
        f.failsafe()
    return FlightResult(code, f.summary(code), f.reason)
