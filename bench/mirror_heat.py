"""Does reading each frame also mirrored help the network? AP50 with and without, on frame-sets.

The shipped detector runs its network once per scale. This script runs it a second time on the
left-right mirrored input and merges the two readings cell by cell, mirrored back: the heat by
`--merge` ("max": the larger of the two, "mean": their mean), the regression averaged (the
sub-cell x offset mirrored). Everything after the network (refinement, calibration, verifier,
combination, NMS) is unchanged, so the figure is the mirrored reading's alone. A scale whose
valid input width is not a whole number of output cells is read once (its mirrored cells
would not line up).

For each frame-set and each way it prints AP50, precision and recall at 0.7, FP per negative
frame with distractors and the median detector time, and writes every box down to 0.05 to
`--out DIR/<set>_<way>.json` (FRAMESET.md predictions), for `bench/compare_detectors.py`.

Prints one JSON object as the last line.
Usage: python bench/mirror_heat.py --frames DIR [DIR ...] [--merge max mean] [--out DIR]
       [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from companion.detector_onnx import OnnxDetector
from companion.eval_detector import evaluate
from models import encoding as enc

MERGES = ("max", "mean")


def merge_mirrored(heat: np.ndarray, reg: np.ndarray, heat_m: np.ndarray, reg_m: np.ndarray,
                   valid_cells: int, how: str) -> tuple[np.ndarray, np.ndarray]:
    """Merge the network's outputs on an input (`heat` Hg x Wg, `reg` 4 x Hg x Wg) with those on
    its mirror (`heat_m`, `reg_m`), over the first `valid_cells` columns (the padding's cells are
    left as the first reading has them). Regression channels: dx (sub-cell, 0..1), dy, log w,
    log h; mirroring maps dx to 1 - dx."""
    if how not in MERGES:
        raise ValueError(f"merge must be one of {MERGES}, got {how!r}")
    w = valid_cells
    heat, reg = heat.copy(), reg.copy()
    hm = heat_m[:, :w][:, ::-1]
    rm = reg_m[:, :, :w][:, :, ::-1].copy()
    rm[0] = 1.0 - rm[0]
    heat[:, :w] = np.maximum(heat[:, :w], hm) if how == "max" else 0.5 * (heat[:, :w] + hm)
    reg[:, :, :w] = 0.5 * (reg[:, :, :w] + rm)
    return heat, reg


class MirroredDetector(OnnxDetector):
    """`OnnxDetector` whose network also reads the mirrored input (`merge_mirrored`)."""

    merge = "max"

    def raw(self, frame, scale=1, inv=None):
        pool = self.pool_for(frame.camera.fx) * int(scale)
        x = enc.encode(frame.depth_m, self.encoding, pool, self.multiple, inv)
        grid = enc.GridSpec(pool=enc.input_pool(self.encoding, pool), stride=self.stride)
        valid_w = -(-frame.depth_m.shape[1] // grid.pool)
        heat, reg = (o[0] for o in self._sess.run(None, {self._input: x[None]}))
        if valid_w % self.stride:
            return heat[0], reg, grid
        x_m = x.copy()
        x_m[..., :valid_w] = x[..., :valid_w][..., ::-1]
        heat_m, reg_m = (o[0] for o in self._sess.run(None, {self._input: x_m[None]}))
        h, r = merge_mirrored(heat[0], reg, heat_m[0], reg_m, valid_w // self.stride, self.merge)
        return h, r, grid


def detector_for(way: str, threads: int) -> OnnxDetector:
    """"once" (the shipped detector) or a merge name (`MirroredDetector`)."""
    if way == "once":
        return OnnxDetector(None, intra_op_threads=threads)
    det = MirroredDetector(None, intra_op_threads=threads)
    det.merge = way
    return det


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, nargs="+", required=True)
    p.add_argument("--merge", nargs="+", choices=MERGES, default=["max"])
    p.add_argument("--out", type=Path, default=None, help="folder for the predictions files")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result: dict = {"sets": {}}
    for d in args.frames:
        row = {}
        for way in ["once", *args.merge]:
            preds: dict = {}
            s = evaluate(d, detector_for(way, args.threads), predictions=preds)
            row[way] = {k: s[k] for k in ("ap50", "precision", "recall",
                                          "fp_per_negative_frame_with_distractors")}
            row[way]["median_ms"] = s["latency_ms"]["median"]
            if args.out is not None:
                path = args.out / f"{d.name}_{way}.json"
                path.write_text(json.dumps({"frames": preds}))
                row[way]["predictions"] = str(path)
            print(d, way, json.dumps(row[way]), file=sys.stderr)
        result["sets"][str(d)] = row
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
