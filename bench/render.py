"""Benchmark of the simulated depth camera: ray casting alone and with stereo noise.

Per camera preset it renders `sitl.scenario.default_scene()` with two drones from varied host
poses along the head-on flight line (6 m up, small random attitude, drones 3-25 m ahead) and
prints one JSON object as the last line: median and p90 milliseconds per frame, and frames/s
from the median. Single-threaded: thread counts are pinned before numpy is imported.

    .venv/bin/python bench/render.py [--frames N]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from companion.frames import R_from_euler  # noqa: E402
from companion.types import CAMERA_PRESETS, Pose, camera_preset  # noqa: E402
from sitl.drones import DRONE_MODELS, DroneInstance  # noqa: E402
from sitl.render import DepthRenderer  # noqa: E402
from sitl.scenario import default_scene  # noqa: E402
from sitl.stereo import StereoNoiseModel  # noqa: E402


def _cases(rng: np.random.Generator, n: int) -> list[tuple[Pose, list[DroneInstance]]]:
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


def _stats(wall_ms: list[float], cpu_ms: list[float]) -> dict:
    """Wall-clock figures, and this thread's CPU time (what one idle core would take; the
    wall figures grow when other processes share the cores)."""
    a, c = np.asarray(wall_ms), np.asarray(cpu_ms)
    return {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
            "fps": round(1000.0 / float(np.median(a)), 1),
            "cpu_median_ms": round(float(np.median(c)), 2),
            "cpu_p90_ms": round(float(np.percentile(c, 90)), 2),
            "cpu_fps": round(1000.0 / float(np.median(c)), 1)}


def bench_camera(name: str, frames: int, seed: int = 0) -> dict:
    cam = camera_preset(name)
    renderer = DepthRenderer(cam)
    noise = StereoNoiseModel()
    scene = default_scene()
    rng = np.random.default_rng(seed)
    cases = _cases(rng, frames)
    renderer.render(scene, *cases[0])  # compile the scene and drone models once
    noise.apply(renderer.render(scene, *cases[0]), cam, rng)  # and the noise tables
    wall: dict[str, list[float]] = {"render": [], "noise": [], "render_plus_noise": []}
    cpu: dict[str, list[float]] = {k: [] for k in wall}
    for pose, drones in cases:
        t0, c0 = time.perf_counter(), time.thread_time()
        frame = renderer.render(scene, pose, drones)
        t1, c1 = time.perf_counter(), time.thread_time()
        noise.apply(frame, cam, rng)
        t2, c2 = time.perf_counter(), time.thread_time()
        for key, (w, c) in {"render": (t1 - t0, c1 - c0), "noise": (t2 - t1, c2 - c1),
                            "render_plus_noise": (t2 - t0, c2 - c0)}.items():
            wall[key].append(w * 1e3)
            cpu[key].append(c * 1e3)
    out = {"width": cam.width, "height": cam.height, "frames": frames}
    out.update({k: _stats(wall[k], cpu[k]) for k in wall})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    out = {"bench": "render", "threads": 1, "numpy": np.__version__,
           "load_avg_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
           "cameras": {name: bench_camera(name, args.frames) for name in CAMERA_PRESETS}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
