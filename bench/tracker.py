"""Tracker speed: milliseconds per update (median) at 1, 4, 8 and 16 targets with clutter,
ours against Stone Soup's JPDA and JPDAwithEHM on the same inputs, in the same run.

Three things are timed on identical scans:
- ``ours_jpda_ms``: our predict + JPDA update of the fixed set of true-started tracks
  (exactly what Stone Soup is given: no initiation or deletion);
- ``ours_tracker_ms``: our whole `Tracker.update` (which also initiates tentative tracks
  from clutter and manages them, so it carries more tracks than the others);
- ``stonesoup_jpda_ms`` / ``stonesoup_ehm_ms``: Stone Soup's associator plus the Kalman
  updates and moment-matched merge (its JPDA tutorial's step).
The ratios are Stone Soup's wall time over ours (`speedup_*`: fixed set; `tracker_speedup_*`:
our whole tracker). Medians of wall-clock and of process-CPU time (the latter is less
disturbed by other jobs on a shared machine); the 1-minute load average is recorded.
Prints one JSON object last.

usage: .venv/bin/python bench/tracker.py [--steps 30] [--clutter 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from companion import jpda  # noqa: E402
from companion.motion import predict  # noqa: E402
from companion.tracker import Tracker, TrackerConfig  # noqa: E402
from companion.types import Detection, Target  # noqa: E402

DT_S = 0.1
BOX_LO, BOX_HI = np.array([4.0, -8.0, -7.0]), np.array([22.0, 8.0, -1.0])
PARAMS = dict(q=0.5, p_detect=0.9, p_gate=0.99, clutter_density=1.0 / float(np.prod(BOX_HI - BOX_LO)))


def make_scans(rng: np.random.Generator, n_targets: int, n_steps: int, clutter_per_scan: float):
    """Targets spread in a 18 x 16 x 6 m box ahead at about 2 m/s; stereo-like anisotropic
    noise; missed with 1 - P_D; Poisson clutter uniform in the box."""
    p0 = rng.uniform(BOX_LO + 2, BOX_HI - [2, 2, 1], (n_targets, 3))
    v = rng.normal(0, 1.2, (n_targets, 3))
    scans = []
    for k in range(1, n_steps + 1):
        zs, Rs = [], []
        for p in p0 + v * k * DT_S:
            if rng.random() < PARAMS["p_detect"]:
                A = rng.normal(0, 1, (3, 3))
                R = 0.01 * np.eye(3) + 0.02 * A @ A.T
                zs.append(rng.multivariate_normal(p, R))
                Rs.append(R)
        for _ in range(rng.poisson(clutter_per_scan)):
            zs.append(rng.uniform(BOX_LO, BOX_HI))
            Rs.append(np.diag(rng.uniform(0.01, 0.2, 3)))
        scans.append((k * DT_S, np.array(zs).reshape(-1, 3), np.array(Rs).reshape(-1, 3, 3)))
    x0 = np.column_stack([p0, v])
    P0 = np.stack([np.diag([0.05] * 3 + [0.3] * 3)] * n_targets)
    return x0, P0, scans


class Stopwatch:
    """Wall and process-CPU milliseconds of each timed block. The CPU clock leaves out the
    time the process waits for a core, which on a shared machine is most of the noise."""

    def __init__(self) -> None:
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []

    def __enter__(self) -> Stopwatch:
        self._w, self._c = time.perf_counter_ns(), time.process_time_ns()
        return self

    def __exit__(self, *exc) -> None:
        self.wall_ms.append((time.perf_counter_ns() - self._w) / 1e6)
        self.cpu_ms.append((time.process_time_ns() - self._c) / 1e6)

    def medians(self, skip: int = 0) -> tuple[float, float]:
        return float(np.median(self.wall_ms[skip:])), float(np.median(self.cpu_ms[skip:]))


def time_ours_jpda(x0, P0, scans) -> Stopwatch:
    x, P = x0.copy(), P0.copy()
    sw = Stopwatch()
    for _, z, R in scans:
        with sw:
            x, P = predict(x, P, DT_S, PARAMS["q"])
            res = jpda.update(x, P, z, R, p_detect=PARAMS["p_detect"], p_gate=PARAMS["p_gate"],
                              clutter_density=PARAMS["clutter_density"])
            x, P = res.x, res.P
    return sw


def time_ours_tracker(scans, warmup: int) -> tuple[Stopwatch, int]:
    cfg = TrackerConfig(q_m2_s3=PARAMS["q"], p_detect=PARAMS["p_detect"], p_gate=PARAMS["p_gate"],
                        clutter_density_per_m3=PARAMS["clutter_density"])
    tracker = Tracker(cfg)
    det = Detection((0, 0, 1, 1), 1.0)
    sw, n_live = Stopwatch(), []
    for k, (t_s, z, R) in enumerate(scans):
        t_ns = round(t_s * 1e9)
        targets = [Target(t_ns, zj, Rj, det, zj, Rj) for zj, Rj in zip(z, R, strict=True)]
        with sw:
            tracks = tracker.update(t_ns, targets)
        if k < warmup:  # tracks are still being initiated: not the steady state
            sw.wall_ms.pop()
            sw.cpu_ms.pop()
        else:
            n_live.append(len(tracks))
    return sw, int(np.median(n_live))


def time_stonesoup(x0, P0, scans, associator) -> Stopwatch:
    from test_jpda_vs_stonesoup import StoneSoupJPDA

    peer = StoneSoupJPDA(x0, P0, associator=associator, **PARAMS)
    sw = Stopwatch()
    for t_s, z, R in scans:
        with sw:
            peer.step(t_s, z, R)
    return sw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--stonesoup-steps", type=int, default=10, help="scans given to Stone Soup (slow)")
    ap.add_argument("--clutter", type=float, default=3.0, help="mean clutter detections per scan")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from stonesoup.dataassociator.probability import JPDA, JPDAwithEHM

    result: dict = {"dt_s": DT_S, "clutter_per_scan": args.clutter, "steps": args.steps,
                    "load_average_1min_start": os.getloadavg()[0], "by_targets": {}}
    for n in (1, 4, 8, 16):
        rng = np.random.default_rng(args.seed + n)
        x0, P0, scans = make_scans(rng, n, args.steps, args.clutter)
        ours = time_ours_jpda(x0, P0, scans)
        tracker_sw, live = time_ours_tracker(scans, warmup=min(5, args.steps // 2))
        # plain JPDA enumerates the product over all tracks: seconds per scan at 16 tracks
        n_ss = args.stonesoup_steps if n < 16 else min(args.stonesoup_steps, 3)
        ss_jpda = time_stonesoup(x0, P0, scans[:n_ss], JPDA)
        ss_ehm = time_stonesoup(x0, P0, scans[: args.stonesoup_steps], JPDAwithEHM)
        row: dict = {"mean_measurements": float(np.mean([len(s[1]) for s in scans])),
                     "ours_tracker_live_tracks": live, "stonesoup_jpda_steps": n_ss}
        for key, sw in (("ours_jpda", ours), ("ours_tracker", tracker_sw), ("stonesoup_jpda", ss_jpda),
                        ("stonesoup_ehm", ss_ehm)):
            row[f"{key}_ms"], row[f"{key}_cpu_ms"] = sw.medians()
        row["speedup_vs_jpda"] = row["stonesoup_jpda_ms"] / row["ours_jpda_ms"]
        row["speedup_vs_ehm"] = row["stonesoup_ehm_ms"] / row["ours_jpda_ms"]
        row["tracker_speedup_vs_jpda"] = row["stonesoup_jpda_ms"] / row["ours_tracker_ms"]
        row["tracker_speedup_vs_ehm"] = row["stonesoup_ehm_ms"] / row["ours_tracker_ms"]
        result["by_targets"][str(n)] = {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}
        print(f"{n:2d} targets: {result['by_targets'][str(n)]}", file=sys.stderr)
    result["load_average_1min_end"] = os.getloadavg()[0]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
