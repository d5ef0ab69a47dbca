"""The new MAVLink handlers (fly here, home, message intervals, typed parameters) under absurd input, over real UDP:
a seeded stream of NaN, infinite, huge and out-of-range fields in DO_REPOSITION, DO_SET_HOME, GET_MESSAGE_INTERVAL
(COMMAND_INT and COMMAND_LONG), SET_POSITION_TARGET_GLOBAL_INT, guided MISSION_ITEM_INTs and PARAM_SETs of the integer
parameters, sent to a vehicle hovering in GUIDED. Nothing raises in a handler, every parameter stays inside its
bounds, home and the vehicle's position stay finite and near where they were, and the vehicle stays armed in GUIDED.
"""

from __future__ import annotations

import math
import os
import random
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from infra.mavlink.frames import HOME_LAT_DEG, HOME_LON_DEG  # noqa: E402
from sitl.vehicle_params import PARAMS  # noqa: E402
from tests.sitl.test_vehicle import Sim  # noqa: E402
from tests.sitl.test_wire_fly_here import take_off  # noqa: E402

M = mavutil.mavlink
ABSURD_F = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 0.0, -0.0, 1e-45, 7.5)
ABSURD_I = (0, -1, 2**31 - 1, -2**31, 900000001, -1800000001, round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7))
# How far the hover may wander while the flood is on: the absurd targets must all be refused, so the vehicle holds
# its GUIDED position hold; 1 m covers that hold's settling after the takeoff.
HOLD_M = 1.0


def test_absurd_fields_in_the_new_handlers_are_refused_and_counted():
    rng = random.Random(15)
    with Sim(speed=10.0, wall_timeout_s=40.0) as sim:
        take_off(sim, 8.0)
        here = np.array(sim.vehicle.state.pos_ned_m, float)
        home = np.array(sim.vehicle.ms.home_ned_m, float)
        mav = sim.gcs.mav
        f, i = (lambda: rng.choice(ABSURD_F)), (lambda: rng.choice(ABSURD_I))
        int_params = [n for n, s in PARAMS.items() if s.wire_type != "REAL32"]
        for k in range(400):
            kind = k % 6
            if kind == 0:
                # a lat/lon that is refused (beyond the poles / antimeridian, or 0/0 = "here") whatever the rest
                x, y = rng.choice(((900000001, 0), (0, -1800000001), (0, 0), (2**31 - 1, -2**31)))
                mav.command_int_send(1, 1, rng.randrange(256), M.MAV_CMD_DO_REPOSITION, 0, 0, f(), f(), f(), f(),
                                     x, y, f())
            elif kind == 1:
                mav.command_long_send(1, 1, rng.choice((M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_GET_MESSAGE_INTERVAL,
                                                        M.MAV_CMD_DO_SET_HOME)), 0, *(f() for _ in range(7)))
            elif kind == 2:
                # each group that a mask may use has one field no handler may take: an impossible latitude, a NaN
                # velocity and acceleration component, a NaN yaw
                mav.set_position_target_global_int_send(0, 1, 1, rng.randrange(256), rng.randrange(65536),
                                                        rng.choice((900000001, -900000001)), i(), f(), f(), math.nan,
                                                        f(), math.nan, f(), f(), math.nan, f())
            elif kind == 3:
                mav.mission_item_int_send(1, 1, 0, rng.randrange(256), rng.choice((16, 22, 0, 65535)), 2, 0,
                                          f(), f(), f(), f(), *rng.choice(((0, 0), (900000001, 0))), f(), 0)
            elif kind == 4:
                mav.param_set_send(1, 1, rng.choice(int_params).encode(), f(), rng.randrange(256))
            else:
                mav.command_int_send(1, 1, rng.randrange(256), M.MAV_CMD_DO_SET_HOME, 0, 0, 0.0, f(), f(), f(),
                                     i(), i(), f())
            if k % 50 == 0:
                time.sleep(0.02)
        assert sim.wait("HEARTBEAT", timeout=3) is not None
        time.sleep(0.3)
        v = sim.vehicle
        assert sim.ep.counters.get("handler_error", 0) == 0, sim.ep.counters
        # they did arrive and were refused, not lost on the way: every global target counted as rejected
        assert sim.ep.counters.get("setpoint_rejected", 0) == sum(1 for k in range(400) if k % 6 == 2), \
            sim.ep.counters
        assert v.armed and v.mode == "GUIDED"
        for name, spec in PARAMS.items():
            assert spec.low <= v.params[name] <= spec.high, name
            if spec.wire_type != "REAL32":
                assert float(v.params[name]).is_integer(), name
        assert np.all(np.isfinite(v.state.pos_ned_m)) and np.all(np.isfinite(v.ms.home_ned_m))
        assert np.linalg.norm(np.array(v.state.pos_ned_m) - here) < HOLD_M, (v.state.pos_ned_m, here)
        # DO_SET_HOME with a sane-looking lat/lon (the origin's own) is a legitimate move of home; others refused
        assert np.linalg.norm(np.array(v.ms.home_ned_m)[:2] - home[:2]) < 1e3
