"""Is a labelled drone visible *in the depth map*, not just in the render?

A frame-set labels every drone with enough rendered pixels (FRAMESET.md), but stereo
matching can lose one: its pixels get no depth, or the matcher smears it into the background
at its own depth. Such a drone cannot be found from depth alone, whatever the detector. This
module tells the two apart from a frame's segmentation mask, so that an evaluation can say how
much of its recall the sensor already lost, and training need not teach a network to fire on
background where a drone was rendered but left no trace.

A drone (mask M, centre depth Z) is *depth-visible* when
- at least `MIN_PIXELS` pixels of M, and at least `MIN_FRACTION` of M, have a measured
  disparity within the drone's own band: f B / Z +- max(`BAND_MIN_PX`, f B r / Z^2), r =
  `EXTENT_M` being about half a small drone's size along the line of sight;
- and at least `MIN_BACKGROUND` of a ring around M (width max(3 px, half the drone's larger
  side), other drones' pixels left out) has no depth or lies farther than that band: it stands
  out from what is behind it. A drone in front of a nearer occluder keeps the occluder's
  pixels in its ring, so a heavily occluded drone can fail this test; that is intended.

Assumes a rectified stereo camera (depth along the optical axis, `CameraModel.fx`,
`baseline_m`) and a segmentation mask whose value k marks the pixels of drone k (1-based,
FRAMESET.md). Frames without a mask give no verdict (None).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_PIXELS = 8
MIN_FRACTION = 0.2
MIN_BACKGROUND = 0.5
BAND_MIN_PX = 0.5
EXTENT_M = 0.4


@dataclass(frozen=True)
class Visibility:
    """What one drone's mask shows in the depth map."""

    mask_px: int          # pixels of the drone's mask
    on_drone_px: int      # mask pixels with a disparity in the drone's band
    background_frac: float  # ring pixels with no depth or farther than the band

    @property
    def visible(self) -> bool:
        return (self.on_drone_px >= MIN_PIXELS and self.on_drone_px >= MIN_FRACTION * self.mask_px
                and self.background_frac >= MIN_BACKGROUND)


def disparity_px(depth_m: np.ndarray, fx_px: float, baseline_m: float) -> np.ndarray:
    """f B / Z per pixel (float64), 0 where there is no depth (0, negative or not finite)."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    disp = np.zeros(depth_m.shape, np.float64)
    disp[valid] = float(fx_px) * float(baseline_m) / depth_m[valid]
    return disp


def drone_visibility(depth_m: np.ndarray, seg: np.ndarray, k: int, z_m: float,
                     bbox: tuple[int, int, int, int], fx_px: float, baseline_m: float,
                     disp: np.ndarray | None = None) -> Visibility:
    """The `Visibility` of drone `k` (1-based mask value) whose centre is `z_m` ahead. `disp`:
    the frame's `disparity_px`, when the caller judges several drones of one frame."""
    mask = seg == k
    n_mask = int(mask.sum())
    if n_mask == 0 or not np.isfinite(z_m) or z_m <= 0:
        return Visibility(n_mask, 0, 0.0)
    fb = float(fx_px) * float(baseline_m)
    d_c = fb / z_m
    band = max(BAND_MIN_PX, fb * EXTENT_M / z_m**2)
    r = max(3, int(0.5 * max(bbox[2] - bbox[0], bbox[3] - bbox[1])))
    # everything below lies within r px of the mask: work on that window, not the whole frame
    ys, xs = np.nonzero(mask)
    win = (slice(max(0, ys.min() - r), ys.max() + r + 1), slice(max(0, xs.min() - r), xs.max() + r + 1))
    m = mask[win]
    d = disp[win] if disp is not None else disparity_px(depth_m[win], fx_px, baseline_m)
    valid = d > 0
    on_drone = int((m & valid & (np.abs(d - d_c) <= band)).sum())
    grown = cv2.dilate(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
    ring = grown & (seg[win] == 0)
    n_ring = int(ring.sum())
    behind = ring & (~valid | (d < d_c - band))
    return Visibility(n_mask, on_drone, float(behind.sum()) / n_ring if n_ring else 1.0)


def frame_visibility(depth_m: np.ndarray, seg: np.ndarray | None, drones, fx_px: float,
                     baseline_m: float) -> list[bool | None]:
    """Depth-visible flag of each of a frame's drones (`DroneLabel`s, in label order, drone j
    being mask value j + 1); all None without a mask or when the mask's shape is not the
    depth map's."""
    if seg is None or seg.shape != depth_m.shape:
        return [None] * len(drones)
    if not drones:
        return []
    disp = disparity_px(depth_m, fx_px, baseline_m)
    return [drone_visibility(depth_m, seg, j + 1, float(d.center_m[2]), tuple(d.bbox), fx_px,
                             baseline_m, disp).visible for j, d in enumerate(drones)]
