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
