"""Where the test logs are: the small ones in the repository, the larger ones in the shared fixture folder."""

from __future__ import annotations

import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
DATA = REPO / "tests" / "data" / "logs"
# The one place that says where the larger shared fixture logs are.
SHARED_FIXTURES = pathlib.Path(os.environ.get("HYBRID_UAV_FIXTURES", REPO.parent / "shared" / "fixtures" / "logs"))


def small_log(name: str) -> pathlib.Path:
    """A log copied into the project's own test data (always present)."""
    p = DATA / name
    assert p.exists(), f"{p} is part of the repository and must exist"
    return p


def shared_log(name: str) -> pathlib.Path:
    """A larger fixture log from the shared folder, or a skip that says where it was looked for."""
    p = SHARED_FIXTURES / name
    if not p.exists():
        pytest.skip(f"shared fixture {name} not found in {SHARED_FIXTURES} (set HYBRID_UAV_FIXTURES to its folder)")
    return p


SMALL_BIN = ["beast_sample.bin", "spark404_log.bin", "pymavlink_test.BIN", "amc_backend_log_80k.bin"]
LARGE_BIN = ["dronekit_log171.bin"]
SMALL_TLOG = ["uavlogviewer_vtol.tlog", "pymavlink_battery_status.tlog"]
LARGE_TLOG = ["pymavlink_swift_flight.tlog", "dronekit_python_flight.tlog"]
SMALL_ULOG = ["pyulog_sample_px4_events.ulg", "pyulog_sample_appended_multiple.ulg"]
LARGE_ULOG = ["pyulog_sample.ulg", "pyulog_sample_log_small.ulg", "pyulog_sample_logging_tagged_and_default_params.ulg"]


def any_log(name: str) -> pathlib.Path:
    return small_log(name) if (DATA / name).exists() else shared_log(name)


@pytest.fixture
def tmp_out(tmp_path: pathlib.Path) -> pathlib.Path:
    return tmp_path
