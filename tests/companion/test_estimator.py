"""companion.estimator.OnlineEstimator on a seeded in-process flight (sitl.plant + sitl.autopilot on M1, 90 s).

Measured (seed 1 noise, 90 s of M1 at 10 Hz, battery setpoint a ±300 W sine): with white noise of 0.5 m on the
position, 0.1 m/s on the velocity and 0.01 rad on the attitude, the filtered velocity error is about 0.045 m/s RMS
against the raw 0.10 m/s (asserted: below 0.6 × raw), the position 0.06 m against 0.49 m (below 0.3 × raw). Fuel with
the EFI measurement: within 2 g of the plant's truth (0.7 g); without it (the model's fuel row alone): 5.2 g of the
19.2 g burnt (27 %, asserted < 35 %). Battery energy: the integral of the reported power, exact to float rounding.
A step takes ~0.1 ms (median).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.estimator import CHI2_999, OnlineEstimator, force_from_attitude
from sitl.autopilot import Autopilot
from sitl.model import missions as ms
from sitl.model.params import default
from sitl.plant import Command, Plant

DT = 0.1
T_S = 90.0
SKIP = 50          # the first 5 s (the start transient) are not scored
NOISE = dict(pos=0.5, vel=0.1, att=0.01)


@pytest.fixture(scope="module")
def flight():
    """Truth of a seeded M1 flight: per step position, velocity, attitude, mass, down accel, battery power, fuel."""
    p, m = default(), ms.get_mission("M1", 0)
    plant = Plant(p, seed=m.seed, wind=m.wind, soc0=0.8)
    ap = Autopilot()
    speed = 1.2 * max(w.speed_m_s for w in m.waypoints) + 1.0
    yaw, st, rows = 0.0, plant.state, []
    for k in range(int(round(T_S / DT))):
        t = k * DT
        pr, vr = ms.reference(m, t)
        acc = ap.position_control(st, pr, vel_ff_m_s=vr, dt_s=DT, speed_xy_m_s=speed)
        if math.hypot(vr[0], vr[1]) > 1.0:
            yaw = math.atan2(vr[1], vr[0])
        st = plant.step(Command(acc, yaw, 300.0 * math.sin(2 * math.pi * t / 40.0)), DT)
        rows.append(dict(pos=st.pos_ned_m[:2].copy(), vel=st.vel_ned_m_s[:2].copy(), ad=float(st.accel_ned_m_s2[2]),
                         att=np.array([st.roll_rad, st.pitch_rad, st.yaw_rad]), mass=st.mass_kg,
                         pb=st.batt_power_w, fuel=plant.fuel_kg))
    assert max(np.hypot(*r["vel"]) for r in rows) > 9.0        # it flew the 10 m/s straight
    return p, rows


def _run(p, rows, noise=True, fuel=True, seed=1, hook=None, **kw):
    rng = np.random.default_rng(seed)
    est = OnlineEstimator(p, DT, **kw)
    out = dict(ev=[], ep=[], rv=[], rp=[], fuel_err=[], eb_err=[], est=est)
    energy = 0.0
    for k, r in enumerate(rows):
        pos = r["pos"] + (rng.normal(0.0, NOISE["pos"], 2) if noise else 0.0)
        vel = r["vel"] + (rng.normal(0.0, NOISE["vel"], 2) if noise else 0.0)
        att = r["att"] + (rng.normal(0.0, NOISE["att"], 3) if noise else 0.0)
        force = force_from_attitude(r["mass"], *att, r["ad"])
        if hook is not None:
            pos, vel = hook(k, pos, vel)
        e = est.step(pos, vel, force, r["pb"], r["fuel"] if (fuel or k == 0) else None)
        if k:
            energy -= r["pb"] * DT                # P_b is the plant's mean over the step
        out["ev"].append(e.vel_m_s - r["vel"])
        out["ep"].append(e.pos_m - r["pos"])
        out["rv"].append((np.full(2, math.nan) if vel is None else vel) - r["vel"])
        out["rp"].append(pos - r["pos"])
        out["fuel_err"].append(e.fuel_kg - r["fuel"])
        out["eb_err"].append(e.batt_energy_j - energy)
    for key in ("ev", "ep", "rv", "rp", "fuel_err", "eb_err"):
        out[key] = np.asarray(out[key])
    out["energy"] = energy
    return out


def _rms(a) -> float:
    a = np.asarray(a)[SKIP:]
    return float(np.sqrt(np.nanmean(a ** 2)))


def test_filtered_velocity_beats_the_measurement_noise(flight):
    p, rows = flight
    o = _run(p, rows)
    v, v_raw, x, x_raw = _rms(o["ev"]), _rms(o["rv"]), _rms(o["ep"]), _rms(o["rp"])
    print(f"\nvelocity error RMS filtered {v:.4f} raw {v_raw:.4f} m/s (ratio {v / v_raw:.2f}); position filtered "
          f"{x:.3f} raw {x_raw:.3f} m; outliers {o['est'].outliers}; step p50 {o['est'].step_ms_percentile(50):.3f}"
          f" p99 {o['est'].step_ms_percentile(99):.3f} ms")
    assert v_raw == pytest.approx(NOISE["vel"], rel=0.1)
    assert v < 0.6 * v_raw
    assert x < 0.3 * x_raw
    # the gate is at 99.9 %: on Gaussian noise it may reject a few, not many
    assert o["est"].outliers < 0.02 * len(rows)
    assert o["est"].step_ms_percentile(50) < 1.0


def test_fuel_and_battery_track_the_plant(flight):
    p, rows = flight
    burnt = rows[0]["fuel"] - rows[-1]["fuel"]
    assert burnt > 0.01
    with_efi = _run(p, rows)
    alone = _run(p, rows, fuel=False)
    print(f"\nfuel burnt {1e3 * burnt:.1f} g; max fuel error with EFI {1e3 * np.abs(with_efi['fuel_err']).max():.2f} g,"
          f" model alone {1e3 * np.abs(alone['fuel_err']).max():.2f} g; battery energy {with_efi['energy']:.0f} J, "
          f"max error {np.abs(with_efi['eb_err']).max():.3g} J")
    assert np.abs(with_efi["fuel_err"]).max() < 2e-3
    # the model's fuel row alone over the climb and the ±300 W battery sine: 5.2 g of 19.2 g (27 %)
    assert np.abs(alone["fuel_err"]).max() < 0.35 * burnt
    assert np.abs(with_efi["eb_err"]).max() < 1e-6 * abs(with_efi["energy"]) + 1e-6
    assert abs(with_efi["energy"]) > 1000.0


def test_clean_measurements_pass_through(flight):
    """Float32-clean telemetry (the SITL's): the estimate stays on it (the running R falls to what the data show)."""
    p, rows = flight
    o = _run(p, rows, noise=False)
    assert _rms(o["ev"]) < 0.01 and _rms(o["ep"]) < 0.03
    assert o["est"].outliers == 0


def test_nan_and_missing_measurements_predict_only(flight):
    p, rows = flight
    nan_at = set(range(100, 900, 37))

    def hook(k, pos, vel):
        if k in nan_at:
            return np.array([math.nan, pos[1]]), None          # a NaN in one, the other group missing
        return pos, vel

    o = _run(p, rows, hook=hook)
    est = o["est"]
    assert np.all(np.isfinite(o["ev"])) and np.all(np.isfinite(o["ep"]))
    assert est.missing == 2 * len(nan_at) and est.outliers < 0.02 * len(rows)
    assert _rms(o["ev"]) < 0.6 * _rms(o["rv"])
    # a step with nothing measured at all (and a NaN input, which is held) is predict-only
    e0 = est.x.copy()
    e = est.step(None, [math.nan, math.nan], [math.nan, 0.0], math.nan, None)
    assert est.predict_only == 1 and est.bad_inputs == 1 and e.used == () and np.all(np.isfinite(e.x))
    assert np.allclose(e.x[:2], e0[:2] + DT * e0[2:4], atol=0.05)


def test_gross_outlier_is_gated_and_counted(flight):
    p, rows = flight
    jump_at = (300, 301, 600)

    def hook(k, pos, vel):
        if k in jump_at:
            return pos + np.array([80.0, -50.0]), vel + np.array([0.0, 15.0])
        return pos, vel

    o = _run(p, rows, hook=hook)
    est = o["est"]
    assert est.outliers_by_group["pos"] >= len(jump_at) and est.outliers_by_group["vel"] >= len(jump_at)
    assert est.gate_resets == 0
    for k in jump_at:
        assert np.hypot(*o["ep"][k]) < 1.0 and np.hypot(*o["ev"][k]) < 0.5
    clean = _run(p, rows)
    assert _rms(o["ev"]) == pytest.approx(_rms(clean["ev"]), rel=0.05)


def test_a_lasting_jump_is_taken_after_max_gated(flight):
    """A position that stays 50 m away (a GNSS reset) is believed after ``max_gated`` gated updates."""
    p, rows = flight

    def hook(k, pos, vel):
        return (pos + np.array([50.0, 0.0]) if k >= 400 else pos), vel

    o = _run(p, rows, hook=hook, max_gated=5)
    assert o["est"].gate_resets >= 1
    assert np.hypot(*(o["ep"][-1] - np.array([50.0, 0.0]))) < 1.0


def test_chi2_table():
    from scipy.stats import chi2
    assert CHI2_999 == pytest.approx([chi2.ppf(0.999, k) for k in range(1, 6)], rel=1e-12)


def test_payload_release_moves_the_model_mass():
    p = default()
    est = OnlineEstimator(p, DT)
    m0 = est.model.dry_mass_kg
    est.set_dry_mass(m0 - p.airframe.payload_kg)
    assert est.model.dry_mass_kg == pytest.approx(m0 - 3.0)
    with pytest.raises(ValueError):
        OnlineEstimator(p, 0.0)


def test_a_model_that_fits_roughly_is_matched_not_gated(flight):
    # the estimator's drag three times the plant's (an airframe the model fits roughly, as ArduCopter's own is fitted
    # by the identified blend): with σ_a fixed the gate rejects half the velocities and the estimate, the model's
    # prediction, is worse than the noisy measurement (measured 469 of 900 gated, 0.54 m/s RMS against the
    # measurement's 0.10); with the innovations matched σ_a grows to ~1.4 m/s² and the estimate beats the
    # measurement again (4 gated, 0.09 m/s). Bounds with room for the seeded noise.
    p, rows = flight
    a = p.airframe
    wrong = dataclasses.replace(p, airframe=dataclasses.replace(
        a, drag_b_x_n_s_m=3 * a.drag_b_x_n_s_m, drag_b_y_n_s_m=3 * a.drag_b_y_n_s_m,
        drag_cda_x_m2=3 * a.drag_cda_x_m2, drag_cda_y_m2=3 * a.drag_cda_y_m2))
    fixed = _run(wrong, rows, match_accel_noise=False)
    matched = _run(wrong, rows)
    n = len(rows)
    assert fixed["est"].outliers_by_group["vel"] > 0.3 * n and _rms(fixed["ev"]) > 2.0 * _rms(fixed["rv"])
    assert matched["est"].outliers_by_group["vel"] < 0.02 * n and _rms(matched["ev"]) < _rms(matched["rv"])
    assert 0.6 < matched["est"].sigma_a < 3.0                 # m/s², up from the 0.3 floor
    # on the right model the matching leaves σ_a near its floor (measured 0.344 with the test's noise)
    assert _run(p, rows)["est"].sigma_a < 0.45
