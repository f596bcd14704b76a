"""The detector's per-box stages (the verifier's crop, the box refinement and their nearest dense
depth) against the plain forms sessions 4-17 ran, which live here: timed by window size, and the
whole detector with either, alternated frame by frame in one process.

Session 18 made those stages faster for near drones and large boxes without changing what the
shipped verifier sees: `companion.box_refine.nearest_dense_depth` finds its run through a depth
histogram instead of one full sort, `refine_box` counts labels by `np.bincount`, and
`companion.verifier.crop_features` builds a window by OpenCV calls and, past
LARGE_WINDOW_PATCHES patch sides, resamples it from its image part alone. The plain forms
below are what the tests hold the fast ones to: the same numbers to the bit, but for the
largest windows, equal to within float rounding.

Frames: a FRAMESET folder (`--frames DIR`) or generated held-out-airframe frames, as in
bench/detector.py. Prints one JSON object as the last line.
Usage: python bench/box_stages.py [--frames DIR] [--n 200] [--threads 2]
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager, nullcontext
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detector_stages import _stats_mean, setup  # noqa: E402  (the same inputs, detector and figures)

from companion import box_refine, verifier  # noqa: E402
from companion.types import CameraModel, DepthFrame  # noqa: E402


def nearest_dense_depth_plain(z: np.ndarray, min_count: int) -> float | None:
    """`box_refine.nearest_dense_depth` by one full sort (sessions 4-17)."""
    zs = np.sort(z)
    if zs.size < min_count:
        return None
    hi = np.searchsorted(zs, zs + 0.3, side="right")
    dense = np.nonzero(hi - np.arange(zs.size) >= min_count)[0]
    if dense.size == 0:
        return None
    i = int(dense[0])
    run = zs[i:hi[i]]
    m = run.size // 2
    return float(run[m] if run.size % 2 else (run[m - 1] + run[m]) / 2)


def largest_component_plain(labels: np.ndarray) -> int:
    """`box_refine.largest_component` by np.unique (sessions 4-17)."""
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    return int(ids[np.argmax(counts)]) if ids.size else 0


def crop_features_plain(depth_m: np.ndarray, bbox: tuple[int, int, int, int], camera: CameraModel,
                        patch_px: int = verifier.PATCH_PX) -> tuple[np.ndarray, np.ndarray]:
    """`verifier.crop_features` as sessions 4-17 computed it (what the shipped verifier was
    trained on): each channel over the whole window, numpy's masked division, resized alone."""
    height, width = depth_m.shape
    wx0, wy0, n = verifier.crop_window(bbox)
    x0, y0, x1, y1 = bbox
    z_ref, valid_frac = box_refine.box_reference_depth(depth_m, bbox, camera)  # plain inside plain_stages
    inv = np.zeros((n, n), np.float32)
    state = np.full((n, n), -1.0, np.float32)
    relief = np.ones((n, n), np.float32)
    sx0, sy0, sx1, sy1 = max(0, wx0), max(0, wy0), min(width, wx0 + n), min(height, wy0 + n)
    if sx1 > sx0 and sy1 > sy0:
        win = depth_m[sy0:sy1, sx0:sx1]
        ok = camera.valid_depth(win)
        ref = np.float32(z_ref if z_ref is not None else 1.0)
        dst = inv[sy0 - wy0:sy1 - wy0, sx0 - wx0:sx1 - wx0]
        np.divide(ref, win, out=dst, where=ok)
        np.clip(dst, 0.0, 3.0, out=dst)
        state[sy0 - wy0:sy1 - wy0, sx0 - wx0:sx1 - wx0] = ok
        side_m = max(1, x1 - x0, y1 - y0) * float(ref) / camera.fx
        rel = relief[sy0 - wy0:sy1 - wy0, sx0 - wx0:sx1 - wx0]
        np.divide(win - ref, np.float32(side_m), out=rel, where=ok)
        np.clip(rel, -1.0, 1.0, out=rel)
    patch = np.stack([cv2.resize(c, (patch_px, patch_px), interpolation=cv2.INTER_AREA)
                      for c in (inv, state, relief)])
    edge = float(x0 <= 0 or y0 <= 0 or x1 >= width or y1 >= height)
    log_z = float(np.log((z_ref if z_ref is not None else 10.0) / 10.0))
    return patch.astype(np.float32), np.array([log_z, valid_frac, edge], np.float32)


# (module, attribute, plain form): what the detector's stages call, swapped by `plain_stages`;
# `refine_box` and `box_reference_depth` themselves run unchanged on the plain pieces
SWAPS = ((verifier, "crop_features", crop_features_plain),
         (box_refine, "nearest_dense_depth", nearest_dense_depth_plain),
         (box_refine, "largest_component", largest_component_plain))


@contextmanager
def plain_stages():
    """The detector (and `box_refine.refine_box`, `verifier.crop_features`) runs the plain forms
    while inside."""
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in SWAPS]
    try:
        for mod, name, fn in SWAPS:
            setattr(mod, name, fn)
        yield
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)


def _best_ms(fn: Callable, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


WINDOW_BINS = ((0, 48), (48, 96), (96, 192), (192, 288), (288, 576), (576, 10_000))


def per_box(frames: list[DepthFrame], detector) -> dict:
    """Median ms per box of each stage, fast and plain, by crop window side, on the boxes
    the detector shows its verifier (the candidates at its candidate floor)."""
    rows = []
    for f in frames:
        for b, _ in detector.candidates(f, detector.candidate_floor):
            crop = _best_ms(lambda: verifier.crop_features(f.depth_m, b, f.camera))  # noqa: B023
            refine = _best_ms(lambda: box_refine.refine_box(f.depth_m, b, f.camera))  # noqa: B023
            with plain_stages():  # the same two calls on the plain forms
                crop_plain = _best_ms(lambda: verifier.crop_features(f.depth_m, b, f.camera))  # noqa: B023
                refine_plain = _best_ms(lambda: box_refine.refine_box(f.depth_m, b, f.camera))  # noqa: B023
            rows.append((verifier.crop_window(b)[2], crop, crop_plain, refine, refine_plain))
    table = np.array(rows).reshape(-1, 5)
    out = {}
    for lo, hi in WINDOW_BINS:
        sel = table[(table[:, 0] >= lo) & (table[:, 0] < hi)]
        if len(sel):
            med = np.median(sel[:, 1:], axis=0).round(3)
            out[f"{lo}-{hi}px"] = {"boxes": len(sel), "crop_ms": med[0], "crop_plain_ms": med[1],
                                   "refine_ms": med[2], "refine_plain_ms": med[3]}
    return out


def whole_detector(frames: list[DepthFrame], detector) -> dict:
    """detect() per frame with the fast and the plain stages, alternated (which goes first
    alternates too), and the two runs' boxes compared."""
    t = {"fast": [], "plain": []}
    same_boxes = True
    for i, f in enumerate(frames):
        got = {}
        for name in (("fast", "plain") if i % 2 == 0 else ("plain", "fast")):
            with plain_stages() if name == "plain" else nullcontext():
                t0 = time.perf_counter()
                got[name] = detector.detect(f)
                t[name].append(1e3 * (time.perf_counter() - t0))
        same_boxes &= [d.bbox for d in got["fast"]] == [d.bbox for d in got["plain"]]
    fast, plain = np.asarray(t["fast"]), np.asarray(t["plain"])
    return {"fast_ms": _stats_all(fast), "plain_ms": _stats_all(plain),
            "paired_median_diff_ms": round(float(np.median(fast - plain)), 3),
            "same_boxes": bool(same_boxes)}


def _stats_all(ms: np.ndarray) -> dict:
    return {**_stats_mean(ms), "max": round(float(ms.max()), 3)}


def main(argv: list[str] | None = None) -> int:
    args, frames, detector = setup(__doc__, argv)  # warmed up on the fast forms
    with plain_stages():
        for f in frames[:10]:
            detector.detect(f)
    out = {"frames": len(frames), "threads": args.threads,
           "whole_detector": whole_detector(frames, detector),
           "per_box_by_window": per_box(frames, detector)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
