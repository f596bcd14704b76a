"""Wall time of closed-loop lockstep encounters on one core (issue: 30 simulated seconds in
under 30 s of wall time, so campaigns of hundreds of runs fit on a 2-core machine).

Runs the full perception chain (render → stereo noise → detector → localizer → tracker →
avoidance → MAVLink → simulated autopilot) for a few encounters and prints one JSON object:
wall seconds per simulated second (median), per-run figures, and where the time went.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--detector", default="onnx", choices=("onnx", "classical"))
    ap.add_argument("--camera-hz", type=float, default=10.0)
    args = ap.parse_args()
    from sitl.encounters import GEOMETRIES, make_scenario, make_spec
    from sitl.lockstep import LockstepOptions, run_encounter

    rows = []
    # one, two and three intruders: the rendering, detection and tracking load grows with them
    geometries = ("head-on", "two", "three", *(g for g in GEOMETRIES if g not in ("head-on", "two", "three")))
    for i in range(args.runs):
        spec = make_spec(geometries[i % len(geometries)], 424_242 + i)
        scenario = make_scenario(spec)
        opts = LockstepOptions(output="velocity", detector=args.detector, camera_hz=args.camera_hz)
        t0, c0 = time.perf_counter(), time.process_time()
        r = run_encounter(scenario, seed=spec.seed, opts=opts)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append({"geometry": spec.geometry, "sim_s": r["sim_s"], "wall_s": round(wall, 2),
                     "cpu_s": round(cpu, 2), "frames": r["frames"],
                     "wall_per_sim_s": round(wall / r["sim_s"], 3),
                     "cpu_per_sim_s": round(cpu / r["sim_s"], 3)})
    print(json.dumps({
        "detector": args.detector, "camera_hz": args.camera_hz, "runs": rows,
        "wall_per_sim_s_median": round(float(np.median([r["wall_per_sim_s"] for r in rows])), 3),
        "cpu_per_sim_s_median": round(float(np.median([r["cpu_per_sim_s"] for r in rows])), 3),
        "wall_s_for_30_sim_s": round(30 * float(np.median([r["wall_per_sim_s"] for r in rows])), 1),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }))


if __name__ == "__main__":
    main()
