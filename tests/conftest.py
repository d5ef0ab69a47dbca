"""Shared test set-up: caches out of $HOME, MAVLink 2, and where the fixture logs are."""

from __future__ import annotations

import os
import pathlib
import tempfile

import pytest

# Before anything imports pymavlink's mavutil (GENERATOR_STATUS is MAVLink 2 only).
os.environ.setdefault("MAVLINK20", "1")
_SCRATCH = pathlib.Path(tempfile.mkdtemp(prefix="hybrid-uav-tests-"))
for var in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME"):
    os.environ[var] = str(_SCRATCH / var.lower())
    os.makedirs(os.environ[var], exist_ok=True)
os.environ.setdefault("MPLBACKEND", "Agg")

from tests.logpaths import tmp_out  # noqa: E402,F401  (fixture)
