"""Is detector B really better than detector A? A paired bootstrap over frames.

Reads two predictions files (FRAMESET.md "Predictions file", as `companion eval-detector
--predictions` writes them) per frame-set, scores both by the rules of
`companion.eval_detector`, and resamples the frames with replacement (the same frames for A
and B: a paired test). With several frame-sets, each is resampled on its own and the figure is
the mean over the sets, as the model card's selection rules use it.

Reports, for AP at IoU 0.5 and recall and precision at `--threshold`: A's and B's value on the frames as they
are, B - A, its 95 % interval over the resamples, and the share of resamples in which B - A is
not above 0. Assumes the frames of a set are independent draws (the generator draws each frame
from its own seed) and that both files hold every box above the same floor.

Prints one JSON object as the last line.
Usage: python bench/compare_detectors.py --frames DIR [DIR ...] --a PRED [PRED ...]
       --b PRED [PRED ...] [--n 2000] [--seed 0] [--threshold 0.7]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from companion.eval_detector import CONF_REPORT, FrameResult, average_precision, score_labelled, scored_boxes
from companion.frameset import iter_frames, read_predictions


def score_file(frames_dir: Path, predictions: Path) -> list[FrameResult]:
    """Every frame of `frames_dir` scored against the boxes `predictions` holds for it (a frame
    the file lacks is an error: the file must cover the whole set)."""
    found = read_predictions(predictions)
    out = []
    for f in iter_frames(frames_dir):
        if f.name not in found:
            raise ValueError(f"{predictions}: no entry for frame {f.name} of {frames_dir}")
        out.append(score_labelled(f, [_box(p, predictions, f.name) for p in found[f.name]]))
    if not out:
        raise ValueError(f"{frames_dir}: no readable frames")
    return out


def _box(p: dict, predictions: Path, name: str) -> tuple[tuple[int, int, int, int], float]:
    """One predicted box as (bbox, confidence); a malformed one is an error naming its frame."""
    try:
        bbox, conf = [float(v) for v in p["bbox"]], float(p["confidence"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{predictions}: frame {name}: a box needs 'bbox' and 'confidence' ({e})") from e
    if len(bbox) != 4 or not np.all(np.isfinite([*bbox, conf])):
        raise ValueError(f"{predictions}: frame {name}: bad box {p!r} (4 finite numbers and a confidence)")
    x0, y0, x1, y1 = (int(round(v)) for v in bbox)
    return (x0, y0, x1, y1), conf


def _recall_precision(results: list[FrameResult], threshold: float) -> tuple[float, float]:
    """Recall and precision of the boxes at or above `threshold` (ignored boxes left out; no
    box at all counts as precision 1)."""
    conf, is_tp, n_gt = scored_boxes(results)
    kept = conf >= threshold
    tp = int(np.count_nonzero(is_tp & kept))
    fp = int(np.count_nonzero(kept)) - tp
    return (tp / n_gt if n_gt else 0.0), (tp / (tp + fp) if tp + fp else 1.0)


METRICS = ("ap50", "recall", "precision")


def metrics(results: list[FrameResult], threshold: float) -> np.ndarray:
    """(AP50, recall, precision at `threshold`) of a list of scored frames."""
    return np.array([average_precision(results)[0], *_recall_precision(results, threshold)])


def paired_bootstrap(sets_a: list[list[FrameResult]], sets_b: list[list[FrameResult]], n: int,
                     seed: int, threshold: float) -> dict:
    """The mean over sets of each metric for A and B, and B - A over `n` paired resamples."""
    rng = np.random.default_rng(seed)
    for a, b in zip(sets_a, sets_b, strict=True):
        if [r.name for r in a] != [r.name for r in b]:
            raise ValueError("A and B must be scored on the same frames")
    value_a = np.mean([metrics(a, threshold) for a in sets_a], axis=0)
    value_b = np.mean([metrics(b, threshold) for b in sets_b], axis=0)
    diffs = np.zeros((n, len(METRICS)))
    for k in range(n):
        per_set = []
        for a, b in zip(sets_a, sets_b, strict=True):
            idx = rng.integers(0, len(a), len(a))
            per_set.append(metrics([b[i] for i in idx], threshold) - metrics([a[i] for i in idx], threshold))
        diffs[k] = np.mean(per_set, axis=0)
    out = {}
    for m, name in enumerate(METRICS):
        lo, hi = np.percentile(diffs[:, m], [2.5, 97.5])
        out[name] = {"a": round(float(value_a[m]), 5), "b": round(float(value_b[m]), 5),
                     "b_minus_a": round(float(value_b[m] - value_a[m]), 5),
                     "ci95": [round(float(lo), 5), round(float(hi), 5)],
                     "share_not_better": round(float(np.mean(diffs[:, m] <= 0)), 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, nargs="+", required=True)
    p.add_argument("--a", type=Path, nargs="+", required=True, help="predictions of A, one per --frames")
    p.add_argument("--b", type=Path, nargs="+", required=True, help="predictions of B, one per --frames")
    p.add_argument("--n", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threshold", type=float, default=CONF_REPORT)
    args = p.parse_args(argv)
    if not len(args.frames) == len(args.a) == len(args.b):
        p.error("give one --a and one --b predictions file per --frames folder")
    if args.n < 1:
        p.error("--n must be at least 1")
    try:
        sets_a = [score_file(d, f) for d, f in zip(args.frames, args.a, strict=True)]
        sets_b = [score_file(d, f) for d, f in zip(args.frames, args.b, strict=True)]
        report = paired_bootstrap(sets_a, sets_b, args.n, args.seed, args.threshold)
    except (OSError, ValueError, KeyError) as e:
        print(f"compare_detectors: {e}", file=sys.stderr)
        return 2
    report.update({"threshold": args.threshold, "frames": [str(d) for d in args.frames],
                   "a": [str(f) for f in args.a], "b": [str(f) for f in args.b],
                   "resamples": args.n, "seed": args.seed})
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
