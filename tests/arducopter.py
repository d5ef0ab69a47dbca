"""Where the tests find real ArduCopter SITL: ``$ARDUPILOT_SITL``, else ``../shared/ardupilot/arducopter`` beside the
repository (what CI has). Without one the test skips with the reason; in CI (``CI`` set) it fails instead, since
there the binary must be there and the ArduCopter checks must never be skipped."""

from __future__ import annotations

import os
import pathlib

import pytest

from tests.logpaths import REPO

SHARED_BINARY = REPO.parent / "shared" / "ardupilot" / "arducopter"


def arducopter_binary() -> pathlib.Path:
    """The ArduCopter SITL binary, or skip (fail in CI) saying why there is none."""
    env = os.environ.get("ARDUPILOT_SITL")
    p = pathlib.Path(env) if env else SHARED_BINARY
    if p.is_file() and os.access(p, os.X_OK):
        return p
    why = (f"no ArduCopter SITL binary at {p} (set ARDUPILOT_SITL to one built with ArduPilot's instructions: "
           f"./waf configure --board sitl && ./waf copter)")
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the ArduCopter checks: {why}")
    pytest.skip(why)


def firmware_pids(workdir) -> list[int]:
    """The processes whose working folder is ``workdir`` (an ArduCopter SITL started there)."""
    import psutil
    want = os.path.realpath(workdir)
    out = []
    for p in psutil.process_iter(["cwd"]):
        try:
            if p.info["cwd"] and os.path.realpath(p.info["cwd"]) == want:
                out.append(p.pid)
        except (psutil.Error, OSError):
            continue
    return out


def kill_firmware(workdir) -> list[int]:
    """SIGKILL every process running in ``workdir`` (a test's crash, or its cleanup); the pids killed."""
    import signal
    pids = firmware_pids(workdir)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return pids


def governed_commands(rec, settle_s: float = 6.0) -> tuple[int, int]:
    """(how many of ArduPilot's Loweheiser commands, LOEC, it sent from ``settle_s`` after the first arming to the
    end of the log, how many of them asked for the governor, GS 1), from the log's ``ARM`` and ``LOEC`` records
    (:func:`log_records`, read with whatever else the test reads): all of them in a flight whose generator was in
    its RUN state when it armed. The starter's 5 s from the "run" request send GS 0, hence the settling; armed in
    IDLE, the driver never leaves it (it changes state only while disarmed) and none of them do."""
    armed = [m.TimeUS for m in rec["ARM"] if m.ArmState]
    assert armed, "the log never armed"
    after = [m for m in rec["LOEC"] if m.TimeUS > armed[0] + settle_s * 1e6]
    return len(after), sum(1 for m in after if m.GS == 1)


def newest_log(workdir) -> pathlib.Path:
    """The DataFlash log ArduPilot wrote last in ``workdir/logs``."""
    logs = sorted((pathlib.Path(workdir) / "logs").glob("*.BIN"))
    assert logs, f"no DataFlash log in {pathlib.Path(workdir) / 'logs'}"
    return logs[-1]


def log_records(path, types) -> dict:
    """{type: [records]} of a DataFlash log, read with pymavlink's reader."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path))
    out = {t: [] for t in types}
    while True:
        x = m.recv_match(type=list(types))
        if x is None:
            return out
        out[x.get_type()].append(x)
