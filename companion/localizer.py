"""3D localization of detected boxes (Carrio et al., IROS 2018, section III-C), and ours.

The paper's three ways to pick the reference depth Z_ref among the valid depths in a box:
  (1) `min`:       the minimum valid depth;
  (2) `q1-mean`:   the mean of the valid depths at or below the first quartile;
  (3) `q1-median`: the median of the valid depths at or below the first quartile;
then the chosen pixel P_i = argmin_i |Z_i - Z_ref| (ties: the one nearest the box centre),
reprojected to 3D.

Ours, `cluster`: the nearest *dense* depth cluster in the box. Flying pixels (stereo mixes
of drone and background at the silhouette) and speckle are sparse, so they never form a
cluster, and a background that fills most of the box is farther than the drone. The near
edge of the cluster is the first depth whose window (the drone's depth extent, taken equal
to its lateral extent from the box size, and 3 sigma_Z in quadrature) holds enough pixels;
a few median-shift steps then settle the window on the drone's depth mode. The cluster's
robust centre (median depth, mean pixel of its members) is pushed back along the viewing
ray by `offset_per_size` x the drone's extent, since stereo sees the near side of the drone
and the labels (and the tracker) want its geometric centre. Measured (bench/localizer.py):
its RMS depth error is 5-10x below `min`'s in every range bin.

Pixel convention: pixel (u, v) = (column, row) has its centre at integer coordinates, the
convention of `CameraModel.cx, cy` (OpenCV).

Covariance in the camera frame propagates sigma_Z = Z^2 sigma_d / (f B)
(`CameraModel.depth_sigma_m`) and a pixel uncertainty sigma_px in u and v through the
Jacobian of X = (u - cx) Z / fx, Y = (v - cy) Z / fy; an isotropic `body_sigma_m` stands for
where on the drone the point lies. It is rotated into NED as R_ned_cam C R_ned_cam^T.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from companion.detector import clip_bbox, validate_frame
from companion.frames import R_ned_cam, cam_to_ned
from companion.types import CameraModel, DepthFrame, Detection, Pose, Target

log = logging.getLogger(__name__)

PAPER_METHODS = ("min", "q1-mean", "q1-median")
METHODS = (*PAPER_METHODS, "cluster")


# --- reprojection ---------------------------------------------------------------------------

def reproject_disparity(u: float, v: float, d: float, *, f: float, cx_l: float, cy_l: float,
                        cx_r: float, T: float) -> np.ndarray:
    """The paper's form: [X Y Z] = T / (cx_l - cx_r - d) * [u - cx_l, v - cy_l, f].

    Sign conventions (OpenCV's stereoRectify Q matrix): `d` = u_l - u_r > 0 is the disparity
    of the pixel, `T` is the x translation of the right camera in the left camera's frame,
    i.e. T = -baseline for a right camera to the right of the left one, and cx_l, cx_r are
    the principal points of the two rectified cameras. With cx_l == cx_r this is
    -B / -d = B / d times [u - cx, v - cy, f], i.e. Z = f B / d.
    """
    w = T / (cx_l - cx_r - d)
    return w * np.array([u - cx_l, v - cy_l, f], dtype=np.float64)


def reproject_depth(u: float, v: float, z_m: float, camera: CameraModel) -> np.ndarray:
    """The depth form: X = (u - cx) Z / fx, Y = (v - cy) Z / fy, Z."""
    return np.array([(u - camera.cx) * z_m / camera.fx, (v - camera.cy) * z_m / camera.fy, z_m])


def reproject_jacobian(u: float, v: float, z_m: float, camera: CameraModel) -> np.ndarray:
    """d[X, Y, Z] / d[u, v, Z] of `reproject_depth`."""
    return np.array([[z_m / camera.fx, 0.0, (u - camera.cx) / camera.fx],
                     [0.0, z_m / camera.fy, (v - camera.cy) / camera.fy],
                     [0.0, 0.0, 1.0]])


# --- the paper's reference-depth methods ---------------------------------------------------

def reference_depth(z_valid: np.ndarray, method: str) -> float:
    """Z_ref of a paper method from the box's valid depths (non-empty, 1-D)."""
    if method == "min":
        return float(z_valid.min())
    q1 = np.quantile(z_valid, 0.25)
    # "Below the first quartile": <= so that a constant patch still has members.
    low = z_valid[z_valid <= q1]
    if method == "q1-mean":
        return float(low.mean())
    if method == "q1-median":
        return float(np.median(low))
    raise ValueError(f"unknown paper method {method!r}; known: {', '.join(PAPER_METHODS)}")


def choose_pixel(us: np.ndarray, vs: np.ndarray, zs: np.ndarray, z_ref: float,
                 centre_uv: tuple[float, float]) -> int:
    """Index of argmin |Z_i - Z_ref|; among equal distances, the one nearest `centre_uv`."""
    dz = np.abs(zs - z_ref)
    ties = np.flatnonzero(dz == dz.min())
    if ties.size == 1:
        return int(ties[0])
    r2 = (us[ties] - centre_uv[0]) ** 2 + (vs[ties] - centre_uv[1]) ** 2
    return int(ties[int(np.argmin(r2))])


# --- our method: nearest dense cluster -------------------------------------------------------

@dataclass(frozen=True)
class ClusterConfig:
    """Parameters of the `cluster` method.

    seed_extent_m: smallest depth extent of the window that finds the cluster's near edge:
        a window sqrt(extent^2 + (3 sigma_Z)^2) deep starting at a pixel is "dense" when it
        holds at least `min_fraction` of the box's valid pixels and at least `min_pixels`.
        With rotor discs and thin arms lost to stereo, a drone can be under 15 % of its box
        (0.15 made near-range errors 30x worse on the dev set; 0.02-0.08 gave the same).
    k_sigma: half-width of the cluster in noise sigmas, added (in quadrature) to half the
        drone's depth extent (taken equal to its lateral extent, from the box); 1.5 kept a
        far drone apart from a background 2-3 sigma behind it more often than 2.5 (dev set:
        RMS depth error at 10-15 m 0.35 vs 0.41 m, others equal).
    iterations: median-shift steps that move the window onto the cluster's centre.
    offset_per_size: centre-behind-surface offset as a fraction of the drone's lateral extent
        (visible pixels are the near side of the drone; the label is its geometric centre).
        0.086 is the least-squares fit of (Z_centre - median true visible depth) / extent
        over 400 rendered drones of all six models (noise-free, seed 11, 1-20 m), and again
        the fit minimising the relative depth error of this method on 585 noisy,
        untruncated frames (default StereoNoiseModel, seed 13); both are dev sets, the
        figures we quote come from other seeds.
    max_extent_m: cap on the extent taken from the box (a box with background in it).
    """

    seed_extent_m: float = 0.15
    min_fraction: float = 0.04
    min_pixels: int = 3
    k_sigma: float = 1.5
    iterations: int = 4
    offset_per_size: float = 0.086
    max_extent_m: float = 2.0


def nearest_dense_start(zsort: np.ndarray, camera: CameraModel, cfg: ClusterConfig,
                        extent_per_depth: float = 0.0) -> int:
    """Index into sorted depths of the near edge of the nearest dense cluster.

    For each sorted depth z_i, count the samples in [z_i, z_i + w(z_i)], w the drone's depth
    extent (at least `seed_extent_m`) and 3 sigma_Z in quadrature; the first z_i whose count
    reaches the density bar wins, so stray near pixels (speckle, flying pixels) that are too
    few to be a drone never set the depth, and a deep drone still counts as one cluster.
    """
    extent = np.clip(extent_per_depth * zsort, cfg.seed_extent_m, max(cfg.seed_extent_m,
                                                                       cfg.max_extent_m))
    width = np.sqrt(extent ** 2 + (3.0 * camera.depth_sigma_m(zsort)) ** 2)
    counts = np.searchsorted(zsort, zsort + width, side="right") - np.arange(zsort.size)
    need = max(cfg.min_pixels, int(np.ceil(cfg.min_fraction * zsort.size)))
    need = min(need, int(counts.max()))
    return int(np.argmax(counts >= need))


def nearest_dense_cluster(zs: np.ndarray, camera: CameraModel, cfg: ClusterConfig,
                          extent_per_depth: float = 0.0) -> np.ndarray:
    """Boolean mask over `zs` of the nearest dense depth cluster (never empty for non-empty zs).

    From the near edge z_0 (`nearest_dense_start`), a window of half-width
    h(c) = sqrt((extent(c) / 2)^2 + (k sigma_Z(c))^2), first [z_0, z_0 + 2 h], is moved onto
    the median c of its members a few times: it settles on the drone's depth mode, not on
    the background behind it. extent(c) = min(max_extent_m, extent_per_depth * c) is the
    drone's depth extent, taken equal to its lateral extent (box size in pixels / fx * Z).
    """
    def half(c: float) -> float:
        extent = min(cfg.max_extent_m, extent_per_depth * c)
        return float(np.hypot(0.5 * extent, cfg.k_sigma * camera.depth_sigma_m(c)))

    order = np.argsort(zs, kind="stable")
    zsort = zs[order]
    i = nearest_dense_start(zsort, camera, cfg, extent_per_depth)
    members = (zsort >= zsort[i]) & (zsort <= zsort[i] + 2.0 * half(float(zsort[i])))
    for _ in range(cfg.iterations):
        c = float(np.median(zsort[members]))
        window = np.abs(zsort - c) <= half(c)
        if not window.any() or np.array_equal(window, members):
            break
        members = window
    mask = np.zeros(zs.size, bool)
    mask[order[members]] = True
    return mask


# --- the localizer --------------------------------------------------------------------------

@dataclass(frozen=True)
class BoxPoint:
    """Where in a box the localizer put the target: pixel (u, v), depth and 3D camera point."""

    u: float
    v: float
    z_m: float
    p_cam_m: np.ndarray
    n_valid: int


class Localizer:
    """Boxes -> 3D targets in the camera frame and, when the host pose is known, local NED."""

    def __init__(self, *, method: str = "cluster", pixel_sigma_px: float = 1.0,
                 body_sigma_m: float = 0.1, cluster: ClusterConfig | None = None) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown localization method {method!r}; known: {', '.join(METHODS)}")
        if pixel_sigma_px < 0 or body_sigma_m < 0:
            raise ValueError("pixel_sigma_px and body_sigma_m must be >= 0")
        self.method = method
        self.pixel_sigma_px = pixel_sigma_px
        self.body_sigma_m = body_sigma_m
        self.cluster = cluster or ClusterConfig()

    def localize(self, frame: DepthFrame, detections: list[Detection], pose: Pose | None = None
                 ) -> list[Target]:
        """One Target per box that has valid depth; others are skipped with a logged reason.

        `pose` defaults to `frame.pose`; without a pose, `p_ned_m` and `cov_ned_m2` are None.
        """
        pose = pose if pose is not None else frame.pose
        reason = validate_frame(frame)
        if reason is not None:
            log.warning("localizer: skipping frame %d: %s", frame.seq, reason)
            return []
        depth = frame.depth_m
        targets = []
        for det in detections:
            point = self.locate(depth, frame.camera, det.bbox)
            if point is None:
                continue
            cov_cam = self.covariance(point, frame.camera)
            p_ned = cov_ned = None
            if pose is not None:
                R = R_ned_cam(frame.camera, pose)
                p_ned = cam_to_ned(frame.camera, pose, point.p_cam_m)
                cov_ned = R @ cov_cam @ R.T
            targets.append(Target(frame.t_ns, point.p_cam_m, cov_cam, det, p_ned, cov_ned))
        return targets

    def locate(self, depth_m: np.ndarray, camera: CameraModel, bbox: tuple[int, int, int, int]
               ) -> BoxPoint | None:
        """The 3D point of one box, or None (logged) when the box is empty or has no valid depth."""
        box = clip_bbox(bbox, depth_m.shape[1], depth_m.shape[0])
        if box is None:
            log.info("localizer: skipping box %s: empty inside the %dx%d image", bbox,
                     depth_m.shape[1], depth_m.shape[0])
            return None
        x0, y0, x1, y1 = box
        patch = depth_m[y0:y1, x0:x1]
        valid = camera.valid_depth(patch)
        if not valid.any():
            log.info("localizer: skipping box %s: no valid depth", bbox)
            return None
        vs, us = np.nonzero(valid)
        us = us.astype(np.float64) + x0
        vs = vs.astype(np.float64) + y0
        zs = patch[valid].astype(np.float64)
        if self.method == "cluster":
            return self._locate_cluster(us, vs, zs, camera, box)
        centre = (0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
        i = choose_pixel(us, vs, zs, reference_depth(zs, self.method), centre)
        return BoxPoint(us[i], vs[i], zs[i], reproject_depth(us[i], vs[i], zs[i], camera), zs.size)

    def _locate_cluster(self, us: np.ndarray, vs: np.ndarray, zs: np.ndarray,
                        camera: CameraModel, box: tuple[int, int, int, int]) -> BoxPoint:
        cfg = self.cluster
        size_px = max(box[2] - box[0], box[3] - box[1])
        m = nearest_dense_cluster(zs, camera, cfg, size_px / camera.fx)
        u, v, z = float(us[m].mean()), float(vs[m].mean()), float(np.median(zs[m]))
        extent = min(cfg.max_extent_m, size_px * z / camera.fx)
        p = reproject_depth(u, v, z, camera)
        p = p + cfg.offset_per_size * extent * p / np.linalg.norm(p)
        return BoxPoint(u, v, z, p, zs.size)

    def covariance(self, point: BoxPoint, camera: CameraModel) -> np.ndarray:
        """3x3 camera-frame covariance of `point` (symmetric positive semi-definite)."""
        s_z = float(camera.depth_sigma_m(point.z_m))
        J = reproject_jacobian(point.u, point.v, point.z_m, camera)
        S = np.diag([self.pixel_sigma_px ** 2, self.pixel_sigma_px ** 2, s_z ** 2])
        C = J @ S @ J.T + (self.body_sigma_m ** 2) * np.eye(3)
        return 0.5 * (C + C.T)
