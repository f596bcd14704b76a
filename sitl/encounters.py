"""Randomised encounter geometries for campaigns: plain-data Scenarios, one per (geometry, seed).

The host flies a straight mission north at `host_speed` (0.2-3 m/s, see MIN_HOST_SPEED_M_S).
Each intruder is put on a collision course with the host's *nominal* path (the path it would
fly without avoidance): it passes through the point where the host will be at its conflict
time t_c, so an encounter without avoidance really is a threat. Intruders never avoid.

Geometries (bearing of the intruder's approach relative to the host's course):
- head-on: from ahead (±10°), same altitude;
- oblique: from 25-65° off the nose, either side;
- crossing: from 75-105° off the nose (abeam);
- climbing / descending: head-on or oblique with a vertical speed of 0.4-1.0 m/s;
- turning: flies a course that misses by 8-15 m, then turns onto the collision course;
- two / three: two or three of the above, conflict times 2-4 s apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl.scenario import IntruderPath, Scenario, default_scene

GEOMETRIES = ("head-on", "oblique", "crossing", "climbing", "descending", "turning", "two", "three")
_SINGLE = ("head-on", "oblique", "crossing", "climbing", "descending", "turning")
MAX_ACCEL_M_S2 = 3.0  # host acceleration assumed for the nominal path (the autopilot's limit)
_HOVER_M_S = 0.05  # host speeds below this: the host hovers at its start point
# The slowest host drawn. A mission must outlast the autopilots' 2 m waypoint acceptance radius
# (NAV_ACC_RAD / WPNAV_RADIUS): a hovering host's one waypoint, or a slower host's, is "reached" at
# once, the mission ends before it is started and the run cannot be flown. At 0.2 m/s the mission
# is >= 3.8 m (>= 19 s), and the host is all but hovering when the intruders arrive.
MIN_HOST_SPEED_M_S = 0.2
_MIN_HEIGHT_D_M = -1.0  # intruders stay at least 1 m above ground (local NED down)


@dataclass(frozen=True)
class EncounterSpec:
    """Everything that defines one randomised run."""

    geometry: str
    seed: int
    host_speed_m_s: float
    intruder_speeds_m_s: tuple[float, ...]


def host_nominal_n(t_s: float, speed_m_s: float, accel_m_s2: float = MAX_ACCEL_M_S2) -> float:
    """North position of the host on its nominal path (accelerates from rest, then cruises)."""
    if speed_m_s <= _HOVER_M_S or t_s <= 0:
        return 0.0
    t_acc = speed_m_s / accel_m_s2
    if t_s <= t_acc:
        return 0.5 * accel_m_s2 * t_s * t_s
    return 0.5 * speed_m_s * t_acc + speed_m_s * (t_s - t_acc)


def _approach_bearing_deg(kind: str, rng: np.random.Generator) -> float:
    """Direction the intruder comes FROM, relative to north (host course), degrees."""
    side = float(rng.choice([-1.0, 1.0]))
    if kind in ("head-on",):
        return float(rng.uniform(-10, 10))
    if kind == "oblique":
        return side * float(rng.uniform(25, 65))
    if kind == "crossing":
        return side * float(rng.uniform(75, 105))
    return float(rng.uniform(-45, 45))  # climbing / descending / turning: from the front half


def _intruder(kind: str, t_c: float, host_speed: float, speed: float, alt: float,
              rng: np.random.Generator, model: str) -> IntruderPath:
    p_c = np.array([host_nominal_n(t_c, host_speed), 0.0, -alt])
    bearing = np.deg2rad(_approach_bearing_deg(kind, rng))
    u_from = np.array([np.cos(bearing), np.sin(bearing), 0.0])  # unit vector towards its start
    v_z = 0.0
    if kind == "climbing":
        v_z = -float(rng.uniform(0.4, 1.0))
    elif kind == "descending":
        v_z = float(rng.uniform(0.4, 1.0))
    v = -u_from * speed + np.array([0.0, 0.0, v_z])
    t_end = t_c + 25.0
    if speed <= 0.05 and v_z == 0.0:  # a hovering intruder: an obstacle on the path
        return IntruderPath(model, (0.0,), (tuple(p_c),))
    p0 = p_c - v * t_c
    p0[2] = min(p0[2], _MIN_HEIGHT_D_M)  # start no lower than 1 m above ground
    if kind == "turning" and speed > 0.05:
        # first leg: parallel to the final course but offset 8-15 m; turn at t_turn
        t_turn = float(rng.uniform(0.35, 0.6)) * t_c
        offset = float(rng.choice([-1, 1]) * rng.uniform(8, 15))
        perp = np.array([-u_from[1], u_from[0], 0.0]) * offset
        p_turn = p_c - v * (t_c - t_turn)
        knots = [(0.0, p_turn + perp - v * t_turn), (t_turn, p_turn + perp * 0.2), (t_c, p_c)]
    else:
        knots = [(0.0, p0), (t_c, p_c)]
    knots += _after_conflict(t_c, p_c, v, t_end)
    ts = tuple(float(k[0]) for k in knots)
    ps = tuple(tuple(float(x) for x in k[1]) for k in knots)
    return IntruderPath(model, ts, ps)


def _after_conflict(t_c: float, p_c: np.ndarray, v: np.ndarray,
                    t_end: float) -> list[tuple[float, np.ndarray]]:
    """Knots past the conflict: the same velocity, levelling off at 1 m above ground instead of
    descending through it."""
    p_end = p_c + v * (t_end - t_c)
    if p_end[2] <= _MIN_HEIGHT_D_M or v[2] <= 0.0:
        return [(t_end, p_end)]
    t_floor = t_c + (_MIN_HEIGHT_D_M - p_c[2]) / v[2]
    p_floor = p_c + v * (t_floor - t_c)
    v_level = np.array([v[0], v[1], 0.0])
    return [(t_floor, p_floor), (t_end, p_floor + v_level * (t_end - t_floor))]


def make_spec(geometry: str, seed: int) -> EncounterSpec:
    if geometry not in GEOMETRIES:
        raise ValueError(f"unknown geometry {geometry!r}; known: {', '.join(GEOMETRIES)}")
    rng = np.random.default_rng([seed, GEOMETRIES.index(geometry)])
    n = {"two": 2, "three": 3}.get(geometry, 1)
    host_speed = float(rng.uniform(MIN_HOST_SPEED_M_S, 3.0))
    speeds = tuple(float(rng.uniform(0.0, 3.0)) for _ in range(n))
    return EncounterSpec(geometry, seed, host_speed, speeds)


def make_scenario(spec: EncounterSpec, *, intruder_models: tuple[str, ...] = ("quad", "hex")) -> Scenario:
    """The Scenario of one spec (deterministic in spec.seed)."""
    rng = np.random.default_rng([spec.seed, 7, GEOMETRIES.index(spec.geometry)])
    alt = float(rng.uniform(4.0, 10.0))
    n = len(spec.intruder_speeds_m_s)
    kinds = [spec.geometry] if spec.geometry in _SINGLE else list(rng.choice(_SINGLE, n))
    t_c0 = float(rng.uniform(9.0, 13.0))
    intruders, t_cs = [], []
    for k, (kind, speed) in enumerate(zip(kinds, spec.intruder_speeds_m_s, strict=True)):
        t_c = t_c0 + k * float(rng.uniform(2.0, 4.0))
        model = str(rng.choice(intruder_models))
        intruders.append(_intruder(str(kind), t_c, spec.host_speed_m_s, speed, alt, rng, model))
        t_cs.append(t_c)
    t_c_last = max(t_cs)
    # the mission goes on ~10 s past the last conflict, so a resumed mission can be timed
    length = host_nominal_n(t_c_last + 10.0, spec.host_speed_m_s)
    moving = spec.host_speed_m_s > _HOVER_M_S
    mission = ((length, 0.0, -alt),) if moving else ((0.0, 0.0, -alt),)
    # The mission flies at exactly the drawn speed: the intruders aim at the nominal path at that
    # speed, so any other cruise speed would turn a collision course into a miss.
    return Scenario(
        name=f"{spec.geometry}-{spec.seed}", scene=default_scene(rng), takeoff_alt_m=alt,
        mission_ned_m=mission, cruise_speed_m_s=spec.host_speed_m_s if moving else 0.5,
        intruders=tuple(intruders), duration_s=t_c_last + 6.0)


def conflict_leg_start_s(path: IntruderPath, host_speed_m_s: float, alt_m: float) -> float:
    """Start time of the leg that leads into the conflict: the knot before the one that lies on the
    host's nominal path (after a turn, the turn; otherwise the start). A hovering intruder: 0."""
    for j in range(1, len(path.t_s)):
        t = path.t_s[j]
        host = np.array([host_nominal_n(t, host_speed_m_s), 0.0, -alt_m])
        if np.linalg.norm(np.asarray(path.p_ned_m[j]) - host) < 1e-6:
            return float(path.t_s[j - 1])
    return float(path.t_s[0])
