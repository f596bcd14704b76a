"""Benchmark: 3D localization error of every method on a simulated frame-set.

Makes a FRAMESET folder with the built-in renderer and stereo noise (default: 300 frames,
one drone per frame at a true depth uniform in [1, 20] m, random model and attitude, the
host level at a random altitude over flat ground with a few buildings, ZED VGA camera and
the default `StereoNoiseModel`), then runs `companion eval-localizer --method all` on it
(ground-truth boxes) and prints the comparison; the last line is one JSON object.

    .venv/bin/python bench/localizer.py [--frames 300] [--seed 7] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.eval_localizer import evaluate, format_table
from companion.frames import R_from_euler, cam_to_ned
from companion.frameset import DroneLabel, write_camera, write_frame
from companion.localizer import METHODS
from companion.types import CameraModel, Pose, camera_preset
from sitl.drones import DRONE_MODELS, DroneInstance
from sitl.render import DepthRenderer
from sitl.scene import Box, Ground
from sitl.stereo import StereoNoiseModel


def random_scene(rng: np.random.Generator) -> tuple:
    """Flat ground and a few box buildings 25-60 m away (background for low drones)."""
    prims: list = [Ground()]
    for _ in range(int(rng.integers(0, 5))):
        r, a = rng.uniform(25.0, 60.0), rng.uniform(-0.8, 0.8)
        h = rng.uniform(5.0, 25.0)
        prims.append(Box((r * np.cos(a), r * np.sin(a), -h / 2), (rng.uniform(4, 12),
                         rng.uniform(4, 12), h), yaw_rad=float(rng.uniform(0, np.pi))))
    return tuple(prims)


def random_drone(camera: CameraModel, pose: Pose, z_m: float, rng: np.random.Generator
                 ) -> DroneInstance | None:
    """A drone whose centre projects inside the image (margin 10 %) at depth z_m, above ground."""
    u = rng.uniform(0.1, 0.9) * camera.width
    v = rng.uniform(0.1, 0.9) * camera.height
    p_cam = z_m * np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    p_ned = cam_to_ned(camera, pose, p_cam)
    if p_ned[2] > -0.6:  # below or touching the ground
        return None
    R = R_from_euler(rng.normal(0, 0.15), rng.normal(0, 0.15), rng.uniform(-np.pi, np.pi))
    return DroneInstance(str(rng.choice(DRONE_MODELS)), p_ned, R)


def make_frameset(out_dir: Path, n_frames: int, rng: np.random.Generator,
                  camera: CameraModel | None = None, noise: StereoNoiseModel | None = None,
                  z_range_m: tuple[float, float] = (1.0, 20.0), min_visible_px: int = 6) -> int:
    """Write `n_frames` labelled frames with one visible drone each; returns frames written."""
    camera = camera or camera_preset("zed-vga")
    noise = noise or StereoNoiseModel()
    renderer = DepthRenderer(camera)
    write_camera(out_dir, camera)
    written = 0
    while written < n_frames:
        pose = Pose(0, np.array([0.0, 0.0, -rng.uniform(2.0, 15.0)]),
                    R_from_euler(0.0, rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi)))
        drone = random_drone(camera, pose, float(rng.uniform(*z_range_m)), rng)
        if drone is None:
            continue
        rendered = renderer.render(random_scene(rng), pose, drones=[drone])
        truth = rendered.drones[0]
        if truth.bbox is None or truth.visible_px < min_visible_px or truth.occluded_fraction > 0.5:
            continue
        depth = noise.apply(rendered, camera, rng)
        label = DroneLabel(truth.bbox, tuple(float(x) for x in truth.center_cam_m), truth.model)
        write_frame(out_dir, f"{written:06d}", depth, [label], seg=rendered.seg)
        written += 1
    return written


def _verdict(report: dict) -> dict:
    """The targets: cluster's RMS depth error below min's in every bin, and below 2 % of
    range (RMS of dZ / Z) in [0, 10) m, both as one pooled bin and in each of its two bins."""
    ours, paper1 = report["methods"]["cluster"]["bins"], report["methods"]["min"]["bins"]
    near = [b for b in ours[:2] if b["rms_z_rel"] is not None and b["count"]]
    # the whole [0, 10) m range as one bin: the count-weighted mean of the squared errors
    n_near = sum(b["count"] for b in near)
    pooled = float(np.sqrt(sum(b["count"] * b["rms_z_rel"] ** 2 for b in near) / n_near)) if near else None
    return {"cluster_rms_z_rel_0_10m_pooled": pooled,
            "cluster_rms_z_rel_below_2pct_0_10m_pooled": pooled is not None and pooled < 0.02,
            "cluster_beats_min_every_bin": all(
                o["rms_z_m"] is not None and p["rms_z_m"] is not None and o["rms_z_m"] < p["rms_z_m"]
                for o, p in zip(ours, paper1, strict=True)),
            "cluster_rms_z_rel_below_2pct_0_10m": all(
                b["rms_z_rel"] is not None and b["rms_z_rel"] < 0.02 for b in ours[:2]),
            "rms_z_m": {m: [b["rms_z_m"] for b in s["bins"]] for m, s in report["methods"].items()},
            "rms_z_rel": {m: [b["rms_z_rel"] for b in s["bins"]] for m, s in report["methods"].items()},
            "rms_3d_m": {m: [b["rms_3d_m"] for b in s["bins"]] for m, s in report["methods"].items()},
            "count": [b["count"] for b in ours]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--keep", type=Path, help="write the frame-set here and keep it")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "set"
        t0 = time.perf_counter()
        make_frameset(out, args.frames, np.random.default_rng(args.seed))
        t_make = time.perf_counter() - t0
        report = evaluate(out, METHODS)
        untruncated = evaluate(out, METHODS, skip_truncated=True)
    print(format_table(report), file=sys.stderr)
    print(format_table(untruncated), file=sys.stderr)
    print(json.dumps({"bench": "localizer", "frames": report["frames"], "seed": args.seed,
                      "camera": "zed-vga", "noise": "StereoNoiseModel()", "make_s": round(t_make, 1),
                      "bins_m": [b["range_m"] for b in report["methods"]["cluster"]["bins"]],
                      "all_boxes": _verdict(report),
                      "untruncated": {"truncated_skipped": untruncated["truncated_skipped"],
                                      **_verdict(untruncated)}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
