"""The built-in baseline position controller: what a stock ArduCopter would do with this airframe.

This is the "unknown policy" the companion is compared against and the flight-mode logic behind the MAVLink
vehicle. It follows ArduCopter's cascade (AC_PosControl): position error → velocity through a square-root
controller (linear close in, constant deceleration far out, so the vehicle brakes at no more than the acceleration
limit), velocity error → acceleration through a PI with velocity feed-forward, the velocity target slew-limited by
the acceleration limit and the acceleration output limited in size and rate (jerk). Horizontal and vertical axes
are shaped separately with their own speed limits (WPNAV_SPEED, WPNAV_SPEED_UP, WPNAV_SPEED_DN).

Mode behaviour (ArduCopter names):

* GUIDED: a position, velocity or acceleration target (or position + velocity feed-forward), as
  SET_POSITION_TARGET_LOCAL_NED carries them. A velocity or acceleration target older than ``guided_timeout_s``
  is dropped and the vehicle holds where it is (ArduCopter's GUID_TIMEOUT). A takeoff in GUIDED climbs to the
  takeoff altitude above the take-off point and then holds.
* LOITER, BRAKE, POSHOLD: hold the position captured on entry (no pilot input in simulation).
* ALT_HOLD: the altitude captured on entry, level attitude (centred sticks): the vehicle drifts with the wind.
* AUTO: fly the mission items in order: NAV_TAKEOFF, NAV_WAYPOINT (hold time in param 1, at the current speed),
  NAV_LOITER_TIME, DO_CHANGE_SPEED, NAV_LAND, NAV_RETURN_TO_LAUNCH; unknown items are skipped. At the end of the
  mission hold at the last position.
* RTL: climb to ``rtl_alt_m`` (or stay higher), fly home, descend, land.
* LAND: hold horizontal position and descend at WPNAV_SPEED_DN down to ``land_alt_low_m``, then at LAND_SPEED;
  on touch-down the vehicle is reported landed (the vehicle disarms).

Heading (ArduCopter's AutoYaw, ArduCopter/autoyaw.cpp): WP_YAW_BEHAVIOR picks it for AUTO waypoints, GUIDED and
RTL (default 2: face the next waypoint, i.e. the direction of the velocity target as AC_PosControl takes it, except
in RTL, which holds); take-off, landing, LOITER, POSHOLD, ALT_HOLD hold it; a GUIDED target's yaw is a fixed heading
and its yaw rate a rate. The yaw command moves within ATC_SLEW_YAW (60 deg/s) and ATC_ACCEL_Y_MAX (270 deg/s^2);
the plant follows it through its own yaw lag (the plant takes a yaw angle, not a rate).

Everything here is arithmetic on the state it is given; :meth:`Autopilot.step` has no I/O and no clock of its own.
The few memories a cascade needs (velocity integrator, shaped velocity target, last acceleration output) live in the
:class:`Autopilot` instance; the mode and mission progress live in :class:`ModeState`, which the vehicle owns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from infra.mavlink.commands import (CMD_DO_CHANGE_SPEED, CMD_DO_GRIPPER, CMD_NAV_LAND, CMD_NAV_LOITER_TIME,
                                   CMD_NAV_LOITER_UNLIM, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT,
                                   NAV_COMMANDS)
from infra.mavlink.mission import MissionItem
from sitl.model.constants import GRAVITY_M_S2
from sitl.plant import Command

#: The command for idling rotors on the ground: an acceleration of g downwards is zero thrust (plant convention).
IDLE_ACCEL = np.array([0.0, 0.0, GRAVITY_M_S2])


@dataclass(frozen=True)
class AutopilotParams:
    """Limits and gains, ArduCopter 4.6 defaults converted to SI (parameter name in each comment)."""

    pos_xy_p: float = 1.0             # PSC_POSXY_P
    vel_xy_p: float = 2.0             # PSC_VELXY_P
    vel_xy_i: float = 1.0             # PSC_VELXY_I
    vel_xy_imax_m_s2: float = 1.0     # PSC_VELXY_IMAX 100 cm/s^2
    pos_z_p: float = 1.0              # PSC_POSZ_P
    vel_z_p: float = 5.0              # PSC_VELZ_P
    vel_z_i: float = 0.5              # not in 4.6 (its vertical loop is P on velocity, PID on accel); removes droop
    speed_xy_m_s: float = 10.0        # WPNAV_SPEED 1000 cm/s
    speed_up_m_s: float = 2.5         # WPNAV_SPEED_UP 250 cm/s
    speed_dn_m_s: float = 1.5         # WPNAV_SPEED_DN 150 cm/s
    accel_xy_m_s2: float = 2.5        # WPNAV_ACCEL 250 cm/s^2 (target shaping)
    accel_xy_max_m_s2: float = 5.0    # the lean-angle limit of the output (about 27 deg)
    accel_z_m_s2: float = 2.5         # WPNAV_ACCEL_Z 100 cm/s^2 is gentler; 2.5 keeps 10 Hz takeoffs brisk
    jerk_xy_m_s3: float = 10.0        # output slew; PSC_JERK_XY 5 m/s^3 acts on the target in AC_PosControl
    jerk_z_m_s3: float = 10.0         # PSC_JERK_Z 5 m/s^3, same remark
    wp_radius_m: float = 2.0          # WPNAV_RADIUS 200 cm
    land_speed_m_s: float = 0.5       # LAND_SPEED 50 cm/s
    land_alt_low_m: float = 10.0      # LAND_ALT_LOW 1000 cm
    rtl_alt_m: float = 15.0           # RTL_ALT 1500 cm
    guided_timeout_s: float = 3.0     # GUID_TIMEOUT 3 s
    takeoff_alt_m: float = 10.0       # default when NAV_TAKEOFF gives none (PILOT_TKOFF_ALT is 0 in 4.6)
    wp_yaw_behavior: int = 2          # WP_YAW_BEHAVIOR 2: face the next waypoint except in RTL
    slew_yaw_rad_s: float = math.radians(60.0)     # ATC_SLEW_YAW 6000 cdeg/s (AC_AttitudeControl.h default)
    accel_yaw_rad_s2: float = math.radians(270.0)  # ATC_ACCEL_Y_MAX 27000 cdeg/s^2
    yaw_p: float = 4.5                # ATC_ANG_YAW_P, the heading error to yaw rate gain


@dataclass
class GuidedTarget:
    """A GUIDED target: any of position (m), velocity (m/s), acceleration (m/s^2) in NED; ``None`` = not given."""

    pos_ned_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    accel_ned_m_s2: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    time_s: float = 0.0


@dataclass
class ModeState:
    """The flight-mode state the autopilot reads and advances (owned by the vehicle).

    ``events`` collects what happened during a step for the vehicle to report: ``("reached", seq)``,
    ``("current", seq)``, ``("mission_done", seq)``, ``("takeoff_done", alt_m)``, ``("landed", None)``,
    ``("timeout", None)``.
    """

    mode: str = "STABILIZE"
    armed: bool = False
    home_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold_ned_m: np.ndarray | None = None
    yaw_target_rad: float = 0.0
    target: GuidedTarget | None = None
    pending_target: GuidedTarget | None = None   # the latest GUIDED target received during a takeoff climb
    takeoff_down_m: float | None = None
    mission: list[MissionItem] = field(default_factory=list)
    mission_index: int = 0          # current seq; 0 is home and never flown
    mission_done: bool = False
    item_started: bool = False
    hold_until_s: float | None = None
    speed_m_s: float | None = None  # DO_CHANGE_SPEED override of speed_xy_m_s
    phase: str = ""                 # RTL: climb / return / land; AUTO: land
    landing: bool = False
    batt_power_setpoint_w: float | None = None   # active DC-DC battery power, W (> 0 discharge); None = passive
    gen_power_setpoint_w: float | None = None    # the generator power the DC-DC holds instead (W); None = none
    engine: str = "run"                          # "run" | "idle" | "stop"
    governor_rpm: float | None = None
    release_payload: bool = False
    events: list[tuple[str, object]] = field(default_factory=list)
    # heading, as ArduCopter's AutoYaw: "hold", "next_wp" (face the path: the horizontal direction of the velocity
    # target), "look_ahead" (the ground course), "fixed" (yaw_goal_rad), "rate" (yaw_rate_cmd_rad_s); None: the
    # mode's default, chosen on its first step
    yaw_mode: str | None = None
    yaw_goal_rad: float | None = None
    #: AUTO on a waypoint leg: the bearing to the waypoint flown to, and, nearing a pass-through waypoint, the next
    #: leg's bearing, turned to before the corner as ArduCopter's nose turns with its S-curve path; None: the path's
    #: direction (the shaped velocity target)
    yaw_wp_rad: float | None = None
    yaw_rate_cmd_rad_s: float = 0.0
    yaw_rate_rad_s: float = 0.0     # the shaped rate of yaw_target_rad


def sqrt_controller(error: float, p: float, accel_max: float) -> float:
    """ArduPilot's square-root controller: velocity for a position ``error`` (m), braking at ``accel_max``."""
    if accel_max <= 0.0 or p <= 0.0:
        return error * p
    linear = accel_max / (p * p)  # where the linear and the sqrt laws meet with equal slope
    if abs(error) <= linear:
        return error * p
    return math.copysign(math.sqrt(2.0 * accel_max * (abs(error) - linear / 2.0)), error)


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.hypot(v[0], v[1]))
    return v * (limit / n) if n > limit > 0.0 else v


class Autopilot:
    """The cascade and the mode logic; call :meth:`step` once per control period."""

    def __init__(self, params: AutopilotParams | None = None, command_type=None):
        self.params = params or AutopilotParams()
        self.command_type = command_type or Command
        self.reset()

    def reset(self) -> None:
        """Forget the controller memories (on arming and on mode changes that capture a new target)."""
        self._i_xy = np.zeros(2)
        self._i_z = 0.0
        self._vel_shaped = None
        self._acc_out = np.zeros(3)

    # ---------------------------------------------------------------------------------------------------- cascade
    def position_control(self, state, pos_ned_m, vel_ff_m_s=None, dt_s: float = 0.1,
                         speed_xy_m_s: float | None = None, carry_m: float = 0.0) -> np.ndarray:
        """Acceleration (NED, m/s^2, gravity excluded) to reach ``pos_ned_m`` with optional feed-forward velocity.

        ``carry_m`` is how far beyond the target the vehicle may keep going without stopping (a pass-through
        waypoint followed by a leg in nearly the same direction): braking is planned for the distance plus it.
        """
        p = self.params
        err = np.asarray(pos_ned_m, float) - state.pos_ned_m
        speed = p.speed_xy_m_s if speed_xy_m_s is None else speed_xy_m_s
        d = float(np.hypot(err[0], err[1]))
        v_xy = np.zeros(2)
        if d > 1e-9:
            v_xy = err[:2] / d * min(sqrt_controller(d + carry_m, p.pos_xy_p, p.accel_xy_m_s2), speed)
        v_z = sqrt_controller(float(err[2]), p.pos_z_p, p.accel_z_m_s2)
        v = np.array([v_xy[0], v_xy[1], v_z])
        if vel_ff_m_s is not None:
            v = v + np.asarray(vel_ff_m_s, float)
        return self.velocity_control(state, v, dt_s, speed_xy_m_s=speed)

    def velocity_control(self, state, vel_ned_m_s, dt_s: float = 0.1, accel_ff_m_s2=None,
                         speed_xy_m_s: float | None = None) -> np.ndarray:
        """Acceleration (NED, m/s^2) to follow ``vel_ned_m_s`` within the speed, acceleration and jerk limits."""
        p = self.params
        v_t = np.asarray(vel_ned_m_s, float).copy()
        v_t[:2] = _limit_norm(v_t[:2], p.speed_xy_m_s if speed_xy_m_s is None else speed_xy_m_s)
        v_t[2] = min(max(v_t[2], -p.speed_up_m_s), p.speed_dn_m_s)
        # Shape the target: it may change no faster than the acceleration limits allow.
        if self._vel_shaped is None:
            self._vel_shaped = np.array(state.vel_ned_m_s, float)
        dv = v_t - self._vel_shaped
        dv[:2] = _limit_norm(dv[:2], p.accel_xy_m_s2 * dt_s)
        dv[2] = min(max(dv[2], -p.accel_z_m_s2 * dt_s), p.accel_z_m_s2 * dt_s)
        v_prev = self._vel_shaped
        self._vel_shaped = v_prev + dv
        a_ff = dv / dt_s if dt_s > 0 else np.zeros(3)
        if accel_ff_m_s2 is not None:
            a_ff = a_ff + np.asarray(accel_ff_m_s2, float)
        e = self._vel_shaped - state.vel_ned_m_s
        self._i_xy = _limit_norm(self._i_xy + p.vel_xy_i * e[:2] * dt_s, p.vel_xy_imax_m_s2)
        self._i_z = min(max(self._i_z + p.vel_z_i * e[2] * dt_s, -1.0), 1.0)
        a = np.empty(3)
        a[:2] = p.vel_xy_p * e[:2] + self._i_xy + a_ff[:2]
        a[2] = p.vel_z_p * e[2] + self._i_z + a_ff[2]
        return self._limit_accel(a, dt_s)

    def _limit_accel(self, a: np.ndarray, dt_s: float) -> np.ndarray:
        p = self.params
        a = np.nan_to_num(np.asarray(a, float))
        a[:2] = _limit_norm(a[:2], p.accel_xy_max_m_s2)
        a[2] = min(max(a[2], -p.accel_z_m_s2 * 2.0), p.accel_z_m_s2 * 2.0)
        da = a - self._acc_out
        da[:2] = _limit_norm(da[:2], p.jerk_xy_m_s3 * dt_s)
        da[2] = min(max(da[2], -p.jerk_z_m_s3 * dt_s), p.jerk_z_m_s3 * dt_s)
        self._acc_out = self._acc_out + da
        return self._acc_out.copy()

    # ------------------------------------------------------------------------------------------------------- modes
    def step(self, state, ms: ModeState, dt_s: float):
        """One control period: the plant command for ``state`` (a PlantState) in the mode ``ms`` describes.

        Returns a ``command_type`` (the plant's Command): the acceleration and yaw from the cascade, the
        powertrain settings (battery and generator setpoints, engine, governor, payload) copied from ``ms`` (the
        generator's only with the converter active: a passive bus has nothing to hold it with).
        """
        acc = self._accel(state, ms, dt_s)
        yaw = self._heading(state, ms, dt_s)
        return self.command_type(accel_ned_m_s2=acc, yaw_rad=float(yaw),
                                 batt_power_setpoint_w=ms.batt_power_setpoint_w, engine=ms.engine,
                                 governor_rpm=ms.governor_rpm, release_payload=ms.release_payload,
                                 gen_power_setpoint_w=(ms.gen_power_setpoint_w if ms.batt_power_setpoint_w is not None
                                                       else None))

    def _accel(self, state, ms: ModeState, dt_s: float) -> np.ndarray:
        if not ms.armed:
            self.reset()
            ms.hold_ned_m = None
            self._ground_heading(state, ms)
            return IDLE_ACCEL.copy()
        pos = state.pos_ned_m
        if ms.hold_ned_m is None:
            ms.hold_ned_m = np.array(pos, float)
        mode = ms.mode
        if mode == "GUIDED":
            acc = self._guided(state, ms, dt_s)
        elif mode == "AUTO":
            acc = self._auto(state, ms, dt_s)
        elif mode == "RTL":
            ms.yaw_mode = self.default_yaw_mode(rtl=True)
            acc = self._rtl(state, ms, dt_s)
        elif mode == "LAND":
            ms.yaw_mode = "hold"
            acc = self._land(state, ms, dt_s, ms.hold_ned_m[:2])
        elif mode == "ALT_HOLD":
            ms.yaw_mode = "hold"
            acc = self._alt_hold(state, ms, dt_s)
        elif mode in ("LOITER", "BRAKE", "POSHOLD") or not state.on_ground:
            ms.yaw_mode = "hold"
            acc = self.position_control(state, ms.hold_ned_m, dt_s=dt_s)
        else:  # STABILIZE on the ground with no pilot: motors at idle
            ms.yaw_mode = "hold"
            acc = np.zeros(3)
        if state.on_ground and acc[2] >= -0.05:
            # on the ground and not climbing: spin at idle (zero thrust), as ArduCopter's landed state does, and
            # start the next climb from hover-thrust acceleration through the jerk limit
            self.reset()
            self._ground_heading(state, ms)
            return IDLE_ACCEL.copy()
        return acc

    # ------------------------------------------------------------------------------------------------------- heading
    def default_yaw_mode(self, rtl: bool = False) -> str:
        """The heading mode WP_YAW_BEHAVIOR gives a waypoint-like flight (ArduCopter autoyaw.cpp default_mode):
        0 hold, 1 face the next waypoint, 2 the same except in RTL (hold), 3 look ahead along the ground course."""
        b = int(self.params.wp_yaw_behavior)
        if b == 0 or (b == 2 and rtl):
            return "hold"
        return "look_ahead" if b == 3 else "next_wp"

    @staticmethod
    def _ground_heading(state, ms: ModeState) -> None:
        # disarmed or landed: the heading target is where the vehicle points (ArduCopter resets its yaw target on
        # the ground), so a take-off starts without a yaw step
        ms.yaw_target_rad = float(state.yaw_rad)
        ms.yaw_rate_rad_s = 0.0

    def _heading(self, state, ms: ModeState, dt_s: float) -> float:
        """The yaw command: the heading target of ``ms.yaw_mode``, reached through ArduCopter's yaw shaping (a
        square-root controller on the heading error with ATC_ANG_YAW_P, the rate within ATC_SLEW_YAW and its
        change within ATC_ACCEL_Y_MAX). The plant follows the command through its own yaw lag."""
        p = self.params
        if not ms.armed or dt_s <= 0.0:
            return ms.yaw_target_rad
        mode = ms.yaw_mode or "hold"
        if mode == "rate":
            want = ms.yaw_rate_cmd_rad_s
        else:
            goal = ms.yaw_target_rad
            if mode == "fixed" and ms.yaw_goal_rad is not None:
                goal = ms.yaw_goal_rad
            elif mode == "next_wp":
                # AC_PosControl::calculate_yaw_and_rate_yaw: the path's direction once the velocity target exceeds
                # 5 % of the horizontal speed limit; slower than that the last direction is kept
                v = self._vel_shaped
                if ms.yaw_wp_rad is not None:
                    ms.yaw_goal_rad = ms.yaw_wp_rad
                elif v is not None and math.hypot(v[0], v[1]) > 0.05 * p.speed_xy_m_s:
                    ms.yaw_goal_rad = math.atan2(v[1], v[0])
                if ms.yaw_goal_rad is not None:
                    goal = ms.yaw_goal_rad
            elif mode == "look_ahead":
                v = state.vel_ned_m_s
                if math.hypot(v[0], v[1]) > 1.0:  # YAW_LOOK_AHEAD_MIN_SPEED 100 cm/s (autoyaw.cpp)
                    ms.yaw_goal_rad = math.atan2(v[1], v[0])
                if ms.yaw_goal_rad is not None:
                    goal = ms.yaw_goal_rad
            err = math.remainder(goal - ms.yaw_target_rad, 2 * math.pi)
            want = sqrt_controller(err, p.yaw_p, p.accel_yaw_rad_s2)
            want = max(-p.slew_yaw_rad_s, min(p.slew_yaw_rad_s, want))
            if abs(want * dt_s) > abs(err):  # never step past the goal within one period
                want = err / dt_s
        step = p.accel_yaw_rad_s2 * dt_s
        ms.yaw_rate_rad_s += max(-step, min(step, want - ms.yaw_rate_rad_s))
        if mode != "rate" and abs(ms.yaw_rate_rad_s * dt_s) > abs(err):
            ms.yaw_rate_rad_s = err / dt_s
        ms.yaw_target_rad = math.remainder(ms.yaw_target_rad + ms.yaw_rate_rad_s * dt_s, 2 * math.pi)
        return ms.yaw_target_rad

    def _alt_hold(self, state, ms: ModeState, dt_s: float) -> np.ndarray:
        """ALT_HOLD with centred sticks: the altitude captured on entry held, the lean angles level (zero
        horizontal acceleration command), so the vehicle drifts with the wind as ArduCopter's does."""
        p = self.params
        v_z = sqrt_controller(float(ms.hold_ned_m[2] - state.pos_ned_m[2]), p.pos_z_p, p.accel_z_m_s2)
        v = np.array([state.vel_ned_m_s[0], state.vel_ned_m_s[1], v_z])
        a = self.velocity_control(state, v, dt_s)
        a[:2] = 0.0
        self._acc_out[:2] = 0.0
        self._i_xy[:] = 0.0
        self._vel_shaped = None
        return a

    def _hold_here(self, state, ms: ModeState) -> None:
        ms.hold_ned_m = np.array(state.pos_ned_m, float)

    def _guided(self, state, ms: ModeState, dt_s: float) -> np.ndarray:
        p = self.params
        if ms.takeoff_down_m is not None:
            ms.yaw_mode = "hold"  # a GUIDED takeoff holds the heading (ArduCopter's takeoff holds auto yaw)
            goal = np.array([ms.hold_ned_m[0], ms.hold_ned_m[1], ms.takeoff_down_m])
            if abs(state.pos_ned_m[2] - ms.takeoff_down_m) < 0.2:
                ms.events.append(("takeoff_done", -ms.takeoff_down_m))
                ms.hold_ned_m = goal
                ms.takeoff_down_m = None
                # a target sent during the climb (a "fly here" right after the takeoff) is flown now, not lost
                ms.target, ms.pending_target = ms.pending_target, None
            return self.position_control(state, goal, dt_s=dt_s)
        t = ms.target
        if ms.yaw_mode is None or (ms.yaw_mode == "hold" and t is None):
            ms.yaw_mode = self.default_yaw_mode()  # ModeGuided::init: auto yaw to its default
        if t is None:
            return self.position_control(state, ms.hold_ned_m, dt_s=dt_s)
        # ModeGuided::set_yaw_state: a yaw given is a fixed heading reached at ATC_SLEW_YAW, a yaw rate given is
        # followed, neither: the default (WP_YAW_BEHAVIOR: face the destination / the direction of travel)
        if t.yaw_rad is not None:
            ms.yaw_mode, ms.yaw_goal_rad = "fixed", math.remainder(t.yaw_rad, 2 * math.pi)
        elif t.yaw_rate_rad_s is not None:
            ms.yaw_mode, ms.yaw_rate_cmd_rad_s = "rate", t.yaw_rate_rad_s
        elif ms.yaw_mode in ("fixed", "rate", "hold"):
            ms.yaw_mode, ms.yaw_goal_rad = self.default_yaw_mode(), None
        stale = state.time_s - t.time_s > p.guided_timeout_s
        if t.pos_ned_m is not None:  # a position target stays valid (ArduCopter times out only vel/accel)
            ff = None if (t.vel_ned_m_s is None or stale) else t.vel_ned_m_s
            return self.position_control(state, t.pos_ned_m, vel_ff_m_s=ff, dt_s=dt_s)
        if stale:
            ms.events.append(("timeout", None))
            ms.target = None
            ms.yaw_rate_cmd_rad_s = 0.0  # as ArduCopter's guided timeout: a yaw rate stops with the velocity
            self._hold_here(state, ms)
            return self.position_control(state, ms.hold_ned_m, dt_s=dt_s)
        if t.vel_ned_m_s is not None:
            return self.velocity_control(state, t.vel_ned_m_s, dt_s, accel_ff_m_s2=t.accel_ned_m_s2)
        self._vel_shaped = None
        return self._limit_accel(t.accel_ned_m_s2, dt_s)

    def _land(self, state, ms: ModeState, dt_s: float, xy) -> np.ndarray:
        p = self.params
        alt = -state.pos_ned_m[2] + ms.home_ned_m[2]
        speed = p.land_speed_m_s if alt <= p.land_alt_low_m else p.speed_dn_m_s
        if state.on_ground and ms.landing:
            ms.events.append(("landed", None))
            ms.landing = False
            self.reset()
            return np.zeros(3)
        ms.landing = True
        err = np.array([xy[0], xy[1], 0.0]) - state.pos_ned_m
        v = np.zeros(3)
        d = float(np.hypot(err[0], err[1]))
        if d > 1e-9:
            v[:2] = err[:2] / d * min(sqrt_controller(d, p.pos_xy_p, p.accel_xy_m_s2), p.speed_xy_m_s)
        v[2] = speed
        return self.velocity_control(state, v, dt_s)

    def _rtl(self, state, ms: ModeState, dt_s: float) -> np.ndarray:
        p = self.params
        home = ms.home_ned_m
        if not ms.phase:
            ms.phase = "climb"
            ms.hold_ned_m = np.array(state.pos_ned_m, float)
        rtl_down = min(home[2] - p.rtl_alt_m, ms.hold_ned_m[2])
        if ms.phase == "climb":
            goal = np.array([ms.hold_ned_m[0], ms.hold_ned_m[1], rtl_down])
            if state.pos_ned_m[2] - rtl_down < 0.5:
                ms.phase = "return"
            return self.position_control(state, goal, dt_s=dt_s)
        if ms.phase == "return":
            goal = np.array([home[0], home[1], rtl_down])
            if np.hypot(*(state.pos_ned_m[:2] - home[:2])) < p.wp_radius_m / 4 and \
                    np.linalg.norm(state.vel_ned_m_s) < 0.5:
                ms.phase = "land"
            return self.position_control(state, goal, dt_s=dt_s, speed_xy_m_s=ms.speed_m_s)
        return self._land(state, ms, dt_s, home[:2])

    def _auto(self, state, ms: ModeState, dt_s: float) -> np.ndarray:
        p = self.params
        if ms.mission_index < 1:
            ms.mission_index = 1
            ms.item_started = False
        self._run_do_items(ms)
        if ms.mission_done or ms.mission_index >= len(ms.mission):
            return self.position_control(state, ms.hold_ned_m, dt_s=dt_s)
        item = ms.mission[ms.mission_index]
        if not ms.item_started:
            # the current item is always a navigation command: the DO items before it ran on the way here
            # (AP_Mission::advance_current_nav_cmd), so MISSION_CURRENT never names a DO item
            ms.events.append(("current", ms.mission_index))
            ms.item_started = True
            ms.hold_until_s = None
            ms.phase = ""
            if item.speed_m_s is not None and item.speed_m_s > 0 and item.command == CMD_NAV_WAYPOINT:
                ms.speed_m_s = min(item.speed_m_s, 30.0)  # as ArduCopter, mission speeds may exceed WPNAV_SPEED
            if item.command in (CMD_NAV_TAKEOFF, CMD_NAV_LAND, CMD_NAV_LOITER_TIME, CMD_NAV_LOITER_UNLIM) and \
                    not item.relative:
                ms.hold_ned_m = np.array(state.pos_ned_m, float)
        speed = ms.speed_m_s
        # heading per command, as ArduCopter's mode_auto.cpp: take-off and landing hold it, RTL takes
        # WP_YAW_BEHAVIOR's RTL choice, waypoints and loiters its default (face the next waypoint)
        if item.command in (CMD_NAV_TAKEOFF, CMD_NAV_LAND):
            ms.yaw_mode = "hold"
        else:
            ms.yaw_mode = self.default_yaw_mode(rtl=item.command == CMD_NAV_RETURN_TO_LAUNCH)
        if item.command == CMD_NAV_RETURN_TO_LAUNCH:
            return self._rtl(state, ms, dt_s)
        if item.command == CMD_NAV_LAND:
            xy = ms.hold_ned_m[:2] if not item.relative else (item.north_m, item.east_m)
            return self._land(state, ms, dt_s, xy)
        if item.command == CMD_NAV_TAKEOFF:
            goal = np.array([ms.hold_ned_m[0], ms.hold_ned_m[1], item.down_m])
            if abs(state.pos_ned_m[2] - item.down_m) < 0.5:
                ms.hold_ned_m = goal
                self._next_item(ms)
            return self.position_control(state, goal, dt_s=dt_s)
        if item.relative:
            goal = np.array([item.north_m, item.east_m, item.down_m])
        else:
            goal = ms.hold_ned_m.copy()
        pass_through = item.command == CMD_NAV_WAYPOINT and item.hold_s <= 0
        if ms.hold_until_s is None:
            dist = float(np.linalg.norm(goal - state.pos_ned_m))
            radius = p.wp_radius_m if item.hold_s <= 0 else p.wp_radius_m / 4
            leg = goal - ms.hold_ned_m
            passed = pass_through and float(leg @ leg) > 1e-6 and float((goal - state.pos_ned_m) @ leg) <= 0.0
            if dist < radius or passed:  # a fast pass-through waypoint counts once the vehicle is past it
                if item.command == CMD_NAV_LOITER_UNLIM:
                    ms.hold_until_s = math.inf
                else:
                    ms.hold_until_s = state.time_s + max(item.hold_s, 0.0)
        if ms.hold_until_s is not None and state.time_s >= ms.hold_until_s:
            ms.hold_ned_m = goal
            self._next_item(ms)
        carry = 0.0
        ms.yaw_wp_rad = None
        if item.command == CMD_NAV_WAYPOINT and item.relative and ms.hold_until_s is None:
            to_go = goal[:2] - state.pos_ned_m[:2]
            ahead = self._turn_ahead(state, ms, goal[:2]) if pass_through else None
            if ahead is not None:
                ms.yaw_wp_rad = ahead
            elif float(np.hypot(*to_go)) > 2.0 * p.wp_radius_m:    # close in, the bearing swings: the path's
                ms.yaw_wp_rad = math.atan2(to_go[1], to_go[0])
        if pass_through and ms.hold_until_s is None:
            carry, v_corner = self._carry_m(ms, state.pos_ned_m[:2], goal[:2])
            d = float(np.hypot(*(goal[:2] - state.pos_ned_m[:2])))
            v_max = math.sqrt(v_corner ** 2 + 2.0 * p.accel_xy_m_s2 * d)
            speed = min(speed if speed is not None else p.speed_xy_m_s, v_max)
        return self.position_control(state, goal, dt_s=dt_s, speed_xy_m_s=speed, carry_m=carry)

    def _turn_ahead(self, state, ms: ModeState, goal_xy) -> float | None:
        """The next leg's bearing once the vehicle is within the distance it covers while turning to it (the turn at
        ATC_SLEW_YAW plus the time to reach that rate at ATC_ACCEL_Y_MAX), else None."""
        p = self.params
        nxt = next((it for it in ms.mission[ms.mission_index + 1:] if it.command in NAV_COMMANDS), None)
        if nxt is None or nxt.command != CMD_NAV_WAYPOINT or not nxt.relative:
            return None
        leg_out = np.array([nxt.north_m, nxt.east_m]) - np.asarray(goal_xy, float)
        if float(np.hypot(*leg_out)) < 1e-6:
            return None
        bearing = math.atan2(leg_out[1], leg_out[0])
        turn = abs(math.remainder(bearing - ms.yaw_target_rad, 2 * math.pi))
        t_turn = turn / p.slew_yaw_rad_s + p.slew_yaw_rad_s / p.accel_yaw_rad_s2
        speed = float(np.hypot(*state.vel_ned_m_s[:2]))
        d = float(np.hypot(*(np.asarray(goal_xy, float) - state.pos_ned_m[:2])))
        return bearing if d <= speed * t_turn else None

    def _carry_m(self, ms: ModeState, here_xy, goal_xy) -> float:
        """Distance the vehicle may run on past the current waypoint: the following pass-through legs, each
        counted by how straight the path stays (cos^4 of the turn, compounded), up to the braking distance; and
        the highest speed at the waypoint for which the turn there stays within the acceleration limit, m/s."""
        p = self.params
        v_corner = math.inf
        need = max(p.speed_xy_m_s, ms.speed_m_s or 0.0) ** 2 / (2 * p.accel_xy_m_s2) + p.wp_radius_m
        carry, weight = 0.0, 1.0
        prev = np.asarray(goal_xy, float)
        leg_in = prev - np.asarray(here_xy, float)
        for item in ms.mission[ms.mission_index + 1:]:
            if item.command not in NAV_COMMANDS:
                continue
            if item.command != CMD_NAV_WAYPOINT or not item.relative:
                break
            nxt = np.array([item.north_m, item.east_m])
            leg_out = nxt - prev
            n_in, n_out = float(np.hypot(*leg_in)), float(np.hypot(*leg_out))
            if n_in < 1e-6 or n_out < 1e-6:
                break
            cos_turn = max(-1.0, min(1.0, float(leg_in @ leg_out) / (n_in * n_out)))
            if math.isinf(v_corner):
                half = 0.5 * math.acos(cos_turn)
                # the turn is taken on an arc of about one leg's length: R = L / (2 sin(theta/2))
                v_corner = math.sqrt(p.accel_xy_max_m_s2 * 0.6 * n_out / (2.0 * math.sin(half))) \
                    if half > 1e-4 else math.inf
            weight *= max(0.0, cos_turn) ** 4
            carry += weight * n_out
            if item.hold_s > 0 or carry >= need or weight < 0.05:
                break
            prev, leg_in = nxt, leg_out
        return carry, (0.0 if math.isinf(v_corner) and carry == 0.0 else v_corner)

    @staticmethod
    def _next_item(ms: ModeState, reached: bool = True) -> None:
        if reached:
            ms.events.append(("reached", ms.mission_index))
        ms.mission_index += 1
        ms.item_started = False
        ms.hold_until_s = None
        ms.phase = ""
        Autopilot._run_do_items(ms)

    @staticmethod
    def _run_do_items(ms: ModeState) -> None:
        """Run the DO items (and skip unknown ones) from the current index up to the next NAV item, at once, as
        AP_Mission::advance_current_nav_cmd does: the current seq only ever names a NAV item. Past the last item
        the mission is complete and its last NAV item stays current."""
        while ms.mission_index < len(ms.mission) and ms.mission[ms.mission_index].command not in NAV_COMMANDS:
            item = ms.mission[ms.mission_index]
            if item.command == CMD_DO_GRIPPER and item.hold_s == 0.0:  # param2 = 0: release
                ms.release_payload = True
            elif item.command == CMD_DO_CHANGE_SPEED and item.speed_m_s is not None and item.speed_m_s > 0:
                ms.speed_m_s = min(item.speed_m_s, 30.0)  # as ArduCopter, mission speeds may exceed WPNAV_SPEED
            ms.events.append(("do", ms.mission_index))
            ms.mission_index += 1
        if ms.mission_index >= len(ms.mission) and ms.mission and not ms.mission_done:
            ms.mission_done = True
            navs = [k for k in range(1, len(ms.mission)) if ms.mission[k].command in NAV_COMMANDS]
            ms.mission_index = navs[-1] if navs else len(ms.mission) - 1
            ms.events.append(("mission_done", ms.mission_index))
