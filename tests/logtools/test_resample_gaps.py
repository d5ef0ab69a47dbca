"""The gap rule from the local sampling interval, and energy-conserving resampling of power, current and flow.

Issue 13, items 3 and 9. The nasty data are written here: an ATTITUDE stream that drops from 4 Hz to ~1 Hz for 19 s
(the log-wide median interval then stays 0.25 s, so a rule of 3 median intervals blanked all 19 s), true dropouts,
and 50 Hz power and fuel-flow logs with content faster than the 10 Hz grid. They go through
:func:`logtools.dataset.build_frame` as the channels hand them over (an :class:`Extraction` of :class:`Series`), so
the metadata's ``gaps`` and the column rules are checked too.
"""

from __future__ import annotations

import numpy as np
import pytest

from logtools import dataset
from logtools.channels import Extraction, Series
from logtools.dataset import build_frame, resample
from tests.logtools.resample_oracle import cell_means

RATE = 10.0
STEP = 1.0 / RATE
TOL = dataset.GAP_SAMPLE_TOLERANCE_STEPS * STEP


def frame(series: dict[str, tuple], rate=RATE):
    ex = Extraction("tlog", "ArduPilot", None, None)
    for name, (t, v, *rule) in series.items():
        ex.put(name, t, v, f"TEST.{name}", *rule)
    return build_frame(ex, rate)


def dist_to_samples(g, t):
    j = np.clip(np.searchsorted(t, g), 1, t.size - 1)
    return np.minimum(np.abs(g - t[j - 1]), np.abs(g - t[j]))


# ------------------------------------------------------------------------------------------------- the gap rule
def attitude_times(rng):
    """ATTITUDE received on a telemetry link: 4 Hz (jittered), ~1 Hz for 19 s, 4 Hz again; then a 5 s hole."""
    a = 100.0 + np.arange(0, 60, 0.25)                                  # 100 .. 159.75 at 4 Hz
    slow = 160.0 + np.arange(1, 20) * 1.0 + rng.uniform(-0.08, 0.08, 19)   # 19 s at ~1 Hz (161 .. 179)
    b = 180.0 + np.arange(0, 40, 0.25)                                  # 180 .. 219.75 at 4 Hz
    c = 225.0 + np.arange(0, 30, 0.25)                                  # 5.25 s without a sample (219.75 -> 225)
    t = np.concatenate([a, slow, b, c]) + 0.013 + rng.uniform(-0.01, 0.01, a.size + 19 + b.size + c.size)
    return t


def test_a_1hz_stretch_in_a_4hz_stream_is_kept_and_a_dropout_is_nan():
    rng = np.random.default_rng(3)
    t = attitude_times(rng)
    roll = 0.3 * np.sin(0.4 * t) + 0.05 * np.sin(3.0 * t)
    yaw = np.angle(np.exp(1j * (0.2 * t + 3.0)))  # wraps through +-pi
    # The trap: the log-wide median interval is 0.25 s, and the 1 Hz stretch's intervals are 4 times that.
    assert np.median(np.diff(t)) == pytest.approx(0.25, abs=0.02) and np.diff(t).max() > 5.0
    df, meta = frame({"roll_rad": (t, roll, "angle"), "yaw_rad": (t, yaw, "angle")})
    g = df["time_s"].to_numpy()
    r = df["roll_rad"].to_numpy()
    slow = (g > 159.9) & (g < 180.1)
    assert slow.sum() >= 200
    assert np.isfinite(r[slow]).all(), "the 1 Hz stretch is data, not a gap"
    # ... and the values are the interpolation of the samples (roll is small: no wrap to undo).
    inside = (g >= t[0]) & (g <= t[-1])
    k = np.flatnonzero(np.diff(t) > 5.0)[0]
    t_a, t_b = t[k], t[k + 1]
    in_hole = (g > t_a) & (g < t_b)
    fill = inside & ~in_hole
    np.testing.assert_allclose(r[fill], np.interp(g[fill], t, roll), atol=1e-12)
    y_want = np.angle(np.exp(1j * np.interp(g[fill], t, np.unwrap(yaw))))
    np.testing.assert_allclose(np.angle(np.exp(1j * (df["yaw_rad"].to_numpy()[fill] - y_want))), 0.0, atol=1e-12)
    # The symptom: grid points 0.02 s from a sample in the slow stretch were NaN.
    d = dist_to_samples(g, t)
    assert np.isfinite(r[inside & (d <= 0.02)]).all()
    # The true dropout (5.25 s in a steady 4 Hz stream) is NaN, except within half a grid step of its edge samples
    # (there, the interpolation of the samples as everywhere: within 0.05 s of the edge sample's value).
    near_a, near_b = in_hole & (g - t_a <= TOL), in_hole & (t_b - g <= TOL)
    assert np.isnan(r[in_hole & ~near_a & ~near_b]).all() and (in_hole & ~near_a & ~near_b).sum() >= 50
    assert near_a.sum() + near_b.sum() >= 1
    np.testing.assert_allclose(r[near_a | near_b], np.interp(g[near_a | near_b], t, roll), atol=1e-12)
    # ... and it is the only gap recorded, for both channels, as the samples either side of it.
    assert meta["gaps"] == {"roll_rad": [[t_a, t_b]], "yaw_rad": [[t_a, t_b]]}
    assert np.isnan(r[~inside]).all()


def test_a_19s_hole_in_a_1hz_stream_is_nan():
    t = np.concatenate([np.arange(0.0, 60.0, 1.0), np.arange(79.0, 140.0, 1.0)]) + 0.5  # 59.5 -> 79.5: 20 s
    rpm = 6000 + 10 * t
    v, gaps = resample(Series(t, rpm, "GENERATOR_STATUS.generator_speed"), np.arange(0, 1401) / 10)
    g = np.arange(0, 1401) / 10
    assert gaps == [[59.5, 79.5]]
    assert np.isnan(v[(g > 59.5 + TOL + 1e-9) & (g < 79.5 - TOL - 1e-9)]).all()
    ok = ((g >= 0.5) & (g <= 59.5 + TOL)) | ((g >= 79.5 - TOL) & (g <= 139.5))
    assert np.isfinite(v[ok]).all()


@pytest.mark.parametrize("lost, is_gap", [(1, False), (2, False), (3, True)])
def test_lost_samples_in_a_steady_stream(lost, is_gap):
    """k = 3 local intervals: one or two lost samples are bridged; three lost (4 intervals) are a hole."""
    t = np.delete(np.arange(0.0, 20.0, 0.25), np.arange(40, 40 + lost)) + 0.011
    v, gaps = resample(Series(t, 2.0 * t, "x"), np.arange(0, 200) / 10)
    g = np.arange(0, 200) / 10
    inside = (g >= t[0]) & (g <= t[-1])
    if is_gap:
        assert len(gaps) == 1 and gaps[0][1] - gaps[0][0] == pytest.approx(0.25 * (lost + 1))
        t_a, t_b = gaps[0]
        hole = (g > t_a + TOL) & (g < t_b - TOL)
        assert hole.sum() >= 6 and np.isnan(v[hole]).all() and np.isfinite(v[inside & ~hole]).all()
    else:
        assert gaps == [] and np.isfinite(v[inside]).all()
        np.testing.assert_allclose(v[inside], 2.0 * g[inside], atol=1e-12)


def test_a_run_of_holes_does_not_vouch_for_itself():
    """Two 5 s holes around one lone sample in a 4 Hz stream: each hole's neighbours include the other, but the
    median of the local intervals is the stream's 0.25 s. The lone sample keeps the grid point next to it."""
    t = np.concatenate([np.arange(0, 10, 0.25), [15.02], np.arange(20.02, 30, 0.25)])
    v, gaps = resample(Series(t, np.sin(t), "x"), np.arange(0, 300) / 10)
    g = np.arange(0, 300) / 10
    assert gaps == [[9.75, 15.02], [15.02, 20.02]]
    assert v[150] == pytest.approx(np.interp(15.0, t, np.sin(t)), abs=1e-12)  # 0.02 s from the lone sample
    assert np.isnan(v[(g > 9.75 + TOL) & (g < 20.02 - TOL) & (np.abs(g - 15.02) > TOL)]).all()


# ---------------------------------------------------------------------------------- energy-conserving resampling
def trapezoid_between(t, v, a, b):
    """The trapezoid integral of the samples over [a, b], the signal's values at a and b interpolated."""
    m = (t > a) & (t < b)
    x = np.concatenate([[a], t[m], [b]])
    return np.trapezoid(np.interp(x, t, v), x)


def power_50hz(duration_s=600.0):
    """A 50 Hz battery power log: hover power, a 7 Hz oscillation, a 10 Hz ripple (a load synchronous with a
    10 Hz loop: point samples on a 10 Hz grid see it always at one phase) and 40 ms pulses every 0.5 s (a servo, a
    heater) that fall between the grid points, plus load steps."""
    t = np.arange(0, int(duration_s * 50) + 1) / 50.0
    p = (900.0 + 120.0 * np.sin(2 * np.pi * 7.0 * t + 0.3) + 60.0 * np.sin(2 * np.pi * 10.0 * t + 0.9)
         + 400.0 * (np.floor(t / 37.3) % 2))
    pulse = (np.round(t * 50).astype(int) % 25 == 2) | (np.round(t * 50).astype(int) % 25 == 3)  # 40 ms at +0.04 s
    return t, p + 800.0 * pulse


def test_power_faster_than_the_grid_conserves_energy():
    t, p = power_50hz()
    df, meta = frame({"batt_power_w": (t, p), "x_m": (t, np.zeros_like(t))})
    g = df["time_s"].to_numpy()
    assert g[0] == 0.0 and g[-1] == pytest.approx(600.0)
    pg = df["batt_power_w"].to_numpy()
    assert np.isfinite(pg).all()
    e_src = np.trapezoid(p, t)
    assert pg.sum() * STEP == pytest.approx(e_src, rel=1e-3)    # the requirement: within 0.1 %
    # ... and exact to rounding over the cells the log covers whole (the two end cells are half outside the log:
    # their mean is over the half that is logged, so counting them whole adds at most half a step of power each).
    e_inner = trapezoid_between(t, p, g[1] - STEP / 2, g[-2] + STEP / 2)
    assert pg[1:-1].sum() * STEP == pytest.approx(e_inner, rel=1e-9)
    # Each grid value is the mean of the logged signal over its cell.
    np.testing.assert_allclose(pg, cell_means(t, p, g, STEP), rtol=1e-9, atol=1e-6)
    # The test can fail: point interpolation of the same log misses the energy by more than 0.1 % (here ~6 %).
    point = np.interp(g, t, p)
    assert abs(point.sum() * STEP / e_src - 1) > 1e-2
    # State-like channels keep point interpolation.
    assert np.isfinite(df["x_m"]).all()


@pytest.mark.parametrize("column", ["batt_current_a", "gen_current_a", "gen_power_w", "load_power_w",
                                    "fuel_flow_l_h"])
def test_every_interval_mean_column(column):
    t, p = power_50hz(120.0)
    df, _ = frame({column: (t, p / 50.0)})
    v, g = df[column].to_numpy(), df["time_s"].to_numpy()
    assert v.sum() * STEP == pytest.approx(np.trapezoid(p / 50.0, t), rel=1e-3)
    e_inner = trapezoid_between(t, p / 50.0, g[1] - STEP / 2, g[-2] + STEP / 2)
    assert v[1:-1].sum() * STEP == pytest.approx(e_inner, rel=1e-9)


def test_state_channels_are_point_interpolated():
    t, p = power_50hz(60.0)
    series = {c: (t, p) for c in ("batt_voltage_v", "batt_soc", "gen_rpm", "fuel_l", "z_m")}
    df, _ = frame(series)
    g = df["time_s"].to_numpy()
    for c in series:
        np.testing.assert_allclose(df[c].to_numpy(), np.interp(g, t, p), atol=1e-9, err_msg=c)
    assert set(dataset.INTERVAL_MEAN_COLUMNS) == {"batt_current_a", "batt_power_w", "gen_current_a", "gen_power_w",
                                                 "load_power_w", "fuel_flow_l_h"}


def test_fuel_flow_and_fuel_used_agree():
    """A 50 Hz fuel flow (l/h, with 10 Hz content) and the engine's consumed-fuel counter, which is its integral:
    the fuel used at the end of the dataset equals ∫flow dt over the grid within 0.1 %."""
    t, p = power_50hz()
    flow = p / 1000.0                                                      # ~1 l/h
    consumed = 0.2 + np.concatenate([[0.0], np.cumsum(np.diff(t) * 0.5 * (flow[1:] + flow[:-1]))]) / 3600.0
    df, meta = frame({"fuel_flow_l_h": (t, flow), "fuel_consumed_l_total": (t, consumed, "hold")})
    fg, used = df["fuel_flow_l_h"].to_numpy(), df["fuel_used_l"].to_numpy()
    burnt = consumed[-1] - consumed[0]
    assert used[0] == 0.0 and used[-1] == pytest.approx(burnt, rel=1e-9)
    assert fg.sum() * STEP / 3600.0 == pytest.approx(used[-1], rel=1e-3)
    assert abs(np.interp(df["time_s"], t, flow).sum() * STEP / 3600.0 / burnt - 1) > 1e-2  # what a point sample gives


def test_slow_source_conserves_energy_and_follows_the_samples():
    """A 1 Hz power log (e.g. a generator status) on the 10 Hz grid: the integral is the trapezoid over the samples,
    and the values are the linear interpolation except in the cells that hold a sample (the kink is averaged)."""
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 301.0)
    p = 1500.0 + rng.normal(0, 200.0, t.size)
    v, gaps = resample(Series(t, p, "GENERATOR_STATUS.power_generated"), np.arange(0, 3001) / 10, rule="mean")
    g = np.arange(0, 3001) / 10
    assert gaps == [] and np.isfinite(v).all()
    assert v.sum() * STEP == pytest.approx(np.trapezoid(p, t), rel=1e-3)
    assert v[1:-1].sum() * STEP == pytest.approx(trapezoid_between(t, p, 0.05, 299.95), rel=1e-9)
    np.testing.assert_allclose(v, cell_means(t, p, g, STEP), rtol=1e-9, atol=1e-6)
    off_kink = dist_to_samples(g, t) > STEP / 2 + 1e-9
    np.testing.assert_allclose(v[off_kink], np.interp(g[off_kink], t, p), atol=1e-9)


def test_an_interval_mean_does_not_spread_across_a_gap():
    """1000 W, then 5 s without a sample, then 200 W: the cells at the hole's edges average only the side that has
    data; inside the hole NaN; the energy of the logged stretches is kept."""
    t = np.concatenate([np.arange(0, 10000) * 0.02, 205.0 + np.arange(0, 10000) * 0.02]) + 0.013
    p = np.where(t < 202.0, 1000.0, 200.0)
    v, gaps = resample(Series(t, p, "BAT.Volt*Curr"), np.arange(0, 4051) / 10, rule="mean")
    g = np.arange(0, 4051) / 10
    assert gaps == [[pytest.approx(199.993), pytest.approx(205.013)]]
    before, after = (g >= t[0]) & (g <= 199.993 + TOL), (g >= 205.013 - TOL) & (g <= t[-1])
    np.testing.assert_allclose(v[before], 1000.0, rtol=1e-9)  # (differences of a running integral: rounding)
    np.testing.assert_allclose(v[after], 200.0, rtol=1e-9)
    assert np.isnan(v[~before & ~after]).all()
    # Energy of the logged stretches (the trapezoid of each side; the hole counts nothing): within 0.1 % (the cells
    # at the four ends of data are counted whole, at most half a grid step of power each).
    e_src = np.trapezoid(p[:10000], t[:10000]) + np.trapezoid(p[10000:], t[10000:])
    assert np.nansum(v) * STEP == pytest.approx(e_src, rel=1e-3)
