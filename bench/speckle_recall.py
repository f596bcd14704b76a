"""Recall by how speckled a frame's depth is (a matcher's streaks in a featureless sky).

A semi-global matcher fills a sky without texture with short runs of arbitrary disparity: small
islands of valid depth in a no-depth background. This script measures, per frame, the share of
pixels in valid-depth islands smaller than `--speck-px` (8-connected), bins the frames by it and
reports, for each predictions file (FRAMESET.md "Predictions file", as `companion eval-detector
--predictions` writes them), the recall at `--threshold` in each bin by the rules of
`companion.eval_detector`. Session 22 used it to show that the detector loses most drones in
speckled SGBM frames (models/HISTORY.md, "Session 22").

Prints one JSON object as the last line.
Usage: python bench/speckle_recall.py --frames DIR --pred NAME=FILE [NAME=FILE ...]
       [--threshold 0.2] [--edges 0.002 0.01] [--speck-px 150]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from companion.eval_detector import score_labelled
from companion.frameset import iter_frames, read_predictions


def speckle_share(depth_m: np.ndarray, speck_px: int = 150) -> float:
    """Share of the frame's pixels in islands of valid depth (> 0) smaller than `speck_px`."""
    valid = (np.nan_to_num(depth_m, nan=0.0, posinf=0.0) > 0).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(valid, connectivity=8)
    area = stats[1:n, cv2.CC_STAT_AREA]
    return float(area[area < speck_px].sum()) / float(depth_m.size)


def bin_labels(edges: list[float]) -> list[str]:
    bounds = [0.0, *edges, None]
    return [f"{lo:g}-{hi:g}" if hi is not None else f">={lo:g}"
            for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, required=True)
    p.add_argument("--pred", nargs="+", required=True, metavar="NAME=FILE")
    p.add_argument("--threshold", type=float, default=0.2)
    p.add_argument("--edges", type=float, nargs="+", default=[0.002, 0.01],
                   help="speckle-share bin edges (fractions of the frame)")
    p.add_argument("--speck-px", type=int, default=150)
    args = p.parse_args(argv)
    preds = {}
    for item in args.pred:
        name, sep, path = item.partition("=")
        if not sep:
            p.error(f"--pred wants NAME=FILE, got {item!r}")
        preds[name] = read_predictions(path)
    edges = sorted(args.edges)
    labels = bin_labels(edges)
    drones = [0] * len(labels)
    found = {name: [0] * len(labels) for name in preds}
    frames = [0] * len(labels)
    for f in iter_frames(args.frames):
        k = int(np.searchsorted(edges, speckle_share(f.depth_m, args.speck_px), side="right"))
        frames[k] += 1
        for name, boxes in preds.items():
            if f.name not in boxes:
                print(f"{name}: no entry for frame {f.name}", file=sys.stderr)
                return 2
            r = score_labelled(f, [(tuple(b["bbox"]), float(b["confidence"])) for b in boxes[f.name]])
            hit = {j for c, j, ign in zip(r.pred_conf, r.pred_match, r.pred_ignored, strict=True)
                   if c >= args.threshold and j is not None and not ign}
            found[name][k] += len(hit)
        drones[k] += len(r.gt_z_m)  # the labels, the same whichever file scored them
    out = {"frames_dir": str(args.frames), "threshold": args.threshold, "speck_px": args.speck_px,
           "bins": {lab: {"frames": frames[i], "drones": drones[i],
                          "recall": {n: (round(found[n][i] / drones[i], 4) if drones[i] else None)
                                     for n in preds}}
                    for i, lab in enumerate(labels)}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
