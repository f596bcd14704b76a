"""Where the tracker expects its drones in the next frame: image regions a detector searches harder.

A drone a detector found once is likely still there one frame later, near where its track
predicts it. Real stereo matching can hide it from the network for frames on end (a streaky
SGBM sky holds the network's heat at the drone down to ~0.004, models/HISTORY.md "Session 22")
while its depth crop still convinces the verifier. So each live track (tentative or confirmed)
within `CueConfig.max_range_m` is predicted to the frame's capture time, projected into the
image, and given a pixel region (a *cue*) sized by its position uncertainty and the largest drone
we expect; the detector (`companion.detector.CuedDetector`) then looks harder inside it (the ONNX
detector: weaker network peaks reach the verifier, and a cue holding no reported box gets its
best box from half the threshold up; `companion.detector_onnx.OnnxDetector.detect_cued`).

Assumptions: tracks are constant-velocity states in local NED (`companion.types.Track`); the
pose is the host's at the frame's capture time; the camera is a pinhole (`CameraModel`), with
p_cam = ((u - cx) Z / fx, (v - cy) Z / fy, Z).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.frames import ned_to_cam
from companion.motion import POS, cv_transition
from companion.types import CameraModel, Pose, Track

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class CueConfig:
    """How big a cue is and which tracks get one; units in the names."""

    half_span_m: float = 0.7      # half the widest drone to be re-found (the families reach 1.4 m)
    sigma_k: float = 2.0          # the region covers this many position standard deviations
    min_half_px: float = 8.0      # never smaller than this either side of the predicted centre
    max_half_frac: float = 0.25   # never larger than this fraction of the image width either side
    max_predict_s: float = 1.0    # a track older than this (not updated) gets no cue
    min_range_m: float = 0.5      # nor one this close to or behind the camera
    # nor one farther than this: beyond it real stereo depth is metres off and its false tracks
    # (SGBM's, at 20-28 m in session 24's campaigns) are what a cue would keep alive
    max_range_m: float = 15.0
    min_hits: int = 1             # nor a track with fewer hits (1: every live track)

    def __post_init__(self) -> None:
        if not (self.half_span_m >= 0 and self.sigma_k >= 0 and self.min_half_px >= 0
                and 0 < self.max_half_frac <= 1 and self.max_predict_s >= 0
                and 0 < self.min_range_m < self.max_range_m and self.min_hits >= 1):
            raise ValueError(f"bad cue configuration: {self}")


DEFAULT_CUES = CueConfig()


def cue_box(p_cam_m: np.ndarray, sigma_m: float, camera: CameraModel, cfg: CueConfig = DEFAULT_CUES
            ) -> Box | None:
    """The pixel region (x0, y0, x1, y1; x1, y1 exclusive) where a drone centred at `p_cam_m`
    (optical frame, metres), known to `sigma_m` (one standard deviation, metres), would have
    its box centre; None when it lies outside the cue ranges or wholly outside the image."""
    x, y, z = (float(c) for c in p_cam_m)
    if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(sigma_m)):
        return None
    if not cfg.min_range_m <= z <= cfg.max_range_m:
        return None
    u, v = camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy
    half_m = cfg.half_span_m + cfg.sigma_k * max(0.0, float(sigma_m))
    half_u = min(max(camera.fx * half_m / z, cfg.min_half_px), cfg.max_half_frac * camera.width)
    half_v = min(max(camera.fy * half_m / z, cfg.min_half_px), cfg.max_half_frac * camera.width)
    x0, y0 = max(0, int(np.floor(u - half_u))), max(0, int(np.floor(v - half_v)))
    x1, y1 = min(camera.width, int(np.ceil(u + half_u))), min(camera.height, int(np.ceil(v + half_v)))
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def predicted_position(track: Track, t_ns: int) -> tuple[np.ndarray, float]:
    """The track's NED position at `t_ns` (constant velocity) and its standard deviation in
    metres (the largest axis of the predicted 3x3 position covariance, without process noise:
    a cue is short-range, at most `CueConfig.max_predict_s` ahead)."""
    F = cv_transition(max(0.0, (t_ns - track.t_ns) * 1e-9))[POS]
    p = F @ track.x_ned
    P = F @ track.P_ned @ F.T
    return p, float(np.sqrt(max(0.0, float(np.linalg.eigvalsh(P).max()))))


def track_cues(tracks: Sequence[Track], t_ns: int, camera: CameraModel, pose: Pose | None,
               cfg: CueConfig = DEFAULT_CUES) -> list[Box]:
    """One cue per live track that projects into the frame captured at `t_ns` from `pose`;
    [] without a pose (nothing can be projected)."""
    if pose is None:
        return []
    cues = []
    for track in tracks:
        if (t_ns - track.t_ns) * 1e-9 > cfg.max_predict_s or track.hits < cfg.min_hits:
            continue
        p_ned, sigma_m = predicted_position(track, t_ns)
        box = cue_box(ned_to_cam(camera, pose, p_ned), sigma_m, camera, cfg)
        if box is not None:
            cues.append(box)
    return cues
