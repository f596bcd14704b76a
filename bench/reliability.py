"""Is a detector's confidence honest on a frame-set? Precision by confidence bin, and recall at
fixed precision.

Reads a predictions file (FRAMESET.md "Predictions file", as `companion eval-detector
--predictions` writes it) and its frame-set, scores every box by the rules of
`companion.eval_detector` (IoU >= 0.5, greedy, highest confidence first; boxes inside an
"ignore" region left out), and reports:
- per confidence bin: the boxes in it and the share of them that are true positives (a
  calibrated confidence c has a precision near c in its bin);
- for each precision level: the highest recall at which the boxes at or above some threshold
  reach that precision, and that threshold.

If precision in each bin tracks the bin's confidence, no threshold or re-calibration moves
recall at a given precision: only a better ranking does. Assumes the file holds every box above
one floor (0.05 for `companion eval-detector`).

Prints one JSON object as the last line.
Usage: python bench/reliability.py --frames DIR --pred PRED [--edges 0.05 0.1 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_detectors import score_file  # noqa: E402

from companion.eval_detector import scored_boxes  # noqa: E402

DEFAULT_EDGES = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
PRECISION_LEVELS = (0.99, 0.95, 0.9, 0.8)


def precision_by_bin(conf: np.ndarray, tp: np.ndarray, edges: list[float]) -> list[dict]:
    """Boxes and their precision in each [edge_k, edge_k+1) bin, the last bin open above."""
    out = []
    for lo, hi in zip(edges, [*edges[1:], np.inf], strict=True):
        m = (conf >= lo) & (conf < hi)
        out.append({"from": lo, "boxes": int(m.sum()),
                    "precision": round(float(tp[m].mean()), 4) if m.any() else None})
    return out


def recall_at_precision(conf: np.ndarray, tp: np.ndarray, n_drones: int,
                        levels: tuple[float, ...] = PRECISION_LEVELS) -> dict[str, dict | None]:
    """Per precision level: the largest recall of a confidence threshold whose boxes reach it
    (None when no threshold does). A threshold keeps every box at or above it, so boxes of equal
    confidence are kept or dropped together."""
    order = np.argsort(-conf, kind="stable")
    hits = np.cumsum(tp[order])
    precision = hits / np.arange(1, len(order) + 1)
    recall = hits / n_drones if n_drones else np.zeros(len(order))
    ends = np.r_[conf[order][1:] != conf[order][:-1], True]  # last box of each confidence
    out: dict[str, dict | None] = {}
    for p in levels:
        ok = np.flatnonzero((precision >= p) & ends)
        if ok.size == 0:
            out[str(p)] = None
            continue
        k = ok[np.argmax(recall[ok])]
        out[str(p)] = {"recall": round(float(recall[k]), 4), "threshold": round(float(conf[order][k]), 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, required=True, help="FRAMESET folder")
    p.add_argument("--pred", type=Path, required=True, help="its predictions file")
    p.add_argument("--edges", type=float, nargs="+", default=list(DEFAULT_EDGES),
                   help="lower edges of the confidence bins (sorted; boxes below the first are left out)")
    args = p.parse_args(argv)
    edges = sorted(args.edges)
    try:
        conf, tp, n = scored_boxes(score_file(args.frames, args.pred))
    except (OSError, ValueError, KeyError) as e:
        print(f"reliability: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"frames": str(args.frames), "predictions": str(args.pred), "drones": n,
                      "boxes": int(conf.size), "bins": precision_by_bin(conf, tp, edges),
                      "recall_at_precision": recall_at_precision(conf, tp, n)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
