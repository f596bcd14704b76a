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
  which one holds a drone back;
- `depth_blob_iou50`: the pixels within `BLOB_TOL_PX` of the drone's true disparity, inside its
  labelled box grown by half its size on each side, span a box with IoU >= 0.5 with the
  label: the depth map itself puts the drone where the label does (a ceiling that no detector
  boxing what the depth shows can pass; background at the drone's depth counts as drone).

Fractions per range bin and per airframe. Prints one JSON object as the last line.
Usage: python bench/detector_losses.py --frames DIR [--threshold 0.7] [--model PATH] [--verifier PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from companion.detector import iou, logit
from companion.detector_onnx import DEFAULT_MODEL, OnnxDetector
from companion.frameset import RANGE_BINS_M, iter_frames, range_bin, read_camera
from companion.types import DepthFrame
from companion.verifier import combine
from companion.visibility import disparity_px, frame_visibility

KEYS = ("candidate_iou50", "candidate_iou30", "final", "final_given_candidate", "own_box",
        "own_box_reboxed_iou50", "own_box_verifier_alone", "network_at_threshold", "depth_blob_iou50")
BLOB_TOL_PX = 0.5  # disparity tolerance of `depth_blob_box`


def depth_blob_box(depth_m: np.ndarray, box: tuple[int, int, int, int], z_m: float, fx_px: float,
                   baseline_m: float, tol_px: float = BLOB_TOL_PX) -> tuple[int, int, int, int] | None:
    """Box of the pixels whose disparity (`companion.visibility.disparity_px`) is within `tol_px`
    of the drone's at `z_m`, searched in `box` grown by half its width / height on each side;
    None if there are none."""
    h, w = depth_m.shape
    bw, bh = box[2] - box[0], box[3] - box[1]
    x0, y0 = max(0, int(box[0] - bw / 2)), max(0, int(box[1] - bh / 2))
    x1, y1 = min(w, int(box[2] + bw / 2)), min(h, int(box[3] + bh / 2))
    disp = disparity_px(depth_m[y0:y1, x0:x1], fx_px, baseline_m)
    near = (disp > 0) & (np.abs(disp - fx_px * baseline_m / z_m) <= tol_px)
    if not near.any():
        return None
    ys, xs = np.nonzero(near)
    return (x0 + int(xs.min()), y0 + int(ys.min()), x0 + int(xs.max()) + 1, y0 + int(ys.max()) + 1)


def drone_outcomes(det: OnnxDetector, frame: DepthFrame, boxes: list[tuple[int, int, int, int]],
                   z_m: list[float], threshold: float) -> list[dict[str, bool]]:
    """The outcomes of KEYS for each labelled box (its drone at depth `z_m`) of one frame."""
    cands = det.candidates(frame, det.candidate_floor)
    finals = det.detect_all(frame, threshold)
    own_logit, own_reboxed = det.verifier.run(frame.depth_m, boxes, frame.camera)
    out = []
    for g, z, lv, rb in zip(boxes, z_m, own_logit, own_reboxed, strict=True):
        overlaps = [(iou(b, g), c) for b, c in cands]
        best = max((o for o, _ in overlaps), default=0.0)
        conf30 = max((c for o, c in overlaps if o >= 0.3), default=det.candidate_floor)
        own = float(combine(np.array([conf30]), np.array([lv]), *det.verifier.weights)[0])
        found = any(iou(d.bbox, g) >= 0.5 for d in finals)
        blob = depth_blob_box(frame.depth_m, g, z, frame.camera.fx, frame.camera.baseline_m)
        out.append({"candidate_iou50": best >= 0.5, "candidate_iou30": best >= 0.3, "final": found,
                    "final_given_candidate": found if best >= 0.5 else None,
                    "own_box": own >= threshold, "own_box_reboxed_iou50": iou(rb, g) >= 0.5,
                    "own_box_verifier_alone": lv >= logit(threshold),
                    "network_at_threshold": conf30 >= threshold,
                    "depth_blob_iou50": blob is not None and iou(blob, g) >= 0.5})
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
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="ONNX network (default: shipped)")
    p.add_argument("--verifier", default="auto", help="a path, or 'auto' (the shipped one)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    det = OnnxDetector(args.model, intra_op_threads=args.threads, verifier=args.verifier)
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
        z_m = [float(f.drones[j].center_m[2]) for j in keep]
        for j, r in zip(keep, drone_outcomes(det, frame, boxes, z_m, args.threshold), strict=True):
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
