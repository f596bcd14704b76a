"""A vectorised numpy ray caster for the simulated depth camera.

Rays are fixed per camera: pixel (u, v) looks along d = ((u - cx)/fx, (v - cy)/fy, 1) in the
optical frame, so the ray parameter t of a hit *is* its depth Z. Each frame the primitives are
moved into the optical frame (not the rays into the world), and every dot product of a ray
with a fixed vector is a separable sum a*x[u] + b*y[v] + c: one broadcast add per term.

Speed comes from screen-space culling: each primitive's oriented bounding box is clipped at
the near plane and projected, and rays are intersected only inside that pixel rectangle. The
ground is analytic per pixel. Everything is float32 and single-threaded.

Assumptions: pinhole camera without distortion; surfaces are opaque; a pixel takes the
surface its centre ray hits first (no anti-aliasing; the stereo model adds edge effects).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.frames import R_from_euler, R_ned_cam, ned_to_cam
from companion.types import CameraModel, Pose
from sitl.drones import DroneInstance, drone_primitives
from sitl.scene import Box, Cylinder, Disc, Ground, Primitive, Sphere

_NEAR_M = 1e-3  # rays start at the optical centre; hits nearer than this are ignored
_F32 = np.float32
# The 12 edges of a box whose 8 corners are ordered by the bits (x, y, z) of their index.
_BOX_EDGES = np.array([(a, a | b) for a in range(8) for b in (1, 2, 4) if not a & b])
_CORNER_SIGNS = np.array([[(i >> k & 1) * 2 - 1 for k in range(3)] for i in range(8)], float)


@dataclass(frozen=True)
class DroneTruth:
    """Ground truth of one drone in a rendered frame.

    `bbox` = (x0, y0, x1, y1), x0/y0 inclusive, x1/y1 exclusive, around the drone's *visible*
    pixels; None when none is visible. `occluded_fraction` is the share of the drone's
    in-image silhouette hidden by nearer surfaces (0 when it has no pixel in the image).
    """

    model: str
    bbox: tuple[int, int, int, int] | None
    center_cam_m: np.ndarray
    visible_px: int
    occluded_fraction: float


@dataclass(frozen=True)
class RenderedFrame:
    """True depth Z (float32, inf = sky), drone ids (uint16, 0 = no drone, k = k-th drone),
    textureless-surface mask, and per-drone truth in the order the drones were given."""

    depth_m: np.ndarray
    seg: np.ndarray
    textureless: np.ndarray
    drones: tuple[DroneTruth, ...]


@dataclass(frozen=True)
class _Shape:
    """A primitive compiled in some source frame (NED for the scene, body for a drone model).

    kind: 'box' (centre, axes columns, half extents), 'cyl' (base, axis, radius, length,
    capped), 'sphere' (centre, radius), 'disc' (centre, normal, radius). `corners` (8, 3) is an
    oriented bounding box used for culling.
    """

    kind: str
    c: np.ndarray
    axes: np.ndarray
    half: np.ndarray
    radius: float
    length: float
    capped: bool
    textured: bool
    corners: np.ndarray


def _obb(c: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    return c + (_CORNER_SIGNS * half) @ axes.T


def _perp_axes(n: np.ndarray) -> np.ndarray:
    """Columns (u, w, n): an orthonormal frame whose third axis is unit `n`."""
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(n, u), n])


def _compile(p: Primitive) -> _Shape:
    if isinstance(p, Box):
        c = np.asarray(p.center_ned_m, float)
        axes = R_from_euler(p.roll_rad, p.pitch_rad, p.yaw_rad)
        half = np.abs(np.asarray(p.size_m, float)) / 2
        return _Shape("box", c, axes, half, 0.0, 0.0, True, p.textured, _obb(c, axes, half))
    if isinstance(p, Cylinder):
        axes = _perp_axes(np.asarray(p.axis_ned, float))
        a = axes[:, 2]
        base = np.asarray(p.base_ned_m, float)
        length, r = abs(float(p.length_m)), abs(float(p.radius_m))
        half = np.array([r, r, length / 2])
        return _Shape("cyl", base, axes, half, r, length, bool(p.capped), p.textured,
                      _obb(base + a * length / 2, axes, half))
    if isinstance(p, Sphere):
        c = np.asarray(p.center_ned_m, float)
        r = abs(float(p.radius_m))
        return _Shape("sphere", c, np.eye(3), np.full(3, r), r, 0.0, True, p.textured,
                      _obb(c, np.eye(3), np.full(3, r)))
    if isinstance(p, Disc):
        c = np.asarray(p.center_ned_m, float)
        axes = _perp_axes(np.asarray(p.normal_ned, float))
        r = abs(float(p.radius_m))
        half = np.array([r, r, 0.0])
        return _Shape("disc", c, axes, half, r, 0.0, True, p.textured, _obb(c, axes, half))
    raise TypeError(f"cannot render primitive {type(p).__name__}")


@dataclass(frozen=True)
class _Group:
    """Compiled shapes of one scene or one drone model, with stacked bounding corners."""

    shapes: tuple[_Shape, ...]
    corners: np.ndarray  # (N, 8, 3)
    grounds: tuple[Ground, ...]


def _compile_group(prims: Sequence[Primitive]) -> _Group:
    grounds = tuple(p for p in prims if isinstance(p, Ground))
    shapes = tuple(_compile(p) for p in prims if not isinstance(p, Ground))
    corners = np.stack([s.corners for s in shapes]) if shapes else np.zeros((0, 8, 3))
    return _Group(shapes, corners, grounds)


class DepthRenderer:
    """Renders true depth, drone segmentation and texture masks for one camera.

    The camera sits at the host pose with its mount (`camera.R_body_cam`, `t_body_cam_m`).
    Scenes are compiled once and cached (by value), drone models once per model.
    """

    def __init__(self, camera: CameraModel, *, scene_cache_size: int = 8):
        if camera.width <= 0 or camera.height <= 0 or camera.fx <= 0 or camera.fy <= 0:
            raise ValueError("camera needs positive image size and focal lengths")
        self.camera = camera
        self._xs = ((np.arange(camera.width) - camera.cx) / camera.fx).astype(_F32)
        self._ys = ((np.arange(camera.height) - camera.cy) / camera.fy).astype(_F32)
        self._dd2 = (self._ys[:, None] ** 2 + self._xs[None, :] ** 2 + 1).astype(_F32)
        self._scene_cache: OrderedDict[tuple, _Group] = OrderedDict()
        self._cache_size = scene_cache_size
        self._drone_models: dict[str, _Group] = {}

    # --- public -----------------------------------------------------------------------------

    def render(self, scene: Sequence[Primitive], pose: Pose,
               drones: Sequence[DroneInstance] = (),
               distractors: Sequence[Primitive] = ()) -> RenderedFrame:
        """Ray-cast `scene`, `distractors` and `drones` from the camera at `pose`."""
        cam = self.camera
        H, W = cam.height, cam.width
        R_nc = R_ned_cam(cam, pose)
        o_ned = np.asarray(pose.p_ned_m, float) + np.asarray(pose.R_ned_body, float) @ cam.t_body_cam_m
        if not (np.all(np.isfinite(R_nc)) and np.all(np.isfinite(o_ned))):
            raise ValueError("pose must be finite")
        R_cn = R_nc.T
        depth = np.full((H, W), np.inf, dtype=_F32)
        owner = np.zeros((H, W), dtype=np.int32)   # 1-based index into `tags`, 0 = nothing
        tags: list[tuple[int, bool]] = [(0, True)]  # (drone id, textured) per drawn shape

        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            groups = [(self._scene_group(scene), 0), (_compile_group(tuple(distractors)), 0)]
            for group, _ in groups:
                for g in group.grounds:
                    self._ground(g, R_cn, o_ned, depth, owner, tags)
                self._draw_group(group, R_cn, -R_cn @ o_ned, 0, depth, owner, tags, None)
            coverage = []
            for k, d in enumerate(drones, start=1):
                group = self._drone_group(d.model)
                R = R_cn @ d.R_ned_body
                t = R_cn @ (np.asarray(d.p_ned_m, float) - o_ned)
                cover = np.zeros((H, W), dtype=bool)
                self._draw_group(group, R, t, k, depth, owner, tags, cover)
                coverage.append(cover)

        tag_drone = np.array([t[0] for t in tags], dtype=np.uint16)
        tag_plain = np.array([not t[1] for t in tags], dtype=bool)
        seg = tag_drone[owner]
        textureless = tag_plain[owner]
        truths = tuple(self._truth(k, d, seg, coverage[k - 1], pose)
                       for k, d in enumerate(drones, start=1))
        return RenderedFrame(depth, seg, textureless, truths)

    # --- groups and culling -----------------------------------------------------------------

    def _scene_group(self, scene: Sequence[Primitive]) -> _Group:
        key = tuple(scene)
        group = self._scene_cache.get(key)
        if group is None:
            group = _compile_group(key)
            self._scene_cache[key] = group
            if len(self._scene_cache) > self._cache_size:
                self._scene_cache.popitem(last=False)
        else:
            self._scene_cache.move_to_end(key)
        return group

    def _drone_group(self, model: str) -> _Group:
        group = self._drone_models.get(model)
        if group is None:
            group = _compile_group(drone_primitives(model, np.zeros(3), np.eye(3)))
            self._drone_models[model] = group
        return group

    def _rects(self, corners_cam: np.ndarray) -> np.ndarray:
        """(N, 4) pixel rectangles (v0, v1, u0, u1) of bounding boxes given in the optical
        frame; empty rectangles (v0 >= v1 or u0 >= u1) for boxes not in view."""
        cam = self.camera
        n = corners_cam.shape[0]
        rects = np.zeros((n, 4), dtype=np.int64)
        if n == 0:
            return rects
        z = corners_cam[..., 2]
        front = z > _NEAR_M
        lo = np.full((n, 2), np.inf)
        hi = np.full((n, 2), -np.inf)
        inf_corner = front.all(axis=1)
        pts = [corners_cam]
        keep = [front]
        straddle = front.any(axis=1) & ~inf_corner
        if straddle.any():
            # Clip the box edges at the near plane so a box reaching behind the camera gets
            # a tight (but still conservative) rectangle instead of the whole image.
            a = corners_cam[:, _BOX_EDGES[:, 0]]
            b = corners_cam[:, _BOX_EDGES[:, 1]]
            za, zb = a[..., 2], b[..., 2]
            cross = (za > _NEAR_M) != (zb > _NEAR_M)
            s = np.where(cross, (_NEAR_M * 1.0001 - za) / np.where(cross, zb - za, 1.0), 0.0)
            pts.append(a + s[..., None] * (b - a))
            keep.append(cross)
        for p, k in zip(pts, keep, strict=True):
            with np.errstate(divide="ignore", invalid="ignore"):
                u = cam.fx * p[..., 0] / p[..., 2] + cam.cx
                v = cam.fy * p[..., 1] / p[..., 2] + cam.cy
            uv = np.stack([u, v], axis=-1)
            lo = np.minimum(lo, np.where(k[..., None], uv, np.inf).min(axis=1))
            hi = np.maximum(hi, np.where(k[..., None], uv, -np.inf).max(axis=1))
        ok = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
        lo = np.where(ok[:, None], lo, 0.0)
        hi = np.where(ok[:, None], hi, -1.0)
        rects[:, 0] = np.clip(np.ceil(lo[:, 1]), 0, cam.height)
        rects[:, 1] = np.clip(np.floor(hi[:, 1]) + 1, 0, cam.height)
        rects[:, 2] = np.clip(np.ceil(lo[:, 0]), 0, cam.width)
        rects[:, 3] = np.clip(np.floor(hi[:, 0]) + 1, 0, cam.width)
        rects[~ok] = 0
        return rects

    def _draw_group(self, group: _Group, R: np.ndarray, t: np.ndarray, drone_id: int,
                    depth: np.ndarray, owner: np.ndarray, tags: list, cover: np.ndarray | None) -> None:
        """Draw shapes given in a source frame; (R, t) map that frame into the optical frame."""
        if not group.shapes:
            return
        rects = self._rects(group.corners @ R.T + t)
        for shape, (v0, v1, u0, u1) in zip(group.shapes, rects, strict=True):
            if v0 >= v1 or u0 >= u1:
                continue
            hit = self._intersect(shape, R, t, v0, v1, u0, u1)
            if hit is None:
                continue
            zbuf = depth[v0:v1, u0:u1]
            closer = hit < zbuf
            tags.append((drone_id, shape.textured))
            np.copyto(zbuf, hit, where=closer)
            np.copyto(owner[v0:v1, u0:u1], len(tags) - 1, where=closer)
            if cover is not None:
                cover[v0:v1, u0:u1] |= np.isfinite(hit)

    # --- ray intersections in the optical frame (depth = ray parameter) ---------------------

    def _lin(self, n: np.ndarray, v0: int, v1: int, u0: int, u1: int) -> np.ndarray:
        """d . n for every ray in the rectangle: n_x x[u] + n_y y[v] + n_z."""
        return (_F32(n[0]) * self._xs[u0:u1])[None, :] + (_F32(n[1]) * self._ys[v0:v1] + _F32(n[2]))[:, None]

    def _intersect(self, s: _Shape, R: np.ndarray, t: np.ndarray, v0, v1, u0, u1) -> np.ndarray | None:
        c = R @ s.c + t
        if s.kind == "box":
            return self._box(c, R @ s.axes, s.half, v0, v1, u0, u1)
        if s.kind == "sphere":
            return self._sphere(c, s.radius, v0, v1, u0, u1)
        if s.kind == "disc":
            return self._disc(c, R @ s.axes[:, 2], s.radius, v0, v1, u0, u1)
        return self._cylinder(c, R @ s.axes[:, 2], s.radius, s.length, s.capped, v0, v1, u0, u1)

    def _box(self, c, axes, half, v0, v1, u0, u1):
        o = -(axes.T @ c)  # camera centre in the box frame
        inside = bool(np.all(np.abs(o) < half))
        tnear = tfar = None
        for i in range(3):
            inv = _F32(1.0) / self._lin(axes[:, i], v0, v1, u0, u1)
            t1 = _F32(-half[i] - o[i]) * inv
            t2 = _F32(half[i] - o[i]) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo, out=tnear)
            tfar = hi if tfar is None else np.minimum(tfar, hi, out=tfar)
        hit = tfar if inside else tnear
        miss = ~(tnear <= tfar) | ~(hit > _NEAR_M)
        hit[miss] = np.inf
        return hit

    def _sphere(self, c, r, v0, v1, u0, u1):
        dd2 = self._dd2[v0:v1, u0:u1]
        b = self._lin(c, v0, v1, u0, u1)
        cc = _F32(c @ c - r * r)
        disc = b * b - dd2 * cc
        root = np.sqrt(disc)
        hit = (b + root if cc < 0 else b - root) / dd2
        hit[~(hit > _NEAR_M)] = np.inf   # also clears NaN from rays that miss
        return hit

    def _disc(self, c, n, r, v0, v1, u0, u1):
        dd2 = self._dd2[v0:v1, u0:u1]
        hit = _F32(n @ c) / self._lin(n, v0, v1, u0, u1)
        dist2 = hit * hit * dd2 - _F32(2.0) * hit * self._lin(c, v0, v1, u0, u1) + _F32(c @ c)
        hit[~((hit > _NEAR_M) & (dist2 <= _F32(r * r)))] = np.inf
        return hit

    def _cylinder(self, base, a, r, length, capped, v0, v1, u0, u1):
        dd2 = self._dd2[v0:v1, u0:u1]
        w = -base                       # camera centre relative to the base
        wa = float(w @ a)
        wp = w - wa * a
        cc = _F32(wp @ wp - r * r)
        da = self._lin(a, v0, v1, u0, u1)
        B = self._lin(wp, v0, v1, u0, u1)
        A = dd2 - da * da
        root = np.sqrt(B * B - A * cc)
        hit = np.full(A.shape, np.inf, dtype=_F32)
        # The near wall root first; the far root shows the inside of an open tube.
        roots = (-B - root, -B + root) if not capped or cc < 0 else (-B - root,)
        for num in roots:
            t = num / A
            s = _F32(wa) + t * da
            ok = (t > _NEAR_M) & (s >= 0) & (s <= length) & np.isinf(hit)
            np.copyto(hit, t, where=ok)
        if capped and (wa < 0 or wa > length):
            cap = self._disc(base + a * (0.0 if wa < 0 else length), a, r, v0, v1, u0, u1)
            np.minimum(hit, cap, out=hit)
        return hit

    def _ground(self, g: Ground, R_cn, o_ned, depth, owner, tags) -> None:
        H, W = depth.shape
        nd = self._lin(R_cn[:, 2], 0, H, 0, W)  # d . e_down, in the optical frame
        hit = _F32(g.d_m - o_ned[2]) / nd
        closer = (hit > _NEAR_M) & (hit < depth)
        tags.append((0, g.textured))
        np.copyto(depth, hit, where=closer)
        np.copyto(owner, len(tags) - 1, where=closer)

    # --- truth ------------------------------------------------------------------------------

    def _truth(self, k: int, d: DroneInstance, seg: np.ndarray, cover: np.ndarray,
               pose: Pose) -> DroneTruth:
        mine = seg == k
        visible = int(np.count_nonzero(mine))
        silhouette = int(np.count_nonzero(cover))
        bbox = None
        if visible:
            rows = np.flatnonzero(mine.any(axis=1))
            cols = np.flatnonzero(mine.any(axis=0))
            bbox = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        occluded = 1.0 - visible / silhouette if silhouette else 0.0
        center = ned_to_cam(self.camera, pose, np.asarray(d.p_ned_m, float))
        return DroneTruth(d.model, bbox, center, visible, float(occluded))
