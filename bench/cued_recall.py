"""What a tracker's cue buys the detector, and what a false cue costs, on a labelled frame-set.

In the loop (`companion.app.Companion.perceive`) every live track is projected into the next
frame as a cue (`companion.cues`), and the detector also shows the verifier the network's best
peaks inside it, down to `cue_floor` (`companion.detector_onnx.CUE_FLOOR`). This script plays
that on single frames:

- a *true cue* per labelled drone: its centre (the label's `center_m`, camera frame) moved by
  Gaussian noise of `--sigma-m` per axis, as a track's prediction would be, and sized by
  `companion.cues.cue_box` with that sigma;
- `--false-cues` *false cues* per frame, at random bearings and ranges (2-20 m) in view, whose
  region overlaps no labelled drone's box: what a spurious track would ask for.

Each frame is detected three ways: without cues, with its true cues, and with its false cues,
each read at every `--thresholds` as `detect_cued` at that confidence reads it (a cue holding no
box at the threshold gets its best box from `--cue-ratio` x the threshold up). Reported by the rules of
`companion.eval_detector`: recall (overall, per range bin, on the depth-visible drones), false
positives, and the false positives the false cues added, per false cue; plus
the median detector time each way. Deterministic per `--seed`.

Prints one JSON object as the last line.
Usage: python bench/cued_recall.py --frames DIR [--n 300] [--sigma-m 0.5] [--false-cues 1]
       [--cue-floor 0.002] [--cue-ratio 0.5] [--thresholds 0.2 0.7] [--threads 1] [--model PATH] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from companion.cues import DEFAULT_CUES, CueConfig, cue_box
from companion.detector import iou
from companion.detector_onnx import CUE_CONFIDENCE_RATIO, CUE_FLOOR, OnnxDetector, cued_report
from companion.eval_detector import score_labelled, summarize
from companion.frameset import iter_frames, read_camera
from companion.types import CameraModel, DepthFrame
from companion.visibility import frame_visibility

FLOOR = 0.05  # lowest confidence kept (the scorer's floor): every threshold asked for is above it


def true_cues(drones, camera: CameraModel, sigma_m: float, rng: np.random.Generator,
              cfg: CueConfig) -> list[tuple[int, int, int, int]]:
    """One cue per drone, around its centre moved by N(0, sigma_m) per axis."""
    out = []
    for d in drones:
        p = np.asarray(d.center_m, float) + rng.normal(0.0, sigma_m, 3)
        box = cue_box(p, sigma_m, camera, cfg)
        if box is not None:
            out.append(box)
    return out


def false_cues(drones, camera: CameraModel, n: int, sigma_m: float, rng: np.random.Generator,
               cfg: CueConfig, tries: int = 50) -> list[tuple[int, int, int, int]]:
    """Up to `n` cues at random points in view (2-20 m), none overlapping a drone's box."""
    out: list[tuple[int, int, int, int]] = []
    for _ in range(tries):
        if len(out) >= n:
            break
        z = rng.uniform(2.0, 20.0)
        u, v = rng.uniform(0, camera.width), rng.uniform(0, camera.height)
        p = np.array([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z])
        box = cue_box(p, sigma_m, camera, cfg)
        if box is not None and all(iou(box, d.bbox) == 0.0 for d in drones):
            out.append(box)
    return out


def cued_filter(dets, cues, threshold: float, ratio: float) -> list[tuple[tuple[int, int, int, int], float]]:
    """What `OnnxDetector.detect_cued` at confidence `threshold` reports (`cued_report`), from the
    boxes its `detect_all(frame, floor, cues)` gives at any lower floor (lower boxes suppress none
    of those it reports)."""
    return [(d.bbox, d.confidence) for d in cued_report(dets, cues, threshold, ratio * threshold)]


def as_reported(preds, threshold: float) -> list[tuple[tuple[int, int, int, int], float]]:
    """The boxes with their confidence raised to `threshold` at least: every one of them is a
    report at this operating point, which is what `summarize` at `threshold` should count."""
    return [(b, max(c, threshold)) for b, c in preds]


def _figures(results: dict[float, list], thresholds: list[float]) -> dict:
    out = {}
    for th in thresholds:
        s = summarize(results[th], th)
        out[f"{th:g}"] = {"recall": s["recall"], "precision": s["precision"], "fp": s["fp"],
                          "recall_by_range_m": {k: v["recall"] for k, v in s["by_range_m"].items()},
                          "recall_depth_visible": s.get("depth_visible", {}).get("recall")}
    return out


def run(frames: Path, detector: OnnxDetector, n: int, sigma_m: float, n_false: int,
        thresholds: list[float], seed: int, ratio: float = CUE_CONFIDENCE_RATIO,
        cfg: CueConfig = DEFAULT_CUES) -> dict:
    """The figures of the module docstring; `ratio` as `OnnxDetector`'s CUE_CONFIDENCE_RATIO."""
    camera, _ = read_camera(frames)
    rng = np.random.default_rng(seed)
    ways = ("none", "true", "false")
    res = {w: {th: [] for th in thresholds} for w in ways}
    ms: dict[str, list[float]] = {w: [] for w in ways}
    n_true = n_false_placed = 0
    k = -1
    for k, f in enumerate(iter_frames(frames)):
        if k >= n:
            break
        frame = DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k)
        if k == 0:
            detector.detect_all(frame, FLOOR)  # warm-up
        seen = frame_visibility(f.depth_m, f.seg, f.drones, camera.fx, camera.baseline_m)
        cues = {"none": [], "true": true_cues(f.drones, camera, sigma_m, rng, cfg),
                "false": false_cues(f.drones, camera, n_false, sigma_m, rng, cfg)}
        n_true += len(cues["true"])
        n_false_placed += len(cues["false"])
        for way, c in cues.items():
            t0 = time.perf_counter()
            dets = detector.detect_all(frame, FLOOR, c)
            ms[way].append(1e3 * (time.perf_counter() - t0))
            for th in thresholds:
                preds = cued_filter(dets, c, th, ratio)
                res[way][th].append(score_labelled(f, as_reported(preds, th), seen))
    if k < 0:
        raise ValueError(f"{frames}: no readable frames")
    first = res["none"][thresholds[0]]
    figures = {w: _figures(res[w], thresholds) for w in ways}
    return {
        "frames": len(first), "drones": sum(len(r.gt_z_m) for r in first),
        "true_cues": n_true, "false_cues": n_false_placed, "sigma_m": sigma_m,
        "cue_floor": detector.cue_floor, "cue_confidence_ratio": round(ratio, 6), "seed": seed,
        "no_cues": figures["none"], "true_cues_on": figures["true"], "false_cues_on": figures["false"],
        # the false positives the false cues added (the frames' own are in both counts)
        "false_positive_per_false_cue": {
            th: round((figures["false"][th]["fp"] - figures["none"][th]["fp"]) / n_false_placed, 5)
            if n_false_placed else None for th in figures["none"]},
        "median_ms": {w: round(float(np.median(v)), 3) for w, v in ms.items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, required=True)
    p.add_argument("--n", type=int, default=300, help="frames to use (the first N)")
    p.add_argument("--sigma-m", type=float, default=0.5)
    p.add_argument("--false-cues", type=int, default=1)
    p.add_argument("--cue-floor", type=float, default=CUE_FLOOR)
    p.add_argument("--cue-ratio", type=float, default=CUE_CONFIDENCE_RATIO,
                   help="a box centred in a cue is reported from this share of the threshold up")
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.2, 0.7])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--model", type=Path, default=None, help="network (default: the shipped one)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if min(args.thresholds) * args.cue_ratio < FLOOR or not 0 < args.cue_ratio <= 1:
        p.error(f"--cue-ratio must be in (0, 1] and --cue-ratio x --thresholds >= {FLOOR}")
    if not (args.frames / "camera.json").is_file():
        print(f"error: {args.frames} is not a frame-set (no camera.json)", file=sys.stderr)
        return 2
    det = OnnxDetector(args.model, intra_op_threads=args.threads, cue_floor=args.cue_floor)
    out = run(args.frames, det, args.n, args.sigma_m, args.false_cues, sorted(args.thresholds), args.seed,
              args.cue_ratio)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
