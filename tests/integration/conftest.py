"""Shared by the integration tests: every subprocess a test starts is killed by its pid at teardown."""

from __future__ import annotations

import pytest


@pytest.fixture
def procs():
    """A list the test appends its started processes (``Proc``) to; each is killed when the test ends."""
    started: list = []
    yield started
    for pr in started:
        pr.kill()
