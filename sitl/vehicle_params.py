"""The simulated vehicle's parameters: ArduCopter's names, units (cm, cm/s as the firmware has them) and bounds.

:data:`PARAMS` is the one table: :class:`sitl.vehicle.Vehicle` keeps the values, the parameter protocol
(:mod:`sitl.mavlink_vehicle.servers`) serves them and the flight log's PARM records write them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ParamSpec", "PARAMS"]


@dataclass(frozen=True)
class ParamSpec:
    """One vehicle parameter: default, bounds, and the AutopilotParams field it sets (with its scale to SI)."""

    default: float
    low: float
    high: float
    field: str | None = None
    scale: float = 1.0


#: The vehicle's own parameters, ArduCopter names and units (cm, cm/s as the firmware has them).
PARAMS: dict[str, ParamSpec] = {
    "SYSID_THISMAV": ParamSpec(1, 1, 255),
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
    "LAND_SPEED": ParamSpec(50, 30, 200, "land_speed_m_s", 0.01),
    "LAND_ALT_LOW": ParamSpec(1000, 100, 10000, "land_alt_low_m", 0.01),
    "RTL_ALT": ParamSpec(1500, 200, 300000, "rtl_alt_m", 0.01),
    "GUID_TIMEOUT": ParamSpec(3.0, 0.1, 5.0, "guided_timeout_s"),
    "PILOT_TKOFF_ALT": ParamSpec(0, 0, 100000, "takeoff_alt_m", 0.01),  # 0: use MIS_TAKEOFF_ALT
    "MIS_TAKEOFF_ALT": ParamSpec(10.0, 0.5, 1000.0),   # PX4's name; MAVSDK sets it with set_takeoff_altitude
    "HYB_BATT_PMAX": ParamSpec(5000.0, 0.0, 50000.0),  # ours: largest |battery setpoint| accepted, W
}
