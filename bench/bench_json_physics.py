"""How much faster than real time real ArduCopter SITL flies on our plant (the JSON backend's lockstep loop).

Workload: ``sitl ardupilot --physics plant`` (:class:`sitl.ardupilot.ArduPilotSITL`, 800 frames per simulated
second, ``--speedup`` high enough not to pace it): boot and EKF alignment on the ground, then GUIDED, arm,
NAV_TAKEOFF 10 m and a hover, until ``--duration`` simulated seconds. A ground station here (pymavlink) only
heartbeats and sends the four commands. Two numbers, measured in the same run:

* ``physics alone``  :meth:`sitl.json_physics.JSONPhysics.frame` with no firmware (the anchor: what our side of
  each frame costs), as frames per wall second and as the real-time factor it would allow;
* ``JSON loop``      the firmware and our plant in lockstep: simulated seconds per wall second (goal ≥ 5x).

Run: ``.venv/bin/python -m bench.bench_json_physics [--duration S] [--speedup N] [--rate HZ]`` (needs the binary:
``--bin`` or ``$ARDUPILOT_SITL``, else ``../shared/ardupilot/arducopter``).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import socket
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

REPO = pathlib.Path(__file__).resolve().parent.parent


def physics_alone(rate_hz: int, frames: int = 20000) -> float:
    """Frames per wall second of the plant alone, hovering-level PWMs."""
    from sitl.json_physics import JSONPhysics
    phys = JSONPhysics()
    pwm = [1640] * 6 + [0] * 3 + [1000] + [0] * 6
    t0 = time.perf_counter()
    for k in range(frames):
        phys.frame(pwm, rate_hz, k)
    return frames / (time.perf_counter() - t0)


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def json_loop(binary: str, duration_s: float, speedup: float, rate_hz: int) -> dict:
    from pymavlink import mavutil

    from sitl.ardupilot import ArduPilotSITL
    mav = mavutil.mavlink
    port = _free_port()
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench-json-physics-"))
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    sim = ArduPilotSITL(binary, out=f"udp:127.0.0.1:{port}", generator="none", speedup=speedup,
                        workdir=work / "run", physics="plant", rate_hz=rate_hz)
    phase, armed_at, last_hb, last_cmd = "ground", None, 0.0, 0.0
    ready = False
    w0 = time.perf_counter()
    try:
        sim.start()
        while sim.plant.t < duration_s and sim.running():
            now = time.monotonic()
            if now - last_hb > 0.5:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                          mav.MAVLINK_MSG_ID_SYS_STATUS, 500000, 0, 0, 0, 0, 0)
                last_hb = now
            m = gcs.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() == "SYS_STATUS":
                ready = bool(m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK)
            if phase == "ground" and ready and now - last_cmd > 1.0:
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          4, 0, 0, 0, 0, 0)                       # GUIDED
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10.0)
                last_cmd = now
                if -sim.plant.body.pos[2] > 0.5:
                    phase, armed_at = "flying", sim.plant.t
        wall = time.perf_counter() - w0
        rtf = sim.plant.real_time_factor()
        alt = -sim.plant.body.pos[2]
    finally:
        gcs.close()
        sim.stop()
        shutil.rmtree(work, ignore_errors=True)
    return dict(rtf=rtf, wall_s=wall, sim_s=sim.plant.t, frames=sim.plant.frames, airborne_at_s=armed_at,
                alt_m=alt)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    ap.add_argument("--speedup", type=float, default=200.0, help="ArduPilot's --speedup cap (default 200)")
    ap.add_argument("--rate", type=int, default=800, help="frames per simulated second (default 800)")
    ap.add_argument("--bin", default=os.environ.get("ARDUPILOT_SITL")
                    or str(REPO.parent / "shared" / "ardupilot" / "arducopter"))
    args = ap.parse_args(argv)
    alone = physics_alone(args.rate)
    print(f"physics alone   {alone:9.0f} frames/s = {alone / args.rate:6.1f}x real time at {args.rate} frames/s "
          f"({1e6 / alone:.1f} us per frame)")
    r = json_loop(args.bin, args.duration, args.speedup, args.rate)
    flew = (f"airborne from {r['airborne_at_s']:.0f} s, {r['alt_m']:.1f} m at the end"
            if r["airborne_at_s"] is not None else "never airborne")
    print(f"JSON loop       {r['frames'] / r['wall_s']:9.0f} frames/s = {r['rtf']:6.1f}x real time "
          f"({r['sim_s']:.0f} simulated s in {r['wall_s']:.1f} wall s, boot included; {flew}); goal >= 5x")
    print(f"ratio           the loop runs at {r['rtf'] / (alone / args.rate):.2f} of the physics-alone speed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
