"""`companion eval-detector DIR`: score a detector on a FRAMESET folder (../shared/FRAMESET.md).

Scoring rules (FRAMESET.md): per box, a prediction is a true positive when its IoU with a not
yet matched ground-truth box is >= 0.5, greedily, highest confidence first; range bins are by
ground-truth Z (companion.frameset.RANGE_BINS_M). Choices of ours, stated so others can
reproduce the numbers:

- A prediction that matches no drone but lies mostly (>= half its area) inside a frame's
  ``"ignore"`` box (drones the generator judged too small or too hidden to demand) is
  dropped: neither a true nor a false positive. Frames without that key ignore nothing.
- Per-bin precision: a matched prediction takes its drone's bin; an unmatched one takes the
  bin of the median valid depth inside its box (what a localizer would report).
- AP: area under the all-points interpolated precision-recall curve (VOC 2010+).
- Frame level (the paper's): a frame with a drone is a true positive when at least one
  drone in it is found, else a false negative; a frame with boxes none of which matches a
  drone is a false positive.
- Negatives: frames with no drone; "with distractors" are those whose labels list a
  non-empty ``"distractors"`` key.
- Latency: wall time of the detector's call per frame (perf_counter), after one warm-up.
- Depth-visible drones (an extra, not a FRAMESET rule): where a frame has a segmentation
  mask, each drone is also judged by `companion.visibility` (did it leave a trace in the depth
  map that stands out from its background?), and ``"depth_visible"`` reports the recall on
  those drones alone, overall and per range bin, and the share of drones that are. Everything
  else counts every labelled drone.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.detector import iou
from companion.detector_onnx import DEFAULT_PROVIDERS, parse_providers
from companion.frameset import (
    RANGE_BINS_M,
    LabelledFrame,
    iter_frames,
    range_bin,
    range_bin_label,
    read_camera,
    write_predictions,
)
from companion.types import DepthFrame
from companion.visibility import frame_visibility

log = logging.getLogger(__name__)

IOU_MATCH = 0.5
CONF_REPORT = 0.7
CONF_FLOOR = 0.05


@dataclass
class FrameResult:
    """One frame's ground truth and predictions, matched."""

    name: str
    gt_z_m: list[float]
    gt_model: list[str]
    pred_conf: list[float]
    pred_match: list[int | None]  # ground-truth index or None
    pred_bin: list[int | None]
    pred_ignored: list[bool]
    distractors: bool
    gt_visible: list[bool | None] | None = None  # depth-visible per drone; None: no mask


def match(gt: list[tuple[int, int, int, int]], preds: list[tuple[tuple[int, int, int, int], float]]
          ) -> list[int | None]:
    """Greedy matching, highest confidence first: index of the matched ground truth or None.

    Each prediction takes the unmatched ground-truth box it overlaps most, if IoU >= 0.5.
    """
    taken = [False] * len(gt)
    out: list[int | None] = [None] * len(preds)
    for i in sorted(range(len(preds)), key=lambda i: -preds[i][1]):
        best, best_iou = None, IOU_MATCH
        for j, g in enumerate(gt):
            if not taken[j]:
                v = iou(preds[i][0], g)
                if v >= best_iou:
                    best, best_iou = j, v
        if best is not None:
            taken[best] = True
            out[i] = best
    return out


def _inside_fraction(box: tuple[int, int, int, int], region: tuple[float, ...]) -> float:
    iw = min(box[2], region[2]) - max(box[0], region[0])
    ih = min(box[3], region[3]) - max(box[1], region[1])
    area = (box[2] - box[0]) * (box[3] - box[1])
    return float(iw * ih / area) if iw > 0 and ih > 0 and area > 0 else 0.0


def _box_range_m(depth_m: np.ndarray, box: tuple[int, int, int, int]) -> float:
    patch = depth_m[box[1]:box[3], box[0]:box[2]]
    with np.errstate(invalid="ignore"):
        v = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(v)) if v.size else float("inf")


def score_frame(name: str, depth_m: np.ndarray, gt: list[tuple[tuple[int, int, int, int], float, str]],
                preds: list[tuple[tuple[int, int, int, int], float]], ignore: list[tuple[float, ...]],
                distractors: bool, gt_visible: list[bool | None] | None = None) -> FrameResult:
    """Match one frame's predictions (bbox, confidence) against its drones (bbox, Z, model)."""
    m = match([g[0] for g in gt], preds)
    bins: list[int | None] = []
    ignored: list[bool] = []
    for (box, _), j in zip(preds, m, strict=True):
        if j is not None:
            bins.append(range_bin(gt[j][1]))
            ignored.append(False)
        else:
            bins.append(range_bin(_box_range_m(depth_m, box)))
            ignored.append(any(_inside_fraction(box, r) >= 0.5 for r in ignore))
    return FrameResult(name, [g[1] for g in gt], [g[2] for g in gt], [p[1] for p in preds], m, bins,
                       ignored, distractors, gt_visible)


def score_labelled(f: LabelledFrame, preds: list[tuple[tuple[int, int, int, int], float]],
                   gt_visible: list[bool | None] | None = None) -> FrameResult:
    """`score_frame` of a labelled frame: its drones, "ignore" regions and distractor flag."""
    gt = [(d.bbox, d.center_m[2], d.model) for d in f.drones]
    ignore = [tuple(b) for b in f.extra.get("ignore", [])]
    return score_frame(f.name, f.depth_m, gt, preds, ignore, bool(f.extra.get("distractors")), gt_visible)


def scored_boxes(results: list[FrameResult]) -> tuple[np.ndarray, np.ndarray, int]:
    """(confidence, is-true-positive) of every box not in an "ignore" region, in frame order,
    and the number of drones in all the frames."""
    conf, tp = [], []
    for r in results:
        for c, j, ign in zip(r.pred_conf, r.pred_match, r.pred_ignored, strict=True):
            if not ign:
                conf.append(c)
                tp.append(j is not None)
    return np.asarray(conf, dtype=np.float64), np.asarray(tp, dtype=bool), sum(len(r.gt_z_m) for r in results)


def average_precision(results: list[FrameResult]) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """AP at IoU 0.5 and the curve (recall, precision, confidence), all-points interpolation."""
    conf, tp, n_gt = scored_boxes(results)
    if n_gt == 0 or not conf.size:
        return 0.0, np.zeros(0), np.zeros(0), np.zeros(0)
    order = np.argsort(-conf, kind="stable")
    c = conf[order]
    t = tp.astype(np.float64)[order]
    ctp, cfp = np.cumsum(t), np.cumsum(1.0 - t)
    recall, precision = ctp / n_gt, ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], recall, [recall[-1]]])
    mpre = np.concatenate([[1.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    ap = float(np.sum((mrec[1:] - mrec[:-1]) * mpre[1:]))
    return ap, recall, precision, c


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 5) if b else None


def summarize(results: list[FrameResult], threshold: float = CONF_REPORT) -> dict:
    """Every figure of the module docstring at confidence `threshold`."""
    nb = len(RANGE_BINS_M)
    c = {"tp": 0, "fp": 0, "f_tp": 0, "f_fp": 0, "f_fn": 0, "neg": 0, "neg_fp": 0,
         "negd": 0, "negd_fp": 0}
    bin_tp, bin_fp, bin_gt, bin_found = [0] * nb, [0] * nb, [0] * nb, [0] * nb
    model_gt: dict[str, int] = {}
    model_found: dict[str, int] = {}
    vis_gt, vis_found = [0] * nb, [0] * nb
    vis = {"judged": 0, "visible": 0, "found": 0}
    for r in results:
        found: set[int] = set()
        frame_fp = 0
        for conf, j, b, ign in zip(r.pred_conf, r.pred_match, r.pred_bin, r.pred_ignored, strict=True):
            if conf < threshold or ign:
                continue
            if j is not None:
                found.add(j)
                c["tp"] += 1
            else:
                frame_fp += 1
                c["fp"] += 1
            if b is not None:
                (bin_tp if j is not None else bin_fp)[b] += 1
        c["f_tp"] += bool(r.gt_z_m) and bool(found)
        c["f_fn"] += bool(r.gt_z_m) and not found
        c["f_fp"] += frame_fp > 0 and not found
        for j, (z, mdl) in enumerate(zip(r.gt_z_m, r.gt_model, strict=True)):
            b = range_bin(z)
            if b is not None:
                bin_gt[b] += 1
                bin_found[b] += j in found
            model_gt[mdl] = model_gt.get(mdl, 0) + 1
            model_found[mdl] = model_found.get(mdl, 0) + (j in found)
            v = r.gt_visible[j] if r.gt_visible is not None else None
            if v is not None:
                vis["judged"] += 1
                if v:
                    vis["visible"] += 1
                    vis["found"] += j in found
                    if b is not None:
                        vis_gt[b] += 1
                        vis_found[b] += j in found
        if not r.gt_z_m:
            c["neg"] += 1
            c["neg_fp"] += frame_fp
            c["negd"] += r.distractors
            c["negd_fp"] += frame_fp if r.distractors else 0
    bins = {range_bin_label(i): {"drones": bin_gt[i], "recall": _ratio(bin_found[i], bin_gt[i]),
                                 "precision": _ratio(bin_tp[i], bin_tp[i] + bin_fp[i])}
            for i in range(len(RANGE_BINS_M))}
    n_gt = sum(len(r.gt_z_m) for r in results)
    ap, _, _, _ = average_precision(results)
    out = {
        "frames": len(results), "drones": n_gt, "threshold": threshold,
        "precision": _ratio(c["tp"], c["tp"] + c["fp"]), "recall": _ratio(c["tp"], n_gt),
        "ap50": round(ap, 5), "tp": c["tp"], "fp": c["fp"], "by_range_m": bins,
        "by_model": {m: {"drones": n, "recall": _ratio(model_found[m], n)}
                     for m, n in sorted(model_gt.items())},
        "frame_precision": _ratio(c["f_tp"], c["f_tp"] + c["f_fp"]),
        "frame_recall": _ratio(c["f_tp"], c["f_tp"] + c["f_fn"]),
        "negative_frames": c["neg"], "fp_per_negative_frame": _ratio(c["neg_fp"], c["neg"]),
        "negative_frames_with_distractors": c["negd"],
        "fp_per_negative_frame_with_distractors": _ratio(c["negd_fp"], c["negd"]),
    }
    if vis["judged"]:
        out["depth_visible"] = {
            "judged": vis["judged"], "visible_share": _ratio(vis["visible"], vis["judged"]),
            "drones": vis["visible"], "recall": _ratio(vis["found"], vis["visible"]),
            "by_range_m": {range_bin_label(i): {"drones": vis_gt[i],
                                                "recall": _ratio(vis_found[i], vis_gt[i])}
                           for i in range(len(RANGE_BINS_M))}}
    return out


def _make_detector(name: str, model: Path | None, threads: int, verifier: str = "auto",
                   providers: tuple[str, ...] = DEFAULT_PROVIDERS):
    if name == "onnx":
        from companion.detector_onnx import OnnxDetector

        ver = None if verifier == "none" else verifier
        # model None: the shipped network for these providers (int8 on CPU, float on a GPU)
        return OnnxDetector(model, intra_op_threads=threads, verifier=ver, providers=providers)
    if name == "classical":
        from companion.detector_classical import ClassicalDetector

        return ClassicalDetector()
    raise ValueError(f"unknown detector {name!r} (onnx | classical)")


def _detect_floor(detector, frame: DepthFrame, floor: float):
    """All boxes down to `floor` when the detector can (ONNX); else what it reports."""
    if hasattr(detector, "detect_all"):
        return detector.detect_all(frame, floor)
    return detector.detect(frame)


def evaluate(dir_: str | Path, detector, threshold: float = CONF_REPORT, floor: float = CONF_FLOOR,
             predictions: dict | None = None, progress: bool = False) -> dict:
    """Run `detector` over every frame of `dir_` and return the summary (plus latency and the
    PR curve under "pr_curve"). Fills `predictions` (name -> boxes) when given."""
    from tqdm import tqdm

    camera, _ = read_camera(dir_)
    results: list[FrameResult] = []
    times: list[float] = []
    warm = False
    frames = iter_frames(dir_)
    for k, f in enumerate(tqdm(frames, disable=not progress, desc="eval", file=sys.stderr)):
        frame = DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k)
        if not warm:
            _detect_floor(detector, frame, floor)
            warm = True
        t0 = time.perf_counter()
        dets = _detect_floor(detector, frame, floor)
        times.append(time.perf_counter() - t0)
        preds = [(d.bbox, d.confidence) for d in dets if d.confidence >= floor]
        if predictions is not None:
            predictions[f.name] = [{"bbox": list(b), "confidence": c} for b, c in preds]
        seen = frame_visibility(f.depth_m, f.seg, f.drones, camera.fx, camera.baseline_m)
        results.append(score_labelled(f, preds, seen))
    if not results:
        raise ValueError(f"{dir_}: no readable frames")
    out = summarize(results, threshold)
    ms = 1000.0 * np.asarray(times)
    out["latency_ms"] = {"median": round(float(np.median(ms)), 3),
                         "p99": round(float(np.percentile(ms, 99)), 3)}
    _, rec, prec, conf = average_precision(results)
    out["pr_curve"] = {"recall": rec.tolist(), "precision": prec.tolist(), "confidence": conf.tolist()}
    return out


def plot_pr(report: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pr = report["pr_curve"]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(pr["recall"], pr["precision"], lw=1.5)
    conf = np.asarray(pr["confidence"])
    if conf.size:
        k = int(np.searchsorted(-conf, -report["threshold"], side="right")) - 1
        if k >= 0:
            ax.plot([pr["recall"][k]], [pr["precision"][k]], "o",
                    label=f"confidence {report['threshold']:g}")
            ax.legend(loc="lower left")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{title}: AP50 = {report['ap50']:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="companion eval-detector", description="score a detector on a frame-set")
    p.add_argument("dir", type=Path)
    p.add_argument("--detector", default="onnx", choices=("onnx", "classical"))
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped one)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--providers", type=parse_providers, default=DEFAULT_PROVIDERS, metavar="A,B,...",
                   help="onnxruntime execution providers, in order of preference (default: CPU)")
    p.add_argument("--verifier", default="auto",
                   help="box verifier: a path, 'none', or 'auto' (the shipped one with the shipped model)")
    p.add_argument("--threshold", type=float, default=CONF_REPORT)
    p.add_argument("--floor", type=float, default=CONF_FLOOR, help="lowest confidence kept")
    p.add_argument("--predictions", type=Path, default=None, help="write every box found here")
    p.add_argument("--plot", type=Path, default=None, help="precision-recall PNG (default: DIR/pr_<det>.png)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        detector = _make_detector(args.detector, args.model, args.threads, args.verifier, args.providers)
        preds: dict = {}
        report = evaluate(args.dir, detector, args.threshold, args.floor, preds, progress=not args.json)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"eval-detector: {e}", file=sys.stderr)
        return 2
    if args.predictions is not None:
        write_predictions(args.predictions, preds)
    plot = args.plot or (args.dir / f"pr_{args.detector}.png")
    try:
        plot_pr(report, plot, f"{args.detector} on {args.dir.name}")
    except OSError as e:
        log.warning("could not write the plot %s: %s", plot, e)
    report.pop("pr_curve")
    report["detector"] = args.detector
    if hasattr(detector, "model_path"):  # which files were scored: the default depends on the providers
        verifier = getattr(detector, "verifier", None)
        report["model"] = str(detector.model_path)
        report["verifier"] = str(verifier.path) if verifier is not None else None
    report["plot"] = str(plot)
    if args.json:
        print(json.dumps(report))
    else:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
