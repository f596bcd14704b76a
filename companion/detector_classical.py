"""Classical drone detector: blobs of depth much closer than their surroundings.

Method (no learning): work in inverse depth (proportional to disparity, where stereo noise
is roughly constant), at reduced resolution. Pool by the block maximum so that a small,
far drone of a few pixels survives. Estimate the local background with a morphological
opening whose window is larger than a drone: it removes close, narrow structures and keeps
planes and ramps (the ground's inverse depth is linear in the image row, so opening keeps
it exactly). The top-hat `inv - opening` is thresholded with a bound that scales with the
stereo error model (`camera.disparity_noise_px`) and a minimum relative contrast, the
survivors are grouped into connected components, boxed at full resolution and scored by
contrast, by apparent size against the size a 0.3-1 m object would have at that depth,
and by compactness; vertical thin structures (poles, trunks) and very elongated ones
(wires, roof edges) are rejected.

Assumptions and limits: invalid depth (0, NaN, inf, out of range) is treated as "far" (sky,
textureless surfaces), which is what makes drones against the sky stand out. A drone
wider *and* taller than the largest background window (close and large) is part of the
background at that scale: several scales are run (`scales`) to cover near drones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from companion.detector import validate_frame
from companion.types import CameraModel, DepthFrame, Detection

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassicalDetectorConfig:
    """Thresholds of the classical detector (pixel sizes are in full-resolution pixels).

    scales: downsampling factors, each with its own background window.
    background_window_px: side of the square opening window, per scale, at full resolution;
        structures narrower than this (in either direction) stand out from the background.
    k_sigma: how many disparity-noise sigmas a pixel must be closer than its background.
    min_contrast_disp_px: absolute floor on that disparity contrast.
    min_relative_contrast: background must be at least this fraction farther (Z_bg/Z - 1).
    object_size_m: the range of physical sizes (largest extent) a drone may have.
    min_area_px: minimum component area at full resolution.
    max_elongation: components longer than this ratio (principal axes) are rejected.
    max_vertical_elongation: vertical components longer than this ratio are rejected (poles).
    background_pool: estimate the background this many times coarser than each scale
        (block maxima, then expanded): about 1 ms cheaper per frame at ZED VGA, at a
        measured cost of about 1 % of precision, so off (1) by default.
    split_depth_ratio, split_min_px: components of at least split_min_px (reduced-resolution)
        pixels spanning more than this depth ratio are cut down to their near layer (see
        `_split_by_depth`), the split_max_components largest only; <= 1 turns it off.
    max_candidates: per scale, at most this many components (the largest) are scored, so a
        frame of noise costs a bounded time.
    group_gap_px: candidate components this close (reduced-resolution pixels) form a chain;
        a chain more elongated than `max_elongation` (the dashes of a wire a fraction of a
        pixel thick) is rejected as a whole.
    sky_fattening_px: against the sky, stereo matchers fatten the foreground by about half
        their matching window (the simulator's StereoNoiseModel by its edge_band_px, 1 px):
        boxes of objects with no background behind them are shrunk by this much per side.
    range_limit_sigmas: components whose depth Z has Z + this many sigma_Z beyond the
        camera's max_depth_m are dropped: there the far surface's noisy pixels straddle the
        range limit and survive as valid islands among holes, which look like drones
        against the sky.
    ring_px: width (reduced-resolution pixels) of the ring around a component that must be
        clearly farther than it: a drone floats in front of its background.
    max_attached_fraction: components whose ring has more than this fraction of pixels at
        about their own depth are part of a larger surface (a ragged far edge of the ground,
        a roof edge) and are rejected.
    min_confidence: detections scoring below this are dropped.
    """

    scales: tuple[int, ...] = (2, 8)
    background_window_px: tuple[int, ...] = (96, 320)
    k_sigma: float = 6.0
    min_contrast_disp_px: float = 0.25
    min_relative_contrast: float = 0.08
    object_size_m: tuple[float, float] = (0.3, 1.0)
    min_area_px: int = 6
    max_elongation: float = 12.0
    max_vertical_elongation: float = 2.5
    range_limit_sigmas: float = 2.5
    group_gap_px: int = 2
    split_depth_ratio: float = 2.0
    split_min_px: int = 32
    split_max_components: int = 8
    max_candidates: int = 50
    background_pool: int = 1
    sky_fattening_px: int = 1
    ring_px: int = 2
    max_attached_fraction: float = 0.35
    min_confidence: float = 0.25

    def __post_init__(self) -> None:
        if len(self.scales) != len(self.background_window_px) or not self.scales:
            raise ValueError("scales and background_window_px must be non-empty and of equal length")
        if any(s < 1 for s in self.scales):
            raise ValueError(f"scales must be >= 1, got {self.scales}")
        lo, hi = self.object_size_m
        if not 0 < lo <= hi:
            raise ValueError(f"object_size_m must be 0 < min <= max, got {self.object_size_m}")


@dataclass(frozen=True)
class _Blob:
    """One candidate component at full resolution before scoring."""

    bbox: tuple[int, int, int, int]
    depth_m: float
    background_depth_m: float
    area_px: float
    elongation: float
    vertical: bool
    fill: float
    attached: float


def inverse_depth(depth_m: np.ndarray, camera: CameraModel) -> np.ndarray:
    """1/Z where depth is valid, 0 ("infinitely far") elsewhere; float32."""
    d = np.asarray(depth_m, dtype=np.float32)
    inv = np.zeros(d.shape, np.float32)
    np.divide(np.float32(1.0), d, out=inv, where=camera.valid_depth(d))
    return inv


def max_pool(img: np.ndarray, s: int) -> np.ndarray:
    """Block maximum over s x s blocks (the image is cropped to a multiple of s)."""
    if s == 1:
        return img
    if s % 2 == 0:
        # 2 x 2 maxima of four strided views are cheaper than any windowed filter; powers
        # of two (the usual scales) recurse on the quarter-size result.
        h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
        a = img[:h, :w]
        half = np.maximum(np.maximum(a[0::2, 0::2], a[0::2, 1::2]),
                          np.maximum(a[1::2, 0::2], a[1::2, 1::2]))
        out = max_pool(half, s // 2)
        return out[: img.shape[0] // s, : img.shape[1] // s]
    h, w = img.shape[0] // s, img.shape[1] // s
    # A dilation anchored at the block's top-left corner, sampled every s pixels, is the
    # block maximum.
    grown = cv2.dilate(img[: h * s, : w * s], np.ones((s, s), np.uint8), anchor=(0, 0),
                       borderType=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(grown[::s, ::s])


def background(inv_small: np.ndarray, k: int) -> np.ndarray:
    """Morphological opening with a k x k square: close (bright) structures narrower than k
    are removed, planes and ramps are kept (the background a drone is seen against).

    The image is padded with the larger of the odd reflection (2 f(edge) - f(edge - i)) and
    the edge value: a ramp rising into the border (the ground at the bottom rows) continues
    as a ramp, where a replicated border would flatten it and the near ground would stand
    out; and a drone touching the border is not mirrored into a valley that would erode the
    background around it.
    """
    r = k // 2
    edge = cv2.copyMakeBorder(inv_small, r, r, r, r, cv2.BORDER_REPLICATE)
    mirror = cv2.copyMakeBorder(inv_small, r, r, r, r, cv2.BORDER_REFLECT_101)
    padded = np.maximum(2.0 * edge - mirror, edge)  # odd reflection, or the edge value
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    opened = cv2.morphologyEx(padded, cv2.MORPH_OPEN, kernel, borderType=cv2.BORDER_REPLICATE)
    return opened[r: r + inv_small.shape[0], r: r + inv_small.shape[1]]


class ClassicalDetector:
    """Depth-discontinuity detector; see the module docstring for the method."""

    def __init__(self, *, config: ClassicalDetectorConfig | None = None) -> None:
        self.config = config or ClassicalDetectorConfig()

    def detect(self, frame: DepthFrame) -> list[Detection]:
        reason = validate_frame(frame)
        if reason is not None:
            log.warning("classical detector: skipping frame %d: %s", frame.seq, reason)
            return []
        cam = frame.camera
        inv = inverse_depth(np.asarray(frame.depth_m, dtype=np.float32), cam)
        dets: list[Detection] = []
        for s, window in zip(self.config.scales, self.config.background_window_px, strict=True):
            if inv.shape[0] // s < 3 or inv.shape[1] // s < 3:
                continue
            for blob in self._blobs_at_scale(inv, cam, s, window):
                conf = self._score(blob, cam)
                if conf >= self.config.min_confidence:
                    dets.append(Detection(blob.bbox, conf))
        return _suppress_contained(dets)

    def _threshold_inv(self, cam: CameraModel) -> float:
        """Minimum inverse-depth contrast (1/m) from the stereo noise: d = f B / Z."""
        c = self.config
        disp = max(c.k_sigma * cam.disparity_noise_px, c.min_contrast_disp_px)
        return disp / (cam.fx * cam.baseline_m)

    def _depth_limit_m(self, cam: CameraModel) -> float:
        """Largest Z with Z + k sigma_Z(Z) <= max_depth_m, sigma_Z = a Z^2 (a = sigma_d / f B)."""
        ka = self.config.range_limit_sigmas * cam.disparity_noise_px / (cam.fx * cam.baseline_m)
        if ka <= 0:
            return cam.max_depth_m
        return (np.sqrt(1.0 + 4.0 * ka * cam.max_depth_m) - 1.0) / (2.0 * ka)

    def _background(self, small: np.ndarray, window: float) -> np.ndarray:
        """`background` of `small` for a window of `window` pixels, computed `background_pool`
        times coarser (block maxima) and expanded back: the large opening is the costliest
        step, and the background varies slowly by construction."""
        f = self.config.background_pool
        if f <= 1 or small.shape[0] < 2 * f or small.shape[1] < 2 * f:
            return background(small, max(3, int(round(window)) | 1))
        coarse = background(max_pool(small, f), max(3, int(round(window / f)) | 1))
        up = np.repeat(np.repeat(coarse, f, axis=0), f, axis=1)
        # The crop of max_pool leaves up to f - 1 rows/columns: extend the last ones.
        return np.pad(up, ((0, small.shape[0] - up.shape[0]), (0, small.shape[1] - up.shape[1])),
                      mode="edge")

    def _blobs_at_scale(self, inv: np.ndarray, cam: CameraModel, s: int, window_px: int
                        ) -> list[_Blob]:
        c = self.config
        small = max_pool(inv, s)
        bg = self._background(small, window_px / s)
        contrast = small - bg
        thr = self._threshold_inv(cam)
        mask = (small > 0) & (contrast > thr) & (small > bg * (1.0 + c.min_relative_contrast))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        labels, stats, n = self._split_by_depth(small, labels, stats, n)
        lab = labels.ravel()
        area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
        keep = area * s * s >= c.min_area_px
        keep[0] = False
        if not keep.any():
            return []
        # Per-component figures for all components at once (a frame has tens of noise
        # specks; a Python loop over them costs more than the image work).
        inv_mean = np.bincount(lab, small.ravel(), n) / np.maximum(area, 1.0)
        attached = _attached_fractions(small, labels, n, inv_mean, c.ring_px, c.min_relative_contrast)
        keep &= attached <= c.max_attached_fraction
        keep &= inv_mean * self._depth_limit_m(cam) >= 1.0
        keep &= ~self._in_long_chain(labels, keep, n)
        idx = np.flatnonzero(keep)
        if idx.size > c.max_candidates:
            # Only a frame of noise has this many; judge its largest components and move on.
            log.debug("classical detector: %d candidates at scale %d, keeping the %d largest",
                      idx.size, s, c.max_candidates)
            idx = idx[np.argsort(-area[idx], kind="stable")[: c.max_candidates]]
        blobs = []
        for i in idx:
            x, y, w, h = (int(v) for v in stats[i, :4])
            comp = labels[y: y + h, x: x + w] == i
            inv_obj = float(np.median(small[y: y + h, x: x + w][comp]))
            blobs.append(self._make_blob(inv, inv_obj, bg[y: y + h, x: x + w][comp], comp,
                                         (x, y, w, h), s, thr, float(attached[i]), cam))
        return blobs

    def _split_by_depth(self, small: np.ndarray, labels: np.ndarray, stats: np.ndarray, n: int
                        ) -> tuple[np.ndarray, np.ndarray, int]:
        """Split components that span very different depths (a drone seen against part of a
        building that also stands out at this scale) into their near layer's components.

        A component of at least `split_min_px` pixels whose 95th/5th percentile inverse
        depths differ by more than `split_depth_ratio` keeps only the pixels no farther than
        that ratio behind its near part (95th percentile), relabelled by connectivity; its
        far remainder is dropped (a structure too large for this scale). Labels and stats
        are updated in place where possible; new labels are appended.
        """
        c = self.config
        if c.split_depth_ratio <= 1.0:
            return labels, stats, n
        extra = []
        areas = stats[:, cv2.CC_STAT_AREA].copy()
        areas[0] = 0
        # The largest few only: a real frame has a handful of large components, and a frame
        # of pure noise must not cost a percentile per speck.
        order = np.argsort(-areas)[: c.split_max_components]
        for i in order[areas[order] >= c.split_min_px]:
            x, y, w, h = (int(v) for v in stats[i, :4])
            win, sub = labels[y: y + h, x: x + w], labels[y: y + h, x: x + w] == i
            vals = small[y: y + h, x: x + w]
            lo, hi = np.percentile(vals[sub], [5.0, 95.0])
            if hi <= lo * c.split_depth_ratio:
                continue
            near = sub & (vals >= hi / c.split_depth_ratio)
            win[sub] = 0
            stats[i, cv2.CC_STAT_AREA] = 0
            m, sub_labels, sub_stats, _ = cv2.connectedComponentsWithStats(near.astype(np.uint8),
                                                                           connectivity=8)
            if m > 1:
                win[near] = sub_labels[near] + (n + len(extra) - 1)
                st = sub_stats[1:].copy()
                st[:, 0] += x
                st[:, 1] += y
                extra.extend(st)
        if not extra:
            return labels, stats, n
        return labels, np.vstack([stats, np.asarray(extra, stats.dtype)]), n + len(extra)

    def _in_long_chain(self, labels: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
        """Per label: True for members of a chain of surviving components, each within
        `group_gap_px` of the next, that together are more elongated than `max_elongation`.

        A wire a fraction of a pixel thick is drawn (and matched by stereo) as a dashed
        staircase of short runs; each run alone looks like a small drone, the chain does not.
        """
        out = np.zeros(n, bool)
        g = self.config.group_gap_px
        if g <= 0 or np.count_nonzero(keep) < 2:
            return out
        members = keep[labels]
        grown = cv2.dilate(members.astype(np.uint8), np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        m, groups = cv2.connectedComponents(grown, connectivity=8)
        group_of = np.zeros(n, np.int64)
        group_of[labels[members]] = groups[members]
        sizes = np.bincount(group_of[keep], minlength=m)
        chains = sizes >= 2
        if not chains[1:].any():
            return out
        # Elongation of every group's member pixels at once, from second moments.
        ys, xs = np.nonzero(members)
        gid = groups[ys, xs]
        cnt = np.bincount(gid, minlength=m).astype(np.float64)
        safe = np.maximum(cnt, 1.0)
        mx, my = np.bincount(gid, xs, m) / safe, np.bincount(gid, ys, m) / safe
        sxx = np.bincount(gid, xs * xs.astype(np.float64), m) / safe - mx * mx + 1.0 / 12.0
        syy = np.bincount(gid, ys * ys.astype(np.float64), m) / safe - my * my + 1.0 / 12.0
        sxy = np.bincount(gid, xs * ys.astype(np.float64), m) / safe - mx * my
        half_tr, det = 0.5 * (sxx + syy), sxx * syy - sxy * sxy
        disc = np.sqrt(np.maximum(half_tr * half_tr - det, 0.0))
        ratio = np.sqrt((half_tr + disc) / np.maximum(half_tr - disc, 1e-9))
        long_groups = chains & (ratio > self.config.max_elongation)
        out[keep] = long_groups[group_of[keep]]
        return out

    def _make_blob(self, inv: np.ndarray, inv_obj: float, bg_comp: np.ndarray, comp: np.ndarray,
                   xywh: tuple[int, int, int, int], s: int, thr: float, attached: float,
                   cam: CameraModel) -> _Blob:
        x, y, w, h = xywh
        inv_bg = float(np.median(bg_comp))
        z_obj = 1.0 / inv_obj
        z_far = z_obj + self.config.object_size_m[1] + 3.0 * float(cam.depth_sigma_m(z_obj))
        bbox = _refine_box(inv, (x * s, y * s, (x + w) * s, (y + h) * s), s, inv_bg, thr, 1.0 / z_far)
        if inv_bg <= 0.0:
            bbox = _shrink(bbox, self.config.sky_fattening_px)
        ys, xs = np.nonzero(comp)
        elong, vertical = _elongation(xs.astype(np.float64), ys.astype(np.float64))
        return _Blob(bbox=bbox, depth_m=1.0 / inv_obj,
                     background_depth_m=(1.0 / inv_bg) if inv_bg > 0 else float("inf"),
                     area_px=float(comp.sum()) * s * s, elongation=elong, vertical=vertical,
                     fill=float(comp.sum()) / float(w * h), attached=attached)

    def _score(self, blob: _Blob, cam: CameraModel) -> float:
        """Confidence in [0, 1]: contrast x apparent-size plausibility x compactness."""
        c = self.config
        if blob.elongation > c.max_elongation:
            return 0.0
        if blob.vertical and blob.elongation > c.max_vertical_elongation:
            return 0.0
        rel = blob.background_depth_m / blob.depth_m - 1.0
        contrast = 1.0 - np.exp(-rel / 0.25) if np.isfinite(rel) else 1.0
        x0, y0, x1, y1 = blob.bbox
        extent_px = max(x1 - x0, y1 - y0)
        lo_px = cam.fx * c.object_size_m[0] / blob.depth_m
        hi_px = cam.fx * c.object_size_m[1] / blob.depth_m
        # Log-ratio distance outside [lo, hi]; a factor 2 off costs about half the score.
        off = max(0.0, np.log(lo_px / extent_px), np.log(extent_px / hi_px))
        size = float(np.exp(-0.5 * (off / 0.6) ** 2))
        compact = 0.5 + 0.5 * min(1.0, blob.fill / 0.5)
        return float(contrast * size * compact)


def _attached_fractions(small: np.ndarray, labels: np.ndarray, n: int, inv_obj: np.ndarray,
                        ring_px: int, rel: float) -> np.ndarray:
    """Per component label: the fraction of the *valid* pixels in the ring around it that are
    not clearly farther than it (0 when the ring has no valid pixel: a drone against the sky).

    The ring is `ring_px` wide; where the rings of two components overlap, one takes the
    pixel (components are rarely that close but for speckle, where either is right).
    Invalid ring pixels are left out rather than counted as far: at the ragged far edge of
    the ground, stereo leaves isolated valid pixels among holes, and those are attached to
    their valid neighbours at the same depth, not floating in front of anything.
    """
    k = np.ones((2 * ring_px + 1, 2 * ring_px + 1), np.uint8)
    lab = labels.astype(np.float32)  # exact below 2^24 labels
    hi = cv2.dilate(lab, k)
    lo = cv2.erode(np.where(labels == 0, np.float32(n), lab), k)
    # A pixel joins the ring of the highest other label within reach, else the lowest; pixels
    # of neighbouring components count too (a speckle field is one surface, not many drones).
    owner = np.where(hi != lab, hi, np.where((lo != lab) & (lo < n), lo, 0)).astype(np.int64)
    ring = (owner > 0) & (small > 0)
    owner = owner[ring]
    vals = small[ring]
    # "Not clearly farther": depth <= Z_obj (1 + rel), i.e. inverse depth >= inv_obj / (1 + rel).
    near = vals >= inv_obj[owner] / (1.0 + rel)
    n_valid = np.bincount(owner, minlength=n).astype(np.float64)
    n_near = np.bincount(owner, near.astype(np.float64), minlength=n)
    return np.divide(n_near, n_valid, out=np.zeros(n), where=n_valid > 0)


def _elongation(xs: np.ndarray, ys: np.ndarray) -> tuple[float, bool]:
    """Ratio of principal axes of a pixel set (>= 1) and whether the long axis is vertical."""
    if xs.size < 2:
        return 1.0, False
    # A pixel is a unit square: add its own variance (1/12) so that 1-pixel-wide lines
    # get a finite ratio.
    cov = np.cov(np.stack([xs, ys])) + np.eye(2) / 12.0
    evals, evecs = np.linalg.eigh(cov)
    ratio = float(np.sqrt(evals[1] / max(evals[0], 1e-9)))
    major = evecs[:, 1]
    return ratio, bool(abs(major[1]) > abs(major[0]))


def _refine_box(inv: np.ndarray, box: tuple[int, int, int, int], s: int, inv_bg: float,
                thr: float, inv_far: float) -> tuple[int, int, int, int]:
    """Tighten a coarse box (on an s-pixel grid) to the full-resolution pixels that are
    clearly in front of the component's background and no farther than the object itself
    may reach (inverse depth >= `inv_far`): the ground below a drone is often nearer than
    the drone's median background, but it is far behind the drone."""
    h, w = inv.shape
    x0, y0 = max(0, box[0] - s), max(0, box[1] - s)
    x1, y1 = min(w, box[2] + s), min(h, box[3] + s)
    patch = inv[y0:y1, x0:x1]
    fg = (patch >= inv_far) & (patch - inv_bg > thr)
    if not fg.any():
        return box
    rows = np.flatnonzero(fg.any(axis=1))
    cols = np.flatnonzero(fg.any(axis=0))
    return (x0 + int(cols[0]), y0 + int(rows[0]), x0 + int(cols[-1]) + 1, y0 + int(rows[-1]) + 1)


def _shrink(box: tuple[int, int, int, int], px: int) -> tuple[int, int, int, int]:
    """`box` shrunk by `px` on each side along each axis it spans more than 2 px + 1."""
    x0, y0, x1, y1 = box
    if px > 0 and x1 - x0 > 2 * px + 1:
        x0, x1 = x0 + px, x1 - px
    if px > 0 and y1 - y0 > 2 * px + 1:
        y0, y1 = y0 + px, y1 - px
    return x0, y0, x1, y1


def _suppress_contained(dets: list[Detection], overlap: float = 0.5) -> list[Detection]:
    """Keep the most confident of boxes that cover each other: a box is dropped when at
    least `overlap` of its own area lies inside a kept, more confident one (the same drone
    seen at two scales)."""
    kept: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.confidence):
        if all(_covered_fraction(d.bbox, k.bbox) < overlap and _covered_fraction(k.bbox, d.bbox)
               < overlap for k in kept):
            kept.append(d)
    return kept


def _covered_fraction(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    """Fraction of box a's area inside box b."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    area = (a[2] - a[0]) * (a[3] - a[1])
    return (iw * ih) / area if iw > 0 and ih > 0 and area > 0 else 0.0
