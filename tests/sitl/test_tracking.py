"""sitl.model.tracking: the translational half of the plant flown by a controller matches sitl.plant.Plant."""

from __future__ import annotations

import math

import numpy as np

from sitl.model import params
from sitl.model.params import WindParams
from sitl.model.tracking import follow_reference
from sitl.plant import Command, Plant

DT = 0.1


def _target(t):
    """Take off to 10 m, then 12 m/s north from 10 s, a turn to east at 25 s, stop at 40 s (hard steps: the attitude
    lag, the tilt limit and the drag all matter)."""
    if t < 10.0:
        return np.array([0.0, 0.0, -10.0]), np.zeros(3)
    if t < 25.0:
        return np.array([12.0 * (t - 10.0), 0.0, -10.0]), np.array([12.0, 0.0, 0.0])
    if t < 40.0:
        return np.array([180.0, 12.0 * (t - 25.0), -10.0]), np.array([0.0, 12.0, 0.0])
    return np.array([180.0, 180.0, -10.0]), np.zeros(3)


def _law(t, pos, vel):
    pos_ref, vel_ref = _target(t)
    acc = 0.8 * (pos_ref - pos) + 1.8 * (vel_ref - vel)
    yaw = math.atan2(vel_ref[1], vel_ref[0]) if np.hypot(vel_ref[0], vel_ref[1]) > 1.0 else 0.0
    return acc, yaw


def test_follow_reference_flies_as_the_plant():
    # the same law on the plant (10 ms steps, its mass falling with the fuel) and on the model (the take-off mass
    # held) over 55 s of steps of 12 m/s, turns and stops in a 4 m/s steady wind. At the plant's 10 ms the two are
    # the same equations: velocity within 0.002 m/s (measured 0.0003; the 0.02 % mass change is the difference).
    # At the default 25 ms substeps within 0.05 m/s RMS and 0.3 m/s at worst (measured 0.04 and 0.15)
    p = params.default()
    wind = (2.0, -3.0, 0.0)
    plant = Plant(p, seed=0, wind=WindParams(wind, 0.0), soc0=0.8)
    n = 550
    v_plant, a_plant, yaw_plant = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    st = plant.state
    for k in range(n):
        acc, yaw = _law(k * DT, st.pos_ned_m, st.vel_ned_m_s)
        st = plant.step(Command(acc, yaw, None, "run", None, False), DT)
        v_plant[k], a_plant[k], yaw_plant[k] = st.vel_ned_m_s, st.accel_ned_m_s2, st.yaw_rad
    ap = p.airframe
    m0 = ap.dry_mass_kg + ap.payload_kg + p.fuel.tank_l * p.fuel.density_kg_l
    exact, _, _ = follow_reference(_law, n, DT, ap, m0, wind, substep_s=Plant.internal_dt_s)
    assert float(np.max(np.linalg.norm(exact - v_plant, axis=1))) < 0.002
    vel, acc, yaw = follow_reference(_law, n, DT, ap, m0, wind)
    err = np.linalg.norm(vel - v_plant, axis=1)
    assert float(np.sqrt(np.mean(err ** 2))) < 0.05 and float(err.max()) < 0.3, (np.sqrt(np.mean(err ** 2)), err.max())
    assert np.max(np.abs(np.angle(np.exp(1j * (yaw - yaw_plant))))) < 0.02          # rad
    # both accelerations are the period's last substep's (measured 0.04 m/s² RMS; the attitude lag left out gives
    # 0.9, the drag's b_y taken for b_x 0.13 and 0.13 m/s in velocity)
    assert float(np.sqrt(np.mean(np.sum((acc - a_plant) ** 2, axis=1)))) < 0.1
    assert np.max(np.abs(vel[-1])) < 0.1                                             # stopped at the end


class _Sink:
    """A power sink for follow_reference: records each substep's load, holds the mass."""

    def __init__(self, mass_kg: float):
        self.mass_kg = mass_kg
        self.loads: list[float] = []

    def send(self, w: float) -> float:
        self.loads.append(w)
        return self.mass_kg


def test_follow_reference_in_the_plants_own_gusts_draws_the_plants_load():
    # in M2's moderate turbulence, with the plant's generator seeded as the plant seeds it and stepped once per
    # period, the model meets the plant's gusts and draws its load: per-period load within 3 W RMS of the plant's
    # (measured 1.0 W on a ~1.5 kW load: the sink holds the take-off mass where the plant's falls with its fuel), the
    # energy within 0.05 %. Another seed's gusts are off by hundreds of watts (measured 643 W RMS), so the match is
    # the draws', not the mean wind's
    from sitl.model.wind import DrydenWind
    p = params.default()
    wp = WindParams((2.0, -3.0, 0.0), WindParams.moderate((1.0, 0.0, 0.0)).w20_kt)
    plant = Plant(p, seed=3, wind=wp, soc0=0.8)
    n = 550
    load_plant = np.zeros(n)
    st = plant.state
    for k in range(n):
        acc, yaw = _law(k * DT, st.pos_ned_m, st.vel_ned_m_s)
        st = plant.step(Command(acc, yaw, None, "run", None, False), DT)
        load_plant[k] = st.load_power_w
    ap = p.airframe
    m0 = ap.dry_mass_kg + ap.payload_kg + p.fuel.tank_l * p.fuel.density_kg_l
    rms = {}
    for seed in (3, 4):
        sink = _Sink(m0)
        follow_reference(_law, n, DT, ap, m0, substep_s=Plant.internal_dt_s,
                         wind=DrydenWind(wp, np.random.default_rng(seed)), power=sink)
        per = np.asarray(sink.loads).reshape(n, -1).mean(axis=1)        # the plant's load: the period's mean
        rms[seed] = float(np.sqrt(np.mean((per - load_plant) ** 2)))
        if seed == 3:
            energy = float(per.sum())
    assert rms[3] < 3.0 and rms[4] > 100.0, rms
    assert abs(energy / load_plant.sum() - 1.0) < 5e-4
