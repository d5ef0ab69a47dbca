#!/usr/bin/env python3
"""Write the ArduCopter SITL fixture logs of this folder with the real firmware (run by hand; the tests never run it).

    MAVLINK20=1 .venv/bin/python tests/data/ardupilot/make_fixtures.py --binary PATH/arducopter \
        --params PATH/params [--only loweheiser,richenpower,ie24,fuel_level] [--speedup 5]

Each fixture is one run of the binary in its own network namespace (``unshare -n``, loopback only, so nothing but this
script can talk to it) and its own working folder under /tmp. The script is its ground station over UDP on
127.0.0.1: it heartbeats, waits for the EKF, starts the generator where there is one (aux function 85 "run"), takes
off in GUIDED to 10 m, flies a lateral pattern of velocity setpoints (several speeds and headings, so the lateral
drag is identifiable from it), lands, and copies the DataFlash log here. The fuel-level fixture is ground only: the
firmware reports monitors 12 and 24 missing in SITL, which sets off the battery failsafe and blocks arming.

Every wait has a bound in simulated seconds and one in wall seconds, each fixture a wall limit (WALL_LIMIT_S); the
firmware is stopped by its process group whatever happens (SIGTERM too), and a failed run leaves its working folder
for inspection. The fixtures are output of ArduPilot (GPL-3.0): see README.md here.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

HERE = os.path.dirname(os.path.abspath(__file__))
PORT = 14550
HOME = "-35.363261,149.165230,584,353"

# Small logs: GPS | CURRENT (Copter's LOG_BITMASK bits 2 and 9; ATT, the EKF, generator and EFI messages are
# written whatever the mask); streamed messages capped at 10 Hz; one EKF core (IMU 0) whose yaw
# estimator does not run (no XKY0/XKY1); no simulated ESC telemetry (ESC/ESCX were a sixth of the first try); a
# quicker landing (2 m/s down to 3 m, then 0.5 m/s).
SMALL_LOG = {"LOG_BITMASK": 4 | 512, "LOG_FILE_RATEMAX": 10, "EK3_IMU_MASK": 1, "EK3_LOG_LEVEL": 0,
             "EK3_GSF_RUN_MASK": 0, "EK3_GSF_USE_MASK": 0, "SIM_ESC_TELEM": 0, "GUID_TIMEOUT": 3,
             "LAND_ALT_LOW": 300, "LAND_SPEED_HIGH": 200}

# (north m/s, east m/s, simulated seconds): several speeds and headings, with stops, 56 s in all.
PATTERN = [(3, 0, 7), (0, 0, 2), (0, 5, 6), (0, 0, 2), (-6, 0, 5), (0, 0, 2), (0, -4, 7), (0, 0, 2),
           (3, 3, 6), (0, 0, 2), (-4, -2, 6), (0, 0, 2), (2, -5, 5), (0, 0, 2)]
# The other fixtures show their devices, not the lateral model: a short hop at half the log rate (4 MB in all).
SHORT = [(3, 0, 5), (0, 0, 2), (0, -4, 5), (0, 0, 2)]

FIXTURES = {
    # Loweheiser generator + its EFI; BATT2 = generator electrical (17), BATT3 = generator fuel (18, 10000 mL tank).
    "loweheiser": dict(parm="hybrid_loweheiser.parm", serial={5: "sim:loweheiser"}, generator=True, warmup_s=5,
                       fly=PATTERN, extra={}),
    # RichenPower + MegaSquirt EFI; BATT2 = generator electrical (17), BATT3 = EFI (27). ~60 s warm-up (arming waits).
    "richenpower": dict(parm="hybrid_richen_megasquirt.parm", serial={5: "sim:richenpower", 6: "sim:megasquirt"},
                        generator=True, warmup_s=5, fly=SHORT, extra={"LOG_FILE_RATEMAX": 5}),
    # Intelligent Energy 2.4 kW fuel cell (protocol V2) + Hirth EFI.
    "ie24": dict(parm="hybrid_ie24_hirth.parm", serial={5: "sim:ie24", 6: "sim:hirth"}, generator=False,
                 warmup_s=0, fly=SHORT, extra={"LOG_FILE_RATEMAX": 5}),
    # Fuel-level monitors (PWM 12 and analog 24) with their tanks: ground only (reported missing in SITL).
    "fuel_level": dict(parm=None, serial={}, generator=False, warmup_s=0, fly=None,
                       extra={"LOG_FILE_RATEMAX": 5, "BATT2_MONITOR": 12, "BATT2_CAPACITY": 5000, "BATT2_LOW_VOLT": 0,
                              "BATT3_MONITOR": 24, "BATT3_CAPACITY": 8000, "BATT3_LOW_VOLT": 0}),
}


WALL_LIMIT_S = 600  # one fixture, in wall seconds, whatever happens (SIGALRM)


class Stop(Exception):
    """SIGTERM or the wall limit: unwinds through ``finally``, which stops the firmware."""


def _stop(signum, frame):
    raise Stop(f"signal {signum}")


def log(msg: str) -> None:
    print(f"[make_fixtures] {msg}", flush=True)


class Gcs:
    """A minimal ground station over pymavlink: heartbeats, tracks simulated time from the vehicle's messages."""

    def __init__(self, speedup: float):
        from pymavlink import mavutil
        self.mavutil = mavutil
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{PORT}", source_system=255, source_component=190)
        self.speedup = speedup
        self.sim_s = 0.0
        self.armed = False
        self.texts: list[str] = []
        self.last_hb = 0.0
        self.rel_alt_m = 0.0

    def pump(self, wall_s: float = 0.02) -> None:
        now = time.monotonic()
        if now - self.last_hb > 0.2:
            self.m.mav.heartbeat_send(6, 8, 0, 0, 0)  # GCS, invalid autopilot
            self.last_hb = now
        end = now + wall_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if msg is None:
                break
            t = msg.get_type()
            if hasattr(msg, "time_boot_ms") and t != "HEARTBEAT":
                self.sim_s = max(self.sim_s, msg.time_boot_ms / 1000.0)
            if t == "HEARTBEAT" and msg.type == 13:  # the hexarotor itself
                self.armed = bool(msg.base_mode & 128)
            elif t == "STATUSTEXT":
                self.texts.append(msg.text)
                log(f"  t={self.sim_s:7.1f}  {msg.text}")
            elif t == "GLOBAL_POSITION_INT":
                self.rel_alt_m = msg.relative_alt / 1000.0
            if time.monotonic() >= end:
                break

    def wait(self, cond, sim_s: float, what: str) -> None:
        """Pump until cond(); fail after sim_s simulated seconds (or 3x that in wall seconds at the speed-up)."""
        t0 = self.sim_s
        wall_end = time.monotonic() + 3.0 * sim_s / self.speedup + 20.0
        while not cond():
            self.pump()
            if self.sim_s - t0 > sim_s or time.monotonic() > wall_end:
                raise RuntimeError(f"timed out waiting for {what} (sim {self.sim_s - t0:.0f} s)")

    def sleep(self, sim_s: float) -> None:
        t0 = self.sim_s
        self.wait(lambda: self.sim_s - t0 >= sim_s, sim_s + 5.0, f"{sim_s} s to pass")

    def command(self, cmd: int, *p: float) -> None:
        p = list(p) + [0.0] * (7 - len(p))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)

    def interval(self, msg_id: int, hz: float) -> None:
        self.command(511, msg_id, 1e6 / hz)  # MAV_CMD_SET_MESSAGE_INTERVAL

    def set_mode(self, name: str) -> None:
        mode = self.m.mode_mapping()[name] if self.m.mode_mapping() else {"GUIDED": 4, "LAND": 9}[name]
        self.m.mav.set_mode_send(1, 1, mode)

    def velocity(self, vn: float, ve: float) -> None:
        self.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0DC7, 0, 0, 0, vn, ve, 0, 0, 0, 0, 0, 0)


def write_defaults(work: str, params_dir: str, spec: dict) -> str:
    files = [os.path.join(params_dir, n) for n in ("copter.parm", "copter-hexa.parm", "common.parm")]
    if spec["parm"]:
        files.append(os.path.join(params_dir, spec["parm"]))
    extra = os.path.join(work, "fixture.parm")
    with open(extra, "w") as fh:
        for k, v in {**SMALL_LOG, **spec["extra"]}.items():
            fh.write(f"{k} {v}\n")
    files.append(extra)
    return ",".join(files)


def fly(name: str, spec: dict, binary: str, params_dir: str, speedup: float, out_dir: str = HERE) -> str:
    work = tempfile.mkdtemp(prefix=f"apfix_{name}_", dir="/tmp")
    cmd = [binary, "--model", "hexa", "--speedup", str(speedup), "-I0", "-w", "--home", HOME,
           "--defaults", write_defaults(work, params_dir, spec), "--serial0", f"udpclient:127.0.0.1:{PORT}"]
    for n, dev in spec["serial"].items():
        cmd += [f"--serial{n}", dev]
    log(f"{name}: {' '.join(cmd)}  (in {work})")
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGALRM, _stop)
    signal.alarm(WALL_LIMIT_S)
    gcs = Gcs(speedup)
    out = open(os.path.join(work, "firmware.out"), "w")
    proc = subprocess.Popen(cmd, cwd=work, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        gcs.wait(lambda: gcs.sim_s > 0 or gcs.texts, 30, "the first message")
        for msg_id, hz in ((30, 10), (33, 4), (1, 2), (373, 2), (147, 1)):  # ATTITUDE, GLOBAL_POSITION_INT,
            gcs.interval(msg_id, hz)                                          # SYS_STATUS, GENERATOR_STATUS, BAT
        if spec["generator"]:
            gcs.command(218, 85, 2)  # MAV_CMD_DO_AUX_FUNCTION: generator, switch high (run); warms up meanwhile
        if not spec["fly"]:
            gcs.sleep(30.0)  # on the ground: the monitors' records from boot on
        else:
            gcs.wait(lambda: any("is using GPS" in s for s in gcs.texts), 90, "the EKF to use GPS")
            gcs.sleep(max(5.0, spec["warmup_s"]))
            gcs.set_mode("GUIDED")
            gcs.sleep(1.0)
            t_arm = gcs.sim_s
            while not gcs.armed:
                gcs.command(400, 1)  # MAV_CMD_COMPONENT_ARM_DISARM
                gcs.sleep(2.0)
                if gcs.sim_s - t_arm > 90:
                    raise RuntimeError("the vehicle would not arm")
            gcs.command(22, 0, 0, 0, 0, 0, 0, 10)  # MAV_CMD_NAV_TAKEOFF to 10 m
            gcs.wait(lambda: gcs.rel_alt_m > 9.3, 30, "the take-off")
            gcs.sleep(2.0)
            for vn, ve, dur in spec["fly"]:
                t0 = gcs.sim_s
                while gcs.sim_s - t0 < dur:
                    gcs.velocity(vn, ve)
                    t1 = gcs.sim_s
                    gcs.wait(lambda: gcs.sim_s - t1 >= 0.25, 5, "a setpoint period")
            gcs.set_mode("LAND")
            gcs.wait(lambda: not gcs.armed, 60, "landing and disarm")
            gcs.sleep(1.0)
    finally:
        signal.alarm(0)
        os.killpg(proc.pid, signal.SIGTERM)  # the firmware's own process group (start_new_session)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        out.close()
        gcs.m.close()
    logs = sorted(f for f in os.listdir(os.path.join(work, "logs")) if f.upper().endswith(".BIN"))
    if not logs:
        raise RuntimeError(f"no log written in {work}/logs")
    dest = os.path.join(out_dir, f"{name}.bin")
    shutil.copyfile(os.path.join(work, "logs", logs[-1]), dest)
    digest = hashlib.sha256(open(dest, "rb").read()).hexdigest()
    log(f"{name}: {dest} {os.path.getsize(dest)} bytes sha256 {digest}")
    shutil.rmtree(work)
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", default=os.environ.get("ARDUPILOT_SITL"), help="the arducopter SITL binary")
    ap.add_argument("--params", help="its params folder (copter.parm, common.parm, hybrid_*.parm)")
    ap.add_argument("--only", default=",".join(FIXTURES))
    ap.add_argument("--speedup", type=float, default=5.0)
    ap.add_argument("--out", default=HERE, help="folder for the logs (default: this one, over the fixtures)")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if not a.binary or not os.path.isfile(a.binary):
        ap.error("--binary (or ARDUPILOT_SITL) must name the arducopter SITL binary")
    params = a.params or os.path.join(os.path.dirname(os.path.abspath(a.binary)), "params")
    if not a.inside:
        # Re-run this script in a fresh network namespace: the firmware binds 0.0.0.0, there only loopback exists.
        args = [sys.executable, os.path.abspath(__file__), "--inside", "--binary", os.path.abspath(a.binary),
                "--params", os.path.abspath(params), "--only", a.only, "--speedup", str(a.speedup),
                "--out", os.path.abspath(a.out)]
        # unshare and sh exec: the child's pid is the inner script's, which a SIGTERM here is passed on to.
        child = subprocess.Popen(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *args])
        signal.signal(signal.SIGTERM, lambda signum, frame: child.terminate())
        return child.wait()
    for name in a.only.split(","):
        fly(name, FIXTURES[name], a.binary, params, a.speedup, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
