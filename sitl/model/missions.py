"""Benchmark missions M1..M5 of CONTROL_AND_MODEL §6 as data (and ``ID``, an identification flight), and their
position/velocity reference.

A mission starts landed at the origin (NED, down = 0). Leg k runs from waypoint k−1 (the origin for k = 0) to
waypoint k in a straight line at ``waypoints[k].speed_m_s``, then holds there ``hold_s``. Turns and loops are
polygons with 10° arcs (the chord error at R = 30 m is 0.11 m). After the last waypoint the reference holds it until
``duration_s``. Shapes follow LIMITS "Loads and numbers chosen" where CAM §6 leaves them open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.model.params import WindParams


@dataclass(frozen=True)
class Waypoint:
    north_m: float
    east_m: float
    down_m: float
    speed_m_s: float        # speed along the leg that ends here
    hold_s: float = 0.0     # hover here before the next leg


@dataclass(frozen=True)
class Mission:
    name: str
    duration_s: float
    waypoints: tuple[Waypoint, ...]
    altitude_m: float
    wind: WindParams
    payload_drop: tuple[int, float] | None   # (waypoint index, kg): release at the middle of that waypoint's hold
    cruise_speed_m_s: float
    seed: int = 0


CLIMB_SPEED_M_S = 1.5        # take-off climb to the mission altitude (estimate)
ARC_STEP_RAD = math.radians(10.0)


def _arc(center, radius, a0, a1, down, speed):
    """Waypoints on a circular arc from angle a0 to a1 (rad, from north towards east), excluding the start."""
    n = max(1, int(math.ceil(abs(a1 - a0) / ARC_STEP_RAD)))
    return [Waypoint(center[0] + radius * math.cos(a0 + (a1 - a0) * k / n),
                     center[1] + radius * math.sin(a0 + (a1 - a0) * k / n), down, speed) for k in range(1, n + 1)]


def _m1_waypoints(alt: float, laps: int = 7) -> list[Waypoint]:
    """Racetrack laps (7 × 200 m straights at 10 m/s, R 30 m turns at 7 m/s) then 3 loops of R 30 m at 6 m/s
    (LIMITS: M1), starting and ending above the origin."""
    d = -alt
    r = 30.0
    wps = [Waypoint(0.0, 0.0, d, CLIMB_SPEED_M_S, 5.0)]
    for _ in range(laps):
        wps.append(Waypoint(200.0, 0.0, d, 10.0))
        wps += _arc((200.0, r), r, -math.pi / 2.0, math.pi / 2.0, d, 7.0)           # (200,0) → (200,60) round the north
        wps.append(Waypoint(0.0, 2.0 * r, d, 10.0))
        wps += _arc((0.0, r), r, math.pi / 2.0, 1.5 * math.pi, d, 7.0)                       # (0,60) → (0,0) round the south
    for _ in range(3):                                                       # loops centred at (0, −30)
        wps += _arc((0.0, -r), r, math.pi / 2.0, math.pi / 2.0 + 2.0 * math.pi, d, 6.0)
    wps.append(Waypoint(0.0, 0.0, d, 6.0, 0.0))
    return wps


def _lawnmower(alt: float, leg_m: float, spacing_m: float, n_legs: int, speed: float, hover_every: int,
               hover_s: float, n_hovers: int) -> list[Waypoint]:
    d = -alt
    wps = [Waypoint(0.0, 0.0, d, CLIMB_SPEED_M_S, 5.0)]
    hovers = 0
    for k in range(n_legs):
        e = k * spacing_m
        n_end = leg_m if k % 2 == 0 else 0.0
        if k > 0:
            wps.append(Waypoint(wps[-1].north_m, e, d, speed))
        hold = 0.0
        if hovers < n_hovers and (k + 1) % hover_every == 0:
            hold, hovers = hover_s, hovers + 1
        wps.append(Waypoint(n_end, e, d, speed, hold))
    wps.append(Waypoint(0.0, 0.0, d, speed))
    return wps


def _m4_waypoints(alt: float) -> list[Waypoint]:
    d = -alt
    return [Waypoint(0.0, 0.0, d, CLIMB_SPEED_M_S, 5.0), Waypoint(2000.0, 0.0, d, 10.0, 60.0),
            Waypoint(0.0, 0.0, d, 10.0, 0.0)]


def _m5_waypoints() -> list[Waypoint]:
    """Climb 0 → 100 m at 3 m/s, then 3 bursts of climbing S-turns (R 25 m at 13 m/s ≈ 6.8 m/s², i.e. the 35°
    tilt limit; LIMITS used R 20 m at 15 m/s, which no 35° hexa can follow) with hovers between."""
    wps = [Waypoint(0.0, 0.0, -100.0, 3.0, 5.0)]
    r = 25.0
    for burst in range(3):
        d0 = -100.0 - 10.0 * burst
        n0 = wps[-1].north_m
        wps.append(Waypoint(n0 + 60.0, 0.0, d0, 13.0))
        pts = []
        centre_n = n0 + 60.0
        for s in range(4):                                                   # S-turns: alternate half circles
            sign = 1.0 if s % 2 == 0 else -1.0
            c = (centre_n + r, 0.0)
            arc = _arc(c, r, math.pi, 0.0 if sign > 0 else 2.0 * math.pi, d0 - 2.5 * (s + 1), 13.0)
            pts += arc
            centre_n += 2.0 * r
        wps += pts
        wps.append(Waypoint(pts[-1].north_m, 0.0, pts[-1].down_m, 5.0, 20.0))
    wps.append(Waypoint(0.0, 0.0, -100.0, 10.0, 0.0))
    return wps


def _id_waypoints(alt: float, seed: int, n_legs: int = 24) -> list[Waypoint]:
    """An identification flight (not a benchmark): slow legs (1-3.5 m/s, near hover power, where the fuel map's
    secant is taken) between seeded random points within ±40 m of home, so both horizontal axes see a spread of
    speeds and accelerations; as the own-vehicle identification test flies (tests/logtools/test_identify_hybrid.py).
    Fly it with a fixed heading (``companion run --yaw 0``) and the battery stepped (``--policy excitation``)."""
    rng = np.random.default_rng(10_000 + seed)
    d = -alt
    wps = [Waypoint(0.0, 0.0, d, CLIMB_SPEED_M_S, 5.0)]
    wps += [Waypoint(float(rng.uniform(-40.0, 40.0)), float(rng.uniform(-40.0, 40.0)), d, float(rng.uniform(1.0, 3.5)))
            for _ in range(n_legs)]
    return wps + [Waypoint(0.0, 0.0, d, 2.0)]


def _wind_direction(seed: int) -> float:
    return float(np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi))


def get_mission(name: str, seed: int = 0) -> Mission:
    """Mission ``M1``..``M5`` (CONTROL_AND_MODEL §6), deterministic for a seed (the seed sets the mean-wind
    direction of M2 and is stored for the Dryden generator); ``ID``, an identification flight (its points from the
    seed: :func:`_id_waypoints`)."""
    name = name.upper()
    if name == "M1":
        wps = _m1_waypoints(10.0)
        return _finish(Mission("M1", 600.0, tuple(wps), 10.0, WindParams.calm(), None, 10.0, seed))
    if name == "M2":
        a = _wind_direction(seed)
        m1 = get_mission("M1", seed)
        wind = WindParams.moderate((6.0 * math.cos(a), 6.0 * math.sin(a), 0.0))
        return Mission("M2", m1.duration_s, m1.waypoints, 10.0, wind, None, 10.0, seed)
    if name == "M3":
        # 90 min lawn-mower at 8 m/s with 3 × 5 min hovers, light turbulence (CAM §6): legs of 600 m, 40 m apart
        wps = _lawnmower(10.0, 600.0, 40.0, 52, 8.0, 13, 300.0, 3)
        return _finish(Mission("M3", 5400.0, tuple(wps), 10.0, WindParams.light(), None, 8.0, seed))
    if name == "M4":
        return _finish(Mission("M4", 500.0, tuple(_m4_waypoints(10.0)), 10.0, WindParams.calm(), (1, 3.0), 10.0,
                               seed))
    if name == "M5":
        return _finish(Mission("M5", 0.0, tuple(_m5_waypoints()), 100.0, WindParams.calm(), None, 13.0, seed))
    if name == "ID":
        return _finish(Mission("ID", 0.0, tuple(_id_waypoints(10.0, seed)), 10.0, WindParams.calm(), None, 2.25,
                               seed))
    raise ValueError(f"unknown mission '{name}' (known: M1, M2, M3, M4, M5, ID)")


def _finish(m: Mission) -> Mission:
    """Duration at least the path time plus 10 s of final hover."""
    t_end = _timeline(m.waypoints)[1][-1]
    if m.duration_s < t_end + 10.0:
        m = Mission(m.name, float(math.ceil(t_end + 10.0)), m.waypoints, m.altitude_m, m.wind, m.payload_drop,
                    m.cruise_speed_m_s, m.seed)
    return m


_TIMELINES: dict[int, tuple] = {}


def _timeline(waypoints: tuple[Waypoint, ...]):
    """Per leg: start point, arrival time, departure time (after the hold), unit velocity; cached per waypoint
    tuple by identity (hashing a 100-waypoint tuple on every call cost more than the lookup it saved)."""
    hit = _TIMELINES.get(id(waypoints))
    if hit is not None and hit[0] is waypoints:
        return hit[1]
    if len(_TIMELINES) > 256:
        _TIMELINES.clear()
    out = _compute_timeline(waypoints)
    _TIMELINES[id(waypoints)] = (waypoints, out)         # the tuple is kept alive, so its id is not reused
    return out


def _compute_timeline(waypoints: tuple[Waypoint, ...]):
    starts, arrive, depart, vels = [], [], [], []
    p = np.zeros(3)
    t = 0.0
    for w in waypoints:
        q = np.array([w.north_m, w.east_m, w.down_m])
        dist = float(np.linalg.norm(q - p))
        dur = dist / w.speed_m_s if dist > 0 else 0.0
        starts.append(p)
        vels.append((q - p) / dur if dur > 0 else np.zeros(3))
        arrive.append(t + dur)
        t = t + dur + w.hold_s
        depart.append(t)
        p = q
    leg_start_t = np.concatenate([[0.0], np.array(depart[:-1])])
    return (np.array(starts), np.array(arrive), np.array(depart), np.array(vels), leg_start_t)


def path_time_s(mission: Mission) -> float:
    """Time the reference takes to fly all waypoints (holds included), s."""
    return float(_timeline(mission.waypoints)[2][-1])


def reference(mission: Mission, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference position (NED, m) and velocity (NED, m/s) at time t_s along the mission path."""
    starts, arrive, depart, vels, t0 = _timeline(mission.waypoints)
    k = int(np.searchsorted(depart, t_s, side="right"))
    if k >= len(depart):
        w = mission.waypoints[-1]
        return np.array([w.north_m, w.east_m, w.down_m]), np.zeros(3)
    if t_s < t0[k]:
        t_s = t0[k]
    if t_s >= arrive[k]:                                                     # holding at waypoint k
        w = mission.waypoints[k]
        return np.array([w.north_m, w.east_m, w.down_m]), np.zeros(3)
    return starts[k] + vels[k] * (t_s - t0[k]), vels[k].copy()


def payload_release_time_s(mission: Mission) -> float | None:
    """When the payload goes (middle of the hold at the drop waypoint), s; None if the mission drops nothing."""
    if mission.payload_drop is None:
        return None
    k = mission.payload_drop[0]
    _, arrive, depart, _, _ = _timeline(mission.waypoints)
    return float(0.5 * (arrive[k] + depart[k]))


def reference_motion(mission: Mission, dt_s: float, response_s: float = 2.0):
    """The reference sampled every ``dt_s`` over the mission: its velocity (n, 3) and its acceleration smoothed by a
    moving mean over ``response_s`` (a position cascade does not follow a step of the reference velocity at once),
    m/s and m/s², NED. What a load forecast along the reference is built on (companion.evaluate, companion.planner)."""
    n = int(round(mission.duration_s / dt_s))
    vel = np.array([reference(mission, k * dt_s)[1] for k in range(n)])
    acc = np.gradient(vel, dt_s, axis=0)
    ker = np.ones(max(1, int(round(response_s / dt_s))))
    ker /= ker.size
    acc = np.column_stack([np.convolve(acc[:, j], ker, mode="same") for j in range(3)])
    return vel, acc
