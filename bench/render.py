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
from frame_cases import random_cases, timing_stats  # noqa: E402

from companion.types import CAMERA_PRESETS, camera_preset  # noqa: E402
from sitl.render import DepthRenderer  # noqa: E402
from sitl.scenario import default_scene  # noqa: E402
from sitl.stereo import StereoNoiseModel  # noqa: E402


def bench_camera(name: str, frames: int, seed: int = 0) -> dict:
    cam = camera_preset(name)
    renderer = DepthRenderer(cam)
    noise = StereoNoiseModel()
    scene = default_scene()
    rng = np.random.default_rng(seed)
    cases = random_cases(rng, frames)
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
    out.update({k: timing_stats(wall[k], cpu[k], digits=2) for k in wall})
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
