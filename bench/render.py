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


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
            "fps": round(1000.0 / float(np.median(a)), 1)}


def bench_camera(name: str, frames: int, seed: int = 0) -> dict:
    cam = camera_preset(name)
    renderer = DepthRenderer(cam)
    noise = StereoNoiseModel()
    scene = default_scene()
    rng = np.random.default_rng(seed)
    cases = _cases(rng, frames)
    renderer.render(scene, *cases[0])  # compile the scene and drone models once
    render_ms, noise_ms, total_ms = [], [], []
    for pose, drones in cases:
        t0 = time.perf_counter()
        frame = renderer.render(scene, pose, drones)
        t1 = time.perf_counter()
        noise.apply(frame, cam, rng)
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        noise_ms.append((t2 - t1) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
    return {"width": cam.width, "height": cam.height, "frames": frames, "render": _stats(render_ms),
            "noise": _stats(noise_ms), "render_plus_noise": _stats(total_ms)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    out = {"bench": "render", "threads": 1, "numpy": np.__version__,
           "cameras": {name: bench_camera(name, args.frames) for name in CAMERA_PRESETS}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
