"""Shared by the depth benchmarks (bench/render.py, bench/stereo_sgbm.py): the random host
poses with two drones ahead that they render, and their timing summary. Imported as a
sibling module (`python bench/<name>.py` puts bench/ on the path)."""

from __future__ import annotations

import numpy as np

from companion.frames import R_from_euler
from companion.types import Pose
from sitl.drones import DRONE_MODELS, DroneInstance


def random_cases(rng: np.random.Generator, n: int) -> list[tuple[Pose, list[DroneInstance]]]:
    """n host poses along the default scene's flight line, each with 2 drones 3-25 m ahead."""
    cases = []
    for _ in range(n):
        host = np.array([rng.uniform(0, 40), rng.uniform(-2, 2), -6.0 + rng.uniform(-1, 1)])
        R = R_from_euler(*rng.uniform([-0.2, -0.2, -0.3], [0.2, 0.2, 0.3]))
        drones = []
        for _ in range(2):
            ahead = R @ np.array([rng.uniform(3, 25), rng.uniform(-3, 3), rng.uniform(-1.5, 1.5)])
            drones.append(DroneInstance(str(rng.choice(DRONE_MODELS)), host + ahead,
                                        R_from_euler(*rng.uniform(-0.3, 0.3, 3))))
        cases.append((Pose(0, host, R), drones))
    return cases


def timing_stats(wall_ms: list[float], cpu_ms: list[float], digits: int = 2) -> dict:
    """Wall-clock figures, and this thread's CPU time (what one idle core would take; the
    wall figures grow when other processes share the cores)."""
    a, c = np.asarray(wall_ms), np.asarray(cpu_ms)
    return {"median_ms": round(float(np.median(a)), digits),
            "p90_ms": round(float(np.percentile(a, 90)), digits),
            "fps": round(1000.0 / float(np.median(a)), 1),
            "cpu_median_ms": round(float(np.median(c)), digits),
            "cpu_p90_ms": round(float(np.percentile(c, 90)), digits),
            "cpu_fps": round(1000.0 / float(np.median(c)), 1)}
