"""Depth-based box refinement: fit a detection's box to the object's own depth silhouette.

The network was trained on one airframe, so its box regression keeps that airframe's flat
shape; on a hexarotor with legs, an octocopter or a VTOL at close range the box is far too
small. Depth itself says where the object ends: around the detection's nearest dense depth
(the localizer's `cluster` idea) the object's pixels lie within its own depth extent plus the
stereo error, and they are connected. The refined box is the bounding box of the connected
pixels within that depth band, searched in a window a few times the original box, and it is
used only when it is a plausible growth of the original (it contains most of it and does not
run into the window's edge, which would mean it merged with a wall or the ground).
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.types import CameraModel

DEPTH_EXTENT_M = 0.6  # half of the largest airframe's depth extent we expect (~1.2 m octo/VTOL)


DENSE_SPAN_M = 0.3  # a dense run: min_count depths within this much of its nearest
_BIN_M = 0.05  # histogram bins of `nearest_dense_depth`'s search
_SORT_ALL_BELOW = 2048  # fewer depths than this: sort them all
_MAX_TRIED_BINS = 16  # candidate bins tried before sorting all


def _first_dense_run(zs: np.ndarray, m: int, starts: int) -> tuple[int, int] | None:
    """(i, end) of the first run zs[i:end] of sorted depths holding at least `m` depths within
    DENSE_SPAN_M of zs[i], for i < `starts`; None if none starts there."""
    top = zs + DENSE_SPAN_M  # the float arithmetic of the run's far end, in z's own dtype
    k = min(starts, zs.size - m + 1)
    # sorted: zs[i..i+m-1] all lie within the span of zs[i] iff the (m-1)-th next one does
    dense = np.flatnonzero(zs[m - 1:m - 1 + k] <= top[:k]) if k > 0 else np.zeros(0, np.intp)
    if dense.size == 0:
        return None
    i = int(dense[0])
    return i, int(np.searchsorted(zs, top[i], side="right"))


def _median_of_run(zs: np.ndarray, i: int, end: int) -> float:
    run = zs[i:end]  # sorted already: its median is its middle, without np.median's partition
    h = run.size // 2
    return float(run[h] if run.size % 2 else (run[h - 1] + run[h]) / 2)


def nearest_dense_depth(z: np.ndarray, min_count: int) -> float | None:
    """Smallest depth that has at least `min_count` valid depths within DENSE_SPAN_M above it,
    as the median of that run of sorted depths; None without one.

    Many depths (a near drone's box, the ground) are not sorted whole: a histogram of 5 cm
    bins says which bins a run can start in (a run starting in bin f lies in bins f to f + 8,
    so those must hold `min_count` between them), and only the depths of such a bin and the 8
    after it are sorted, bin by bin from the nearest. Bins are contiguous in sorted order, so
    a run found there is the run the full sort finds, to the bit (`tests/test_box_refine.py`)."""
    n = int(z.size)
    m = max(1, int(min_count))
    if n < min_count or n == 0:
        return None
    if n >= _SORT_ALL_BELOW:
        z_lo, z_hi = z.min(), z.max()
        if np.isfinite(z_lo) and np.isfinite(z_hi) and (z_hi - z_lo) / _BIN_M < 1e6:
            return _nearest_dense_by_bins(z, m, z_lo)
    zs = np.sort(z)
    found = _first_dense_run(zs, m, zs.size)
    return None if found is None else _median_of_run(zs, *found)


def _nearest_dense_by_bins(z: np.ndarray, m: int, z_lo) -> float | None:
    """`nearest_dense_depth` of many finite depths through the histogram (see there)."""
    bins = ((z - z_lo) / _BIN_M).astype(np.int64)  # monotone in z: each bin is a sorted range
    counts = np.bincount(bins)
    span = int(np.ceil(DENSE_SPAN_M / _BIN_M)) + 3  # bins a run can reach, with rounding slack
    reach = np.convolve(counts, np.ones(span, np.int64))[span - 1:]  # counts[f:f + span].sum()
    candidates = np.flatnonzero(reach >= m)
    if candidates.size == 0:
        return None  # no bin holds the start of a dense run
    if candidates.size > _MAX_TRIED_BINS:
        candidates = candidates[:_MAX_TRIED_BINS]
    for f in candidates:
        zs = np.sort(z[(bins >= f) & (bins < f + span)])
        found = _first_dense_run(zs, m, int(counts[f]))  # bin f's depths come first
        if found is not None:
            return _median_of_run(zs, *found)
    # not within the first candidate bins: the plain form on the depths beyond them
    zs = np.sort(z[bins > candidates[-1]])
    found = _first_dense_run(zs, m, zs.size)
    return None if found is None else _median_of_run(zs, *found)


def box_reference_depth(depth_m: np.ndarray, bbox: tuple[int, int, int, int], camera: CameraModel
                        ) -> tuple[float | None, float]:
    """(nearest dense depth in the box, or None; fraction of the box's pixels with depth). The
    box is clipped at the image's top-left (the bottom-right clips itself by slicing)."""
    x0, y0, x1, y1 = (int(v) for v in bbox)
    inner = depth_m[max(0, y0):max(0, y1), max(0, x0):max(0, x1)]
    if inner.size == 0:
        return None, 0.0
    ok = camera.valid_depth(inner)
    z = inner[ok]
    return nearest_dense_depth(z, max(3, z.size // 20)), float(ok.mean())


def _window(bbox: tuple[int, int, int, int], width: int, height: int, grow: float
            ) -> tuple[int, int, int, int]:
    """The search window of `refine_box`: `bbox` grown by `grow` times its size on each side,
    clipped to the image."""
    x0, y0, x1, y1 = bbox
    bw, bh = max(1, x1 - x0), max(1, y1 - y0)
    return (max(0, int(x0 - grow * bw)), max(0, int(y0 - grow * bh)),
            min(width, int(x1 + grow * bw)), min(height, int(y1 + grow * bh)))


def refined_box_bound(bbox: tuple[int, int, int, int], width: int, height: int, *, grow: float = 1.5
                      ) -> tuple[int, int, int, int]:
    """The largest box `refine_box` can return for `bbox` in a `width` x `height` image: it
    returns `bbox` or its union with a component inside the search window. Lets a caller skip
    refining a box whose score could not reach a threshold even at that size."""
    wx0, wy0, wx1, wy1 = _window(bbox, width, height, grow)
    return (min(bbox[0], wx0), min(bbox[1], wy0), max(bbox[2], wx1), max(bbox[3], wy1))


def _label_type(shape: tuple[int, int]) -> int:
    """16-bit labels when every 8-connected labelling of a mask this size fits them (at most one
    component per 2 x 2 block): the same labels, faster (0.22 against 0.35 ms a frame of
    windows, session 13)."""
    h, w = shape
    return cv2.CV_16U if (h + 1) // 2 * ((w + 1) // 2) < 65535 else cv2.CV_32S


def largest_component(labels: np.ndarray) -> int:
    """The label (> 0) covering most pixels of `labels`, the lowest on a tie; 0 if none does."""
    counts = np.bincount(labels.ravel(), minlength=1)
    counts[0] = 0  # the background
    return int(np.argmax(counts))


def refine_box(depth_m: np.ndarray, bbox: tuple[int, int, int, int], camera: CameraModel,
               *, grow: float = 1.5) -> tuple[int, int, int, int]:
    """The box of the depth silhouette around `bbox`, or `bbox` itself when none is plausible."""
    height, width = depth_m.shape
    x0, y0, x1, y1 = bbox
    z_ref, _ = box_reference_depth(depth_m, bbox, camera)
    if z_ref is None:
        return bbox
    tol = DEPTH_EXTENT_M + 3.0 * float(camera.depth_sigma_m(z_ref))
    wx0, wy0, wx1, wy1 = _window(bbox, width, height, grow)
    win = depth_m[wy0:wy1, wx0:wx1]
    with np.errstate(invalid="ignore"):
        mask = (camera.valid_depth(win) & (np.abs(win - z_ref) <= tol)).astype(np.uint8)
    if not mask.any():
        return bbox
    # close the small gaps stereo leaves in a thin airframe (arms, rotor discs)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                           ltype=_label_type(mask.shape))
    k = largest_component(labels[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0])
    if k == 0:
        return bbox
    sx, sy, sw, sh = (int(v) for v in stats[k, :4])
    nx0, ny0, nx1, ny1 = wx0 + sx, wy0 + sy, wx0 + sx + sw, wy0 + sy + sh
    touches = ((nx0 <= wx0 and wx0 > 0) or (ny0 <= wy0 and wy0 > 0)
               or (nx1 >= wx1 and wx1 < width) or (ny1 >= wy1 and wy1 < height))
    if touches:
        return bbox  # merged with something larger than a drone: keep the network's box
    # the union keeps what the network saw even where stereo left holes
    return (min(x0, nx0), min(y0, ny0), max(x1, nx1), max(y1, ny1))
