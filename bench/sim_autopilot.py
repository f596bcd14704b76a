"""How much faster than real time the simulated autopilot runs in lockstep.

Flies the head-on scenario's mission (takeoff, one waypoint) on `SimAutopilot` with all
default telemetry packed, stepping every 10 ms of simulated time (the campaign's physics
step), with and without a 10 Hz OBSTACLE_DISTANCE stream feeding collision prevention.
Reports, per flavour and case, the median over repeats of simulated seconds per CPU second
(thread time: the machine is shared and loaded) and of CPU microseconds per step().

Usage: .venv/bin/python bench/sim_autopilot.py [--sim-s 30] [--repeats 5]
Prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as m2

from sitl.autopilot import SimAutopilot
from sitl.autopilot_mission import GeoOrigin
from sitl.scenario import get_scenario

NS = 1_000_000_000


def _cmd(gcs, ap, t, command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    ap.handle(gcs.command_long_encode(1, 1, command, 0, *p), t)


def fly(flavour: str, sim_s: float, with_obstacles: bool) -> tuple[float, float]:
    """(simulated s per CPU s, CPU us per step) for one flight."""
    sc = get_scenario("head-on", seed=1)
    ap = SimAutopilot(flavour=flavour, scenario=sc, cp_dist_m=3.0 if with_obstacles else 0.0)
    gcs = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    n, e, d = sc.mission_ned_m[0]
    lat, lon, _ = GeoOrigin().global_from_ned(np.array([n, e, d]))
    items = [(0, 0, 16, 0.0, 0.0, 0.0), (0, 0, 22, 0.0, 0.0, sc.takeoff_alt_m),
             (0, 0, 16, lat, lon, -d)]
    if flavour == "px4":
        items = items[1:]
    t = 0
    ap.handle(gcs.mission_count_encode(1, 1, len(items), 0), t)
    for seq, (_, _, cmd, la, lo, alt) in enumerate(items):
        ap.handle(gcs.mission_item_int_encode(1, 1, seq, 6, cmd, 0, 1, 0, 0, 0, 0,
                                              int(la * 1e7), int(lo * 1e7), alt, 0), t)
    free = [2001] * 72
    if with_obstacles:
        ap.handle(gcs.obstacle_distance_encode(0, 0, free, 5, 20, 2000, 5.0, 0.0, 12), t)
    if flavour == "px4":
        _cmd(gcs, ap, t, 176, 1, 4, 4)  # AUTO.MISSION
        _cmd(gcs, ap, t, 400, 1)
    else:
        _cmd(gcs, ap, t, 176, 1, 4)  # GUIDED
        _cmd(gcs, ap, t, 400, 1)
        _cmd(gcs, ap, t, 22, 0, 0, 0, 0, 0, 0, sc.takeoff_alt_m)
    steps = int(sim_s / 0.01)
    c0 = time.thread_time()
    for k in range(1, steps + 1):
        t = k * 10_000_000
        if with_obstacles and k % 10 == 0:
            ap.handle(gcs.obstacle_distance_encode(0, 0, free, 5, 20, 2000, 5.0, 0.0, 12), t)
        if flavour == "ardupilot" and k == 800:
            _cmd(gcs, ap, t, 176, 1, 3)  # AUTO after the takeoff
        ap.step(t)
    cpu = time.thread_time() - c0
    if ap.truth.mission_start_t_ns is None:
        raise RuntimeError(f"{flavour}: the mission did not start")
    return sim_s / cpu, cpu / steps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim-s", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    out: dict = {"sim_s": args.sim_s, "repeats": args.repeats, "step_dt_s": 0.01,
                 "physics_rate_hz": 200.0, "loadavg_1min": os.getloadavg()[0]}
    for flavour in ("px4", "ardupilot"):
        for obst in (False, True):
            runs = [fly(flavour, args.sim_s, obst) for _ in range(args.repeats)]
            key = f"{flavour}{'_cp' if obst else ''}"
            out[f"{key}_realtime_factor_median"] = round(float(np.median([r[0] for r in runs])), 1)
            out[f"{key}_cpu_us_per_step_median"] = round(float(np.median([r[1] for r in runs])), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
