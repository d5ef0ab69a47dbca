"""What commands the simulated vehicle: COMMAND_LONG / COMMAND_INT (acked as ArduCopter acks them), SET_MODE, the
GUIDED setpoints (SET_POSITION_TARGET_LOCAL_NED; in lockstep each one also advances the clock one period) and the
battery setpoint (HYBRID_BATTERY_SETPOINT, or NAMED_VALUE_FLOAT ``HBS_SETP`` as stock firmware carries it) and the
generator setpoint the DC-DC holds (NAMED_VALUE_FLOAT ``HBS_GEN``; NaN none).

Unknown commands get COMMAND_ACK UNSUPPORTED, invalid arguments DENIED, refusals in the current state FAILED;
non-finite or absurd setpoints are dropped and counted (``setpoint_rejected``); battery setpoints beyond
HYB_BATT_PMAX are clamped by the vehicle.
"""

from __future__ import annotations

import math

import numpy as np

from infra.mavlink import dialect
from infra.mavlink.commands import (ARM_FORCE_MAGIC, AUX_GENERATOR, AUX_GENERATOR_POSITIONS,
                                    CMD_COMPONENT_ARM_DISARM, CMD_DO_AUX_FUNCTION, CMD_DO_CHANGE_SPEED,
                                    CMD_DO_ENGINE_CONTROL, CMD_DO_GRIPPER, CMD_DO_REPOSITION, CMD_DO_SET_HOME,
                                    CMD_DO_SET_MISSION_CURRENT, CMD_DO_SET_MODE, CMD_GET_HOME_POSITION,
                                    CMD_GET_MESSAGE_INTERVAL, CMD_LOWEHEISER_SET_STATE, CMD_MISSION_START,
                                    CMD_NAV_LAND, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF,
                                    CMD_PREFLIGHT_REBOOT_SHUTDOWN, CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                                    CMD_REQUEST_MESSAGE, CMD_SET_MESSAGE_INTERVAL, LOCKSTEP_IGNORED_TEXT,
                                    LOWEHEISER_FULL_THROTTLE_RPM,
                                    REPOSITION_FLAG_CHANGE_MODE, RESULT_ACCEPTED, RESULT_DENIED, RESULT_FAILED,
                                    RESULT_UNSUPPORTED)
from infra.mavlink.frames import (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_GLOBAL, FRAME_LOCAL_OFFSET_NED,
                                  LOCAL_FRAMES, MASK_ACC, MASK_FORCE, MASK_POS, MASK_VEL, MASK_YAW, MASK_YAW_RATE)
from sitl.autopilot import GuidedTarget
from sitl.mavlink_vehicle.fields import text_field
from sitl.mavlink_vehicle.global_targets import RELATIVE_FRAMES, TERRAIN_FRAMES, latlon_ok, target_ned
from sitl.mavlink_vehicle.streams import DEFAULT_INTERVALS_S, ON_REQUEST, STREAMABLE
from sitl.vehicle import VEHICLE_MODE_NAMES, Result

#: MAV_RESULT of each :class:`~sitl.vehicle.Result` code.
RESULT_OF = {"accepted": RESULT_ACCEPTED, "denied": RESULT_DENIED, "failed": RESULT_FAILED}
#: Largest |position| (m), |velocity| (m/s), |acceleration| (m/s^2) of a GUIDED target taken as meant.
MAX_ABS_POS_M, MAX_ABS_VEL_M_S, MAX_ABS_ACC_M_S2 = 1.0e5, 100.0, 50.0
MSG_ID_SET_MODE = 11   # ArduPilot acks SET_MODE with command = the message id


class CommandHandler:
    """The command messages of one :class:`~sitl.mavlink_vehicle.endpoint.MavlinkVehicle` (``endpoint``)."""

    def __init__(self, endpoint):
        self.ep = endpoint
        #: messages a command asked for, sent after its COMMAND_ACK as ArduPilot queues them: (name, link)
        self.after_ack: list = []

    def handlers(self) -> dict:
        """Message type -> ``handler(link, msg)``."""
        return {"COMMAND_LONG": self._on_command_long, "COMMAND_INT": self._on_command_int,
                "SET_MODE": self._on_set_mode, "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
                "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
                "HYBRID_BATTERY_SETPOINT": self._on_hybrid_battery_setpoint,
                "NAMED_VALUE_FLOAT": self._on_named_value_float}

    def _ack(self, link, msg, command: int, result: int) -> None:
        ack = self.ep.enc.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.ep.send(ack, link)

    def _on_command_long(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._ack(link, msg, msg.command, self.command(link, msg.command, params, msg))
        self._after_ack()

    def _on_command_int(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        self._ack(link, msg, msg.command, self.command(link, msg.command, params, msg))
        self._after_ack()

    def _after_ack(self) -> None:
        queued, self.after_ack = self.after_ack, []
        for name, link in queued:
            self.ep.send_named(name, link)
        if self.ep.reboot_after_ack:
            self.ep.reboot()

    def command(self, link, cmd: int, p: list[float], msg=None) -> int:
        """Execute MAV_CMD ``cmd`` with params ``p`` (7 floats); return the MAV_RESULT."""
        v = self.ep.vehicle

        def res(r: Result) -> int:
            if not r.ok and r.reason:
                v.say(r.reason[:50], 4)
            return RESULT_OF[r.code]

        if cmd == CMD_DO_REPOSITION:
            # ArduCopter 4.7 takes DO_REPOSITION as COMMAND_INT only (COMMAND_LONG: UNSUPPORTED, seen on its SITL)
            if msg is None or msg.get_type() != "COMMAND_INT":
                self.ep.count("unsupported_command")
                return RESULT_UNSUPPORTED
            return self.reposition(msg)
        if cmd == CMD_DO_SET_HOME:
            return self.set_home(p, msg)
        if cmd == CMD_GET_HOME_POSITION:
            self.after_ack.append(("HOME_POSITION", link))
            return RESULT_ACCEPTED
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            return self.get_message_interval(link, p[0])
        if cmd == CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            # GCS_MAVLINK::handle_preflight_reboot: refused while armed; param1 1 (or 3, to the bootloader) reboots
            if v.armed:
                v.say("Reboot refused: vehicle armed"[:50], 4)
                return RESULT_FAILED
            if p[0] not in (1.0, 3.0):
                return RESULT_UNSUPPORTED
            self.ep.reboot_after_ack = True
            return RESULT_ACCEPTED
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return RESULT_DENIED
            return res(v.arm(p[0] == 1.0, force=(p[1] == ARM_FORCE_MAGIC)))
        if cmd == CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:2]):
                return RESULT_DENIED
            if not int(p[0]) & 1:  # only custom modes, as ArduPilot
                return RESULT_UNSUPPORTED
            mode = int(p[1])
            if mode != p[1] or mode not in VEHICLE_MODE_NAMES:   # every mode the vehicle flies
                return RESULT_DENIED
            return res(v.set_mode(mode))
        if cmd == CMD_NAV_TAKEOFF:
            alt = p[6]
            return res(v.takeoff(None if math.isnan(alt) else alt))
        if cmd == CMD_NAV_LAND:
            return res(v.set_mode("LAND"))
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            return res(v.set_mode("RTL"))
        if cmd == CMD_MISSION_START:
            return res(v.set_mode("AUTO"))
        if cmd == CMD_DO_SET_MISSION_CURRENT:
            if not math.isfinite(p[0]):
                return RESULT_DENIED
            r = v.set_mission_current(int(p[0]))
            if r.ok:
                self.ep.send_named("MISSION_CURRENT")
            return res(r)
        if cmd == CMD_DO_CHANGE_SPEED:
            speed = p[1]
            if not math.isfinite(speed) or speed <= 0:
                return RESULT_DENIED
            v.ms.speed_m_s = min(speed, v.autopilot.params.speed_xy_m_s)
            return RESULT_ACCEPTED
        if cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = 148 if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES else p[0]
            if not math.isfinite(msg_id):
                return RESULT_DENIED
            cls = self.ep.mod.mavlink_map.get(int(msg_id))
            if cls is None:
                return RESULT_DENIED
            name = cls.msgname
            if name == "PARAM_VALUE" or name == "MISSION_COUNT":
                return RESULT_UNSUPPORTED
            if name == "MESSAGE_INTERVAL":   # param2: the id whose interval is asked for
                return self.get_message_interval(link, p[1])
            if self.ep.builder.build(name) is None:
                return RESULT_UNSUPPORTED
            self.after_ack.append((name, link))
            return RESULT_ACCEPTED
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return RESULT_DENIED
            cls = self.ep.mod.mavlink_map.get(int(p[0]))
            if cls is None or cls.msgname not in STREAMABLE:
                return RESULT_UNSUPPORTED if cls is not None else RESULT_DENIED
            us = p[1]
            name = cls.msgname
            if us == -1:
                self.ep.set_stream_interval(name, None)
            elif us == 0:   # the default rate: off for the ones off until asked
                self.ep.set_stream_interval(name, DEFAULT_INTERVALS_S.get(name))
            elif us > 0:
                self.ep.set_stream_interval(name, max(us * 1e-6, 0.01), start_now=True)
            else:
                return RESULT_DENIED
            return RESULT_ACCEPTED
        if cmd == CMD_DO_AUX_FUNCTION:
            # GCS_MAVLINK::handle_do_aux_function: position (param2) 0 low, 1 middle, 2 high, else DENIED; an aux
            # function that does not run is FAILED. Here only 85, the generator: stop / idle / run (the
            # AP_Generator_Loweheiser meaning of the three positions), at the governor speed in force.
            if not all(math.isfinite(x) for x in p[:2]) or p[1] not in (0.0, 1.0, 2.0):
                return RESULT_DENIED
            if p[0] != AUX_GENERATOR:
                v.say(f"Aux function {p[0]:.0f} not available"[:50], 4)
                return RESULT_FAILED
            engine = {pos: name for name, pos in AUX_GENERATOR_POSITIONS.items()}[int(p[1])]
            return res(v.set_engine(engine, v.ms.governor_rpm))
        if cmd == CMD_DO_ENGINE_CONTROL:
            if p[0] not in (0.0, 1.0):
                return RESULT_DENIED
            return res(v.set_engine("run" if p[0] == 1.0 else "stop", v.ms.governor_rpm))
        if cmd == CMD_LOWEHEISER_SET_STATE:
            # p2 engine state 0 off / 1 run (2 = idle, our extension); p3 governor 0 manual / 1 governed;
            # p4 manual throttle % (taken as a speed demand: rpm = 8000 x throttle / 100, SIM_Loweheiser's scale).
            if not all(math.isfinite(x) for x in p[1:3]) or p[1] not in (0.0, 1.0, 2.0) or p[2] not in (0.0, 1.0):
                return RESULT_DENIED
            engine = {0.0: "stop", 1.0: "run", 2.0: "idle"}[p[1]]
            rpm = None
            if p[2] == 0.0:
                if not math.isfinite(p[3]) or not 0.0 <= p[3] <= 100.0:
                    return RESULT_DENIED
                rpm = LOWEHEISER_FULL_THROTTLE_RPM * p[3] / 100.0
            return res(v.set_engine(engine, rpm))
        if cmd == CMD_DO_GRIPPER:
            return res(v.release_payload()) if p[1] == 0.0 else RESULT_ACCEPTED
        self.ep.count("unsupported_command")
        return RESULT_UNSUPPORTED

    # fly here, home, intervals --------------------------------------------------------------------------
    def _home_down(self) -> float:
        return float(self.ep.vehicle.ms.home_ned_m[2])

    def reposition(self, msg) -> int:
        """MAV_CMD_DO_REPOSITION (COMMAND_INT) as ArduCopter's ``handle_command_int_do_reposition``: DENIED unless in
        GUIDED or the change-mode flag (param2 bit 0) is set, for a latitude / longitude out of range, a frame
        without an altitude meaning, and for what ``Location::sanitize`` would change (lat = lon = 0, "here"; a
        relative altitude of 0); then GUIDED is entered if needed (FAILED if refused) and the position target set
        (FAILED if the vehicle refuses it, e.g. disarmed). Speed, radius and yaw (params 1, 3, 4) are ignored, as
        ArduCopter ignores them.

        During a GUIDED takeoff the climb is left for the target, as ArduCopter does (:meth:`_leave_takeoff`).

        Deliberate difference: disarmed, FAILED and the mode unchanged (:meth:`_cannot_fly_to`). ArduCopter accepts
        a target given disarmed (and enters GUIDED) but flies nowhere with it, the takeoff replacing it; this
        vehicle's GUIDED takes no target until armed, so accepting would tell the user something untrue."""
        v = self.ep.vehicle
        flags = int(msg.param2) if math.isfinite(msg.param2) else 0
        if v.mode != "GUIDED" and not flags & REPOSITION_FLAG_CHANGE_MODE:
            return RESULT_DENIED
        if not latlon_ok(msg.x, msg.y) or (msg.x == 0 and msg.y == 0) or \
                (msg.frame in RELATIVE_FRAMES and msg.z == 0):
            return RESULT_DENIED
        ned = target_ned(msg.x, msg.y, msg.z, msg.frame, self.ep.home, self._home_down())
        if ned is None:
            return RESULT_DENIED
        why = self._cannot_fly_to()
        if why:   # refused before the mode changes, as ArduCopter sets the target first
            v.say(f"Reposition: {why}"[:50], 4)
            return RESULT_FAILED
        if v.mode != "GUIDED":
            r = v.set_mode("GUIDED")
            if not r.ok:
                v.say(r.reason[:50], 4)
                return RESULT_FAILED
        self._leave_takeoff()
        r = v.set_guided_target(GuidedTarget(ned))
        if not r.ok:
            v.say(f"Reposition: {r.reason}"[:50], 4)
            return RESULT_FAILED
        return RESULT_ACCEPTED

    def guided_waypoint(self, msg) -> bool:
        """MISSION_ITEM_INT / MISSION_ITEM with ``current = 2``: fly there in GUIDED (ArduCopter's ``do_guided``:
        a NAV_WAYPOINT only, and only while in GUIDED). True if taken."""
        v = self.ep.vehicle
        if v.mode != "GUIDED" or msg.command != 16:
            return False
        if msg.get_type() == "MISSION_ITEM_INT":
            lat, lon = int(msg.x), int(msg.y)
        else:
            if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                return False
            lat, lon = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
        if lat == 0 and lon == 0:
            return False
        ned = target_ned(lat, lon, msg.z, msg.frame, self.ep.home, self._home_down())
        if ned is None:
            return False
        why = self._cannot_fly_to()
        if why:
            v.say(f"Guided: {why}"[:50], 4)
            return False
        self._leave_takeoff()
        r = v.set_guided_target(GuidedTarget(ned))
        if not r.ok:
            v.say(f"Guided: {r.reason}"[:50], 4)
        return r.ok

    def _cannot_fly_to(self) -> str:
        """Why a fly-here target would not be flown now ("" if it would): disarmed."""
        return "" if self.ep.vehicle.armed else "not armed"

    def _leave_takeoff(self) -> None:
        """A fly-here command during a GUIDED takeoff ends the climb, as in ArduCopter (its set_destination leaves
        the takeoff submode for the new target at once). The vehicle drops streamed setpoints while it climbs
        (sitl.vehicle.Vehicle.set_guided_target), so the climb is ended here first: the takeoff's target altitude
        is cleared, the same state the vehicle is in once a takeoff completes."""
        v = self.ep.vehicle
        if v.mode == "GUIDED" and v.ms.takeoff_down_m is not None:
            v.ms.takeoff_down_m = None
            v.say("Takeoff left for a new target", 6)

    def set_home(self, p, msg) -> int:
        """MAV_CMD_DO_SET_HOME as GCS_MAVLINK's: param1 1 (or no position) = the current position; else the given
        latitude / longitude / altitude (COMMAND_INT: in its frame; COMMAND_LONG: above mean sea level, ArduPilot's
        frame for it). Home moves; the EKF origin (the local frame's zero) does not, as in ArduPilot."""
        v = self.ep.vehicle
        if p[0] == 1.0:
            return self._home_here()
        if msg is not None and msg.get_type() == "COMMAND_INT":
            lat, lon, alt, frame = int(msg.x), int(msg.y), float(msg.z), int(msg.frame)
        elif all(math.isfinite(x) for x in p[4:7]):
            lat, lon, alt, frame = int(round(p[4] * 1e7)), int(round(p[5] * 1e7)), float(p[6]), FRAME_GLOBAL
        else:
            return RESULT_DENIED
        if lat == 0 and lon == 0:
            return self._home_here()
        if frame in TERRAIN_FRAMES:
            return RESULT_DENIED
        ned = target_ned(lat, lon, alt, frame, self.ep.home, self._home_down())
        if ned is None:
            return RESULT_DENIED
        v.ms.home_ned_m = ned
        self.after_ack.append(("HOME_POSITION", None))
        return RESULT_ACCEPTED

    def _home_here(self) -> int:
        self.ep.vehicle.ms.home_ned_m = np.array(self.ep.vehicle.state.pos_ned_m, float)
        self.after_ack.append(("HOME_POSITION", None))
        return RESULT_ACCEPTED

    def get_message_interval(self, link, msg_id: float) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL as GCS_MAVLINK's: a MESSAGE_INTERVAL with the interval in us (-1 = not
        streamed) and ACCEPTED for what this vehicle can send; interval 0 and FAILED for any other id."""
        if not math.isfinite(msg_id) or not 0 <= msg_id < 2 ** 24:
            return RESULT_DENIED
        mid = int(msg_id)
        cls = self.ep.mod.mavlink_map.get(mid)
        name = cls.msgname if cls is not None else None
        if name in STREAMABLE:
            interval = self.ep.intervals_s.get(name)
            us = -1 if interval is None or interval <= 0 else int(round(interval * 1e6))
            result = RESULT_ACCEPTED
        elif name in ON_REQUEST:
            us, result = -1, RESULT_ACCEPTED
        else:
            us, result = 0, RESULT_FAILED
        self.ep.send(self.ep.enc.message_interval_encode(mid, us), link)
        return result

    def _on_set_mode(self, link, msg) -> None:
        if msg.target_system != self.ep.sysid:
            self.ep.count("other_system")
            return
        if not msg.base_mode & 1:
            result = RESULT_UNSUPPORTED
        elif msg.custom_mode not in VEHICLE_MODE_NAMES:
            result = RESULT_DENIED
        else:
            result = RESULT_OF[self.ep.vehicle.set_mode(int(msg.custom_mode)).code]
        self._ack(link, msg, MSG_ID_SET_MODE, result)

    # setpoints ------------------------------------------------------------------------------------------
    def _on_set_position_target_local_ned(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        try:
            self._apply_target(msg)
        finally:
            if self.ep.clock.lockstep:
                self.ep.tick()

    def _on_set_position_target_global_int(self, link, msg) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT as ArduCopter's handler: only in GUIDED; position (lat / lon / alt in the
        message's frame, :mod:`~sitl.mavlink_vehicle.global_targets`), velocity, acceleration, yaw and yaw rate by
        the type mask, in the combinations ArduCopter takes (position; velocity (+ acceleration); acceleration;
        position + velocity, not above terrain); force targets, partly ignored vectors, bad positions and
        velocities over 1000 m/s are refused (counted ``setpoint_rejected``). Not a lockstep clock tick."""
        if not self.ep.for_us(msg):
            return
        v = self.ep.vehicle
        if v.mode != "GUIDED":
            self.ep.count("setpoint_refused")
            return
        mask = msg.type_mask
        groups = {}
        if mask & MASK_POS != MASK_POS:
            if mask & MASK_POS or (mask & MASK_VEL != MASK_VEL and msg.coordinate_frame in TERRAIN_FRAMES):
                self.ep.count("setpoint_rejected")
                return
            ned = target_ned(msg.lat_int, msg.lon_int, msg.alt, msg.coordinate_frame, self.ep.home,
                             self._home_down())
            if ned is None or np.any(np.abs(ned) > MAX_ABS_POS_M):
                self.ep.count("setpoint_rejected")
                return
            groups["pos"] = ned
        for key, bits, vals, limit in (("vel", MASK_VEL, (msg.vx, msg.vy, msg.vz), MAX_ABS_VEL_M_S),
                                       ("acc", MASK_ACC, (msg.afx, msg.afy, msg.afz), MAX_ABS_ACC_M_S2)):
            used = mask & bits
            if used == bits:
                continue
            if used != 0 or (key == "acc" and mask & MASK_FORCE):
                self.ep.count("setpoint_rejected")
                return
            arr = np.array(vals, float)
            if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > limit):
                self.ep.count("setpoint_rejected")
                return
            groups[key] = arr
        if "pos" in groups and "acc" in groups and "vel" not in groups:
            self.ep.count("setpoint_rejected")   # position + acceleration alone: ArduCopter refuses it
            return
        yaw = None if mask & MASK_YAW else msg.yaw
        yaw_rate = None if mask & MASK_YAW_RATE else msg.yaw_rate
        if (yaw is not None and not math.isfinite(yaw)) or (yaw_rate is not None and not math.isfinite(yaw_rate)):
            self.ep.count("setpoint_rejected")
            return
        if not groups:
            self.ep.count("setpoint_rejected")   # yaw alone: ArduCopter's handler has no branch for it
            return
        r = v.set_guided_target(GuidedTarget(groups.get("pos"), groups.get("vel"), groups.get("acc"), yaw, yaw_rate))
        if not r.ok:
            self.ep.count("setpoint_refused")

    def _apply_target(self, msg) -> None:
        v = self.ep.vehicle
        mask = msg.type_mask
        if mask & (MASK_POS | MASK_VEL | MASK_ACC | MASK_YAW | MASK_YAW_RATE) == \
                (MASK_POS | MASK_VEL | MASK_ACC | MASK_YAW | MASK_YAW_RATE):
            if not self.ep.clock.lockstep:  # a pure clock tick, for a clock this vehicle does not have
                self.ep.count("lockstep_tick_ignored")
                self.ep.notice("a companion sends lockstep clock ticks, but this vehicle runs on its own clock: "
                               "start it with --lockstep (or the companion without)", LOCKSTEP_IGNORED_TEXT)
            return
        groups = {}
        for key, bits, vals, limit in (("pos", MASK_POS, (msg.x, msg.y, msg.z), MAX_ABS_POS_M),
                                       ("vel", MASK_VEL, (msg.vx, msg.vy, msg.vz), MAX_ABS_VEL_M_S),
                                       ("acc", MASK_ACC, (msg.afx, msg.afy, msg.afz), MAX_ABS_ACC_M_S2)):
            used = mask & bits
            if used == bits:
                continue
            if used != 0 or (key == "acc" and mask & MASK_FORCE):
                self.ep.count("setpoint_rejected")  # partly ignored vectors and force targets: ArduCopter refuses
                return
            arr = np.array(vals, float)
            if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > limit):
                self.ep.count("setpoint_rejected")
                v.say(f"Guided: bad {key} target ignored", 4)
                return
            groups[key] = arr
        yaw = None if mask & MASK_YAW else msg.yaw
        yaw_rate = None if mask & MASK_YAW_RATE else msg.yaw_rate
        if (yaw is not None and not math.isfinite(yaw)) or (yaw_rate is not None and not math.isfinite(yaw_rate)):
            self.ep.count("setpoint_rejected")
            return
        frame = msg.coordinate_frame
        s = v.state
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
            rot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            groups = {k: rot @ a for k, a in groups.items()}
            if yaw is not None and frame == FRAME_BODY_OFFSET_NED:
                yaw = s.yaw_rad + yaw
        elif frame not in LOCAL_FRAMES:
            self.ep.count("setpoint_rejected")
            return
        if "pos" in groups and frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_NED):
            groups["pos"] = groups["pos"] + s.pos_ned_m
        if not groups and yaw is None and yaw_rate is None:
            return
        if not groups:  # yaw only: hold here with that heading
            groups["pos"] = np.array(v.ms.hold_ned_m if v.ms.hold_ned_m is not None else s.pos_ned_m, float)
        r = v.set_guided_target(GuidedTarget(groups.get("pos"), groups.get("vel"), groups.get("acc"), yaw, yaw_rate))
        if not r.ok:
            self.ep.count("setpoint_refused")

    def _on_hybrid_battery_setpoint(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        self._battery_setpoint(msg.power_w)

    def _on_named_value_float(self, link, msg) -> None:
        # the transport stock ArduPilot firmware can carry (ardupilot/scripts/hybrid_battery_setpoint.lua reads it)
        name = text_field(msg.name)
        if name == dialect.BATTERY_SETPOINT_NAME:
            self._battery_setpoint(msg.value)
        elif name == dialect.GENERATOR_SETPOINT_NAME:
            if not self.ep.vehicle.set_generator_setpoint(msg.value).ok:
                self.ep.count("setpoint_refused")

    def _battery_setpoint(self, p: float) -> None:
        if math.isinf(p):
            self.ep.count("batt_setpoint_clamped")
        self.ep.vehicle.set_battery_setpoint(None if math.isnan(p) else p)
