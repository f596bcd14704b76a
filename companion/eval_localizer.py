"""`companion eval-localizer DIR`: score 3D localization on a FRAMESET folder (../shared/FRAMESET.md).

Each box is localized (companion.localizer) and its 3D point compared with the label's
`center_m` (the drone's geometric centre, camera optical frame). Reported per range bin of
ground-truth Z (companion.frameset.RANGE_BINS_M, as the paper's Table II) and overall:
the count, RMS and max of the depth error (Z) and of the 3D position error, the RMS of the
depth error relative to the true depth, how many boxes had no valid depth ("missed"), and
how well the localizer's covariance fits its errors (mean NEES, 3 when it is right).

Boxes come from the labels (`--boxes gt`, the default: this isolates the localizer) or from
a detector (`--boxes detector`): then only detector boxes matched to a drone (IoU >= 0.5,
greedy, highest confidence first, as eval-detector) are scored.

`--skip-truncated` leaves out drones whose labelled box touches the image border: part of
such a drone is outside the image, its centre often too, and no box method can see it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.eval_detector import match
from companion.frameset import RANGE_BINS_M, iter_frames, range_bin, read_camera, write_predictions
from companion.localizer import METHODS, Localizer
from companion.types import DepthFrame, Detection

log = logging.getLogger(__name__)


@dataclass
class MethodErrors:
    """Per-box errors of one method: ground-truth Z, Z error, 3D error and the normalised
    squared error e^T C^-1 e of the localizer's covariance C (NEES: 3 on average, and above
    the chi-square 99 % point 11.34 for 1 % of boxes, when C is right), per range bin."""

    z_true: list[float] = field(default_factory=list)
    dz: list[float] = field(default_factory=list)
    d3: list[float] = field(default_factory=list)
    nees: list[float] = field(default_factory=list)
    missed_z: list[float] = field(default_factory=list)

    def add(self, p_cam_m: np.ndarray | None, center_m: np.ndarray,
            cov_cam_m2: np.ndarray | None = None) -> None:
        if p_cam_m is None:
            self.missed_z.append(float(center_m[2]))
            return
        e = p_cam_m - center_m
        self.z_true.append(float(center_m[2]))
        self.dz.append(float(e[2]))
        self.d3.append(float(np.linalg.norm(e)))
        self.nees.append(float(e @ np.linalg.solve(cov_cam_m2, e)) if cov_cam_m2 is not None
                         else float("nan"))


CHI2_3DOF_99 = 11.345


def _stats(z: np.ndarray, dz: np.ndarray, d3: np.ndarray, nees: np.ndarray, missed: int) -> dict:
    if z.size == 0:
        return {"count": 0, "missed": missed, "rms_z_m": None, "max_z_m": None,
                "rms_z_rel": None, "rms_3d_m": None, "max_3d_m": None, "bias_z_m": None,
                "nees_mean": None, "nees_over_chi2_99": None}
    have_nees = bool(np.isfinite(nees).all())
    return {"count": int(z.size), "missed": missed,
            "rms_z_m": float(np.sqrt(np.mean(dz ** 2))), "max_z_m": float(np.max(np.abs(dz))),
            "rms_z_rel": float(np.sqrt(np.mean((dz / z) ** 2))),
            "rms_3d_m": float(np.sqrt(np.mean(d3 ** 2))), "max_3d_m": float(np.max(d3)),
            "bias_z_m": float(np.mean(dz)),
            "nees_mean": float(np.mean(nees)) if have_nees else None,
            "nees_over_chi2_99": float(np.mean(nees > CHI2_3DOF_99)) if have_nees else None}


def summarize(errors: MethodErrors) -> dict:
    """{"bins": [per RANGE_BINS_M bin], "all": {...}}; boxes beyond the last bin count in "all"."""
    z, dz, d3, nees = (np.asarray(a, float) for a in (errors.z_true, errors.dz, errors.d3, errors.nees))
    missed = np.asarray(errors.missed_z, float)
    bins = []
    for i, (lo, hi) in enumerate(RANGE_BINS_M):
        sel = np.array([range_bin(v) == i for v in z], bool)
        n_missed = int(sum(range_bin(v) == i for v in missed))
        bins.append({"range_m": [lo, hi], **_stats(z[sel], dz[sel], d3[sel], nees[sel], n_missed)})
    return {"bins": bins, "all": _stats(z, dz, d3, nees, int(missed.size))}


def _make_detector(name: str):
    if name == "classical":
        from companion.detector_classical import ClassicalDetector

        return ClassicalDetector()
    if name == "onnx":
        from companion.detector_onnx import OnnxDetector

        return OnnxDetector()
    raise ValueError(f"unknown detector {name!r} (classical | onnx)")


def touches_border(bbox: tuple[int, int, int, int], width: int, height: int) -> bool:
    return bbox[0] <= 0 or bbox[1] <= 0 or bbox[2] >= width or bbox[3] >= height


def evaluate(dir_: str | Path, methods: tuple[str, ...] = ("cluster",), boxes: str = "gt",
             detector=None, predictions: dict | None = None,
             predictions_method: str | None = None, skip_truncated: bool = False) -> dict:
    """Localize every box of `dir_` with each method and score it against `center_m`.

    `boxes` is "gt" or "detector" (then `detector` must be given). When `predictions` is a
    dict it is filled (frame name -> boxes with `center_m` from `predictions_method`, by
    default the first method) in the FRAMESET predictions format. `skip_truncated` leaves
    drones whose box touches the image border out of the scores (not out of `predictions`).
    """
    if boxes not in ("gt", "detector"):
        raise ValueError(f"boxes must be 'gt' or 'detector', got {boxes!r}")
    if boxes == "detector" and detector is None:
        raise ValueError("boxes='detector' needs a detector")
    camera, _ = read_camera(dir_)
    localizers = {m: Localizer(method=m) for m in methods}
    pred_method = predictions_method or methods[0]
    if pred_method not in localizers:
        localizers[pred_method] = Localizer(method=pred_method)
    errors = {m: MethodErrors() for m in methods}
    n_frames = n_gt = n_boxes = n_matched = n_truncated = 0
    for k, f in enumerate(iter_frames(dir_)):
        n_frames += 1
        n_gt += len(f.drones)
        frame = DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k)
        if boxes == "gt":
            dets = [Detection(d.bbox, 1.0, d.model) for d in f.drones]
            matched = list(range(len(dets)))
        else:
            dets = detector.detect(frame)
            matched = match([d.bbox for d in f.drones], [(d.bbox, d.confidence) for d in dets])
        n_boxes += len(dets)
        if skip_truncated:
            cut = {j for j, d in enumerate(f.drones) if touches_border(d.bbox, camera.width, camera.height)}
            n_truncated += len(cut)
            matched = [None if j in cut else j for j in matched]
        n_matched += sum(j is not None for j in matched)
        points = {m: [loc.locate(f.depth_m, camera, d.bbox) for d in dets]
                  for m, loc in localizers.items()}
        for m in methods:
            for p, j in zip(points[m], matched, strict=True):
                if j is not None:
                    errors[m].add(None if p is None else p.p_cam_m,
                                  np.asarray(f.drones[j].center_m, float),
                                  None if p is None else localizers[m].covariance(p, camera))
        if predictions is not None:
            predictions[f.name] = [
                {"bbox": list(d.bbox), "confidence": d.confidence,
                 **({} if p is None else {"center_m": p.p_cam_m.tolist()})}
                for d, p in zip(dets, points[pred_method], strict=True)]
    if n_frames == 0:
        raise ValueError(f"{dir_}: no readable frames")
    return {"dir": str(dir_), "boxes": boxes, "frames": n_frames, "drones": n_gt,
            "boxes_scored": n_matched, "boxes_total": n_boxes, "truncated_skipped": n_truncated,
            "methods": {m: summarize(e) for m, e in errors.items()}}


def _fmt(v: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def format_table(report: dict) -> str:
    """A readable table: one block per method, one row per range bin."""
    lines = [f"{report['dir']}: {report['frames']} frames, {report['drones']} drones, "
             f"{report['boxes_scored']} boxes scored ({report['boxes']} boxes"
             + (f", {report['truncated_skipped']} truncated left out)" if report["truncated_skipped"]
                else ")")]
    head = (f"{'method':<10} {'range m':<9} {'n':>5} {'miss':>4} {'rmsZ m':>8} {'maxZ m':>8} "
            f"{'rmsZ %':>7} {'rms3D m':>8} {'max3D m':>8} {'biasZ m':>8} {'NEES':>6}")
    lines += [head, "-" * len(head)]
    for m, s in report["methods"].items():
        for b in [*s["bins"], {"range_m": None, **s["all"]}]:
            rng = "all" if b["range_m"] is None else f"{b['range_m'][0]:g}-{b['range_m'][1]:g}"
            lines.append(f"{m:<10} {rng:<9} {b['count']:>5} {b['missed']:>4} {_fmt(b['rms_z_m']):>8} "
                         f"{_fmt(b['max_z_m']):>8} {_fmt(b['rms_z_rel'], 100, 2):>7} "
                         f"{_fmt(b['rms_3d_m']):>8} {_fmt(b['max_3d_m']):>8} {_fmt(b['bias_z_m']):>8} "
                         f"{_fmt(b['nees_mean'], 1, 2):>6}")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion eval-localizer", description=__doc__.splitlines()[0])
    p.add_argument("dir", type=Path, help="FRAMESET folder")
    p.add_argument("--method", choices=[*METHODS, "all"], default="cluster",
                   help="localization method, or all of them (default: cluster)")
    p.add_argument("--boxes", choices=["gt", "detector"], default="gt",
                   help="localize the labelled boxes (default) or a detector's matched boxes")
    p.add_argument("--detector", choices=["classical", "onnx"], default="classical",
                   help="detector for --boxes detector (default: classical)")
    p.add_argument("--predictions", type=Path, help="write the boxes with their center_m here "
                   "(with --method all, the centres are those of cluster)")
    p.add_argument("--skip-truncated", action="store_true",
                   help="leave out drones whose labelled box touches the image border")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    methods = METHODS if args.method == "all" else (args.method,)
    try:
        detector = _make_detector(args.detector) if args.boxes == "detector" else None
        preds: dict | None = {} if args.predictions else None
        report = evaluate(args.dir, methods, args.boxes, detector, preds,
                          "cluster" if args.method == "all" else args.method, args.skip_truncated)
    except (FileNotFoundError, ValueError, RuntimeError, OSError) as e:
        print(f"companion eval-localizer: {e}", file=sys.stderr)
        return 1
    if preds is not None:
        write_predictions(args.predictions, preds)
    print(json.dumps(report) if args.json else format_table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
