"""Benchmark of the SGBM depth generator (sitl.stereo_sgbm) at ZED VGA.

Renders `sitl.scenario.default_scene()` with two drones from varied host poses along the
head-on flight line (as bench/render.py does) and times the stages of `SgbmStereo.depth`:
rendering both views, shading the pair, matching, and the total; then the matcher alone in
each SGBM mode on the same pairs (how the default mode was chosen). Then what the matcher
makes of simple surfaces: the disparity error on textured ground 2-20 m ahead (RMS of errors
under 2 px, share of larger outliers, robust sigma = 1.4826 MAD) for the default settings
and the median over `SgbmStereo.randomised` draws, and the share of pixels given depth on a
textureless wall and in a featureless sky. Prints one JSON object as the last line with
median and p90 milliseconds, wall and this thread's CPU time (the wall figures grow when
other processes share the cores). Single-threaded.

    .venv/bin/python bench/stereo_sgbm.py [--frames N] [--camera zed-vga]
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

from companion.frames import R_from_euler  # noqa: E402
from companion.types import CAMERA_PRESETS, Pose, camera_preset  # noqa: E402
from sitl.scenario import default_scene  # noqa: E402
from sitl.scene import Box, Ground  # noqa: E402
from sitl.stereo_sgbm import SgbmStereo  # noqa: E402


def _timed(fn, wall: list[float], cpu: list[float]):
    t0, c0 = time.perf_counter(), time.thread_time()
    out = fn()
    wall.append((time.perf_counter() - t0) * 1e3)
    cpu.append((time.thread_time() - c0) * 1e3)
    return out


def bench(camera: str, frames: int, seed: int = 0) -> dict:
    cam = camera_preset(camera)
    stereo = SgbmStereo(cam)
    scene = default_scene()
    rng = np.random.default_rng(seed)
    cases = random_cases(rng, frames)
    stereo.depth(scene, *cases[0], rng=rng)  # compile the scene, drone models, texture tile
    keys = ("render_pair", "shading", "sgbm", "total")
    wall: dict[str, list[float]] = {k: [] for k in keys}
    cpu: dict[str, list[float]] = {k: [] for k in keys}
    pairs, valid = [], []
    for pose, drones in cases:
        t0, c0 = time.perf_counter(), time.thread_time()
        pair = _timed(lambda pose=pose, drones=drones: stereo.render(scene, pose, drones),
                      wall["render_pair"], cpu["render_pair"])
        imgs = _timed(lambda pair=pair: stereo.images(pair, rng), wall["shading"], cpu["shading"])
        depth = _timed(lambda imgs=imgs: stereo.match(*imgs), wall["sgbm"], cpu["sgbm"])
        wall["total"].append((time.perf_counter() - t0) * 1e3)
        cpu["total"].append((time.thread_time() - c0) * 1e3)
        pairs.append(imgs)
        valid.append(float(np.count_nonzero(depth)) / depth.size)
    out = {"camera": camera, "width": cam.width, "height": cam.height, "frames": frames,
           "valid_fraction_median": round(float(np.median(valid)), 3)}
    out.update({k: timing_stats(wall[k], cpu[k], digits=1) for k in keys})
    modes = {}
    for mode in ("3way", "sgbm", "hh4"):
        matcher = SgbmStereo(cam, mode=mode)
        w: list[float] = []
        c: list[float] = []
        for imgs in pairs[: max(3, frames // 3)]:
            _timed(lambda imgs=imgs, m=matcher: m.match(*imgs), w, c)
        modes[mode] = timing_stats(w, c, digits=1)
    out["sgbm_by_mode"] = modes
    return out


def _ground_error(stereo: SgbmStereo, seed: int) -> tuple[float, float, float, float]:
    """(valid share, RMS of |e| < 2 px, share of |e| > 2 px, robust sigma) of the disparity
    error e on flat textured ground seen from 1.5 m, pitched 20 deg down, over 2-20 m."""
    cam = stereo.camera
    fb = cam.fx * cam.baseline_m
    pose = Pose(0, np.array([0.0, 0.0, -1.5]), R_from_euler(0.0, -0.35, 0.0))
    depth, left = stereo.depth((Ground(0.0),), pose, rng=np.random.default_rng(seed))
    truth = left.depth_m
    m = np.isfinite(truth) & (truth > 2.0) & (truth < 20.0)
    z = depth[m]
    ok = z > 0
    e = fb / z[ok] - fb / truth[m][ok]
    inl = np.abs(e) < 2.0
    return (float(ok.mean()), float(np.sqrt(np.mean(e[inl] ** 2))), float(np.mean(~inl)),
            float(1.4826 * np.median(np.abs(e))))


def accuracy(camera: str, draws: int = 8) -> dict:
    cam = camera_preset(camera)
    keys = ("valid", "rms_px", "outliers_over_2px", "robust_sigma_px")
    default = _ground_error(SgbmStereo(cam), 0)
    rand = np.median([_ground_error(SgbmStereo.randomised(cam, np.random.default_rng(k)), k)
                      for k in range(draws)], axis=0)
    level = Pose(0, np.array([0.0, 0.0, -2.0]), np.eye(3))
    wall, _ = SgbmStereo(cam).depth((Box((4.5, 0.0, -2.0), (1.0, 80.0, 80.0), textured=False),),
                                    level, rng=np.random.default_rng(1))
    up = Pose(0, np.array([0.0, 0.0, -2.0]), R_from_euler(0.0, 0.9, 0.0))  # all sky
    sky, _ = SgbmStereo(cam, sky_texture=0.0).depth((Ground(0.0),), up, rng=np.random.default_rng(2))
    clouds, _ = SgbmStereo(cam).depth((Ground(0.0),), up, rng=np.random.default_rng(2))
    return {"ground_default": {k: round(v, 3) for k, v in zip(keys, default, strict=True)},
            f"ground_randomised_median_of_{draws}": {k: round(float(v), 3)
                                                     for k, v in zip(keys, rand, strict=True)},
            "textureless_wall_valid": round(float(np.count_nonzero(wall)) / wall.size, 3),
            "featureless_sky_valid": round(float(np.count_nonzero(sky)) / sky.size, 3),
            "cloudy_sky_valid": round(float(np.count_nonzero(clouds)) / clouds.size, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--camera", default="zed-vga", choices=CAMERA_PRESETS)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    out = {"bench": "stereo_sgbm", "threads": 1, "opencv": cv2.__version__,
           "load_avg_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count()}
    out.update(bench(args.camera, args.frames))
    out["accuracy"] = accuracy(args.camera)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
