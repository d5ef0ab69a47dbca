"""The endpoint's clock on simulated time: ``Clock(speed)`` paces the periods against a (simulated) wall clock, and
``Clock(speed=None)`` sends every stream at its rate in simulated time. No assertion here reads the machine's clock."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")

from infra.mavlink import dialect  # noqa: E402
from sitl.mavlink_vehicle import DEFAULT_INTERVALS_S, Clock, MavlinkVehicle  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.net import free_port  # noqa: E402
from tests.sitl import fake_plant  # noqa: E402


class _SimulatedWallClock:
    """Stands in for the endpoint's ``time`` module: ``monotonic`` reads a counter that only ``sleep`` moves, so the
    pacing of a run is a function of the code alone, whatever this machine's stalls."""

    def __init__(self):
        self.now_s = 1000.0

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        self.now_s += dt_s


@pytest.mark.parametrize("speed", [20.0, 2.0, 0.5])
def test_speed_paces_simulated_time_by_the_wall_clock(monkeypatch, speed):
    """``Clock(speed)``: step k (of 0.1 s) is taken when k * 0.1 / speed wall seconds have passed, not before.

    Replaces a wall-clock assertion (sim seconds per wall second over 1.5 s of real time, to ±50 %) that a stall of
    this machine could fail: here the wall clock is simulated, and the assertion is exact."""
    from sitl.mavlink_vehicle import endpoint
    wall = _SimulatedWallClock()
    monkeypatch.setattr(endpoint, "time", wall)
    v = Vehicle(fake_plant.Plant())
    ep = MavlinkVehicle(v, [], Clock(speed=speed))   # no outs: poll() waits with time.sleep
    at = []
    v.on_step.append(lambda _v: at.append(wall.monotonic() - 1000.0))
    assert ep.run(duration_s=2.0) == 20
    assert v.time_s == pytest.approx(2.0)
    assert at == pytest.approx([k * 0.1 / speed for k in range(1, 21)], abs=1e-9)


class _SentFrames:
    """Stands in for a link's socket and keeps every datagram the endpoint sends (nothing is lost to a receive
    buffer, as a real socket left unread during a fast run would lose them)."""

    def __init__(self, sock):
        self.sock, self.frames = sock, []

    def sendto(self, data, addr):
        self.frames.append(bytes(data))
        return len(data)

    def recvfrom(self, size):
        return self.sock.recvfrom(size)

    def close(self):
        self.sock.close()


def test_max_speed_sends_each_stream_at_its_rate_in_simulated_time():
    """``Clock(speed=None)``: 10 s of simulated time are exactly 100 periods, and every stream is sent at its rate
    in simulated time however long the run took in wall time (the speed=max counterpart of the test above)."""
    v = Vehicle(Plant())
    with MavlinkVehicle(v, [("127.0.0.1", free_port())], Clock(speed=None)) as ep:
        sent = ep.links[0].sock = _SentFrames(ep.links[0].sock)
        assert ep.run(duration_s=10.0) == 100
    assert v.steps == 100 and v.time_s == pytest.approx(10.0)
    parser = dialect.load().MAVLink(None)
    n: dict[str, int] = {}
    for frame in sent.frames:
        t = parser.decode(bytearray(frame)).get_type()
        n[t] = n.get(t, 0) + 1
    # due at t = 0 and then every interval up to 10 s inclusive; BATTERY_STATUS is three (battery, generator, fuel)
    for name, interval_s in DEFAULT_INTERVALS_S.items():
        if name == "HEARTBEAT":
            continue   # plus one per wall second while the clock stands still (none here, but not promised)
        want = (round(10.0 / interval_s) + 1) * (3 if name == "BATTERY_STATUS" else 1)
        assert n.get(name, 0) == want, (name, n)
    assert n["HEARTBEAT"] >= 11 and len(sent.frames) == ep.sent == sum(n.values())
