"""MAVLink 2 signing on the companion's link: the key file's formats (32 raw bytes or hex; short, all-zero or
missing refused); a signed link dropping unsigned and wrongly signed packets and signing its own; a signed flight
end to end over real UDP on 127.0.0.1 (``sitl run --signing-key``): the right key flies, another never sees a
heartbeat and exits 3.

Every subprocess has a wall-clock bound and is killed by its pid at teardown.
"""

from __future__ import annotations

import json
import math
import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.link import Link  # noqa: E402
from infra.mavlink.signing import load_signing_key  # noqa: E402
from tests.integration.flights import Proc, companion, vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402


def test_signing_key_file_formats(tmp_path):
    raw = bytes(range(1, 33))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex().upper() + "\n")
    (tmp_path / "short").write_bytes(b"abc")
    (tmp_path / "zero").write_bytes(bytes(32))
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    for bad in ("short", "zero", "missing"):
        with pytest.raises(ValueError):
            load_signing_key(tmp_path / bad)


def _sender(port: int, key: bytes | None):
    from pymavlink import mavutil

    from infra.mavlink import dialect
    mod = dialect.load()
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    conn.mav = mod.MAVLink(conn, srcSystem=1, srcComponent=1)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn, mod


def test_signed_link_drops_unsigned_and_wrong_key_and_signs_its_own():
    key = bytes(range(1, 33))
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", signing_key=key).open()
    try:
        for sender_key in (None, bytes(range(2, 34))):
            conn, mod = _sender(port, sender_key)
            conn.mav.heartbeat_send(mod.MAV_TYPE_HEXAROTOR, mod.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3)
            time.sleep(0.05)
            link.poll(0.2)
            assert "HEARTBEAT" not in link.tel.last_seen
            conn.close()
        assert link.counters.get("bad_data", 0) >= 2
        conn, mod = _sender(port, key)
        conn.mav.heartbeat_send(mod.MAV_TYPE_HEXAROTOR, mod.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3)
        assert link.wait_heartbeat(2.0)
        link.send_battery_setpoint(None)
        got = None
        end = time.monotonic() + 2.0
        while got is None and time.monotonic() < end:
            got = conn.recv_match(type="HYBRID_BATTERY_SETPOINT", blocking=True, timeout=0.2)
        assert got is not None and got.get_signed() and math.isnan(got.power_w)
        conn.close()
    finally:
        link.close()


def test_signed_flight_end_to_end_and_wrong_key_refused(tmp_path, procs):
    """``sitl run --signing-key K``: a companion with K flies; one with another key never sees a heartbeat (its
    packets are all dropped as badly signed) and exits 3."""
    good, bad = tmp_path / "good.key", tmp_path / "bad.key"
    good.write_bytes(bytes(range(1, 33)))
    bad.write_text(bytes(range(2, 34)).hex())
    runs = {}
    for name, key in (("good", good), ("bad", bad)):
        port = free_port()
        procs.append(Proc(vehicle(port, 5.0, "--lockstep", "--signing-key", str(good), wall_timeout=30), name))
        c = Proc(companion(port, "decentralized", 5.0, tmp_path / f"{name}.json", "--lockstep", "--signing-key",
                           str(key)) + ["--connect-timeout", "5"], name)
        procs.append(c)
        runs[name] = c
    assert runs["good"].wait(timeout=40) == 0, runs["good"].stderr
    assert runs["bad"].wait(timeout=40) == 3, runs["bad"].stderr
    s_good = json.loads((tmp_path / "good.json").read_text())
    s_bad = json.loads((tmp_path / "bad.json").read_text())
    assert s_good["steps"] == 50 and s_good["link_counters"].get("bad_data", 0) == 0
    assert s_bad["steps"] == 0 and s_bad["link_counters"].get("bad_data", 0) > 0 and "heartbeat" in s_bad["reason"]
    assert "Traceback" not in runs["good"].stderr + runs["bad"].stderr
