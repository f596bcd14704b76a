"""Time per avoidance decision (planning, i.e. under threat) and per sector map, by track count.

Usage: .venv/bin/python bench/avoidance_decide.py [--calls N]
Prints one JSON object (medians and 90th percentiles in milliseconds) as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from avoidance.planner import Avoider
from avoidance.sectors import obstacle_sectors
from companion.types import Track, VehicleState


def encounter(n_tracks: int, rng: np.random.Generator) -> list[Track]:
    """Intruders converging on the host's path within a few seconds, so every call plans."""
    trs = []
    for k in range(n_tracks):
        p = np.array([20.0 + 5 * k, rng.uniform(-6, 6), -10.0 + rng.uniform(-1, 1)])
        v = np.array([-3.0, -p[1] / 6.0, 0.0])
        trs.append(Track(k, 0, np.r_[p, v], np.eye(6) * 0.05, confirmed=True))
    return trs


def time_calls(fn, calls: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU milliseconds per call. On a shared, loaded machine the CPU time is the
    better estimate of what one call costs an otherwise idle core."""
    wall, cpu = np.empty(calls), np.empty(calls)
    for i in range(calls):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(i)
        wall[i] = (time.perf_counter() - t0) * 1e3
        cpu[i] = (time.thread_time() - c0) * 1e3
    return wall, cpu


def decide_at(av: Avoider, t_ns: int, trs: list[Track], veh: VehicleState, v_des: np.ndarray) -> None:
    """One decision at 30 Hz spacing with the same geometry every call (all stamps moved to t_ns),
    so every call plans against the same encounter."""
    av.decide(t_ns, [replace(t, t_ns=t_ns) for t in trs], replace(veh, t_ns=t_ns), v_des)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    veh = VehicleState(0, np.array([0.0, 0, -10]), np.array([4.0, 0, 0]), np.eye(3), armed=True, landed=False)
    v_des = np.array([4.0, 0.0, 0.0])
    result: dict[str, float | int] = {"calls": args.calls}
    for n in (1, 3, 10):
        trs = encounter(n, rng)
        av = Avoider()
        assert av.decide(0, trs, veh, v_des).threat, "benchmark encounter must be a threat"
        # 30 Hz decision times, as a camera pipeline would give; the same snapshot every call.
        wall, cpu = time_calls(lambda i, av=av, trs=trs: decide_at(av, i * 33_333_333, trs, veh, v_des),
                               args.calls)
        result[f"decide_{n}_tracks_median_ms"] = round(float(np.median(wall)), 3)
        result[f"decide_{n}_tracks_p90_ms"] = round(float(np.percentile(wall, 90)), 3)
        result[f"decide_{n}_tracks_cpu_median_ms"] = round(float(np.median(cpu)), 3)
        wall, cpu = time_calls(lambda i, trs=trs: obstacle_sectors(trs, veh, 0, fov_deg_body=(-43.6, 43.6),
                                                                   min_distance_cm=30, max_distance_cm=2000),
                               args.calls)
        result[f"sectors_{n}_tracks_median_ms"] = round(float(np.median(wall)), 3)
        result[f"sectors_{n}_tracks_cpu_median_ms"] = round(float(np.median(cpu)), 3)
    result["load_avg_1min"] = round(os.getloadavg()[0], 2)
    # Worst case: three intruders too close for any lateral escape, so both search stages run and the
    # fallback picks the least bad velocity.
    close = [Track(k, 0, np.array([5.0, 1.5 * (k - 1), -10.0, -4.0, 0.0, 0.0]), np.eye(6) * 0.05, True)
             for k in range(3)]
    av = Avoider()
    assert "no admissible" in av.decide(0, close, veh, v_des).reason
    wall, cpu = time_calls(lambda i: decide_at(av, i * 33_333_333, close, veh, v_des), args.calls)
    result["decide_3_tracks_fallback_median_ms"] = round(float(np.median(wall)), 3)
    result["decide_3_tracks_fallback_cpu_median_ms"] = round(float(np.median(cpu)), 3)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
