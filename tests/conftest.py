"""Shared test set-up: caches out of $HOME, MAVLink 2, and where the fixture logs are."""

from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import tempfile

import pytest

# Before anything imports pymavlink's mavutil (GENERATOR_STATUS is MAVLink 2 only).
os.environ.setdefault("MAVLINK20", "1")
_SCRATCH = pathlib.Path(tempfile.mkdtemp(prefix="hybrid-uav-tests-"))
atexit.register(shutil.rmtree, _SCRATCH, ignore_errors=True)
for var in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME"):
    os.environ[var] = str(_SCRATCH / var.lower())
    os.makedirs(os.environ[var], exist_ok=True)
os.environ.setdefault("MPLBACKEND", "Agg")

from tests.logpaths import tmp_out  # noqa: E402,F401  (fixture)


@pytest.fixture(scope="session")
def external_cluster():
    """A ``dask scheduler`` and a ``dask worker`` (2 processes, 1 thread each) on 127.0.0.1, started as separate
    processes the way an operator runs them, ended by their pids; yields the scheduler's address."""
    import signal
    import subprocess
    import sys

    from tests.logpaths import REPO
    from tests.net import free_port

    port = free_port()
    env = dict(os.environ)
    py = sys.executable
    sched = subprocess.Popen([py, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([py, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2",
                               "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard", "--death-timeout", "30"],
                              cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import distributed
        with distributed.Client(f"tcp://127.0.0.1:{port}", timeout=30) as c:
            c.wait_for_workers(2, timeout=30)
        yield f"tcp://127.0.0.1:{port}"
    finally:
        for p in (worker, sched):
            p.send_signal(signal.SIGINT)
        for p in (worker, sched):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


@pytest.fixture
def firmware_cleanup():
    """A list a test appends its ArduCopter SITL working folders to; whatever still runs there is killed at the end
    (tests/arducopter.py)."""
    from tests.arducopter import kill_firmware
    folders = []
    yield folders
    for wd in folders:
        kill_firmware(wd)


# ---------------------------------------------------------------------------------------- two phases (make test)
#: the test files whose processes load the machine or whose loops run on the wall clock: ArduCopter SITL (the
#: lockstep flights on our plant use both cores: firmware, JSON bridge, companion; the others fly at a --speedup on
#: the firmware's clock), real-time flights and relays, MAVProxy, Dask clusters, the fleet's kill and stop signals, a
#: browser. They carry the marker ``processes``. `make test` runs the rest first on two pytest-xdist workers (in
#: process: nothing in them runs on the wall clock), then these alone, one at a time, as a serial run does: beside
#: another worker the real-time ArduCopter flight of tests/integration/test_companion_ardupilot.py tracked 2.14 m
#: against its 2 m (0.75-0.78 m alone).
PROCESS_FILES = {
    "tests/companion/test_evaluate.py",
    "tests/logtools/test_fleet.py",
    "tests/sitl/test_ardupilot_launcher.py", "tests/sitl/test_json_physics.py", "tests/sitl/test_live_log.py",
    "tests/sitl/test_loweheiser_device.py", "tests/sitl/test_signing.py", "tests/sitl/test_vehicle.py",
    "tests/sitl/test_wire_mavproxy.py",
}
PROCESS_DIRS = ("tests/integration/", "tests/conformance/")
#: of those, the ones whose outcome does not depend on the machine's speed, marked ``load_tolerant`` as well: the
#: flights of our vehicle in lockstep (--lockstep: the companion's ticks are its clock) and the Dask clusters (the
#: same rows and bytes however fast). `make test` runs them in its first phase beside the in-process tests, the
#: longest first. ArduCopter on our plant is not among them: its JSON frames are the firmware's clock, but the
#: companion flies on the wall clock at the firmware's measured pace (companion.loop._Flight._repace), so when the
#: other worker's tests take the cores its ticks come late on the firmware's clock. Beside them its M1 flights
#: passed in most runs and once idled the engine (the arming race companion.loop now waits out); once (2026-12-25)
#: the passive flight's ticks came 20-186 ms late at --speedup 10 and it tracked 11.6 m against its 2 m.
LOAD_TOLERANT = {
    "tests/integration/test_companion_plan_run.py::test_plan_flown_over_mavlink_on_our_vehicle_matches_its_prediction"
    "_and_saves",
    "tests/integration/test_companion_plan_run.py::test_a_variable_speed_plan_over_mavlink_on_our_vehicle_matches_its"
    "_own_governor_prediction",
    "tests/integration/test_companion_run.py::test_m1_lockstep_end_to_end",
    "tests/integration/test_companion_run.py::test_m1_corrected_fuel_ratio_matches_inprocess",
    "tests/sitl/test_json_physics.py",
    "tests/companion/test_evaluate.py",
    "tests/logtools/test_fleet.py",
    # chromium compiling the viewer's wasm: heavy, but its waits are timeouts of 60-120 s against ~35 s alone
    "tests/integration/test_dashboard_browser.py",
}
#: the longest of them, started first so that no worker is left with one at the end
LOAD_TOLERANT_FIRST = (
    "tests/integration/test_companion_plan_run.py::test_plan_flown_over_mavlink_on_our_vehicle_matches_its_prediction"
    "_and_saves",
    "tests/logtools/test_fleet.py")


def pytest_collection_modifyitems(config, items):
    root = pathlib.Path(__file__).resolve().parent.parent
    first = []
    for item in items:
        rel = pathlib.Path(item.path).resolve().relative_to(root).as_posix()
        if rel in PROCESS_FILES or rel.startswith(PROCESS_DIRS):
            item.add_marker(pytest.mark.processes)
            node = rel + "::" + item.name
            if rel in LOAD_TOLERANT or node in LOAD_TOLERANT:
                item.add_marker(pytest.mark.load_tolerant)
            if rel in LOAD_TOLERANT_FIRST or node in LOAD_TOLERANT_FIRST:
                first.append(item)
    if first:
        items[:] = first + [i for i in items if i not in first]
