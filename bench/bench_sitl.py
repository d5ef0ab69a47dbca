"""How much faster than real time the MAVLink vehicle runs a 10-minute mission.

Workload: mission M1 (600 s of simulated flight: takeoff, 376 waypoints) flown by the built-in autopilot in AUTO on
``sitl.plant.Plant``, at the 10 Hz control period, with every ArduPilot-rate stream encoded and sent over UDP on
127.0.0.1. Three ways, in the same run:

* ``bare``      the vehicle stepping with no MAVLink at all (the anchor: what the plant + autopilot cost);
* ``max``       ``--speed max`` with an out nobody listens on (no companion); goal ≥ 100x real time;
* ``lockstep``  ``--lockstep`` driven by a trivial pymavlink companion in another process, which for each period
  sends one clock-tick SET_POSITION_TARGET_LOCAL_NED and waits for that period's LOCAL_POSITION_NED; goal ≥ 50x.

The ratios printed are simulated seconds per wall second (the speed-up over real time).

Run: ``.venv/bin/python -m bench.bench_sitl [--duration S]`` (or the file as a script from the repository root).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import socket
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

REPO = pathlib.Path(__file__).resolve().parent.parent


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _vehicle(mission_name: str = "M1"):
    from sitl.model.missions import get_mission
    from sitl.plant import Plant
    from infra.mavlink.mission import mission_items_from_waypoints
    from sitl.vehicle import Vehicle

    m = get_mission(mission_name, 0)
    v = Vehicle(Plant(seed=0, wind=m.wind),
                mission=mission_items_from_waypoints(m.waypoints, m.altitude_m, m.payload_drop))
    v.arm(True)
    v.set_mode("AUTO")
    return v


def bench_bare(duration_s: float) -> float:
    v = _vehicle()
    n = int(round(duration_s / v.period_s))
    t0 = time.perf_counter()
    for _ in range(n):
        v.step()
        v.events.clear()
        v.messages.clear()
    return v.time_s / (time.perf_counter() - t0)


def bench_max(duration_s: float) -> float:
    from sitl.mavlink_vehicle import Clock, MavlinkVehicle

    v = _vehicle()
    ep = MavlinkVehicle(v, [("127.0.0.1", _free_port())], Clock(speed=None))
    t0 = time.perf_counter()
    ep.run(duration_s=duration_s, wall_timeout_s=600)
    wall = time.perf_counter() - t0
    ep.close()
    return v.time_s / wall


def _client(port: int, periods: int) -> int:
    """The trivial companion: tick, wait for the period's state, repeat."""
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    if gcs.wait_heartbeat(timeout=10) is None:
        return 3
    for k in range(1, periods + 1):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0xDFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        while True:
            m = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            if m is None:
                return 3
            if m.time_boot_ms >= k * 100:
                break
    return 0


def bench_lockstep(duration_s: float) -> float:
    from sitl.mavlink_vehicle import Clock, MavlinkVehicle

    v = _vehicle()
    port = _free_port()
    periods = int(round(duration_s / v.period_s))
    ep = MavlinkVehicle(v, [("127.0.0.1", port)], Clock(lockstep=True))
    ep.open()
    client = subprocess.Popen([sys.executable, str(pathlib.Path(__file__).resolve()), "--client", str(port),
                               str(periods)], cwd=REPO)
    try:
        # the clock starts at the first tick; time from there
        while v.steps == 0 and client.poll() is None:
            ep.poll(0.05)
            ep.service()
        t0 = time.perf_counter()
        ep.run(duration_s=duration_s, wall_timeout_s=600)
        wall = time.perf_counter() - t0
        rc = client.wait(timeout=30)
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
        ep.close()
    if rc != 0:
        raise RuntimeError(f"lockstep client failed ({rc})")
    return (v.time_s - v.period_s) / wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds (default 600)")
    ap.add_argument("--client", nargs=2, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.client:
        return _client(*args.client)
    bare = bench_bare(args.duration)
    fast = bench_max(args.duration)
    lock = bench_lockstep(args.duration)
    print(f"sitl M1 {args.duration:.0f} s: bare vehicle {bare:.0f}x real time (anchor)")
    print(f"  --speed max, no companion:        {fast:.0f}x real time  (goal >= 100x; {fast / bare:.2f} of bare)")
    print(f"  --lockstep, pymavlink companion:  {lock:.0f}x real time  (goal >= 50x; {lock / bare:.2f} of bare)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
