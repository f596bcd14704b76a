"""Time per avoidance decision (planning, i.e. under threat) and per sector map, by track count.

Usage: .venv/bin/python bench/avoidance_decide.py [--calls N]
Prints one JSON object (medians and 90th percentiles in milliseconds) as the last line.
"""

from __future__ import annotations

import argparse
import json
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


def time_calls(fn, calls: int) -> np.ndarray:
    out = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(i)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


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
        ms = time_calls(lambda i, av=av, trs=trs: av.decide(i * 33_333_333, trs,
                                                            replace(veh, t_ns=i * 33_333_333), v_des),
                        args.calls)
        result[f"decide_{n}_tracks_median_ms"] = round(float(np.median(ms)), 3)
        result[f"decide_{n}_tracks_p90_ms"] = round(float(np.percentile(ms, 90)), 3)
        ms = time_calls(lambda i, trs=trs: obstacle_sectors(trs, veh, 0, fov_deg_body=(-43.6, 43.6),
                                                            min_distance_cm=30, max_distance_cm=2000),
                        args.calls)
        result[f"sectors_{n}_tracks_median_ms"] = round(float(np.median(ms)), 3)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
