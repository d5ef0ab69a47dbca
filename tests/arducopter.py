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
