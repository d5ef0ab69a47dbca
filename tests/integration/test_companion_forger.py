"""A forger on a signed link (issue 14, item 1): frames signed with a wrong key and a far-future timestamp, and a
flood of them from every link id, reach the companion mid-flight from the vehicle's own address (through a router
that merges a radio's traffic, as mavlink-router or MAVProxy do). Under pymavlink's own signature check one such
frame would lock the vehicle's stream out (tests/infra/test_signing.py); with the project's check the flight goes on
to its end, and the summary counts what was dropped.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from infra.mavlink import dialect  # noqa: E402
from infra.mavlink.signing import enable_signing, signing_timestamp_now  # noqa: E402
from tests.integration.flights import Proc, companion, vehicle  # noqa: E402
from tests.integration.relay import Router  # noqa: E402
from tests.net import free_port  # noqa: E402

KEY = bytes(range(1, 33))
WRONG = bytes(range(7, 39))
FUTURE = 10 * 365 * 24 * 3600 * 100_000   # ten years ahead, in signing units (10 us)
FORGED_MAX = 5000                        # bounded: at most this many forged frames, at most FORGE_S of them
FORGE_S = 4.0


def _forge(sock, router_port, start: threading.Event, sent: list):
    """Far-future frames of the vehicle's system and component, wrongly signed: first one link id, then all 256."""
    mod = dialect.load()
    start.wait(60)
    end = time.monotonic() + FORGE_S
    n = 0
    while n < FORGED_MAX and time.monotonic() < end:
        enc = mod.MAVLink(None, srcSystem=1, srcComponent=1)
        enable_signing(enc, WRONG, link_id=n % 256 if n >= 50 else 0)
        enc.signing.timestamp = signing_timestamp_now() + FUTURE
        frame = (enc.heartbeat_encode(13, 3, 0, 4, 4) if n % 2 else
                 enc.local_position_ned_encode(0, 1e3, 1e3, -1e3, 50.0, 50.0, 0.0)).pack(enc)
        sock.sendto(frame, ("127.0.0.1", router_port))
        n += 1
        time.sleep(0.002)
    sent.append(n)


def test_a_forger_mid_flight_is_dropped_and_m1_is_flown_to_its_end(tmp_path, procs):
    keyf = tmp_path / "k.key"
    keyf.write_bytes(KEY)
    cport = free_port()
    forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forger.bind(("127.0.0.1", 0))
    start, sent = threading.Event(), []
    try:
        with Router(cport, forger.getsockname()) as router:
            summary = tmp_path / "s.json"
            c = Proc(companion(cport, "decentralized", 600.0, summary, "--lockstep", "--signing-key", str(keyf)),
                     "companion")
            procs.append(c)
            procs.append(Proc(vehicle(router.port, 700.0, "--lockstep", "--signing-key", str(keyf),
                                      wall_timeout=60), "vehicle"))
            t = threading.Thread(target=_forge, args=(forger, router.port, start, sent), daemon=True)
            t.start()
            assert c.wait_line("flying decentralized", timeout=40), c.stderr
            start.set()                                     # mid-flight
            rc = c.wait(timeout=60)
            t.join(10)
    finally:
        forger.close()
    assert rc == 0, c.stderr
    s = json.loads(summary.read_text())
    assert s["steps"] == 6000 and s["exit_code"] == 0      # the whole of M1 (600 s at 10 Hz)
    forged = router.forwarded_forged
    assert sent and forged > 200, (sent, forged)
    # every forged frame that reached the companion while it listened is counted as dropped for its signature
    dropped = s["link_counters"].get("bad_signature", 0)
    assert 0.5 * forged <= dropped <= forged, (dropped, forged)
