"""A hostile third process on a MAVLink link (tests/integration/test_hostile_traffic.py): for ``--seconds`` (at most
``--max`` datagrams) it sends, to each ``--to HOST:PORT``, a seeded mix of random bytes, MAVLink 1 and 2 frames with
absurd values (NaN, ±inf, huge counts), commands and setpoints addressed to other systems or sent as other
systems, truncated frames and oversized ones. Prints what it sent, by kind, as one JSON line.

Run: ``python -m tests.integration.hostile_sender --to 127.0.0.1:PORT [--to ...] --seconds S --seed N``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from infra.mavlink import dialect  # noqa: E402

ABSURD = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0)
#: (target system, target component) of the commands and setpoints sent: never the vehicle's own (1, 1) or (1, 0),
#: so a vehicle that obeys any of them obeyed what was not addressed to it.
OTHER_TARGETS = ((2, 1), (9, 0), (1, 5), (77, 1))


def _encoders(mod, rng):
    """MAVLink 2 and MAVLink 1 encoders for a few system ids: the vehicle's own (1), another vehicle's, a GCS's."""
    out = []
    for sysid, compid in ((1, 1), (77, 1), (255, 190), (rng.randint(2, 250), rng.randint(1, 250))):
        for v1 in (False, True):
            enc = mod.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            if v1:
                enc.WIRE_PROTOCOL_VERSION = "1.0"
                enc.protocol_marker = mod.PROTOCOL_MARKER_V1
            out.append(enc)
    return out


def _frame(mod, enc, rng) -> tuple[str, bytes]:
    a = lambda: rng.choice(ABSURD)  # noqa: E731
    kind = rng.randrange(9)
    if kind == 0:
        return "random_bytes", bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
    if kind == 1:
        m = enc.local_position_ned_encode(rng.getrandbits(32), a(), a(), a(), a(), a(), a())
    elif kind == 2:
        m = enc.heartbeat_encode(rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.getrandbits(32),
                                 rng.randrange(256))
    elif kind == 3:  # a command for another system, or from one
        m = enc.command_long_encode(*rng.choice(OTHER_TARGETS), rng.choice((400, 176, 21, 20, 22)), 0,
                                    *(a() for _ in range(7)))
    elif kind == 4:
        m = enc.set_position_target_local_ned_encode(rng.getrandbits(32), *rng.choice(OTHER_TARGETS), 1,
                                                     rng.randrange(65536), *(a() for _ in range(11)))
    elif kind == 5:
        m = enc.battery_status_encode(rng.randrange(256), 0, 0, rng.randrange(-32768, 32768), [65535] * 10,
                                      rng.randrange(-32768, 32768), rng.choice((-1, 2 ** 31 - 1)),
                                      rng.choice((-1, 2 ** 31 - 1)), rng.randrange(-128, 128))
    elif kind == 6:
        m = enc.set_mode_encode(rng.choice((2, 9)), 1, rng.getrandbits(32))  # SET_MODE has no component
    else:
        m = enc.attitude_encode(rng.getrandbits(32), a(), a(), a(), a(), a(), a())
    frame = m.pack(enc)
    if kind == 7:
        return "truncated", frame[:rng.randint(1, max(1, len(frame) - 1))]
    if kind == 8:
        return "oversized", frame + bytes(rng.getrandbits(8) for _ in range(rng.randint(200, 1200)))
    return m.get_type().lower(), frame


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--to", action="append", required=True)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--max", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    mod = dialect.load()
    targets = [(h, int(p)) for h, p in (t.rsplit(":", 1) for t in args.to)]
    assert all(h == "127.0.0.1" for h, _ in targets), "loopback only"
    encs = _encoders(mod, rng)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: dict[str, int] = {}
    end = time.monotonic() + args.seconds
    n = 0
    while n < args.max and time.monotonic() < end:
        kind, data = _frame(mod, rng.choice(encs), rng)
        for t in targets:
            try:
                sock.sendto(data, t)
            except OSError:
                pass
        sent[kind] = sent.get(kind, 0) + 1
        n += 1
        if n % 20 == 0:
            time.sleep(0.005)  # about 2000 datagrams a second per target
    print(json.dumps({"datagrams": n, "by_kind": sent}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
