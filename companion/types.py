"""Core value types that flow between stages.

Every value is a frozen dataclass stamped with integer nanoseconds (`t_ns`) of the one
injected clock (autopilot time mapped onto the companion's, see DESIGN.md). Arrays are
numpy float64 unless stated; frames are named in field names:

- camera optical: x right, y down, z forward (OpenCV). `p_cam_m`.
- body FRD: x forward, y right, z down. `p_body_m`.
- local NED: MAVLink LOCAL_POSITION_NED. `p_ned_m`, `v_ned_m_s`.

Rotation matrices are named `R_<to>_<from>`: `R_ned_body @ v_body == v_ned`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

# Camera optical axes expressed in body FRD for a forward-looking camera with no tilt:
# optical z (forward) = body x, optical x (right) = body y, optical y (down) = body z.
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole model of the rectified left camera of a stereo pair, plus its mount.

    Assumes rectified images (no distortion), square-ish pixels and depth along the optical
    axis. `R_body_cam` rotates optical-frame vectors into body FRD; `t_body_cam_m` is the
    camera centre in body FRD.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    min_depth_m: float = 0.3
    max_depth_m: float = 20.0
    disparity_noise_px: float = 0.08
    R_body_cam: np.ndarray = field(default_factory=lambda: R_BODY_CAM_FORWARD.copy())
    t_body_cam_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def disparity_px(self, depth_m: np.ndarray | float) -> np.ndarray | float:
        """Disparity d = f B / Z (the paper's `cx_l - cx_r - d` term with equal principal points)."""
        return self.fx * self.baseline_m / np.asarray(depth_m, dtype=np.float64)

    def depth_from_disparity(self, disparity_px: np.ndarray | float) -> np.ndarray | float:
        return self.fx * self.baseline_m / np.asarray(disparity_px, dtype=np.float64)

    def depth_sigma_m(self, depth_m: np.ndarray | float) -> np.ndarray | float:
        """Stereo depth standard deviation: sigma_Z = Z^2 sigma_d / (f B)."""
        z = np.asarray(depth_m, dtype=np.float64)
        return z * z * self.disparity_noise_px / (self.fx * self.baseline_m)

    def valid_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Mask of usable depth: finite and inside [min_depth_m, max_depth_m].

        On a 2-D float32 image the mask comes from OpenCV's inRange over the range cast to
        float32, which is how numpy compares float32 with a Python float (NaN and inf fail a
        bound): the same mask as `valid_depth_reference`, several times faster on a frame and
        with less fixed cost on the small windows the detector reads (models/HISTORY.md, session 13)."""
        bounds = self._f32_bounds(depth_m)
        if bounds is None:
            return self.valid_depth_reference(depth_m)
        return cv2.inRange(depth_m, *bounds).astype(bool)

    def valid_depth_reference(self, depth_m: np.ndarray) -> np.ndarray:
        """`valid_depth` in plain numpy, for any shape and dtype (what the fast path is tested against)."""
        d = np.asarray(depth_m)
        with np.errstate(invalid="ignore"):
            return np.isfinite(d) & (d >= self.min_depth_m) & (d <= self.max_depth_m)

    def has_valid_depth(self, depth_m: np.ndarray) -> bool:
        """`valid_depth(depth_m).any()`, counted without building the boolean mask."""
        bounds = self._f32_bounds(depth_m)
        if bounds is None:
            return bool(self.valid_depth_reference(depth_m).any())
        return cv2.countNonZero(cv2.inRange(depth_m, *bounds)) > 0

    def _f32_bounds(self, depth_m) -> tuple[float, float] | None:
        """The depth range as float32 values when OpenCV can give `valid_depth_reference`'s
        answer: a non-empty 2-D float32 array and Python-float bounds (numpy casts those to
        float32 to compare; a numpy float64 bound it would not)."""
        if not (isinstance(depth_m, np.ndarray) and depth_m.ndim == 2 and depth_m.dtype == np.float32
                and depth_m.size and type(self.min_depth_m) is float and type(self.max_depth_m) is float):
            return None
        return float(np.float32(self.min_depth_m)), float(np.float32(self.max_depth_m))

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same camera at another image size (intrinsics scaled)."""
        sx, sy = width / self.width, height / self.height
        return _replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                        cx=self.cx * sx, cy=self.cy * sy)

    def with_mount(self, R_body_cam: np.ndarray, t_body_cam_m: np.ndarray) -> CameraModel:
        return _replace(self, R_body_cam=np.asarray(R_body_cam, float),
                        t_body_cam_m=np.asarray(t_body_cam_m, float))

    # FRAMESET camera.json (../shared/FRAMESET.md); extra keys are ours and ignored by others.
    def to_json_dict(self, depth_unit_m: float = 0.001) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "baseline_m": self.baseline_m,
                "depth_unit_m": depth_unit_m, "name": self.name,
                "min_depth_m": self.min_depth_m, "max_depth_m": self.max_depth_m,
                "disparity_noise_px": self.disparity_noise_px}

    @classmethod
    def from_json_dict(cls, d: dict) -> CameraModel:
        try:
            return cls(name=str(d.get("name", "frameset")), width=int(d["width"]),
                       height=int(d["height"]), fx=float(d["fx"]), fy=float(d["fy"]),
                       cx=float(d["cx"]), cy=float(d["cy"]), baseline_m=float(d["baseline_m"]),
                       min_depth_m=float(d.get("min_depth_m", 0.3)),
                       max_depth_m=float(d.get("max_depth_m", 20.0)),
                       disparity_noise_px=float(d.get("disparity_noise_px", 0.08)))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"camera.json is missing or has a bad field: {e}") from e

    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        return cls.from_json_dict(json.loads(Path(path).read_text()))


def _replace(cam: CameraModel, **kw) -> CameraModel:
    from dataclasses import replace

    return replace(cam, **kw)


def camera_preset(name: str) -> CameraModel:
    """Named stereo cameras: `zed-vga`, `zed-hd720`, `d435`."""
    if name == "zed-vga":
        return CameraModel(name=name, width=672, height=376, fx=350.4, fy=350.4, cx=336.0,
                           cy=188.0, baseline_m=0.12, min_depth_m=0.3, max_depth_m=25.0)
    if name == "zed-hd720":
        return CameraModel(name=name, width=1280, height=720, fx=700.8, fy=700.8, cx=640.0,
                           cy=360.0, baseline_m=0.12, min_depth_m=0.3, max_depth_m=25.0)
    if name == "d435":
        return CameraModel(name=name, width=848, height=480, fx=424.0, fy=424.0, cx=424.0,
                           cy=240.0, baseline_m=0.05, min_depth_m=0.2, max_depth_m=15.0)
    raise ValueError(f"unknown camera {name!r}; known: zed-vga, zed-hd720, d435")


CAMERA_PRESETS = ("zed-vga", "zed-hd720", "d435")


@dataclass(frozen=True)
class Pose:
    """Host pose in local NED at time `t_ns`: body origin position and body->NED rotation."""

    t_ns: int
    p_ned_m: np.ndarray
    R_ned_body: np.ndarray


@dataclass(frozen=True)
class VehicleState:
    """What the companion knows of its own vehicle, from MAVLink telemetry."""

    t_ns: int
    p_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    R_ned_body: np.ndarray
    armed: bool = False
    landed: bool = True
    mode: str = "UNKNOWN"
    autopilot: str = "unknown"  # "px4" | "ardupilot" | "unknown"

    @property
    def pose(self) -> Pose:
        return Pose(self.t_ns, self.p_ned_m, self.R_ned_body)

    @property
    def yaw_rad(self) -> float:
        return float(np.arctan2(self.R_ned_body[1, 0], self.R_ned_body[0, 0]))


@dataclass(frozen=True)
class DepthFrame:
    """One depth map: metres along the optical axis, float32 HxW; 0, NaN or inf = no depth."""

    t_ns: int
    depth_m: np.ndarray
    camera: CameraModel
    pose: Pose | None = None
    seq: int = 0


@dataclass(frozen=True)
class Detection:
    """A box in pixels: x0, y0 inclusive, x1, y1 exclusive (as in FRAMESET.md)."""

    bbox: tuple[int, int, int, int]
    confidence: float
    label: str = "drone"


@dataclass(frozen=True)
class Target:
    """A localized detection: a 3D point in the camera frame with covariance, and in NED when
    the host pose at capture is known."""

    t_ns: int
    p_cam_m: np.ndarray
    cov_cam_m2: np.ndarray
    detection: Detection
    p_ned_m: np.ndarray | None = None
    cov_ned_m2: np.ndarray | None = None


@dataclass(frozen=True)
class Track:
    """A tracked intruder in local NED: state [pN, pE, pD, vN, vE, vD] and its covariance."""

    track_id: int
    t_ns: int
    x_ned: np.ndarray
    P_ned: np.ndarray
    confirmed: bool = False
    hits: int = 0
    misses: int = 0

    @property
    def p_ned_m(self) -> np.ndarray:
        return self.x_ned[:3]

    @property
    def v_ned_m_s(self) -> np.ndarray:
        return self.x_ned[3:6]


@dataclass(frozen=True)
class VelocityCommand:
    """What avoidance asks of the autopilot: a NED velocity, or None to leave it alone."""

    t_ns: int
    v_ned_m_s: np.ndarray | None
    threat: bool
    reason: str = ""
    min_separation_m: float = float("inf")
    time_to_cpa_s: float = float("inf")
