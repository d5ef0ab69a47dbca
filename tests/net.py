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
