"""`sitl run --log` writes its log as it flies (issue 14, item 2): stopped by a signal it exits with the conventional
code and a whole log; killed outright, the log on disk still reads, in pymavlink and in `logtools`, up to within a
second of the kill.

The oracle for "the kill" is the vehicle's own clock as it goes out on the wire: the last ATTITUDE.time_boot_ms this
test received before it sent the signal. The vehicle runs in real time (``--speed 1``), bounded by ``--wall-timeout``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import DFReader, mavutil  # noqa: E402

from logtools.pipeline import ingest_with_metadata  # noqa: E402
from tests.logpaths import REPO  # noqa: E402
from tests.net import free_port  # noqa: E402

FLY_S = 5.0  # wall seconds of flight before the signal (the t = 5 s)
#: The log may lag the wire by its flush period (sitl.flightlog.recorder.LIVE_FLUSH_S, 0.5 s) plus one control
#: period; the issue's bound is 1 s.
WITHIN_S = 1.0


def _fly_and_signal(tmp_path, sig):
    port = free_port()
    log = tmp_path / "F.bin"
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--mission", "M1", "--auto", "--speed", "1",
                             "--out", f"udp:127.0.0.1:{port}", "--log", str(log), "--wall-timeout", "60"],
                            cwd=REPO, stderr=subprocess.PIPE, text=True)
    last_ms = None
    try:
        deadline = None
        hard = time.monotonic() + 40.0
        while time.monotonic() < hard:
            m = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
            if m is not None:
                last_ms = m.time_boot_ms
                if deadline is None:
                    deadline = time.monotonic() + FLY_S  # from the vehicle's first message, not its imports
            if deadline is not None and time.monotonic() >= deadline:
                break
        assert last_ms is not None, "the vehicle sent no ATTITUDE"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        gcs.close()
    return proc.returncode, err, log, last_ms * 1e-3


def _pymavlink_pos_times(path) -> tuple[list[float], int]:
    log = DFReader.DFReader_binary(str(path))
    t, n = [], 0
    while True:
        m = log.recv_match()
        if m is None:
            break
        n += 1
        if m.get_type() == "POS":
            t.append(m.TimeUS * 1e-6)
    return t, n


def _check_log(log, sent_s):
    assert log.exists() and not [p for p in os.listdir(log.parent) if p.endswith(".part")]
    pos_t, n = _pymavlink_pos_times(log)
    assert n > 100 and pos_t, "pymavlink reads the log"
    assert pos_t[-1] >= sent_s - WITHIN_S, (pos_t[-1], sent_s)
    frame, meta = ingest_with_metadata(log)
    assert frame["x_m"].notna().sum() > 20, "logtools ingests it, with position"
    assert frame["time_s"].iloc[-1] >= sent_s - WITHIN_S - 0.1  # one 10 Hz grid step
    return meta


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130), (signal.SIGHUP, 129)])
def test_a_stop_signal_ends_the_run_cleanly_with_the_whole_log(tmp_path, sig, code):
    rc, err, log, sent_s = _fly_and_signal(tmp_path, sig)
    assert rc == code, err
    assert f"stopped by {signal.Signals(sig).name}" in err and "Traceback" not in err, err
    meta = _check_log(log, sent_s)
    assert meta["notes"]["truncated_last_record"] == "False", "closed cleanly: no record cut short"


def test_sigkill_leaves_the_log_up_to_within_a_second_of_the_kill(tmp_path):
    rc, err, log, sent_s = _fly_and_signal(tmp_path, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    _check_log(log, sent_s)
