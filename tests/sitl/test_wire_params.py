"""The parameter protocol of our vehicle over real UDP as ArduCopter speaks it (issue 15): each parameter with
ArduPilot's wire type, one count and one index order, every parameter the vehicle's own flight log writes as PARM on
the link with the same value, PARAM_SET of an integer parameter rounded as AP_Param rounds it, the facts about the
vehicle and the plant's capacities refused, and MAVSDK's typed getters.

The expected types are ArduCopter 4.7.0-dev SITL's own (its PARAM_VALUEs in a full download, 1398 parameters, seen
with pymavlink): MAV_PARAM_TYPE 2 INT8, 4 INT16, 6 INT32, 9 REAL32. SYSID_THISMAV is INT16 in 4.6, whose name this
vehicle keeps (4.7 calls it MAV_SYSID, also INT16).
"""

from __future__ import annotations

import asyncio
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.flightlog import FlightLog  # noqa: E402
from sitl.vehicle_params import PARAMS  # noqa: E402
from tests.sitl.test_vehicle import Sim  # noqa: E402

M = mavutil.mavlink
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9
ARDUCOPTER_TYPES = {
    "SYSID_THISMAV": INT16, "WPNAV_SPEED": REAL32, "WPNAV_RADIUS": REAL32, "PSC_POSXY_P": REAL32,
    "LAND_SPEED": INT16, "LAND_ALT_LOW": INT16, "RTL_ALT": INT32, "GUID_TIMEOUT": REAL32, "PILOT_TKOFF_ALT": REAL32,
    "BATT_MONITOR": INT8, "BATT2_MONITOR": INT8, "BATT3_MONITOR": INT8, "BATT_CAPACITY": INT32,
    "BATT3_CAPACITY": INT32, "AHRS_EKF_TYPE": INT8, "EK3_ENABLE": INT8, "EK3_PRIMARY": INT8, "FRAME_CLASS": INT8,
    "FRAME_TYPE": INT8, "GEN_TYPE": INT8, "EFI_TYPE": INT8, "LOG_BITMASK": INT32, "FENCE_ENABLE": INT8,
    "ARMING_CHECK": INT32, "FS_GCS_ENABLE": INT8, "WP_YAW_BEHAVIOR": INT8, "ATC_SLEW_YAW": REAL32,
    "AUTO_OPTIONS": INT32,
}


def download(sim, timeout=5.0):
    """Every PARAM_VALUE of one PARAM_REQUEST_LIST: {name: message}."""
    sim.gcs.mav.param_request_list_send(1, 1)
    got = {}
    while True:
        m = sim.wait("PARAM_VALUE", timeout=1.0 if got else timeout)
        if m is None:
            return got
        got[m.param_id] = m
        if len(got) == m.param_count:
            return got


def test_download_types_count_and_index():
    with Sim(speed=10.0) as sim:
        got = download(sim)
        count = {m.param_count for m in got.values()}
        assert len(count) == 1 and count.pop() == len(got)
        assert sorted(m.param_index for m in got.values()) == list(range(len(got)))
        for name, ptype in ARDUCOPTER_TYPES.items():
            assert name in got, name
            assert got[name].param_type == ptype, (name, got[name].param_type)
            if ptype != REAL32:
                assert float(got[name].param_value).is_integer(), name
        assert set(PARAMS) <= set(got)
        assert (got["FRAME_CLASS"].param_value, got["FENCE_ENABLE"].param_value, got["BATT2_MONITOR"].param_value,
                got["SYSID_THISMAV"].param_value) == (2, 0, 17, 1)
        # the plant's capacities: the default plant's 5 Ah pack and 4 l tank (sitl.model.params)
        assert (got["BATT_CAPACITY"].param_value, got["BATT3_CAPACITY"].param_value) == (5000, 4000)
        # a read by index answers with that index; by name with 65535, as ArduPilot
        sim.gcs.mav.param_request_read_send(1, 1, b"", got["RTL_ALT"].param_index)
        one = sim.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT")
        assert one.param_index == got["RTL_ALT"].param_index and one.param_value == 1500
        sim.gcs.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
        one = sim.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT")
        assert one.param_index == 65535


def test_every_parm_of_the_vehicles_log_is_on_the_link(tmp_path):
    """The flight log's PARM records (written from the vehicle's parameters, sitl.flightlog) and the link's
    parameters: every name logged is on the link, with the same value (both are the float the parameter holds)."""
    path = tmp_path / "v.bin"
    with Sim(speed=10.0) as sim:
        s = sim.plant.state
        log = FlightLog(path, params=dict(sim.vehicle.params), seed=0, noise=False).open(
            float(s.fuel_capacity_l), float(sim.plant.params.battery.capacity_ah))
        log.close()
        got = download(sim)
    mlog = mavutil.mavlink_connection(str(path))
    parm = {}
    while True:
        m = mlog.recv_match(type="PARM")
        if m is None:
            break
        parm[m.Name] = m.Value
    assert len(parm) >= 13
    missing = sorted(set(parm) - set(got))
    assert missing == [], missing
    for name, value in parm.items():
        assert got[name].param_value == pytest.approx(value, rel=1e-6), name


def test_param_set_rounds_integers_and_refuses_the_fixed_ones():
    with Sim(speed=10.0) as sim:
        def set_param(name, value, ptype):
            sim.gcs.mav.param_set_send(1, 1, name.encode(), value, ptype)
            return sim.wait("PARAM_VALUE", lambda m: m.param_id == name)

        echo = set_param("LAND_SPEED", 60.7, INT16)   # AP_Param: +0.01 away from zero, then towards zero
        assert (echo.param_value, echo.param_type, echo.param_index) == (60, INT16, 65535)
        assert sim.vehicle.params["LAND_SPEED"] == 60
        assert set_param("LAND_SPEED", 69.995, INT16).param_value == 70
        assert set_param("WPNAV_SPEED", 777.5, REAL32).param_value == 777.5
        # a fact about the vehicle (its frame) and a plant's capacity: refused, the value in force echoed
        assert set_param("FRAME_CLASS", 1, INT8).param_value == 2
        assert set_param("BATT_CAPACITY", 1000, INT32).param_value == 5000
        assert set_param("FENCE_ENABLE", 1, INT8).param_value == 0


def test_mavsdk_typed_getters():
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.param import ParamAsync

    with Sim(speed=5.0, gcs=False) as sim:
        async def client():
            cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
            async with mavsdk.Mavsdk(cfg) as m:
                await m.add_any_connection(f"udpin://127.0.0.1:{sim.port}")
                system = await m.first_autopilot(timeout_s=5)
                param = ParamAsync(system)
                sysid = await param.get_param_int("SYSID_THISMAV")
                speed = await param.get_param_float("WPNAV_SPEED")
                await param.set_param_int("LAND_SPEED", 70)
                return sysid, speed

        sysid, speed = asyncio.run(asyncio.wait_for(client(), 18))
        assert sysid == 1 and speed == pytest.approx(1000.0)
        assert sim.vehicle.params["LAND_SPEED"] == 70
