"""Loopback helpers for the tests that open real UDP sockets."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A UDP port on 127.0.0.1 that nothing holds right now."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_for_senders(port: int, count: int, timeout_s: float = 20.0) -> set:
    """Hold ``port`` until datagrams from ``count`` distinct senders have arrived (or ``timeout_s`` passes), then
    release it. Lets a test start its listener only once every sender it expects is already transmitting."""
    import time
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.2)
    seen: set = set()
    deadline = time.monotonic() + timeout_s
    try:
        while len(seen) < count and time.monotonic() < deadline:
            try:
                _, addr = s.recvfrom(4096)
            except socket.timeout:
                continue
            seen.add(addr)
    finally:
        s.close()
    return seen
