"""Encounter scenarios as plain data, shared by the camera source and the simulated autopilot.

Conventions (both sides must agree, and a real PX4/ArduPilot SITL run uses the same ones):
- positions are local NED metres relative to the host's home (where it armed);
- scenario time `t_s` = 0 is the moment the host's mission starts (the first HEARTBEAT that
  shows the vehicle armed in its mission mode: PX4 AUTO.MISSION, ArduPilot AUTO);
- intruders fly piecewise-linear paths through (t_s, p_ned_m) knots and hold the last knot;
  they never avoid.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from sitl.scene import Box, Cylinder, Ground, Primitive, Sphere


@dataclass(frozen=True)
class IntruderPath:
    """A scripted intruder: model name (see sitl.drones) and time-stamped NED knots."""

    model: str
    t_s: tuple[float, ...]
    p_ned_m: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        if len(self.t_s) != len(self.p_ned_m) or len(self.t_s) < 1:
            raise ValueError("IntruderPath needs as many times as knots, at least one")
        if any(b <= a for a, b in zip(self.t_s, self.t_s[1:], strict=False)):
            raise ValueError("IntruderPath times must increase")

    def position(self, t_s: float) -> np.ndarray:
        t = np.asarray(self.t_s)
        p = np.asarray(self.p_ned_m, dtype=np.float64)
        return np.array([np.interp(t_s, t, p[:, k]) for k in range(3)])

    def velocity(self, t_s: float) -> np.ndarray:
        t = np.asarray(self.t_s)
        if len(t) < 2 or t_s < t[0] or t_s >= t[-1]:
            return np.zeros(3)
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        p = np.asarray(self.p_ned_m, dtype=np.float64)
        return (p[i + 1] - p[i]) / (t[i + 1] - t[i])


@dataclass(frozen=True)
class Scenario:
    """One encounter: the scene, the host's mission and the intruders."""

    name: str
    scene: tuple[Primitive, ...]
    takeoff_alt_m: float
    mission_ned_m: tuple[tuple[float, float, float], ...]
    cruise_speed_m_s: float
    intruders: tuple[IntruderPath, ...]
    duration_s: float
    camera: str = "zed-vga"
    safety_radius_m: float = 2.0
    notes: str = field(default="", compare=False)

    def intruder_positions(self, t_s: float) -> np.ndarray:
        """(K, 3) NED positions of all intruders at scenario time t_s."""
        if not self.intruders:
            return np.zeros((0, 3))
        return np.stack([i.position(t_s) for i in self.intruders])

    def with_intruders(self, intruders: tuple[IntruderPath, ...]) -> Scenario:
        return replace(self, intruders=intruders)


def default_scene(rng: np.random.Generator | None = None) -> tuple[Primitive, ...]:
    """Ground with a few buildings, poles and trees off the flight line (N axis, E = 0)."""
    rng = rng or np.random.default_rng(0)
    prims: list[Primitive] = [Ground(0.0)]
    for _ in range(8):
        n = float(rng.uniform(5, 80))
        e = float(rng.choice([-1, 1]) * rng.uniform(12, 40))
        w, d, h = (float(x) for x in rng.uniform([4, 4, 4], [12, 12, 18]))
        prims.append(Box((n, e, -h / 2), (w, d, h), float(rng.uniform(0, np.pi))))
    for _ in range(10):
        n = float(rng.uniform(0, 80))
        e = float(rng.choice([-1, 1]) * rng.uniform(8, 30))
        h = float(rng.uniform(3, 8))
        prims.append(Cylinder((n, e, 0.0), (0.0, 0.0, -1.0), 0.25, h))
        prims.append(Sphere((n, e, -h), float(rng.uniform(1.2, 2.5))))
    return tuple(prims)


def head_on(seed: int = 1) -> Scenario:
    """Host flies 60 m north at 2 m/s and 6 m altitude; one quadrotor comes at it head-on at
    2 m/s along the same line, so without avoidance they collide."""
    rng = np.random.default_rng(seed)
    alt = 6.0
    start_n = float(rng.uniform(38.0, 42.0))
    speed = 2.0
    t_end = 40.0
    intruder = IntruderPath(
        model="quad",
        t_s=(0.0, t_end),
        p_ned_m=((start_n, 0.0, -alt), (start_n - speed * t_end, 0.0, -alt)),
    )
    return Scenario(
        name="head-on",
        scene=default_scene(rng),
        takeoff_alt_m=alt,
        mission_ned_m=((60.0, 0.0, -alt),),
        cruise_speed_m_s=2.0,
        intruders=(intruder,),
        duration_s=32.0,
    )


SCENARIOS = {"head-on": head_on}


def get_scenario(name: str, seed: int = 1) -> Scenario:
    try:
        return SCENARIOS[name](seed)
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


__all__ = ["IntruderPath", "Scenario", "get_scenario", "head_on", "default_scene", "Box"]
