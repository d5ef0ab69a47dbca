"""A lossy UDP relay on 127.0.0.1 between a vehicle (``sitl run --out udp:127.0.0.1:RELAY``) and a companion
listening on ``udpin:127.0.0.1:COMPANION``: both directions lose, duplicate and reorder datagrams, from one seeded
RNG, in one thread.

Each datagram is dropped with probability ``drop``; a kept one is held back by a random delay up to ``max_delay_s``
with probability ``reorder`` (later datagrams overtake it) and sent a second time with probability ``duplicate``.
``inspect(direction, data)`` sees every datagram as it arrives, before the impairments (``"up"``: companion →
vehicle, ``"down"``: vehicle → companion), so a test can check what the companion *sent*. Outages drop everything
both ways: :meth:`LossyRelay.flap` (``down_s`` at the start of each of ``count`` intervals of ``every_s``, from
now) and :meth:`LossyRelay.cut` (down for good). Nothing here decodes MAVLink; the relay is bounded by ``stop()``
and by ``wall_timeout_s``.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time


class LossyRelay:
    def __init__(self, companion_port: int, drop: float = 0.2, duplicate: float = 0.05, reorder: float = 0.1,
                 max_delay_s: float = 0.03, seed: int = 0, inspect=None, wall_timeout_s: float = 60.0):
        self.companion_addr = ("127.0.0.1", int(companion_port))
        self.drop, self.duplicate, self.reorder, self.max_delay_s = drop, duplicate, reorder, max_delay_s
        self.rng = random.Random(seed)
        self.inspect = inspect
        self.wall_timeout_s = wall_timeout_s
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # the vehicle's --out
        self.vehicle_side.bind(("127.0.0.1", 0))
        self.companion_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # what the companion sees
        self.companion_side.bind(("127.0.0.1", 0))
        for s in (self.vehicle_side, self.companion_side):
            s.setblocking(False)
        self.port = self.vehicle_side.getsockname()[1]
        self.vehicle_addr = None
        self.counts = {k: 0 for k in ("up", "down", "dropped", "duplicated", "delayed", "sent", "outage")}
        self._flaps: tuple[float, float, float, int] | None = None     # (start, every_s, down_s, count)
        self._cut_at = float("inf")
        self._queue: list = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> "LossyRelay":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for s in (self.vehicle_side, self.companion_side):
            s.close()
        if self.error is not None:
            raise self.error

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def flap(self, every_s: float, down_s: float, count: int) -> None:
        """From now: the link down for ``down_s`` at the start of each of ``count`` intervals of ``every_s``."""
        self._flaps = (time.monotonic(), float(every_s), float(down_s), int(count))

    def cut(self) -> None:
        """The link down for good, from now."""
        self._cut_at = time.monotonic()

    def _down(self, now: float) -> bool:
        if now >= self._cut_at:
            return True
        if self._flaps is None:
            return False
        t0, every, down, count = self._flaps
        k, into = divmod(now - t0, every)
        return 0 <= k < count and into < down

    def _schedule(self, sock, data: bytes, addr, now: float) -> None:
        r = self.rng
        if self._down(now):
            self.counts["outage"] += 1
            return
        if r.random() < self.drop:
            self.counts["dropped"] += 1
            return
        copies = 2 if r.random() < self.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1
        for _ in range(copies):
            delay = r.uniform(0.0, self.max_delay_s) if r.random() < self.reorder else 0.0
            if delay:
                self.counts["delayed"] += 1
            self._seq += 1
            heapq.heappush(self._queue, (now + delay, self._seq, sock, data, addr))

    def _flush(self, now: float) -> None:
        q = self._queue
        while q and q[0][0] <= now:
            _, _, sock, data, addr = heapq.heappop(q)
            try:
                sock.sendto(data, addr)
                self.counts["sent"] += 1
            except OSError:  # the far end is not (or no longer) listening
                pass

    def _run(self) -> None:
        end = time.monotonic() + self.wall_timeout_s
        try:
            while not self._stop.is_set() and time.monotonic() < end:
                wait = 0.01
                if self._queue:
                    wait = min(wait, max(self._queue[0][0] - time.monotonic(), 0.0))
                ready, _, _ = select.select([self.vehicle_side, self.companion_side], [], [], wait)
                now = time.monotonic()
                for s in ready:
                    while True:
                        try:
                            data, addr = s.recvfrom(65535)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:
                            break
                        if s is self.vehicle_side:
                            self.vehicle_addr = addr
                            self.counts["down"] += 1
                            if self.inspect is not None:
                                self.inspect("down", data)
                            self._schedule(self.companion_side, data, self.companion_addr, now)
                        else:
                            self.counts["up"] += 1
                            if self.inspect is not None:
                                self.inspect("up", data)
                            if self.vehicle_addr is not None:
                                self._schedule(self.vehicle_side, data, self.vehicle_addr, now)
                self._flush(time.monotonic())
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            self.error = exc


class Router:
    """A radio's traffic merged, as mavlink-router or MAVProxy merge it: whatever reaches :attr:`port` (the vehicle,
    and a third party at ``forger_addr``) goes to the companion from one address; the companion's traffic goes to the
    vehicle only. ``inspect("up", data)`` sees what the companion sends."""

    def __init__(self, companion_port: int, forger_addr, inspect=None):
        self.out = ("127.0.0.1", companion_port)
        self.forger_addr = forger_addr
        self.radio = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # what vehicle and forger send to
        self.radio.bind(("127.0.0.1", 0))
        self.port = self.radio.getsockname()[1]
        self.ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # what the companion sees
        self.ground.bind(("127.0.0.1", 0))
        self.vehicle = None
        self.forwarded_forged = 0
        self.inspect = inspect
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        end = time.monotonic() + 90.0
        while not self._stop.is_set() and time.monotonic() < end:
            ready, _, _ = select.select([self.radio, self.ground], [], [], 0.05)
            for s in ready:
                data, addr = s.recvfrom(65535)
                if s is self.radio:
                    if addr == self.forger_addr:
                        self.forwarded_forged += 1
                    else:
                        self.vehicle = addr
                    self.ground.sendto(data, self.out)
                else:
                    if self.inspect is not None:
                        self.inspect("up", data)
                    if self.vehicle is not None:
                        self.radio.sendto(data, self.vehicle)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(5)
        self.radio.close()
        self.ground.close()
