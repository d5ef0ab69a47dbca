"""companion.telemetry reads BATTERY_STATUS as ArduPilot fills it."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")


def _battery(mav, consumed_mah: int):
    return mav.battery_status_encode(0, 0, 0, 32767, [48000] + [65535] * 9, 1500, consumed_mah, -1, 60)


def test_consumed_charge_below_zero_is_a_count_and_minus_one_is_unknown():
    """A hybrid's generator charges the pack past what it drew: ArduPilot then sends its float count cast to int32,
    negative (GCS_Common send_battery_status); only -1 means "not provided". The companion's real-time SOC is
    built on this count, so a negative count read as unknown froze it (a passive flight's SOC end 0.80 for 0.82)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from companion.telemetry import Telemetry

    mav = apm.MAVLink(None, 1, 1)
    tel = Telemetry()
    tel.take(_battery(mav, 250), 1)
    assert tel.batt_consumed_ah == 0.25
    tel.take(_battery(mav, -420), 1)
    assert tel.batt_consumed_ah == -0.42
    tel.take(_battery(mav, -1), 1)
    assert math.isnan(tel.batt_consumed_ah)
