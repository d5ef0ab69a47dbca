"""Jobs for the fleet runner's tests, importable by Dask worker processes (they unpickle these by module name)."""

from __future__ import annotations

import os
import time


def die_once(marker_dir: str, key: str) -> str:
    """Kill this worker process the first time it runs for ``key``; return ``key`` the second time."""
    marker = os.path.join(marker_dir, key)
    if not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(str(os.getpid()))
        os._exit(1)
    return key


def die_always(key: str) -> str:
    os._exit(1)


def raise_always(key: str) -> str:
    raise RuntimeError(f"reader bug on {key}")


def busy(key: str, seconds: float) -> tuple[int, float, float]:
    """(worker pid, start, end) of a job that holds its worker for ``seconds``."""
    t0 = time.time()
    time.sleep(seconds)
    return os.getpid(), t0, time.time()


def die_or_busy(key: str, *args):
    """``die_always`` for the key "always", else ``busy``."""
    return die_always(key) if key == "always" else busy(key, *args)


def hold_first_time(marker_dir: str, key: str) -> tuple[str, int]:
    """The first run for ``key`` writes this worker's pid to a marker and holds the worker (up to 60 s, for a test
    to kill it); a later run returns ``(key, pid)`` at once."""
    marker = os.path.join(marker_dir, key)
    if not os.path.exists(marker):
        with open(marker + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(marker + ".tmp", marker)
        time.sleep(60.0)
    return key, os.getpid()
