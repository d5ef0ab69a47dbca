"""The simulated vehicle's parameters: ArduCopter's names, units (cm, cm/s as the firmware has them), bounds and the
type each has on the wire.

:data:`PARAMS` is the one table: :class:`sitl.vehicle.Vehicle` keeps the values, the parameter protocol
(:mod:`sitl.mavlink_vehicle.servers`) serves them (PARAM_VALUE ``param_type`` from :attr:`ParamSpec.wire_type`) and
the flight log's PARM records write them. Two more, the flight pack's and the tank's capacity, belong to the plant
rather than to the vehicle's settings: :func:`plant_params` gives them (read-only on the wire).

Wire types are ArduPilot's: each name's ``AP_Int8`` / ``AP_Int16`` / ``AP_Int32`` / ``AP_Float`` declaration in
the firmware, as ArduCopter 4.7.0-dev SITL (../shared/ardupilot, commit 2598e9d4) reports them in PARAM_VALUE
(checked with a parameter download, 1398 parameters). That firmware calls SYSID_THISMAV ``MAV_SYSID`` (renamed in
4.7); this vehicle speaks as 4.6.2 and keeps the 4.6 name, an AP_Int16 there too.

A parameter whose ``low == high`` is a fact about this vehicle that a ground station reads (its frame, its battery
monitors, that it has no fence); setting it to anything else is refused, because nothing here would change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["INT_RANGES", "ParamSpec", "PARAMS", "WIRE_TYPES", "plant_params"]

#: The MAV_PARAM_TYPE names ArduPilot uses (it has no unsigned or 64-bit parameters).
WIRE_TYPES = ("INT8", "INT16", "INT32", "REAL32")
#: The range of each integer wire type.
INT_RANGES = {"INT8": (-128, 127), "INT16": (-32768, 32767), "INT32": (-2**31, 2**31 - 1)}


@dataclass(frozen=True)
class ParamSpec:
    """One vehicle parameter: default, bounds, the AutopilotParams field it sets (with its scale to SI), and its
    wire type (a :data:`WIRE_TYPES` name)."""

    default: float
    low: float
    high: float
    field: str | None = None
    scale: float = 1.0
    wire_type: str = "REAL32"

    def __post_init__(self):
        if self.wire_type not in WIRE_TYPES:
            raise ValueError(f"wire_type {self.wire_type!r}")
        if self.wire_type in INT_RANGES:
            lo, hi = INT_RANGES[self.wire_type]
            if not lo <= self.low <= self.high <= hi or any(float(x) != int(x) for x in (self.default, self.low,
                                                                                        self.high)):
                raise ValueError(f"bounds {self.low}..{self.high} do not fit {self.wire_type}")


def _fixed(value: float, wire_type: str) -> ParamSpec:
    """A parameter that states a fact about this vehicle (module doc): only ``value`` is accepted."""
    return ParamSpec(value, value, value, wire_type=wire_type)


#: The vehicle's own parameters, ArduCopter names and units (cm, cm/s as the firmware has them).
PARAMS: dict[str, ParamSpec] = {
    "SYSID_THISMAV": ParamSpec(1, 1, 255, wire_type="INT16"),   # 4.7: MAV_SYSID (module doc)
    "WPNAV_SPEED": ParamSpec(1000, 20, 2000, "speed_xy_m_s", 0.01),
    "WPNAV_SPEED_UP": ParamSpec(250, 10, 1000, "speed_up_m_s", 0.01),
    "WPNAV_SPEED_DN": ParamSpec(150, 10, 500, "speed_dn_m_s", 0.01),
    "WPNAV_ACCEL": ParamSpec(250, 50, 500, "accel_xy_m_s2", 0.01),
    "WPNAV_RADIUS": ParamSpec(200, 5, 1000, "wp_radius_m", 0.01),
    "PSC_POSXY_P": ParamSpec(1.0, 0.5, 2.0, "pos_xy_p"),
    "PSC_VELXY_P": ParamSpec(2.0, 0.1, 6.0, "vel_xy_p"),
    "PSC_VELXY_I": ParamSpec(1.0, 0.0, 3.0, "vel_xy_i"),
    "PSC_POSZ_P": ParamSpec(1.0, 1.0, 3.0, "pos_z_p"),
    "PSC_VELZ_P": ParamSpec(5.0, 1.0, 8.0, "vel_z_p"),
    "LAND_SPEED": ParamSpec(50, 30, 200, "land_speed_m_s", 0.01, "INT16"),
    "LAND_ALT_LOW": ParamSpec(1000, 100, 10000, "land_alt_low_m", 0.01, "INT16"),
    "RTL_ALT": ParamSpec(1500, 200, 300000, "rtl_alt_m", 0.01, "INT32"),
    "GUID_TIMEOUT": ParamSpec(3.0, 0.1, 5.0, "guided_timeout_s"),
    "PILOT_TKOFF_ALT": ParamSpec(0, 0, 100000, "takeoff_alt_m", 0.01),  # 0: use MIS_TAKEOFF_ALT
    "MIS_TAKEOFF_ALT": ParamSpec(10.0, 0.5, 1000.0),   # PX4's name; MAVSDK sets it with set_takeoff_altitude
    "HYB_BATT_PMAX": ParamSpec(5000.0, 0.0, 50000.0),  # ours: largest |battery setpoint| accepted, W
    # heading (sitl.autopilot's AutoYaw): 0 never change yaw, 1 face the next waypoint, 2 ... except in RTL, 3 the
    # ground course
    "WP_YAW_BEHAVIOR": ParamSpec(2, 0, 3, "wp_yaw_behavior", 1.0, "INT8"),
    "ATC_SLEW_YAW": ParamSpec(6000.0, 500.0, 18000.0, "slew_yaw_rad_s", math.radians(0.01)),       # cdeg/s
    "ATC_ACCEL_Y_MAX": ParamSpec(27000.0, 0.0, 72000.0, "accel_yaw_rad_s2", math.radians(0.01)),  # cdeg/s^2
    # bit 0: arming allowed in AUTO (ArduCopter's AUTO_OPTIONS; the other bits are not implemented and refused)
    "AUTO_OPTIONS": ParamSpec(0, 0, 1, wire_type="INT32"),
    # What the vehicle is (module doc: fixed). Values as the flight log has always written them (sitl.flightlog).
    "FRAME_CLASS": _fixed(2, "INT8"),       # hexa
    "FRAME_TYPE": _fixed(1, "INT8"),        # X
    "AHRS_EKF_TYPE": _fixed(3, "INT8"),     # EKF3 (ours is the plant's truth: a perfect estimator)
    "EK3_ENABLE": _fixed(1, "INT8"),
    "EK3_PRIMARY": _fixed(0, "INT8"),
    "BATT_MONITOR": _fixed(4, "INT8"),      # analog voltage and current: the flight pack, BATTERY_STATUS id 0
    "BATT2_MONITOR": _fixed(17, "INT8"),    # generator electrical, BATTERY_STATUS id 1
    "BATT3_MONITOR": _fixed(11, "INT8"),    # fuel flow (A = l/h, mAh = ml), BATTERY_STATUS id 2
    # Not one of ArduPilot's GEN_TYPE values (0..5, AP_Generator.h): our own unit, neither Loweheiser (4) nor
    # RichenPower (3); logtools reads our BAT[1] as generator electrical because it is not 4.
    "GEN_TYPE": _fixed(6, "INT8"),
    "EFI_TYPE": _fixed(0, "INT8"),          # no EFI driver: EFI_STATUS comes from the generator unit's own engine
    "LOG_BITMASK": _fixed(176126, "INT32"),
    "FENCE_ENABLE": _fixed(0, "INT8"),      # no geofence in this vehicle (ArduCopter's default is 0 too)
    # The checks this vehicle makes before arming are not switchable one by one: 1 (all) only; force-arming
    # (COMPONENT_ARM_DISARM param2 21196) skips them as in ArduCopter.
    "ARMING_CHECK": _fixed(1, "INT32"),
    "FS_GCS_ENABLE": _fixed(0, "INT8"),     # no GCS failsafe in this vehicle (ArduCopter's default is 0 too)
}


def plant_params(tank_l: float, batt_capacity_ah: float) -> dict[str, tuple[float, str]]:
    """The parameters that come from the plant, ``{name: (value, wire type)}``: the flight pack's capacity (mAh)
    and the tank's (ml, as ArduPilot's fuel monitors take it). Read-only on the wire."""
    return {"BATT_CAPACITY": (float(round(batt_capacity_ah * 1000.0)), "INT32"),
            "BATT3_CAPACITY": (float(round(tank_l * 1000.0)), "INT32")}
