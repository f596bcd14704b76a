"""Where the shipped ONNX detector spends a frame: milliseconds per stage, median over frames.

Wraps, for the duration of the run, the functions `OnnxDetector.detect` calls (frame checks,
inverse depth, encoding, the network's onnxruntime run, heat-map decoding, NMS, box
refinement, the verifier's crops and its onnxruntime run) with timers, and reports each
stage's total per frame (median, mean, p99) beside the whole `detect` call; `other` is what
the stages leave of it (Python glue, calibration, the combination). The timers cost about a
microsecond a call, so the stages add up to slightly more than an untimed frame.

Frames: a FRAMESET folder (`--frames DIR`) or generated held-out-airframe frames, as in
bench/detector.py. Prints one JSON object as the last line.
Usage: python bench/detector_stages.py [--frames DIR] [--n 200] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detector import _frames, _stats  # noqa: E402  (bench/detector.py: the same inputs and figures)

import companion.detector_onnx as det_mod  # noqa: E402
from companion import verifier as ver_mod  # noqa: E402
from companion.types import DepthFrame, camera_preset  # noqa: E402
from models import encoding as enc  # noqa: E402

# (module, attribute, stage): the module-level functions the detector looks up at call time
STAGES = ((det_mod, "validate_frame", "validate"), (enc, "inverse_depth", "inverse_depth"),
          (enc, "encode", "encode"), (enc, "decode_heatmap", "decode"), (det_mod, "nms_boxes", "nms"),
          (det_mod, "refine_box", "refine"), (ver_mod, "crop_batch", "verifier_crops"))


def _timed(fn: Callable, stage: str, acc: dict[str, float]) -> Callable:
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[stage] += time.perf_counter() - t0
    return wrapper


@contextmanager
def timers(detector: det_mod.OnnxDetector, acc: dict[str, float]):
    """Time every stage of `detector` into `acc` (seconds by stage) while inside."""
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in STAGES]
    sessions = [(detector, "network")] + ([(detector.verifier, "verifier_net")] if detector.verifier else [])
    saved_runs = [(obj._sess, obj._sess.run) for obj, _ in sessions]
    try:
        for mod, name, stage in STAGES:
            setattr(mod, name, _timed(getattr(mod, name), stage, acc))
        for obj, stage in sessions:
            obj._sess.run = _timed(obj._sess.run, stage, acc)
        yield acc
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)
        for sess, run in saved_runs:
            sess.run = run


def _stats_mean(ms: list[float]) -> dict:
    """bench/detector.py's median and p99, and the mean (stage means add up; medians do not)."""
    return {**_stats(np.asarray(ms)), "mean": round(float(np.mean(ms)), 3)}


def setup(doc: str, argv: list[str] | None
          ) -> tuple[argparse.Namespace, list[DepthFrame], det_mod.OnnxDetector]:
    """The options (--frames, --n, --threads), frames and warmed-up shipped detector of a
    benchmark of the detector's stages (this one and bench/box_stages.py)."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--frames", type=Path, default=None, help="FRAMESET folder (default: generated)")
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    cam = camera_preset("zed-vga")
    depths = _frames(args.frames, args.n)
    frames = [DepthFrame(t_ns=i, depth_m=d, camera=cam, seq=i) for i, d in enumerate(depths)]
    detector = det_mod.OnnxDetector(intra_op_threads=args.threads)
    for f in frames[:10]:
        detector.detect(f)
    return args, frames, detector


def main(argv: list[str] | None = None) -> int:
    args, frames, detector = setup(__doc__, argv)
    per_stage: dict[str, list[float]] = defaultdict(list)
    total: list[float] = []
    for f in frames:
        acc: dict[str, float] = defaultdict(float)
        with timers(detector, acc):
            t0 = time.perf_counter()
            detector.detect(f)
            total.append(1e3 * (time.perf_counter() - t0))
        for _, _, stage in STAGES:
            per_stage[stage].append(1e3 * acc[stage])
        for stage in ("network", "verifier_net"):
            per_stage[stage].append(1e3 * acc[stage])
        # the timed stages do not nest (none calls another), so what they leave is the glue
        per_stage["other"].append(total[-1] - sum(1e3 * v for v in acc.values()))
    out = {"frames": len(frames), "threads": args.threads, "detect_ms": _stats_mean(total),
           "stages_ms": {k: _stats_mean(v) for k, v in per_stage.items()}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
