"""Benchmark: the classical detector's latency, recall/precision and false alarms.

Renders (built-in renderer + default `StereoNoiseModel`, ZED VGA) a set of frames with one
drone each (true depth uniform in [1, 20] m, random model and attitude; the scene sampler
of bench/localizer.py) and, per distractor kind (bird, ball, pole, wire, branch, balloon,
kite), frames with one distractor and no drone. Reports recall and precision at IoU >= 0.5
per range bin, detections per distractor frame, and the detector's per-frame latency: wall
time (perf_counter) and CPU time (process_time; less sensitive to a loaded machine), median
and p90, after one warm-up call. The last line is one JSON object.

    .venv/bin/python bench/detector_classical.py [--frames 200] [--negatives 30] [--seed 5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from localizer import random_drone, random_scene  # noqa: E402  (bench/localizer.py)

from companion.detector_classical import ClassicalDetector  # noqa: E402
from companion.eval_detector import match  # noqa: E402
from companion.frames import R_from_euler, cam_to_ned  # noqa: E402
from companion.frameset import RANGE_BINS_M, range_bin, range_bin_label  # noqa: E402
from companion.types import DepthFrame, Pose, camera_preset  # noqa: E402
from sitl.drones import distractor_primitives  # noqa: E402
from sitl.render import DepthRenderer  # noqa: E402
from sitl.stereo import StereoNoiseModel  # noqa: E402

DISTRACTORS = ("bird", "ball", "pole", "wire", "branch", "balloon", "kite")


def _pose(rng: np.random.Generator) -> Pose:
    return Pose(0, np.array([0.0, 0.0, -rng.uniform(2.0, 15.0)]),
                R_from_euler(0.0, rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi)))


def positives(n: int, rng: np.random.Generator, renderer: DepthRenderer, noise: StereoNoiseModel):
    """(depth, [(bbox, z)]) for n frames with one visible drone each."""
    cam = renderer.camera
    out = []
    while len(out) < n:
        pose = _pose(rng)
        drone = random_drone(cam, pose, float(rng.uniform(1.0, 20.0)), rng)
        if drone is None:
            continue
        r = renderer.render(random_scene(rng), pose, drones=[drone])
        t = r.drones[0]
        if t.bbox is None or t.visible_px < 6 or t.occluded_fraction > 0.5:
            continue
        out.append((noise.apply(r, cam, rng), [(t.bbox, float(t.center_cam_m[2]))]))
    return out


def negatives(kind: str, n: int, rng: np.random.Generator, renderer: DepthRenderer,
              noise: StereoNoiseModel) -> list[np.ndarray]:
    """n depth maps with one distractor of `kind` 3-20 m ahead (inside the view) and no drone."""
    cam = renderer.camera
    out = []
    while len(out) < n:
        pose = _pose(rng)
        z = rng.uniform(3.0, 20.0)
        u, v = rng.uniform(0.1, 0.9) * cam.width, rng.uniform(0.1, 0.9) * cam.height
        p_ned = cam_to_ned(cam, pose, z * np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]))
        if p_ned[2] > -0.6:
            continue
        r = renderer.render(random_scene(rng), pose,
                            distractors=distractor_primitives(kind, p_ned, rng))
        out.append(noise.apply(r, cam, rng))
    return out


def _timed(det: ClassicalDetector, frame: DepthFrame, wall: list, cpu: list):
    t0, c0 = time.perf_counter(), time.process_time()
    dets = det.detect(frame)
    wall.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
    return dets


def _ms(x: list[float]) -> dict:
    a = 1000.0 * np.asarray(x)
    return {"median": round(float(np.median(a)), 2), "p90": round(float(np.percentile(a, 90)), 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--negatives", type=int, default=30, help="frames per distractor kind")
    p.add_argument("--seed", type=int, default=5)
    args = p.parse_args(argv)
    cam = camera_preset("zed-vga")
    rng = np.random.default_rng(args.seed)
    renderer, noise, det = DepthRenderer(cam), StereoNoiseModel(), ClassicalDetector()
    pos = positives(args.frames, rng, renderer, noise)
    det.detect(DepthFrame(0, pos[0][0], cam))  # warm-up
    wall: list[float] = []
    cpu: list[float] = []
    nb = len(RANGE_BINS_M)
    gt_bin, found_bin, tp, fp = [0] * nb, [0] * nb, 0, 0
    for depth, gt in pos:
        dets = _timed(det, DepthFrame(0, depth, cam), wall, cpu)
        m = match([g[0] for g in gt], [(d.bbox, d.confidence) for d in dets])
        tp += sum(j is not None for j in m)
        fp += sum(j is None for j in m)
        for j, (_, z) in enumerate(gt):
            b = range_bin(z)
            if b is not None:
                gt_bin[b] += 1
                found_bin[b] += j in m
    per_kind = {}
    for kind in DISTRACTORS:
        n_det = [len(_timed(det, DepthFrame(0, d, cam), wall, cpu))
                 for d in negatives(kind, args.negatives, rng, renderer, noise)]
        per_kind[kind] = {"frames": len(n_det), "detections_per_frame": round(float(np.mean(n_det)), 3),
                          "frames_with_detection": int(np.count_nonzero(n_det))}
    n_gt = sum(gt_bin)
    report = {"bench": "detector_classical", "camera": cam.name, "noise": "StereoNoiseModel()",
              "seed": args.seed, "positive_frames": len(pos),
              "recall": round(tp / max(1, n_gt), 4), "precision": round(tp / max(1, tp + fp), 4),
              "fp_per_positive_frame": round(fp / max(1, len(pos)), 3),
              "recall_by_range_m": {range_bin_label(i): round(found_bin[i] / max(1, gt_bin[i]), 4)
                                    for i in range(len(RANGE_BINS_M))},
              "distractors": per_kind, "latency_wall_ms": _ms(wall), "latency_cpu_ms": _ms(cpu),
              "load_avg_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
