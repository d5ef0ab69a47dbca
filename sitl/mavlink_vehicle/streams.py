"""The messages the simulated vehicle sends, built from its state as ArduCopter 4.6 fills them, and how often.

Streams (rates in simulated time, as the ArduPilot scheduler runs in simulated time): HEARTBEAT 1 Hz; ATTITUDE
10 Hz; SYS_STATUS, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, BATTERY_STATUS (id 0 flight battery, id 1 fuel),
GENERATOR_STATUS and EFI_STATUS 5 Hz; WIND 2 Hz; GPS_RAW_INT, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT and
SYSTEM_TIME 1 Hz (:data:`DEFAULT_INTERVALS_S`). SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM (:data:`DATA_STREAMS`)
and REQUEST_MESSAGE change or trigger them; in lockstep :data:`LOCKSTEP_EVERY_PERIOD` are sent every period.
"""

from __future__ import annotations

import math

from infra.mavlink.frames import ned_to_global
from sitl.mavlink_vehicle.fields import int32, lat_e7, lon_e7, wire_int

# Default stream intervals, s of simulated time.
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0, "ATTITUDE": 0.1, "SYS_STATUS": 0.2, "LOCAL_POSITION_NED": 0.2, "GLOBAL_POSITION_INT": 0.2,
    "BATTERY_STATUS": 0.2, "GENERATOR_STATUS": 0.2, "EFI_STATUS": 0.2, "GPS_RAW_INT": 1.0,
    "EXTENDED_SYS_STATE": 1.0, "HOME_POSITION": 1.0, "MISSION_CURRENT": 1.0, "SYSTEM_TIME": 1.0, "WIND": 0.5,
}
#: Sent every control period in lockstep, so the companion sees every step.
LOCKSTEP_EVERY_PERIOD = ("LOCAL_POSITION_NED", "ATTITUDE", "BATTERY_STATUS", "GENERATOR_STATUS")
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids) as ArduPilot fills them.
DATA_STREAMS = {
    1: ("GPS_RAW_INT",),
    2: ("SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT", "EXTENDED_SYS_STATE"),
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    10: ("ATTITUDE",),
    12: ("BATTERY_STATUS", "GENERATOR_STATUS", "EFI_STATUS", "HOME_POSITION", "SYSTEM_TIME", "WIND"),
}
DATA_STREAMS[0] = tuple(sorted({n for g in DATA_STREAMS.values() for n in g}))

INT16_MAX, UINT16_MAX = 32767, 65535


class MessageBuilder:
    """Encode the vehicle's messages for its current state.

    Parameters
    ----------
    mod : the generated ``hybrid_uav`` dialect module (its enums).
    enc : the endpoint's ``MAVLink`` encoder (its system and component ids, its signing).
    vehicle : the :class:`~sitl.vehicle.Vehicle` whose state is reported.
    home : (lat deg, lon deg, alt m MSL) of the local NED origin.
    """

    def __init__(self, mod, enc, vehicle, home):
        self.mod, self.enc, self.vehicle, self.home = mod, enc, vehicle, tuple(home)

    def time_boot_ms(self) -> int:
        return int(round(self.vehicle.time_s * 1000.0)) & 0xFFFFFFFF

    def build(self, name: str, instance: int = 0):
        """The message ``name`` for the current state (None if not something this vehicle sends)."""
        m, v, s = self.enc, self.vehicle, self.vehicle.state
        if name == "HEARTBEAT":
            base = self.mod.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.mod.MAV_MODE_FLAG_STABILIZE_ENABLED
            if v.mode in ("GUIDED", "AUTO", "RTL", "LOITER", "BRAKE", "LAND"):
                base |= self.mod.MAV_MODE_FLAG_GUIDED_ENABLED
            if v.armed:
                base |= self.mod.MAV_MODE_FLAG_SAFETY_ARMED
            status = self.mod.MAV_STATE_ACTIVE if v.armed else self.mod.MAV_STATE_STANDBY
            return m.heartbeat_encode(self.mod.MAV_TYPE_HEXAROTOR, self.mod.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                      v.mode_number, status, 3)
        if name == "SYS_STATUS":
            M = self.mod
            sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                       | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                       | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                       | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY
                       | M.MAV_SYS_STATUS_PREARM_CHECK)
            return m.sys_status_encode(sensors, sensors, sensors, 100, wire_int(s.batt_voltage_v * 1000, 0, 65535),
                                       wire_int(s.batt_current_a * 100, -1, 32767), wire_int(s.soc * 100, -1, 100),
                                       0, 0, 0, 0, 0, 0)
        if name == "ATTITUDE":
            return m.attitude_encode(self.time_boot_ms(), s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, 0.0)
        if name == "LOCAL_POSITION_NED":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            return m.local_position_ned_encode(self.time_boot_ms(), p[0], p[1], p[2], vel[0], vel[1], vel[2])
        if name == "GLOBAL_POSITION_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = ned_to_global(p[0], p[1], p[2], self.home)
            hdg = math.degrees(s.yaw_rad) % 360.0
            return m.global_position_int_encode(self.time_boot_ms(), lat_e7(lat), lon_e7(lon), int32(alt * 1000),
                                                int32(-p[2] * 1000), wire_int(vel[0] * 100, -32768, 32767),
                                                wire_int(vel[1] * 100, -32768, 32767),
                                                wire_int(vel[2] * 100, -32768, 32767), wire_int(hdg * 100, 0, 35999))
        if name == "GPS_RAW_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = ned_to_global(p[0], p[1], p[2], self.home)
            gs = math.hypot(vel[0], vel[1])
            cog = math.degrees(math.atan2(vel[1], vel[0])) % 360.0 if gs > 0.1 else 0.0
            return m.gps_raw_int_encode(int(self.vehicle.time_s * 1e6), 3, lat_e7(lat), lon_e7(lon), int32(alt * 1000),
                                        121, 200, wire_int(gs * 100, 0, 65534), wire_int(cog * 100, 0, 35999), 10)
        if name == "HOME_POSITION":
            h = v.ms.home_ned_m
            lat, lon, alt = ned_to_global(h[0], h[1], h[2], self.home)
            return m.home_position_encode(lat_e7(lat), lon_e7(lon), int32(alt * 1000), float(h[0]), float(h[1]),
                                          float(h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(v.time_s * 1e6))
        if name == "EXTENDED_SYS_STATE":
            M = self.mod
            if s.on_ground:
                ls = M.MAV_LANDED_STATE_ON_GROUND
            elif v.ms.takeoff_down_m is not None:
                ls = M.MAV_LANDED_STATE_TAKEOFF
            elif v.ms.landing:
                ls = M.MAV_LANDED_STATE_LANDING
            else:
                ls = M.MAV_LANDED_STATE_IN_AIR
            return m.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, ls)
        if name == "BATTERY_STATUS":
            return self.battery(instance)
        if name == "GENERATOR_STATUS":
            return self.generator()
        if name == "EFI_STATUS":
            rpm = float(s.engine_rpm)
            return m.efi_status_encode(1, 0.0, rpm, s.fuel_used_l * 1000.0, s.fuel_flow_l_h * 1000.0 / 60.0,
                                       s.throttle_pct, s.throttle_pct, math.nan, 101.3, math.nan, math.nan,
                                       math.nan, math.nan, math.nan, math.nan, s.throttle_pct, math.nan, 12.0,
                                       math.nan)
        if name == "MISSION_CURRENT":
            ms = v.ms
            n = len(ms.mission)
            if n < 2:
                state = self.mod.MISSION_STATE_NO_MISSION
            elif ms.mission_done:
                state = self.mod.MISSION_STATE_COMPLETE
            elif v.mode == "AUTO":
                state = self.mod.MISSION_STATE_ACTIVE
            else:
                state = self.mod.MISSION_STATE_NOT_STARTED if ms.mission_index == 0 else \
                    self.mod.MISSION_STATE_PAUSED
            return m.mission_current_encode(min(ms.mission_index, max(n - 1, 0)), max(n - 1, 0), state)
        if name == "SYSTEM_TIME":
            return m.system_time_encode(0, self.time_boot_ms())
        if name == "WIND":
            # ArduPilot's WIND: the direction the wind blows FROM (deg), horizontal speed, vertical speed (up +)
            wn, we, wd = (float(x) for x in s.wind_ned_m_s)
            frm = math.degrees(math.atan2(-we, -wn)) % 360.0
            return m.wind_encode(frm, math.hypot(wn, we), -wd)
        if name == "AUTOPILOT_VERSION":
            M = self.mod
            caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            return m.autopilot_version_encode(caps, (4 << 24) | (6 << 16) | (2 << 8) | 255, 0, 0, 0,
                                              [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
        return None

    def battery(self, instance: int):
        m, s = self.enc, self.vehicle.state
        if instance == 0:
            mv = wire_int(s.batt_voltage_v * 1000.0, 0, 10 * 65534)
            cells = [UINT16_MAX] * 10
            # A pack above 65.5 V is split over the cell slots, as ArduPilot does.
            k = 0
            while mv > 0 and k < 10:
                cells[k] = wire_int(min(mv, 65534.0), 0, 65534)
                mv -= cells[k]
                k += 1
            return m.battery_status_encode(0, self.mod.MAV_BATTERY_FUNCTION_ALL, self.mod.MAV_BATTERY_TYPE_LIPO,
                                           INT16_MAX, cells, wire_int(s.batt_current_a * 100, -32768, 32767),
                                           wire_int(s.batt_consumed_ah * 1000, -1, 2**31 - 1), -1,
                                           wire_int(s.soc * 100, -1, 100))
        # Fuel, as ArduPilot's Generator-Fuel monitor reports it: 1 V, capacity 100 "mAh", consumed = % of tank
        # used, remaining = fuel %; the current slot carries the fuel flow (A <-> l/h, LOGS.md §B.2).
        cap = float(s.fuel_capacity_l) if s.fuel_capacity_l and s.fuel_capacity_l > 0 else math.nan
        frac = s.fuel_l / cap if math.isfinite(cap) else math.nan
        cells = [1000] + [UINT16_MAX] * 9
        return m.battery_status_encode(1, self.mod.MAV_BATTERY_FUNCTION_UNKNOWN, self.mod.MAV_BATTERY_TYPE_UNKNOWN,
                                       INT16_MAX, cells, wire_int(s.fuel_flow_l_h * 100, -1, 32767),
                                       wire_int((1.0 - frac) * 100, -1, 100), -1, wire_int(frac * 100, -1, 100))

    def generator(self):
        M, s, ms = self.mod, self.vehicle.state, self.vehicle.ms
        if not s.engine_on:
            flags = M.MAV_GENERATOR_STATUS_FLAG_OFF
        elif ms.engine == "idle":
            flags = M.MAV_GENERATOR_STATUS_FLAG_IDLE | M.MAV_GENERATOR_STATUS_FLAG_READY
        else:
            flags = M.MAV_GENERATOR_STATUS_FLAG_READY
            if s.gen_power_w > 0:
                flags |= M.MAV_GENERATOR_STATUS_FLAG_GENERATING
            if s.batt_power_w < 0:
                flags |= M.MAV_GENERATOR_STATUS_FLAG_CHARGING
        bus = s.bus_voltage_v if s.bus_voltage_v > 1.0 else math.nan
        sp = ms.batt_power_setpoint_w
        sp_a = sp / bus if sp is not None and math.isfinite(bus) else math.nan
        return self.enc.generator_status_encode(flags, wire_int(s.engine_rpm, 0, 65534), float(s.batt_current_a),
                                                float(s.load_power_w / bus) if math.isfinite(bus) else math.nan,
                                                float(s.gen_power_w), float(s.bus_voltage_v), INT16_MAX,
                                                float(sp_a), INT16_MAX, wire_int(s.time_s, 0, 2**32 - 1), -1)
