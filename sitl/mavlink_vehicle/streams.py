"""The messages the simulated vehicle sends, built from its state as ArduCopter fills them, and how often.

Streams (rates in simulated time, as the ArduPilot scheduler runs in simulated time): HEARTBEAT 1 Hz; ATTITUDE
10 Hz; SYS_STATUS, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, BATTERY_STATUS (ids 0, 1, 2: the log's BAT instances),
GENERATOR_STATUS and EFI_STATUS 5 Hz; WIND 2 Hz; GPS_RAW_INT, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT and
SYSTEM_TIME 1 Hz (:data:`DEFAULT_INTERVALS_S`). VFR_HUD, RC_CHANNELS, SERVO_OUTPUT_RAW, EKF_STATUS_REPORT and
NAV_CONTROLLER_OUTPUT are off until asked for (:data:`OFF_UNTIL_ASKED`), as every stream of ArduCopter is (its
``MAVn_*`` / ``SRn_*`` stream rates default to 0). SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM (:data:`DATA_STREAMS`,
ArduPilot's groups) and REQUEST_MESSAGE change or trigger them; in lockstep :data:`LOCKSTEP_EVERY_PERIOD` are sent
every period.

**Deliberate difference.** The :data:`DEFAULT_INTERVALS_S` set streams unasked, so a plain script or the companion
sees the vehicle at once; ArduCopter sends only HEARTBEAT (plus HOME_POSITION and GPS_GLOBAL_ORIGIN once) until a
ground station asks. A client that asks, as every ground station and MAVSDK do, sees the same on both.

Positions are turned into latitude and longitude about the EKF origin (the ``home`` given to the builder) with
ArduPilot's own flat-earth arithmetic, :func:`infra.mavlink.frames.latlon_from_ne`.
"""

from __future__ import annotations

import math

from infra.mavlink.frames import latlon_from_ne
from sitl.mavlink_vehicle.fields import int32, lat_e7, lon_e7, wire_int

# Default stream intervals, s of simulated time.
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0, "ATTITUDE": 0.1, "SYS_STATUS": 0.2, "LOCAL_POSITION_NED": 0.2, "GLOBAL_POSITION_INT": 0.2,
    "BATTERY_STATUS": 0.2, "GENERATOR_STATUS": 0.2, "EFI_STATUS": 0.2, "GPS_RAW_INT": 1.0,
    "EXTENDED_SYS_STATE": 1.0, "HOME_POSITION": 1.0, "MISSION_CURRENT": 1.0, "SYSTEM_TIME": 1.0, "WIND": 0.5,
}
#: Streams this vehicle has that are off until a client asks (as all of ArduCopter's are).
OFF_UNTIL_ASKED = ("VFR_HUD", "RC_CHANNELS", "SERVO_OUTPUT_RAW", "EKF_STATUS_REPORT", "NAV_CONTROLLER_OUTPUT")
#: Every message that SET_MESSAGE_INTERVAL can stream.
STREAMABLE = tuple(DEFAULT_INTERVALS_S) + OFF_UNTIL_ASKED
#: Messages sent only when asked (REQUEST_MESSAGE, GET_HOME_POSITION ...), never streamed.
ON_REQUEST = ("AUTOPILOT_VERSION", "GPS_GLOBAL_ORIGIN")
#: Sent every control period in lockstep, so the companion sees every step.
LOCKSTEP_EVERY_PERIOD = ("LOCAL_POSITION_NED", "ATTITUDE", "BATTERY_STATUS", "GENERATOR_STATUS")
#: The BATTERY_STATUS ids, each the flight log's BAT instance of the same monitor (BATTn_MONITOR in the vehicle's
#: parameters): 0 the flight pack (4), 1 generator electrical (17), 2 fuel flow (11).
BATTERY_IDS = (0, 1, 2)
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids), each message in the group ArduPilot 4.7's stream tables put it in
# (libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp, STREAM_*_msgs, the MAVn_* rates): 2 EXTENDED_STATUS
# (MAVn_EXT_STAT), 3 RC_CHANNELS (MAVn_RC_CHAN), 6 POSITION (MAVn_POSITION), 10 EXTRA1 (MAVn_EXTRA1: the generator and
# the EFI are there since 4.5), 11 EXTRA2 (MAVn_EXTRA2), 12 EXTRA3 (MAVn_EXTRA3). Group 1 (RAW_SENSORS: RAW_IMU,
# SCALED_PRESSURE ...) has nothing this vehicle sends. ArduPilot sends HEARTBEAT, HOME_POSITION and
# EXTENDED_SYS_STATE on their own schedule, outside the groups; so does this vehicle.
DATA_STREAMS = {
    1: (),
    2: ("SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT", "NAV_CONTROLLER_OUTPUT"),
    3: ("SERVO_OUTPUT_RAW", "RC_CHANNELS"),
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    10: ("ATTITUDE", "GENERATOR_STATUS", "EFI_STATUS"),
    11: ("VFR_HUD",),
    12: ("WIND", "SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT"),
}
DATA_STREAMS[0] = tuple(sorted({n for g in DATA_STREAMS.values() for n in g}))

INT16_MAX, UINT16_MAX = 32767, 65535
#: EKF_STATUS_REPORT flags ArduCopter's EKF3 reports once it is using GPS (seen on ArduCopter 4.7 SITL: 0x33F):
#: attitude, horizontal and vertical velocity, relative and absolute horizontal position, absolute vertical
#: position, predicted relative and absolute horizontal position. No terrain height (AGL), no constant-position mode.
EKF_GOOD_FLAGS = 0x001 | 0x002 | 0x004 | 0x008 | 0x010 | 0x020 | 0x100 | 0x200
#: RC input: the transmitter ArduPilot's SITL simulates, at rest, as ArduCopter 4.7 SITL reports it in RC_CHANNELS
#: (8 channels; roll, pitch, yaw centred, throttle low, 5 and 8 at 1800, 6 and 7 low; RSSI 255, unknown). This
#: vehicle reads no RC: the channels are reported so a ground station sees the receiver SITL has, nothing acts on
#: them.
RC_IDLE_US = (1500, 1500, 1000, 1500, 1800, 1000, 1000, 1800)
#: Motor PWM of a thrust, the flight log's RCOU mapping (sitl.flightlog.recorder): 1100 us at no thrust to 1900 us
#: at twice the weight (the plant has no motors of its own, only the total thrust), the same on all six.
PWM_IDLE_US, PWM_RANGE_US, MOTORS = 1100, 800, 6
GRAVITY_M_S2 = 9.80665
#: The Loweheiser driver's maintenance interval (AP_Generator_Loweheiser: the manufacturer's 300 hours), s.
LOWEHEISER_MAINTENANCE_S = 300 * 3600


def motor_pwm_us(thrust_n: float, mass_kg: float) -> int:
    """The six motors' PWM (us) of a total thrust (see :data:`PWM_IDLE_US`)."""
    if not (math.isfinite(thrust_n) and mass_kg > 0):
        return PWM_IDLE_US
    frac = min(max(thrust_n / (mass_kg * GRAVITY_M_S2 * 2.0), 0.0), 1.0)
    return int(round(PWM_IDLE_US + PWM_RANGE_US * frac))


def sensor_bits(M, armed: bool, flying: bool, has_generator: bool) -> tuple[int, int, int]:
    """SYS_STATUS (present, enabled, health) as ArduCopter 4.7 SITL sets them (seen on the wire).

    Present: the IMU, compass, baro, GPS, the rate / attitude / yaw / altitude / horizontal-position controllers, the
    motor outputs, the RC receiver (SITL's simulated transmitter, :data:`RC_IDLE_US`), the geofence, the AHRS, the
    battery, the pre-arm checks, and propulsion (the generator). Enabled
    as present, but the geofence (FENCE_ENABLE 0) and, except while flying, the altitude and horizontal-position
    controllers. Healthy: what is enabled, plus the geofence (a fence that is not enabled is not breached: MAVProxy
    prints "fence breach" when the health bit is clear), all healthy here (the EKF and sensors are ideal).

    Deliberate differences: no terrain database and no logging bit
    (the log is written by the process, not reported); ArduCopter's quirk of a health bit for a proximity sensor
    that is not present is not copied.
    """
    present = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
               | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
               | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
               | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS
               | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER)
    controllers = M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    if has_generator:
        present |= M.MAV_SYS_STATUS_SENSOR_PROPULSION
    enabled = present | (controllers if armed and flying else 0)
    present |= controllers | M.MAV_SYS_STATUS_GEOFENCE
    health = enabled | M.MAV_SYS_STATUS_GEOFENCE
    return present, enabled, health


class MessageBuilder:
    """Encode the vehicle's messages for its current state.

    Parameters
    ----------
    mod : the generated ``hybrid_uav`` dialect module (its enums).
    enc : the endpoint's ``MAVLink`` encoder (its system and component ids, its signing).
    vehicle : the :class:`~sitl.vehicle.Vehicle` whose state is reported.
    home : (lat deg, lon deg, alt m MSL) of the local NED origin (the EKF origin; home starts there).
    """

    def __init__(self, mod, enc, vehicle, home):
        self.mod, self.enc, self.vehicle, self.home = mod, enc, vehicle, tuple(home)
        #: the vehicle's time (s) at the last boot: the wire's boot clock starts there (a reboot moves it)
        self.boot_s = 0.0
        #: seconds the engine has run, counted by the endpoint each period (GENERATOR_STATUS.runtime)
        self.engine_runtime_s = 0.0

    def boot_time_s(self) -> float:
        """Seconds since the (last) boot, the clock of every ``time_boot_ms`` and ``time_usec`` sent."""
        return max(self.vehicle.time_s - self.boot_s, 0.0)

    def time_boot_ms(self) -> int:
        return int(round(self.boot_time_s() * 1000.0)) & 0xFFFFFFFF

    def time_usec(self) -> int:
        return int(self.boot_time_s() * 1e6)

    def global_of(self, ned) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m MSL) of a NED point about the origin, with ArduPilot's arithmetic."""
        lat, lon = latlon_from_ne(float(ned[0]), float(ned[1]), self.home[0], self.home[1])
        return lat, lon, self.home[2] - float(ned[2])

    def build(self, name: str, instance: int = 0):
        """The message ``name`` for the current state (None if not something this vehicle sends)."""
        m, v, s = self.enc, self.vehicle, self.vehicle.state
        M = self.mod
        if name == "HEARTBEAT":
            # ArduCopter: custom mode, stabilize and manual input always; guided in the position-controlled modes
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED \
                | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if v.mode in ("GUIDED", "AUTO", "RTL", "LOITER", "BRAKE", "LAND"):
                base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
            if v.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            # ArduCopter: STANDBY while landed (armed or not), ACTIVE in the air
            status = M.MAV_STATE_STANDBY if s.on_ground else M.MAV_STATE_ACTIVE
            return m.heartbeat_encode(M.MAV_TYPE_HEXAROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v.mode_number,
                                      status, 3)
        if name == "SYS_STATUS":
            present, enabled, health = sensor_bits(M, v.armed, not s.on_ground, self._has_generator())
            return m.sys_status_encode(present, enabled, health, 0, wire_int(s.batt_voltage_v * 1000, 0, 65535),
                                       wire_int(s.batt_current_a * 100, -1, 32767), wire_int(s.soc * 100, -1, 100),
                                       0, 0, 0, 0, 0, 0)
        if name == "ATTITUDE":
            return m.attitude_encode(self.time_boot_ms(), s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, 0.0)
        if name == "LOCAL_POSITION_NED":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            return m.local_position_ned_encode(self.time_boot_ms(), p[0], p[1], p[2], vel[0], vel[1], vel[2])
        if name == "GLOBAL_POSITION_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = self.global_of(p)
            hdg = math.degrees(s.yaw_rad) % 360.0
            rel = float(v.ms.home_ned_m[2]) - float(p[2])   # above home
            return m.global_position_int_encode(self.time_boot_ms(), lat_e7(lat), lon_e7(lon), int32(alt * 1000),
                                                int32(rel * 1000), wire_int(vel[0] * 100, -32768, 32767),
                                                wire_int(vel[1] * 100, -32768, 32767),
                                                wire_int(vel[2] * 100, -32768, 32767), wire_int(hdg * 100, 0, 35999))
        if name == "GPS_RAW_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = self.global_of(p)
            gs = math.hypot(vel[0], vel[1])
            cog = math.degrees(math.atan2(vel[1], vel[0])) % 360.0 if gs > 0.1 else 0.0
            return m.gps_raw_int_encode(self.time_usec(), 3, lat_e7(lat), lon_e7(lon), int32(alt * 1000),
                                        121, 200, wire_int(gs * 100, 0, 65534), wire_int(cog * 100, 0, 35999), 10)
        if name == "HOME_POSITION":
            h = v.ms.home_ned_m
            lat, lon, alt = self.global_of(h)
            # x, y, z: home in the local frame (about the EKF origin); q NaN as ArduCopter sends it
            return m.home_position_encode(lat_e7(lat), lon_e7(lon), int32(alt * 1000), float(h[0]), float(h[1]),
                                          float(h[2]), [math.nan] * 4, 0.0, 0.0, 0.0, self.time_usec())
        if name == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = self.home
            return m.gps_global_origin_encode(lat_e7(lat), lon_e7(lon), int32(alt * 1000), self.time_usec())
        if name == "EXTENDED_SYS_STATE":
            if s.on_ground:
                ls = M.MAV_LANDED_STATE_ON_GROUND
            elif v.ms.takeoff_down_m is not None:
                ls = M.MAV_LANDED_STATE_TAKEOFF
            elif v.ms.landing:
                ls = M.MAV_LANDED_STATE_LANDING
            else:
                ls = M.MAV_LANDED_STATE_IN_AIR
            return m.extended_sys_state_encode(M.MAV_VTOL_STATE_MC, ls)
        if name == "BATTERY_STATUS":
            return self.battery(instance)
        if name == "GENERATOR_STATUS":
            return self.generator()
        if name == "EFI_STATUS":
            # AP_EFI_Loweheiser / AP_EFI::send_mavlink_status: healthy while the unit reports (ours always does);
            # what the unit does not measure is 0 (the state's zero-initialised fields: engine load, spark dwell,
            # barometric pressure, ignition timing, pt compensation, fuel pressure); manifold pressure and
            # temperatures, injection time and exhaust gas temperature, which our plant does not model, are NaN
            # ("unknown") rather than made up.
            rpm = float(s.engine_rpm)
            return m.efi_status_encode(1, 0.0, rpm, s.fuel_used_l * 1000.0,
                                       s.fuel_flow_l_h * 1000.0 / 60.0, 0.0, s.throttle_pct, 0.0, 0.0, math.nan,
                                       math.nan, math.nan, 0.0, math.nan, math.nan, s.throttle_pct, 0.0, 12.0, 0.0)
        if name == "MISSION_CURRENT":
            return self.mission_current()
        if name == "SYSTEM_TIME":
            return m.system_time_encode(0, self.time_boot_ms())
        if name == "WIND":
            # ArduPilot's WIND: the direction the wind blows FROM (deg), horizontal speed, vertical speed (up +)
            wn, we, wd = (float(x) for x in s.wind_ned_m_s)
            frm = math.degrees(math.atan2(-we, -wn)) % 360.0
            return m.wind_encode(frm, math.hypot(wn, we), -wd)
        if name == "VFR_HUD":
            vel = s.vel_ned_m_s
            wind = s.wind_ned_m_s
            air = math.hypot(float(vel[0]) - float(wind[0]), float(vel[1]) - float(wind[1]))
            # airspeed: the speed through the air (ArduCopter without an airspeed sensor: its EKF's estimate; ours is
            # exact); throttle: thrust as % of the airframe's maximum (ArduCopter: its motors' throttle, 0..100)
            return m.vfr_hud_encode(air, math.hypot(float(vel[0]), float(vel[1])),
                                    wire_int(math.degrees(s.yaw_rad) % 360.0, 0, 359),
                                    wire_int(100.0 * s.thrust_n / self._max_thrust_n(), 0, 100),
                                    self.home[2] - float(s.pos_ned_m[2]), -float(vel[2]))
        if name == "RC_CHANNELS":
            chans = list(RC_IDLE_US) + [0] * (18 - len(RC_IDLE_US))
            return m.rc_channels_encode(self.time_boot_ms(), len(RC_IDLE_US), *chans, 255)
        if name == "SERVO_OUTPUT_RAW":
            pwm = motor_pwm_us(float(s.thrust_n), float(s.mass_kg))
            return m.servo_output_raw_encode(self.time_usec() & 0xFFFFFFFF, 0, *([pwm] * MOTORS), 0, 0,
                                             *([0] * 8))
        if name == "EKF_STATUS_REPORT":
            # a perfect estimator (the plant's truth): every variance 0, the flags of a healthy EKF3 using GPS
            return m.ekf_status_report_encode(EKF_GOOD_FLAGS, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        if name == "NAV_CONTROLLER_OUTPUT":
            return self.nav_controller_output()
        if name == "AUTOPILOT_VERSION":
            caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            return m.autopilot_version_encode(caps, (4 << 24) | (6 << 16) | (2 << 8) | 255, 0, 0, 0,
                                              [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
        return None

    def _has_generator(self) -> bool:
        return hasattr(self.vehicle.state, "engine_rpm")

    def _max_thrust_n(self) -> float:
        air = getattr(getattr(self.vehicle.plant, "params", None), "airframe", None)
        t = float(getattr(air, "max_thrust_n", 0.0) or 0.0)
        return t if t > 0 else 2.0 * GRAVITY_M_S2 * max(float(self.vehicle.state.mass_kg), 1e-3)

    def nav_target_ned(self):
        """The position the vehicle is flying to, NED about the origin (None: none, e.g. a velocity target)."""
        v = self.vehicle
        ms = v.ms
        if v.mode == "GUIDED":
            if ms.takeoff_down_m is not None:
                return (float(v.state.pos_ned_m[0]), float(v.state.pos_ned_m[1]), float(ms.takeoff_down_m))
            t = ms.target
            if t is not None and t.pos_ned_m is not None:
                return tuple(float(x) for x in t.pos_ned_m)
            return None if t is not None else (None if ms.hold_ned_m is None else tuple(map(float, ms.hold_ned_m)))
        if v.mode == "AUTO" and 0 < ms.mission_index < len(ms.mission):
            it = ms.mission[ms.mission_index]
            if it.relative:
                return (it.north_m, it.east_m, it.down_m)
            return (float(v.state.pos_ned_m[0]), float(v.state.pos_ned_m[1]), it.down_m)
        return None

    def nav_controller_output(self):
        """NAV_CONTROLLER_OUTPUT as ArduCopter fills it: desired roll / pitch / heading (deg), bearing (deg 0..360)
        and distance (m) to the target, altitude error (m, target above the vehicle +), no cross-track (ours does
        not compute one: 0). With no position target (a velocity target, or a mode without one) distance and
        bearing are 0 and the altitude error 0."""
        s = self.vehicle.state
        tgt = self.nav_target_ned()
        dist = bearing = alt_err = 0.0
        if tgt is not None:
            dn, de = tgt[0] - float(s.pos_ned_m[0]), tgt[1] - float(s.pos_ned_m[1])
            dist = math.hypot(dn, de)
            bearing = math.degrees(math.atan2(de, dn)) % 360.0 if dist > 0 else 0.0
            alt_err = float(s.pos_ned_m[2]) - tgt[2]
        yaw_t = getattr(self.vehicle.ms, "yaw_target_rad", s.yaw_rad)
        nav_bearing = (math.degrees(yaw_t) + 180.0) % 360.0 - 180.0
        return self.enc.nav_controller_output_encode(math.degrees(s.roll_rad), math.degrees(s.pitch_rad),
                                                     wire_int(nav_bearing, -180, 180), wire_int(bearing, 0, 359),
                                                     wire_int(dist, 0, UINT16_MAX), alt_err, 0.0, 0.0)

    def mission_current(self):
        """MISSION_CURRENT as ArduPilot's GCS_Common fills it: seq and total in the wire numbering (total = the items
        after home: ``num_commands() - 1``); mission_state NO_MISSION with home alone, COMPLETE once flown, ACTIVE in
        AUTO (armed or not: entering AUTO starts it, at item 1), else NOT_STARTED (ArduPilot stops a mission on leaving AUTO);
        mission_mode 1 in AUTO, else 0."""
        M, v = self.mod, self.vehicle
        ms = v.ms
        n = len(ms.mission)   # the vehicle stores the mission as the wire numbers it (sitl.vehicle.stored_mission)
        total, seq = max(n - 1, 0), min(ms.mission_index, max(n - 1, 0))
        if v.mode == "AUTO" and n >= 2 and seq == 0 and not ms.mission_done:
            seq = 1   # AUTO starts the mission at its first item after home (ArduCopter reports 1 at once)
        if n < 2:
            state = M.MISSION_STATE_NO_MISSION
        elif ms.mission_done:
            state = M.MISSION_STATE_COMPLETE
        elif v.mode == "AUTO":
            state = M.MISSION_STATE_ACTIVE
        else:
            state = M.MISSION_STATE_NOT_STARTED
        return self.enc.mission_current_encode(seq, total, state, 1 if v.mode == "AUTO" else 0)

    def battery(self, instance: int):
        """BATTERY_STATUS ``instance`` as ArduPilot's GCS_Common ``send_battery_status`` fills it for each monitor:
        function and type UNKNOWN (ArduPilot sends those for every monitor), temperature INT16_MAX (none), the
        total voltage in the first cell slot (split over the slots above 65.5 V), current in cA, consumed mAh
        (signed, as ArduPilot casts its float count: a generator charging the pack past what it drew makes it < 0),
        remaining % (-1 without a capacity), charge state OK.

        0: the flight pack (BATT_MONITOR 4). 1: generator electrical (BATT2_MONITOR 17: bus volts, generator amps,
        no capacity). 2: fuel flow (BATT3_MONITOR 11: 1 V fixed, l/h in the current slot, ml used as
        mAh, the tank in ml as capacity) -- what the flight log's BAT instances 0, 1, 2 hold.
        """
        M, m, s = self.mod, self.enc, self.vehicle.state
        if instance == 0:
            volt, curr_a, used_mah, pct = s.batt_voltage_v, s.batt_current_a, s.batt_consumed_ah * 1000.0, s.soc * 100
            energy = -1
        elif instance == 1:
            volt = s.bus_voltage_v
            curr_a = s.gen_current_a
            used_mah = math.nan   # not integrated here (the log's BAT[1].CurrTot is 0): -1, unknown
            pct = -1
            energy = -1
        else:
            cap_ml = float(s.fuel_capacity_l) * 1000.0 if s.fuel_capacity_l and s.fuel_capacity_l > 0 else math.nan
            volt, curr_a, used_mah = 1.0, s.fuel_flow_l_h, s.fuel_used_l * 1000.0
            pct = 100.0 * (1.0 - used_mah / cap_ml) if math.isfinite(cap_ml) else -1
            energy = -1
        cells = [UINT16_MAX] * 10
        mv = wire_int(volt * 1000.0, 0, 10 * 65534) if math.isfinite(volt) else 0
        k = 0
        while mv > 0 and k < 10:
            cells[k] = min(mv, 65534)
            mv -= cells[k]
            k += 1
        return m.battery_status_encode(instance, M.MAV_BATTERY_FUNCTION_UNKNOWN, M.MAV_BATTERY_TYPE_UNKNOWN,
                                       INT16_MAX, cells, wire_int(curr_a * 100, -32767, 32767),
                                       wire_int(used_mah, -2**31, 2**31 - 1) if math.isfinite(used_mah) else -1,
                                       energy, wire_int(pct, -1, 100), 0, M.MAV_BATTERY_CHARGE_STATE_OK)

    def generator(self):
        """GENERATOR_STATUS as ArduPilot's Loweheiser driver fills it (AP_Generator_Loweheiser::send_generator_status):
        one state flag for the state commanded -- OFF (stop), IDLE (idle), GENERATING (run, the engine running) or
        WARMING_UP (run, the engine still starting: the driver's warm-up, our plant's crank) -- no READY or CHARGING;
        the engine's rpm, battery current, power generated, bus volts; temperatures INT16_MAX (not measured);
        runtime = the seconds the engine has run (counted by the endpoint, :attr:`engine_runtime_s`), and the time to
        maintenance from the driver's 300 h interval.

        Deliberate differences: ``load_current`` is the current to the UAV (load power / bus voltage, the message's
        definition, which the companion reads as the load); the Loweheiser driver puts its unit's generator current
        there. ``bat_current_setpoint`` is the battery-current setpoint this vehicle honours (HYBRID_BATTERY_SETPOINT
        / bus volts; NaN when passive); the driver has none and sends NaN always."""
        M, s, ms = self.mod, self.vehicle.state, self.vehicle.ms
        if ms.engine == "stop":
            flags = M.MAV_GENERATOR_STATUS_FLAG_OFF
        elif ms.engine == "idle":
            flags = M.MAV_GENERATOR_STATUS_FLAG_IDLE
        elif s.engine_on:
            flags = M.MAV_GENERATOR_STATUS_FLAG_GENERATING
        else:
            flags = M.MAV_GENERATOR_STATUS_FLAG_WARMING_UP
        bus = s.bus_voltage_v if s.bus_voltage_v > 1.0 else math.nan
        sp = ms.batt_power_setpoint_w
        sp_a = sp / bus if sp is not None and math.isfinite(bus) else math.nan
        runtime = int(self.engine_runtime_s)
        return self.enc.generator_status_encode(flags, wire_int(s.engine_rpm, 0, 65534), float(s.batt_current_a),
                                                float(s.load_power_w / bus) if math.isfinite(bus) else math.nan,
                                                float(s.gen_power_w), float(s.bus_voltage_v), INT16_MAX,
                                                float(sp_a), INT16_MAX, wire_int(runtime, 0, 2**32 - 1),
                                                wire_int(LOWEHEISER_MAINTENANCE_S - runtime, -2**31, 2**31 - 1))
