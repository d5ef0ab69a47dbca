"""companion.telemetry reads BATTERY_STATUS as ArduPilot fills it."""

from __future__ import annotations

import math
import os

import pytest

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
    tel.take(_battery(mav, -1), 1)                  # before any count: not provided
    assert math.isnan(tel.batt_consumed_ah)
    tel.take(_battery(mav, 250), 1)
    assert tel.batt_consumed_ah == 0.25
    tel.take(_battery(mav, -420), 1)
    assert tel.batt_consumed_ah == -0.42
    # once counting, -1 is the count passing -1 mAh (a flight through ArduCopter on our plant sampled it at set-up,
    # and its SOC stayed at its start value the whole flight: 0.80 to 0.80 where ArduPilot's own log went to 0.79)
    tel.take(_battery(mav, -1), 1)
    assert tel.batt_consumed_ah == -0.001


def _generator(mav, batt_a, load_field_a, power_field_w, bus_v=48.0):
    # GENERATOR_STATUS: status, speed, battery_current, load_current, power_generated, bus_voltage, ...
    return mav.generator_status_encode(0, 5000, batt_a, load_field_a, power_field_w, bus_v, 32767, math.nan, 32767,
                                       0, 0)


def test_generator_status_is_read_in_the_convention_of_the_vehicles_driver():
    """Our vehicle fills GENERATOR_STATUS as MAVLink defines it (load_current the load's); ArduPilot's Loweheiser
    driver puts the unit's generator current in load_current and curr_rot x bus voltage (the load) in
    power_generated; its RichenPower driver the generator's output current, with the rest NaN. The same flight
    state (load 1600 W, generator 1300 W, battery 300 W at a 48 V bus) reads the same in each."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from companion.telemetry import Telemetry, generator_fields_for

    assert [generator_fields_for(g) for g in (None, math.nan, 0, 3, 4, 5, 6)] == \
        ["spec", "spec", "spec", "output", "loweheiser", "spec", "spec"]
    mav = apm.MAVLink(None, 1, 1)
    for fields, msg in (("spec", _generator(mav, 6.25, 1600.0 / 48.0, 1300.0)),
                        ("loweheiser", _generator(mav, 6.25, 1300.0 / 48.0, 1600.0)),
                        ("output", _generator(mav, math.nan, 1300.0 / 48.0, math.nan))):
        tel = Telemetry(generator_fields=fields)
        tel.batt_voltage_v = 48.0
        if fields == "output":                               # the battery's current from its own monitor (cA)
            tel.take(mav.battery_status_encode(0, 0, 0, 32767, [48000] + [65535] * 9, 625, 0, -1, 60), 1)
        tel.take(msg, 1)
        assert tel.load_power_w == pytest.approx(1600.0, abs=0.01), fields
        assert tel.gen_power_w == pytest.approx(1300.0, abs=0.01), fields
        assert tel.batt_current_a == pytest.approx(6.25), fields
