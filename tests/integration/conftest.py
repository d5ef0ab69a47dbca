"""Shared by the integration tests: every subprocess a test starts is killed by its pid at teardown, and the
dialect is generated once per module before its processes race to do it."""

from __future__ import annotations

import pytest


@pytest.fixture
def procs():
    """A list the test appends its started processes (``Proc``) to; each is killed when the test ends."""
    started: list = []
    yield started
    for pr in started:
        pr.kill()


@pytest.fixture(scope="module", autouse=True)
def dialect_generated():
    """Generate the dialect once, before several processes race to do it."""
    from infra.mavlink import dialect
    dialect.load()
