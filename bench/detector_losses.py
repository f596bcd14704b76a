"""Where the ONNX detector loses the drones of a frame-set: its candidates, or its ranking.

For every depth-visible drone (`companion.visibility`; frames need segmentation masks) of a
FRAMESET.md folder it records:
- `candidate_iou50` / `candidate_iou30`: a network candidate (all scales, refined, calibrated,
  at or above the verifier's candidate floor, before the verifier) overlaps the drone's box by
  IoU >= 0.5 / 0.3;
- `final`: a final box (after the verifier and NMS) at IoU >= 0.5 scores >= `--threshold`;
- `final_given_candidate`: the same, among the drones with a candidate at IoU >= 0.5;
- `own_box`: the drone's labelled box itself, through the verifier and the combination (with
  the confidence of the best candidate at IoU >= 0.3, else the candidate floor), scores >=
  `--threshold`: the ranking's ceiling if the candidates were perfect;
- `own_box_reboxed_iou50`: the verifier's box for the labelled box keeps IoU >= 0.5;
- `own_box_verifier_alone`: the verifier's own probability for the labelled box (its logit
  through a sigmoid, without the combination) is >= `--threshold`;
- `network_at_threshold`: the best candidate at IoU >= 0.3 has a calibrated network
  confidence >= `--threshold`. The combination needs both stages to agree, so these two say
  which one holds a drone back.

Fractions per range bin and per airframe. Prints one JSON object as the last line.
Usage: python bench/detector_losses.py --frames DIR [--threshold 0.7] [--verifier PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from companion.detector import iou, logit
from companion.detector_onnx import OnnxDetector
from companion.frameset import RANGE_BINS_M, iter_frames, range_bin, read_camera
from companion.types import DepthFrame
from companion.verifier import combine
from companion.visibility import frame_visibility

KEYS = ("candidate_iou50", "candidate_iou30", "final", "final_given_candidate", "own_box",
        "own_box_reboxed_iou50", "own_box_verifier_alone", "network_at_threshold")


def drone_outcomes(det: OnnxDetector, frame: DepthFrame, boxes: list[tuple[int, int, int, int]],
                   threshold: float) -> list[dict[str, bool]]:
    """The outcomes of KEYS for each labelled box of one frame."""
    cands = det.candidates(frame, det.candidate_floor)
    finals = det.detect_all(frame, threshold)
    own_logit, own_reboxed = det.verifier.run(frame.depth_m, boxes, frame.camera)
    out = []
    for g, lv, rb in zip(boxes, own_logit, own_reboxed, strict=True):
        overlaps = [(iou(b, g), c) for b, c in cands]
        best = max((o for o, _ in overlaps), default=0.0)
        conf30 = max((c for o, c in overlaps if o >= 0.3), default=det.candidate_floor)
        own = float(combine(np.array([conf30]), np.array([lv]), *det.verifier.weights)[0])
        found = any(iou(d.bbox, g) >= 0.5 for d in finals)
        out.append({"candidate_iou50": best >= 0.5, "candidate_iou30": best >= 0.3, "final": found,
                    "final_given_candidate": found if best >= 0.5 else None,
                    "own_box": own >= threshold, "own_box_reboxed_iou50": iou(rb, g) >= 0.5,
                    "own_box_verifier_alone": lv >= logit(threshold),
                    "network_at_threshold": conf30 >= threshold})
    return out


def summarize(rows: list[tuple[str, float, dict]]) -> dict:
    """{group: {n, key: fraction}} over all drones, each range bin and each airframe."""
    groups: dict[str, list[dict]] = defaultdict(list)
    labels = tuple(f"{lo:g}-{hi:g} m" for lo, hi in RANGE_BINS_M)
    for model, z, r in rows:
        groups["all"].append(r)
        b = range_bin(z)
        if b is not None:
            groups[labels[b]].append(r)
        groups[model].append(r)
    order = ["all", *[b for b in labels if b in groups], *sorted(set(groups) - {"all", *labels})]
    out = {}
    for name in order:
        rs = groups[name]
        g = {"n": len(rs)}
        for k in KEYS:
            vals = [r[k] for r in rs if r[k] is not None]
            g[k] = round(float(np.mean(vals)), 4) if vals else None
        out[name] = g
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, required=True)
    p.add_argument("--threshold", type=float, default=0.7)
    p.add_argument("--verifier", default="auto", help="a path, or 'auto' (the shipped one)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    det = OnnxDetector(intra_op_threads=args.threads, verifier=args.verifier)
    if det.verifier is None:
        print("bench/detector_losses.py needs a verifier", file=sys.stderr)
        return 2
    camera, _ = read_camera(args.frames)
    rows, masked = [], 0
    for k, f in enumerate(iter_frames(args.frames)):
        if not f.drones:
            continue
        visible = frame_visibility(f.depth_m, f.seg, f.drones, camera.fx, camera.baseline_m)
        masked += visible[0] is not None
        keep = [j for j, v in enumerate(visible) if v]
        if not keep:
            continue
        frame = DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k)
        boxes = [tuple(int(v) for v in f.drones[j].bbox) for j in keep]
        for j, r in zip(keep, drone_outcomes(det, frame, boxes, args.threshold), strict=True):
            rows.append((f.drones[j].model, float(f.drones[j].center_m[2]), r))
    if masked == 0:
        print(f"{args.frames}: no frame with drones has a segmentation mask", file=sys.stderr)
        return 2
    print(json.dumps({"frames": str(args.frames), "threshold": args.threshold,
                      "verifier": str(det.verifier.path), "depth_visible_drones": len(rows),
                      "fractions": summarize(rows)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
