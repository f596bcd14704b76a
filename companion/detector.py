"""The detector interface shared by every detector, and the frame checks they all apply.

A detector turns one `DepthFrame` into boxes (`Detection`s) in the frame's pixel grid. It
keeps no state between frames (a tracker downstream does that), does no I/O and reads no
clock, so the same object runs live, in SITL and in replay.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from companion.types import DepthFrame, Detection


@runtime_checkable
class Detector(Protocol):
    """Anything with `detect(frame) -> list[Detection]`.

    Implementations must call `validate_frame` first and return `[]` (after logging the
    reason) for a frame it rejects, never raise on bad data.
    """

    def detect(self, frame: DepthFrame) -> list[Detection]: ...


@runtime_checkable
class CuedDetector(Detector, Protocol):
    """A detector that can also be told where boxes are expected (`cues`: (x0, y0, x1, y1)
    regions in the frame's pixels, e.g. where the tracker predicts its tracks,
    `companion.cues`) and look harder there: a drone seen in the last frames is likely there
    again, so a weaker box centred in a cue may be reported. Outside the cues, and with no
    cues at all, `detect_cued` returns exactly what `detect` does."""

    def detect_cued(self, frame: DepthFrame, cues: Sequence[tuple[int, int, int, int]]
                    ) -> list[Detection]: ...


def validate_frame(frame: DepthFrame) -> str | None:
    """Why `frame` must be skipped, or None when it can be processed.

    Checks, in order: depth is a numpy array, is 2-D, is a real (float or integer) dtype,
    matches the camera's height x width, and has at least one usable pixel (finite and
    inside the camera's [min_depth_m, max_depth_m]; 0, NaN and inf mean "no depth").
    """
    depth = frame.depth_m
    if not isinstance(depth, np.ndarray):
        return f"depth is a {type(depth).__name__}, not a numpy array"
    if depth.ndim != 2:
        return f"depth must be 2-D, got shape {depth.shape}"
    if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
        return f"depth has dtype {depth.dtype}, expected float32/float64"
    cam = frame.camera
    if depth.shape != (cam.height, cam.width):
        return (f"depth shape {depth.shape} does not match camera {cam.name!r} "
                f"({cam.height}, {cam.width})")
    if depth.size == 0:
        return "depth is empty"
    if cam.has_valid_depth(depth):
        return None
    # Only a frame with no usable pixel pays for finding out why.
    if np.issubdtype(depth.dtype, np.floating) and np.isnan(depth).all():
        return "depth is all NaN"
    if not np.any(depth):
        return "depth is all zero"
    return f"no pixel has valid depth in [{cam.min_depth_m}, {cam.max_depth_m}] m"


def clip_bbox(bbox: tuple[int, int, int, int], width: int, height: int
              ) -> tuple[int, int, int, int] | None:
    """`bbox` (x0, y0 inclusive; x1, y1 exclusive) clipped to the image, or None if empty."""
    x0, y0, x1, y1 = (int(v) for v in bbox)
    x0, x1 = max(0, x0), min(width, x1)
    y0, y1 = max(0, y0), min(height, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def logit(p: np.ndarray | float) -> np.ndarray:
    """log(p / (1 - p)) of a confidence, clipped to (1e-6, 1 - 1e-6) so 0 and 1 stay finite."""
    q = np.minimum(np.maximum(np.asarray(p, dtype=np.float64), 1e-6), 1 - 1e-6)  # np.clip, faster
    return np.log(q / (1 - q))


def iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    """Intersection over union of two pixel boxes (x1, y1 exclusive)."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def non_max_suppression(dets: list[Detection], iou_threshold: float = 0.5) -> list[Detection]:
    """Greedy NMS: keep the most confident box, drop others overlapping it by >= threshold."""
    kept: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.confidence):
        if all(iou(d.bbox, k.bbox) < iou_threshold for k in kept):
            kept.append(d)
    return kept
