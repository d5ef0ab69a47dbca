"""The real-time loop's pace on a SITL faster than real time (companion.loop._Flight._repace): measured again every
PACE_WINDOW_S of the vehicle's clock, so that the policy's period stays a period of the vehicle's time when a lockstep
backend's speed changes with the machine's load; a vehicle whose clock stopped leaves the pace as it was."""

from __future__ import annotations

import types

import pytest

from companion import loop


def _flight(ratio: float, period: float = 0.1):
    return types.SimpleNamespace(period=period, _pace_mark=None, pace_ratio=ratio)


def _wall_period(f) -> float:
    return loop._Flight.wall_period.fget(f)


def _fly(f, wall_s: float, speed: float, wall0: float, t0: float, step_wall: float = 0.02):
    """Wakes every ``step_wall`` s for ``wall_s`` s while the vehicle's clock runs at ``speed`` × ours, its time seen
    at the 20-Hz (vehicle time) quantum of its position stream; returns the wall and vehicle time at the end."""
    n = int(round(wall_s / step_wall))
    for i in range(1, n + 1):
        w = wall0 + i * step_wall
        t = t0 + speed * i * step_wall
        loop._Flight._repace(f, w, 0.05 * int(t / 0.05))
    return wall0 + n * step_wall, t0 + speed * n * step_wall


def test_the_pace_follows_a_vehicle_that_slows_and_speeds_up():
    f = _flight(6.0)
    w, t = _fly(f, 10.0, 6.0, 100.0, 20.0)
    assert f.pace_ratio == pytest.approx(6.0, rel=0.02)
    # the machine gets busy: the lockstep firmware runs at 2.5x; within two windows (10 s of its clock) the period
    # in our seconds is its 0.1 s again (2 % for the position stream's 0.05-s quantum over a 5-s window)
    w, t = _fly(f, 4.0, 2.5, w, t)
    assert f.pace_ratio == pytest.approx(2.5, rel=0.02)
    assert _wall_period(f) == pytest.approx(0.1 / 2.5, rel=0.02)
    w, t = _fly(f, 8.0, 9.0, w, t)
    assert f.pace_ratio == pytest.approx(9.0, rel=0.02)


def test_a_stopped_clock_leaves_the_pace_as_it_was():
    f = _flight(5.0)
    w, t = _fly(f, 3.0, 5.0, 0.0, 0.0)
    before = (f.pace_ratio, _wall_period(f))
    _fly(f, 30.0, 0.0, w, t)                # the firmware killed: its positions' time stands still
    assert (f.pace_ratio, _wall_period(f)) == before
    # a vehicle time that goes back (a restart) starts a new window instead of a negative ratio
    loop._Flight._repace(f, w + 31.0, 1.0)
    assert f._pace_mark == (w + 31.0, 1.0) and f.pace_ratio == before[0]
