"""The MAVLink numbers both ends of our links use: MAV_CMD, MAV_RESULT, MAV_MISSION_RESULT and ArduCopter's flight
modes. One table, so the vehicle and the companion cannot disagree on a number.

Sources: common.xml and ardupilotmega.xml (MAV_CMD, MAV_RESULT), loweheiser.xml (the generator command), and
ArduCopter's ``mode.h`` (``Mode::Number``) for the custom modes.
"""

from __future__ import annotations

# MAV_CMD: navigation (mission items)
CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
NAV_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TIME, CMD_NAV_RETURN_TO_LAUNCH,
                          CMD_NAV_LAND, CMD_NAV_TAKEOFF})
# MAV_CMD: actions
CMD_DO_SET_MODE = 176
CMD_DO_SET_HOME = 179           # param1 1 = here, else lat / lon / alt in params 5..7 (x, y, z)
CMD_DO_REPOSITION = 192         # "fly here" (COMMAND_INT): param2 bit 0 = switch to GUIDED
CMD_DO_CHANGE_SPEED = 178
CMD_DO_GRIPPER = 211             # param2 0 = release (the payload drop)
CMD_DO_AUX_FUNCTION = 218        # param1 an RC aux function, param2 its switch position (0 low, 1 middle, 2 high)
CMD_DO_ENGINE_CONTROL = 223
CMD_DO_SET_MISSION_CURRENT = 224
CMD_MISSION_START = 300
CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246   # param1 1 = reboot the autopilot
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510  # answered with MESSAGE_INTERVAL
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
CMD_LOWEHEISER_SET_STATE = 10151
#: its manual throttle's scale as a speed demand: 0..100 % = 0..8000 rpm (ArduPilot's SIM_Loweheiser update_send; our
#: plant's rated speed, sitl.model.params.EngineParams.rated_rpm)
LOWEHEISER_FULL_THROTTLE_RPM = 8000.0
REPOSITION_FLAG_CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
ARM_FORCE_MAGIC = 21196          # param2 of COMPONENT_ARM_DISARM that skips the pre-arm checks
#: ArduPilot's aux function "generator" (RC_Channel::AUX_FUNC::GENERATOR) and its positions: stop, idle, run
AUX_GENERATOR = 85
AUX_GENERATOR_POSITIONS = {"stop": 0, "idle": 1, "run": 2}
#: SYS_STATUS onboard_control_sensors_* bit of the pre-arm checks (MAV_SYS_STATUS_PREARM_CHECK)
SENSOR_PREARM_CHECK = 0x10000000

# MAV_RESULT
RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4
# MAV_MISSION_RESULT / MAV_MISSION_TYPE
MISSION_ACCEPTED = 0
MISSION_TYPE_MISSION = 0

#: ArduCopter custom_mode numbers (ArduCopter/mode.h) of the modes our vehicle flies.
COPTER_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}


# Our lockstep protocol's two STATUSTEXTs (each within MAVLink's 50 characters), so that each end of a mismatched
# link can name the mismatch: a lockstep vehicle says the first each wall second until its clock is first ticked; a
# vehicle on its own clock says the second when a lockstep tick (a SET_POSITION_TARGET_LOCAL_NED that ignores
# everything) reaches it.
LOCKSTEP_WAITING_TEXT = "Lockstep: waiting for clock ticks"
LOCKSTEP_IGNORED_TEXT = "Lockstep ticks ignored: not in lockstep"
