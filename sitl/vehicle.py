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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from infra.mavlink.commands import COPTER_MODES, MODE_NAMES
from infra.mavlink.mission import MissionItem
from sitl.autopilot import Autopilot, AutopilotParams, GuidedTarget, ModeState
from sitl.vehicle_params import PARAMS

ARMABLE_MODES = {"STABILIZE", "GUIDED", "LOITER", "AUTO"}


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
            if k not in PARAMS:
                raise KeyError(f"unknown parameter {k}")
            self.params[k] = float(v)
        self.autopilot = Autopilot(self._autopilot_params(), command_type=command_type)
        self.ms = ModeState()
        self.ms.home_ned_m = np.array(plant.state.pos_ned_m, float)
        if mission is not None:
            self.ms.mission = list(mission)
        self.steps = 0
        self._carry_s = 0.0
        self.last_command = None
        self.messages: list[tuple[int, str]] = []   # (MAV_SEVERITY, text) for STATUSTEXT, drained by the endpoint
        self.events: list[tuple[str, object]] = []  # mission/landing events, drained by the endpoint
        self.on_step: list[Callable[[Vehicle], None]] = []
        self.counters: dict[str, int] = {}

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
        return COPTER_MODES[self.ms.mode]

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

    # -------------------------------------------------------------------------------------------------- params
    def _autopilot_params(self) -> AutopilotParams:
        kw = {s.field: self.params[n] * s.scale for n, s in PARAMS.items() if s.field}
        if kw["takeoff_alt_m"] <= 0:
            kw["takeoff_alt_m"] = self.params["MIS_TAKEOFF_ALT"]
        return AutopilotParams(**kw)

    def set_param(self, name: str, value: float) -> Result:
        """Set a parameter; out-of-range or non-finite values are refused (the old value stays)."""
        spec = PARAMS.get(name)
        if spec is None:
            return Result("failed", f"unknown parameter {name}")
        if not _finite(value) or not spec.low <= value <= spec.high:
            self.count("param_rejected")
            return Result("denied", f"{name} {value} outside [{spec.low}, {spec.high}]")
        self.params[name] = float(value)
        if spec.field or name == "MIS_TAKEOFF_ALT":
            self.autopilot.params = self._autopilot_params()
        return ACCEPTED

    # --------------------------------------------------------------------------------------------------- modes
    def set_mode(self, mode: str | int) -> Result:
        """Switch flight mode (name or ArduCopter number)."""
        name = MODE_NAMES.get(mode) if isinstance(mode, int) else str(mode).upper()
        if name not in COPTER_MODES:
            return Result("failed", f"unknown mode {mode}")
        ms = self.ms
        if name == "AUTO" and len(ms.mission) < 2:
            return Result("failed", "AUTO needs a mission")
        if name == ms.mode and name != "AUTO":
            return ACCEPTED
        here = np.array(self.plant.state.pos_ned_m, float)
        ms.mode = name
        ms.hold_ned_m = here
        ms.target = None
        ms.takeoff_down_m = None
        ms.phase = ""
        ms.landing = False
        if name == "AUTO":
            if ms.mission_done or ms.mission_index >= len(ms.mission):
                ms.mission_index = 0
            ms.mission_done = False
            ms.item_started = False
        self.autopilot._vel_shaped = None
        self.say(f"Mode {name}")
        self.events.append(("mode", name))
        return ACCEPTED

    def arm(self, arm: bool = True, force: bool = False) -> Result:
        ms = self.ms
        if arm:
            if ms.armed:
                return ACCEPTED
            if ms.mode not in ARMABLE_MODES and not force:
                return Result("failed", f"Arm: mode {ms.mode} not armable")
            ms.armed = True
            ms.hold_ned_m = np.array(self.plant.state.pos_ned_m, float)
            ms.yaw_target_rad = float(self.plant.state.yaw_rad)
            if self.plant.state.on_ground:
                ms.home_ned_m = np.array(self.plant.state.pos_ned_m, float)
            self.autopilot.reset()
            self.say("Arming motors")
            return ACCEPTED
        if not ms.armed:
            return ACCEPTED
        if not self.plant.state.on_ground and not force:
            return Result("failed", "Disarm: vehicle is flying")
        self._disarm()
        return ACCEPTED

    def _disarm(self) -> None:
        self.ms.armed = False
        self.ms.takeoff_down_m = None
        self.say("Disarming motors")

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
        ms.target = None
        return ACCEPTED

    def land(self) -> Result:
        return self.set_mode("LAND")

    def set_guided_target(self, target: GuidedTarget) -> Result:
        """A GUIDED target (SET_POSITION_TARGET_LOCAL_NED); only taken in GUIDED, like ArduCopter.

        While a GUIDED takeoff is climbing, targets are accepted but dropped (counted), so a companion that streams
        setpoints from the start (MAVSDK's offboard does, at 20 Hz) cannot cut the takeoff short.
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
            return ACCEPTED  # a GUIDED takeoff runs to its altitude first; targets streamed meanwhile are dropped
        self.ms.target = target
        return ACCEPTED

    # ------------------------------------------------------------------------------------------------- mission
    def set_mission(self, items: Sequence[MissionItem]) -> None:
        ms = self.ms
        ms.mission = list(items)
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
        cmd = self.autopilot.step(self.plant.state, ms, self.period_s)
        self.last_command = cmd
        state = self.plant.step(cmd, self.period_s)
        self.steps += 1
        for ev in ms.events:
            if ev[0] == "landed":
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
