"""ArduCopter's modes, arming and missions around the plant and the baseline autopilot, on a simulated clock.

:class:`Vehicle` knows nothing about MAVLink; :mod:`sitl.mavlink_vehicle` translates messages into its methods. Each
call that ArduCopter would answer with a COMMAND_ACK returns a :class:`Result` (``ok`` plus the reason, which the
endpoint maps to ACCEPTED / DENIED / FAILED). Time advances only through :meth:`Vehicle.step` (one control period)
or :meth:`Vehicle.advance` (as many whole periods as fit, the remainder carried over), so a run is a pure function
of the plant, the parameters and the sequence of calls.

The plant is any object with ``step(cmd, dt_s) -> state`` and a ``state`` property whose state has the fields of
``sitl.plant.PlantState``; its command class is taken from the plant's module (``Command``) unless given.
"""

from __future__ import annotations

import math
import sys
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from infra.mavlink.commands import (CMD_DO_CHANGE_SPEED, CMD_DO_GRIPPER, CMD_NAV_TAKEOFF, COPTER_MODES,
                                   NAV_COMMANDS)
from infra.mavlink.mission import MissionItem
from sitl.autopilot import Autopilot, AutopilotParams, GuidedTarget, ModeState
from sitl.vehicle_params import PARAMS

#: The flight modes this vehicle flies, by ArduCopter's numbers (Mode::Number in ArduCopter/mode.h): the MAVLink
#: layer's table plus ALT_HOLD and POSHOLD.
VEHICLE_MODES: dict[str, int] = {**COPTER_MODES, "ALT_HOLD": 2, "POSHOLD": 16}
VEHICLE_MODE_NAMES: dict[int, str] = {v: k for k, v in VEHICLE_MODES.items()}

#: Modes ArduCopter arms in (each mode's allows_arming, ArduCopter/mode*.h and mode_auto.cpp): AUTO only with
#: AUTO_OPTIONS bit 0 ("allow arming"); RTL, LAND and BRAKE never.
ARMABLE_MODES = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"}

#: Parameters the vehicle reads when its table has them, else these defaults (ArduCopter's), with the
#: AutopilotParams field and scale each sets.
OPTIONAL_PARAMS: dict[str, tuple[float, str | None, float]] = {
    "WP_YAW_BEHAVIOR": (2, "wp_yaw_behavior", 1.0),
    "ATC_SLEW_YAW": (6000, "slew_yaw_rad_s", math.radians(0.01)),        # cdeg/s
    "ATC_ACCEL_Y_MAX": (27000, "accel_yaw_rad_s2", math.radians(0.01)),  # cdeg/s^2
    "AUTO_OPTIONS": (0, None, 1.0),
}


def stored_mission(items: Sequence[MissionItem]) -> list[MissionItem]:
    """The mission as ArduPilot stores it, so that our index is the wire's seq: a DO_CHANGE_SPEED before each item
    whose own speed changes the speed in force (the rule of ``infra.mavlink.mission.wire_items``), each waypoint
    keeping its speed. A mission uploaded over MAVLink already has its DO_CHANGE_SPEED items and stays as it is."""
    out: list[MissionItem] = []
    speed = None
    for k, it in enumerate(items):
        if k and it.command == CMD_DO_CHANGE_SPEED:
            speed = it.speed_m_s
        elif k and it.command not in (CMD_DO_GRIPPER, CMD_NAV_TAKEOFF) and it.speed_m_s is not None \
                and it.speed_m_s != speed:
            out.append(MissionItem(CMD_DO_CHANGE_SPEED, speed_m_s=it.speed_m_s))
            speed = it.speed_m_s
        out.append(it)
    return out


@dataclass(frozen=True)
class Result:
    """Outcome of a vehicle command: ``code`` is "accepted", "denied" (invalid arguments) or "failed" (state)."""

    code: str
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.code == "accepted"


ACCEPTED = Result("accepted")


def _finite(*xs) -> bool:
    return all(x is not None and math.isfinite(x) for x in xs)


class Vehicle:
    """A simulated ArduCopter-like vehicle.

    Parameters
    ----------
    plant : the plant (see module docstring).
    period_s : control period, s (ArduCopter's position controller runs faster; 0.1 s is the companion's rate).
    params : parameter overrides, ``{name: value}`` (names of :data:`PARAMS`); unknown names raise KeyError.
    mission : optional list of :class:`~infra.mavlink.mission.MissionItem` (seq 0 = home) preloaded.
    command_type : the plant's command class; default ``Command`` from the plant's module.
    """

    def __init__(self, plant, period_s: float = 0.1, params: Mapping[str, float] | None = None,
                 mission: Sequence[MissionItem] | None = None, command_type=None):
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.plant = plant
        self.period_s = float(period_s)
        if command_type is None:
            command_type = getattr(sys.modules.get(type(plant).__module__), "Command", None)
        self.params: dict[str, float] = {k: float(v.default) for k, v in PARAMS.items()}
        for k, v in (params or {}).items():
            if k in OPTIONAL_PARAMS and k not in PARAMS:
                self.params[k] = float(v)
                continue
            if k not in PARAMS:
                raise KeyError(f"unknown parameter {k}")
            self.params[k] = float(v)
        self.autopilot = Autopilot(self._autopilot_params(), command_type=command_type)
        self.ms = ModeState()
        self.ms.home_ned_m = np.array(plant.state.pos_ned_m, float)
        if mission is not None:
            self.ms.mission = stored_mission(mission)
        self.steps = 0
        self._carry_s = 0.0
        self.last_command = None
        self.messages: list[tuple[int, str]] = []   # (MAV_SEVERITY, text) for STATUSTEXT, drained by the endpoint
        self.events: list[tuple[str, object]] = []  # mission/landing events, drained by the endpoint
        self.on_step: list[Callable[[Vehicle], None]] = []
        self.counters: dict[str, int] = {}
        # what the flight log records apart from the state, each entry (time_s, kind, ...): ("arm", armed, forced,
        # method, mode number), ("event", LogEvent id), ("mode", number), ("cmd", seq), ("mission", None) when the whole mission
        # changed, ("param", name, value); drained by sitl.flightlog (bounded: a vehicle without a log keeps only
        # the latest)
        self.journal: deque[tuple] = deque(maxlen=100_000)
        self.auto_armed = False

    # --------------------------------------------------------------------------------------------------- state
    @property
    def state(self):
        """The plant's current state (PlantState)."""
        return self.plant.state

    @property
    def time_s(self) -> float:
        return float(self.plant.state.time_s)

    @property
    def mode(self) -> str:
        return self.ms.mode

    @property
    def mode_number(self) -> int:
        return VEHICLE_MODES[self.ms.mode]

    @property
    def armed(self) -> bool:
        return self.ms.armed

    @property
    def landed(self) -> bool:
        return bool(self.plant.state.on_ground)

    def count(self, what: str) -> None:
        """Count an anomaly (rejected input and the like); the endpoint reports the counters."""
        self.counters[what] = self.counters.get(what, 0) + 1

    def say(self, text: str, severity: int = 6) -> None:
        self.messages.append((severity, text))

    def _journal(self, kind: str, *args) -> None:
        self.journal.append((self.time_s, kind, *args))

    # -------------------------------------------------------------------------------------------------- params
    def param(self, name: str) -> float:
        """A parameter's value; the optional ones (:data:`OPTIONAL_PARAMS`) at ArduCopter's default when unset."""
        if name in self.params:
            return self.params[name]
        return float(OPTIONAL_PARAMS[name][0])

    def _autopilot_params(self) -> AutopilotParams:
        kw = {s.field: self.params[n] * s.scale for n, s in PARAMS.items() if s.field}
        for n, (_, fld, scale) in OPTIONAL_PARAMS.items():
            if fld and fld not in kw:
                kw[fld] = self.param(n) * scale
        if kw["takeoff_alt_m"] <= 0:
            kw["takeoff_alt_m"] = self.params["MIS_TAKEOFF_ALT"]
        return AutopilotParams(**kw)

    def set_param(self, name: str, value: float) -> Result:
        """Set a parameter; out-of-range or non-finite values are refused (the old value stays)."""
        spec = PARAMS.get(name)
        if spec is None and name in OPTIONAL_PARAMS:
            if not _finite(value):
                self.count("param_rejected")
                return Result("denied", f"{name} {value} not finite")
            self.params[name] = float(value)
            self.autopilot.params = self._autopilot_params()
            self._journal("param", name, float(value))
            return ACCEPTED
        if spec is None:
            return Result("failed", f"unknown parameter {name}")
        if not _finite(value) or not spec.low <= value <= spec.high:
            self.count("param_rejected")
            return Result("denied", f"{name} {value} outside [{spec.low}, {spec.high}]")
        self.params[name] = float(value)
        self.autopilot.params = self._autopilot_params()
        self._journal("param", name, float(value))
        return ACCEPTED

    # --------------------------------------------------------------------------------------------------- modes
    def set_mode(self, mode: str | int) -> Result:
        """Switch flight mode (name or ArduCopter number)."""
        name = VEHICLE_MODE_NAMES.get(mode) if isinstance(mode, int) else str(mode).upper()
        if name not in VEHICLE_MODES:
            return Result("failed", f"unknown mode {mode}")
        ms = self.ms
        if name == "AUTO" and len(ms.mission) < 2:
            return Result("failed", "AUTO needs a mission")
        if name == ms.mode and name != "AUTO":
            return ACCEPTED
        if name == "AUTO" and ms.armed and self.plant.state.on_ground and not self._starts_with_takeoff():
            # ModeAuto::init: armed on the ground, the mission must begin with a take-off
            return Result("failed", "Auto: Missing Takeoff Cmd")
        here = np.array(self.plant.state.pos_ned_m, float)
        ms.mode = name
        ms.hold_ned_m = here
        ms.target = ms.pending_target = None
        ms.takeoff_down_m = None
        ms.phase = ""
        ms.landing = False
        ms.yaw_mode, ms.yaw_goal_rad, ms.yaw_rate_cmd_rad_s = None, None, 0.0
        if name == "AUTO":
            if ms.mission_done or ms.mission_index >= len(ms.mission):
                ms.mission_index = 0
            ms.mission_done = False
            ms.item_started = False
        self.autopilot._vel_shaped = None
        self.say(f"Mode {name}")
        self.events.append(("mode", name))
        self._journal("mode", VEHICLE_MODES[name])
        if name == "AUTO" and ms.armed:
            self._set_auto_armed()  # AUTO armed: the mission starts, as MISSION_START starts it in ArduCopter
        return ACCEPTED

    def _starts_with_takeoff(self) -> bool:
        for it in self.ms.mission[max(self.ms.mission_index, 1):]:
            if it.command in NAV_COMMANDS:
                return it.command == CMD_NAV_TAKEOFF
        return False

    def _set_auto_armed(self) -> None:
        if not self.auto_armed:
            self.auto_armed = True
            self._journal("event", 15)  # LogEvent::AUTO_ARMED

    def arm(self, arm: bool = True, force: bool = False) -> Result:
        ms = self.ms
        if arm:
            if ms.armed:
                return ACCEPTED
            auto_ok = ms.mode == "AUTO" and int(self.param("AUTO_OPTIONS")) & 1
            if ms.mode not in ARMABLE_MODES and not auto_ok and not force:
                # AP_Arming_Copter::arm_checks, as the firmware says it ("Arm: " + the mode's name)
                return Result("failed", f"Arm: {ms.mode} mode not armable")
            ms.armed = True
            ms.hold_ned_m = np.array(self.plant.state.pos_ned_m, float)
            ms.yaw_target_rad = float(self.plant.state.yaw_rad)
            if self.plant.state.on_ground:
                ms.home_ned_m = np.array(self.plant.state.pos_ned_m, float)
            self.autopilot.reset()
            self.say("Arming motors")
            self._journal("arm", True, bool(force), 1, self.mode_number)  # AP_Arming::Method::MAVLINK
            self._journal("event", 10)                 # LogEvent::ARMED
            if ms.mode == "AUTO":
                self._set_auto_armed()
            return ACCEPTED
        if not ms.armed:
            return ACCEPTED
        if not self.plant.state.on_ground and not force:
            return Result("failed", "Disarm: vehicle is flying")
        self._disarm(method=1)
        return ACCEPTED

    def _disarm(self, method: int = 13) -> None:
        """Disarm; ``method`` is AP_Arming::Method as the ARM record logs it (1 MAVLink, 13 landed)."""
        self.ms.armed = False
        self.ms.takeoff_down_m = self.ms.pending_target = None
        self.auto_armed = False
        self.say("Disarming motors")
        self._journal("arm", False, False, method, self.mode_number)
        self._journal("event", 11)  # LogEvent::DISARMED

    def takeoff(self, alt_m: float | None = None) -> Result:
        """GUIDED takeoff to ``alt_m`` above the current point (NaN/None: the default takeoff altitude)."""
        ms = self.ms
        if alt_m is None or (isinstance(alt_m, float) and math.isnan(alt_m)):
            alt_m = self.autopilot.params.takeoff_alt_m
        if not math.isfinite(alt_m) or not 0.0 < alt_m <= 1000.0:
            return Result("denied", f"takeoff altitude {alt_m} m")
        if ms.mode != "GUIDED":
            return Result("failed", "takeoff needs GUIDED")
        if not ms.armed:
            return Result("failed", "takeoff needs the vehicle armed")
        if not self.plant.state.on_ground:
            return Result("failed", "already flying")
        ms.hold_ned_m = np.array(self.plant.state.pos_ned_m, float)
        ms.takeoff_down_m = float(self.plant.state.pos_ned_m[2] - alt_m)
        ms.target = ms.pending_target = None
        self._set_auto_armed()  # Mode::do_user_takeoff sets auto_armed
        return ACCEPTED

    def land(self) -> Result:
        return self.set_mode("LAND")

    def set_guided_target(self, target: GuidedTarget) -> Result:
        """A GUIDED target (SET_POSITION_TARGET_LOCAL_NED); only taken in GUIDED, like ArduCopter.

        While a GUIDED takeoff is climbing, targets are accepted and held back (counted): the latest is flown when
        the climb ends, so a companion that streams setpoints from the start (MAVSDK's offboard does, at 20 Hz)
        cannot cut the takeoff short, and a single "fly here" sent just before the top is not lost.
        """
        if self.ms.mode != "GUIDED":
            return Result("failed", "not in GUIDED")
        if not self.ms.armed:
            return Result("failed", "not armed")
        for arr in (target.pos_ned_m, target.vel_ned_m_s, target.accel_ned_m_s2):
            if arr is not None and not np.all(np.isfinite(arr)):
                self.count("setpoint_rejected")
                return Result("denied", "non-finite setpoint")
        for x in (target.yaw_rad, target.yaw_rate_rad_s):
            if x is not None and not math.isfinite(x):
                self.count("setpoint_rejected")
                return Result("denied", "non-finite yaw")
        target.time_s = self.time_s
        if self.ms.takeoff_down_m is not None:
            self.count("setpoint_during_takeoff")
            self.ms.pending_target = target  # a GUIDED takeoff runs to its altitude first, then flies the latest
            return ACCEPTED
        self.ms.target = target
        return ACCEPTED

    # ------------------------------------------------------------------------------------------------- mission
    def set_mission(self, items: Sequence[MissionItem]) -> None:
        ms = self.ms
        ms.mission = stored_mission(items)
        self._journal("mission", None)
        ms.mission_index = 0
        ms.mission_done = False
        ms.item_started = False
        if ms.mode == "AUTO" and len(items) < 2:
            self.set_mode("LOITER")

    def set_mission_current(self, seq: int) -> Result:
        if not 0 <= seq < len(self.ms.mission):
            return Result("denied", f"no mission item {seq}")
        self.ms.mission_index = seq
        self.ms.mission_done = False
        self.ms.item_started = False
        self.events.append(("current", seq))
        return ACCEPTED

    # ----------------------------------------------------------------------------------------------- powertrain
    def set_battery_setpoint(self, power_w: float | None) -> Result:
        """Active DC-DC battery power, W (> 0 discharge); None or NaN = passive bus; clamped to HYB_BATT_PMAX."""
        if power_w is None or math.isnan(power_w):
            self.ms.batt_power_setpoint_w = None
            return ACCEPTED
        pmax = self.params["HYB_BATT_PMAX"]
        if abs(power_w) > pmax:
            self.count("batt_setpoint_clamped")
            power_w = math.copysign(pmax, power_w)
        self.ms.batt_power_setpoint_w = float(power_w)
        return ACCEPTED

    def set_generator_setpoint(self, power_w: float | None) -> Result:
        """The generator power (W at the bus) the DC-DC holds, the battery taking the rest of the load at every
        plant sub-step (:attr:`sitl.plant.Command.gen_power_setpoint_w`); None or NaN = none (the battery setpoint
        rules). It acts only while the converter is active (a battery setpoint given); clamped to 0 and up."""
        if power_w is None or math.isnan(power_w):
            self.ms.gen_power_setpoint_w = None
            return ACCEPTED
        if math.isinf(power_w):
            return Result("denied", f"generator setpoint {power_w}")
        self.ms.gen_power_setpoint_w = max(float(power_w), 0.0)
        return ACCEPTED

    def set_engine(self, engine: str, governor_rpm: float | None = None) -> Result:
        if engine not in ("run", "idle", "stop"):
            return Result("denied", f"engine state {engine}")
        if governor_rpm is not None and (not math.isfinite(governor_rpm) or not 0 <= governor_rpm <= 20000):
            return Result("denied", f"governor rpm {governor_rpm}")
        self.ms.engine = engine
        self.ms.governor_rpm = governor_rpm
        return ACCEPTED

    def release_payload(self) -> Result:
        self.ms.release_payload = True
        return ACCEPTED

    # ---------------------------------------------------------------------------------------------------- clock
    def step(self):
        """Advance exactly one control period; return the new plant state."""
        ms = self.ms
        was_on_ground = bool(self.plant.state.on_ground)
        cmd = self.autopilot.step(self.plant.state, ms, self.period_s)
        self.last_command = cmd
        state = self.plant.step(cmd, self.period_s)
        self.steps += 1
        if ms.armed and was_on_ground and not state.on_ground:
            self._journal("event", 28)  # LogEvent::NOT_LANDED
        for ev in ms.events:
            if ev[0] in ("current", "do"):
                self._journal("cmd", int(ev[1]))  # AP_Mission logs each command as it starts
            if ev[0] == "landed":
                self._journal("event", 17)  # LAND_COMPLETE_MAYBE
                self._journal("event", 18)  # LAND_COMPLETE
                self._disarm()
                self.say("Landed")
            elif ev[0] == "takeoff_done":
                self.say(f"Takeoff complete at {ev[1]:.1f} m")
            elif ev[0] == "mission_done":
                self.say("Mission complete")
            elif ev[0] == "reached":
                self.say(f"Reached command #{ev[1]}")
            self.events.append(ev)
        ms.events.clear()
        for hook in self.on_step:
            hook(self)
        return state

    def advance(self, dt_s: float) -> int:
        """Advance by ``dt_s`` seconds in whole control periods (the remainder is carried); return periods run."""
        self._carry_s += dt_s
        n = int(math.floor(self._carry_s / self.period_s + 1e-9))
        self._carry_s -= n * self.period_s
        for _ in range(n):
            self.step()
        return n
