"""Resampling rules: interpolate continuous channels, hold counters, wrap angles, never bridge a gap."""

import numpy as np

from logtools.channels import Series
from logtools.dataset import resample


def grid(t0, t1, hz):
    return np.arange(int(round((t1 - t0) * hz)) + 1) / hz + t0


def test_linear_channel_is_interpolated_exactly():
    t = np.arange(0.0, 10.0, 0.25)  # 4 Hz source
    s = Series(t, 3.0 * t - 1.0, "x")
    g = grid(0.0, 9.7, 10)
    v, gaps = resample(s, g)
    assert gaps == []
    np.testing.assert_allclose(v, 3.0 * g - 1.0, atol=1e-12)


def test_gap_longer_than_three_source_intervals_is_nan():
    t = np.concatenate([np.arange(0, 5, 0.1), np.arange(8, 10, 0.1)])  # 3 s hole in a 10 Hz channel
    s = Series(t, np.ones_like(t), "x")
    g = grid(0, 9.9, 10)
    v, gaps = resample(s, g)
    inside_hole = (g > 4.9 + 1e-9) & (g < 8 - 1e-9)
    assert np.isnan(v[inside_hole]).all()
    assert np.isfinite(v[~inside_hole]).all()
    assert len(gaps) == 1 and abs(gaps[0][0] - 4.9) < 1e-9 and abs(gaps[0][1] - 8.0) < 1e-9


def test_short_dropout_is_bridged():
    t = np.delete(np.arange(0, 5, 0.1), [20, 21])  # two samples lost: 0.3 s span <= 3 x 0.1 s
    s = Series(t, t.copy(), "x")
    v, gaps = resample(s, grid(0, 4.9, 10))
    assert np.isfinite(v).all() and gaps == []


def test_slow_channel_fills_a_fast_grid():
    t = np.arange(0, 20.0, 1.0)  # 1 Hz generator record on a 10 Hz grid
    s = Series(t, 100 * t, "GEN.rpm")
    v, _ = resample(s, grid(0, 19, 10))
    assert np.isfinite(v).all()


def test_outside_the_logged_span_is_nan():
    s = Series(np.array([2.0, 3.0, 4.0]), np.array([1.0, 2.0, 3.0]), "x")
    v, _ = resample(s, grid(0, 6, 10))
    g = grid(0, 6, 10)
    assert np.isnan(v[g < 2 - 1e-9]).all() and np.isnan(v[g > 4 + 1e-9]).all()


def test_hold_rule_keeps_the_last_value():
    s = Series(np.array([0.0, 1.0, 2.0]), np.array([5.0, 7.0, 9.0]), "counter", "hold")
    v, _ = resample(s, grid(0, 2, 10))
    np.testing.assert_array_equal(v[:10], 5.0)
    np.testing.assert_array_equal(v[10:20], 7.0)
    assert v[20] == 9.0


def test_angle_interpolates_across_the_wrap():
    # Yaw going from +179 deg to -179 deg must pass through 180, not through 0.
    t = np.array([0.0, 1.0])
    a = np.deg2rad([179.0, -179.0])
    v, _ = resample(Series(t, a, "yaw", "angle"), np.array([0.0, 0.5, 1.0]))
    assert abs(abs(v[1]) - np.pi) < 1e-9
    assert np.all(v <= np.pi) and np.all(v > -np.pi)
