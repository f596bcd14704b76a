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


_BOX, _CYL, _SPHERE, _DISC = range(4)
_KINDS = (_BOX, _CYL, _SPHERE, _DISC)
# Per-call numpy overhead expressed in pixels of kernel work: small shapes of one kind are
# intersected together over their union rectangle when that costs less than one call each.
# Measured on bench/render.py's zed-vga cases (median CPU ms per frame): never batching 16.5,
# 500 px 10.7, 2500 px 10.6, 10000 px 10.4, 50000 px 18.8: a broad optimum.
_BATCH_OVERHEAD_PX = 2500


def _perp_axes(n: np.ndarray) -> np.ndarray:
    """Columns (u, w, n): an orthonormal frame whose third axis is unit `n`."""
    norm = np.linalg.norm(n)
    if not norm > 0:
        raise ValueError("cylinder axis and disc normal must be non-zero")
    n = n / norm
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(n, u), n])


def _shape_params(p: Primitive) -> tuple:
    """(kind, point, axes, half extents, radius, length, capped) of one primitive.

    point: box/sphere/disc centre, cylinder base. axes: box axes as columns; for a cylinder
    or disc the last column is the axis or normal."""
    if isinstance(p, Box):
        axes = R_from_euler(p.roll_rad, p.pitch_rad, p.yaw_rad)
        half = np.abs(np.asarray(p.size_m, float)) / 2
        return _BOX, np.asarray(p.center_ned_m, float), axes, half, 0.0, 0.0, True
    if isinstance(p, Cylinder):
        r, length = abs(float(p.radius_m)), abs(float(p.length_m))
        return (_CYL, np.asarray(p.base_ned_m, float), _perp_axes(np.asarray(p.axis_ned, float)),
                np.array([r, r, length / 2]), r, length, bool(p.capped))
    if isinstance(p, Sphere):
        r = abs(float(p.radius_m))
        return _SPHERE, np.asarray(p.center_ned_m, float), np.eye(3), np.full(3, r), r, 0.0, True
    if isinstance(p, Disc):
        r = abs(float(p.radius_m))
        return (_DISC, np.asarray(p.center_ned_m, float), _perp_axes(np.asarray(p.normal_ned, float)),
                np.array([r, r, 0.0]), r, 0.0, True)
    raise TypeError(f"cannot render primitive {type(p).__name__}")


class _Group:
    """One scene or one drone model compiled into parameter arrays in its source frame (NED
    for a scene, body FRD for a drone model), with oriented bounding boxes for culling."""

    def __init__(self, prims: Sequence[Primitive]):
        self.grounds = tuple(p for p in prims if isinstance(p, Ground))
        shapes = [p for p in prims if not isinstance(p, Ground)]
        params = [_shape_params(p) for p in shapes]
        n = len(params)
        self.n = n
        self.kind = np.array([q[0] for q in params], dtype=np.int8)
        self.point = np.array([q[1] for q in params], float).reshape(n, 3)
        self.axes = np.array([q[2] for q in params], float).reshape(n, 3, 3)
        self.half = np.array([q[3] for q in params], float).reshape(n, 3)
        self.radius = np.array([q[4] for q in params], np.float32)
        self.length = np.array([q[5] for q in params], np.float32)
        self.capped = np.array([q[6] for q in params], bool)
        self.textured = np.array([p.textured for p in shapes], bool)
        if not (np.all(np.isfinite(self.point)) and np.all(np.isfinite(self.half))):
            raise ValueError("primitives must have finite positions and sizes")
        # OBB corners; a cylinder's box is centred half-way along its axis
        centre = self.point.copy()
        cyl = self.kind == _CYL
        centre[cyl] += self.axes[cyl, :, 2] * self.half[cyl, 2:3]
        scaled_axes = self.axes * self.half[:, None, :]
        self.corners = centre[:, None, :] + np.einsum("kc,nrc->nkr", _CORNER_SIGNS, scaled_axes)


class _Posed:
    """A group's parameters moved into the optical frame for one frame (float32)."""

    def __init__(self, g: _Group, R: np.ndarray, t: np.ndarray):
        self.point = (g.point @ R.T + t).astype(_F32)
        self.axes = np.matmul(R, g.axes).astype(_F32)
        self.half = g.half.astype(_F32)
        self.radius, self.length, self.capped = g.radius, g.length, g.capped


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (K, 3) arrays (np.cross is slow for small inputs)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _col(a: np.ndarray) -> np.ndarray:
    """(K,) parameters as (K, 1, 1) for broadcasting over a (K, h, w) batch of rays."""
    return a[:, None, None]


class DepthRenderer:
    """Renders true depth, drone segmentation and texture masks for one camera.

    The camera sits at the host pose with its mount (`camera.R_body_cam`, `t_body_cam_m`).
    Scenes are compiled once and cached (by value, a few at a time), drone models once each;
    the caches make one renderer unsafe to share between threads (use one per thread).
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
        R_nc = R_ned_cam(cam, pose)
        o_ned = np.asarray(pose.p_ned_m, float) + np.asarray(pose.R_ned_body, float) @ cam.t_body_cam_m
        if not (np.all(np.isfinite(R_nc)) and np.all(np.isfinite(o_ned))):
            raise ValueError("pose must be finite")
        R_cn = R_nc.T
        fb = _Framebuffer(cam.height, cam.width)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            groups = [self._scene_group(scene)] + ([_Group(tuple(distractors))] if distractors else [])
            for group in groups:
                for g in group.grounds:
                    self._ground(g, R_cn, o_ned, fb)
                self._draw_group(group, R_cn, -R_cn @ o_ned, 0, fb)
            spans = []
            for k, d in enumerate(drones, start=1):
                first = fb.n_tags
                rect = self._draw_group(self._drone_group(d.model), R_cn @ d.R_ned_body,
                                        R_cn @ (np.asarray(d.p_ned_m, float) - o_ned), k, fb)
                spans.append((first, fb.n_tags, rect))
        return fb.finish(self.camera, pose, drones, spans)

    # --- groups and culling -----------------------------------------------------------------

    def _scene_group(self, scene: Sequence[Primitive]) -> _Group:
        key = tuple(scene)
        try:
            hash(key)
        except TypeError:  # primitives holding arrays: fine to draw, not to cache
            return _Group(key)
        group = self._scene_cache.get(key)
        if group is None:
            group = _Group(key)
            self._scene_cache[key] = group
            if len(self._scene_cache) > self._cache_size:
                self._scene_cache.popitem(last=False)
        else:
            self._scene_cache.move_to_end(key)
        return group

    def _drone_group(self, model: str) -> _Group:
        group = self._drone_models.get(model)
        if group is None:
            group = _Group(drone_primitives(model, np.zeros(3), np.eye(3)))
            self._drone_models[model] = group
        return group

    def _rects(self, corners_cam: np.ndarray) -> np.ndarray:
        """(N, 4) pixel rectangles (v0, v1, u0, u1) of the rays that can hit bounding boxes
        given in the optical frame; empty (v0 >= v1 or u0 >= u1) for boxes out of view."""
        cam = self.camera
        n = corners_cam.shape[0]
        z = corners_cam[..., 2]
        front = z > _NEAR_M
        pts, keep = [corners_cam], [front]
        if not front.all():
            # Clip the box edges at the near plane, so a box reaching behind the camera gets
            # a tight, still conservative rectangle instead of the whole image.
            a = corners_cam[:, _BOX_EDGES[:, 0]]
            b = corners_cam[:, _BOX_EDGES[:, 1]]
            za, zb = a[..., 2], b[..., 2]
            cross = (za > _NEAR_M) != (zb > _NEAR_M)
            s = np.where(cross, (_NEAR_M * 1.0001 - za) / np.where(cross, zb - za, 1.0), 0.0)
            pts.append(a + s[..., None] * (b - a))
            keep.append(cross)
        lo = np.full((n, 2), np.inf)
        hi = np.full((n, 2), -np.inf)
        for p, k in zip(pts, keep, strict=True):
            zz = np.where(k, p[..., 2], 1.0)
            uv = np.stack([cam.fx * p[..., 0] / zz + cam.cx, cam.fy * p[..., 1] / zz + cam.cy], axis=-1)
            lo = np.minimum(lo, np.where(k[..., None], uv, np.inf).min(axis=1))
            hi = np.maximum(hi, np.where(k[..., None], uv, -np.inf).max(axis=1))
        ok = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
        lo = np.clip(np.where(ok[:, None], lo, 0.0), -1.0, 1e6)
        hi = np.clip(np.where(ok[:, None], hi, -1.0), -1.0, 1e6)
        rects = np.empty((n, 4), dtype=np.int64)
        rects[:, 0] = np.clip(np.ceil(lo[:, 1]), 0, cam.height)
        rects[:, 1] = np.clip(np.floor(hi[:, 1]) + 1, 0, cam.height)
        rects[:, 2] = np.clip(np.ceil(lo[:, 0]), 0, cam.width)
        rects[:, 3] = np.clip(np.floor(hi[:, 0]) + 1, 0, cam.width)
        return rects

    def _draw_group(self, group: _Group, R: np.ndarray, t: np.ndarray, drone_id: int,
                    fb: _Framebuffer) -> tuple[int, int, int, int] | None:
        """Draw a group's shapes; (R, t) map its source frame into the optical frame. Returns
        the union rectangle of what was drawn (None if nothing was in view)."""
        base = fb.add_tags(drone_id, group.textured)
        if group.n == 0:
            return None
        rects = self._rects(group.corners @ R.T + t)
        area = (rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])
        seen = (rects[:, 1] > rects[:, 0]) & (rects[:, 3] > rects[:, 2])
        if not seen.any():
            return None
        posed = _Posed(group, R, t)
        for kind in _KINDS:
            idx = np.flatnonzero(seen & (group.kind == kind))
            if idx.size == 0:
                continue
            r = rects[idx]
            union = (r[:, 0].min(), r[:, 1].max(), r[:, 2].min(), r[:, 3].max())
            u_area = (union[1] - union[0]) * (union[3] - union[2])
            if idx.size > 1 and u_area <= area[idx].mean() + _BATCH_OVERHEAD_PX:
                self._draw(kind, posed, idx, union, base, fb, drone_id)
            else:
                for i in idx:
                    self._draw(kind, posed, np.array([i]), tuple(rects[i]), base, fb, drone_id)
        drawn = rects[seen]
        return (int(drawn[:, 0].min()), int(drawn[:, 1].max()),
                int(drawn[:, 2].min()), int(drawn[:, 3].max()))

    def _draw(self, kind: int, posed: _Posed, idx: np.ndarray, rect, base: int,
              fb: _Framebuffer, drone_id: int) -> None:
        v0, v1, u0, u1 = (int(x) for x in rect)
        X, Y, dd2 = self._xs[u0:u1], self._ys[v0:v1], self._dd2[v0:v1, u0:u1]
        kernel = (self._box, self._cylinder, self._sphere, self._disc_shape)[kind]
        hit = kernel(posed, idx, X, Y, dd2)
        if idx.size == 1:
            t, own = hit[0], base + int(idx[0])
        else:
            arg = hit.argmin(axis=0)
            t = np.take_along_axis(hit, arg[None], axis=0)[0]
            own = (base + idx)[arg]
        fb.merge(v0, v1, u0, u1, t, own, drone_id)

    # --- ray intersections in the optical frame, batched over K shapes ----------------------
    # Rays d = (X[u], Y[v], 1): the ray parameter of a hit is its depth.

    @staticmethod
    def _lin(n: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """d . n for (K, 3) vectors n over the ray rectangle: (K, h, w)."""
        return (n[:, 0, None, None] * X) + (n[:, 1, None, None] * Y[:, None] + n[:, 2, None, None])

    def _box(self, P: _Posed, idx, X, Y, dd2):
        c, A, h = P.point[idx], P.axes[idx], P.half[idx]
        o = -np.einsum("kji,kj->ki", A, c)  # camera centre in each box frame
        inside = (np.abs(o) < h).all(axis=1)
        tnear = tfar = None
        for i in range(3):
            inv = _F32(1.0) / self._lin(A[:, :, i], X, Y)
            t1 = _col(-h[:, i] - o[:, i]) * inv
            t2 = _col(h[:, i] - o[:, i]) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2, out=t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo, out=tnear)
            tfar = hi if tfar is None else np.minimum(tfar, hi, out=tfar)
        hit = np.where(_col(inside), tfar, tnear) if inside.any() else tnear
        hit[~((tnear <= tfar) & (hit > _NEAR_M))] = np.inf
        return hit

    def _sphere(self, P: _Posed, idx, X, Y, dd2):
        c, r = P.point[idx], P.radius[idx]
        b = self._lin(c, X, Y)
        cc = np.einsum("ki,ki->k", c, c) - r * r
        # b^2 - dd2 cc written as dd2 r^2 - |d x c|^2, free of cancellation for small far
        # spheres; d x c = (Y cz - cy, cx - X cz, X cy - Y cx), the first two are 1-D
        cx, cy, cz = _col(c[:, 0]), _col(c[:, 1]), _col(c[:, 2])
        Xr, Yc = X[None, None, :], Y[None, :, None]
        cross2 = (Xr * cy - Yc * cx) ** 2
        cross2 += (Yc * cz - cy) ** 2
        cross2 += (cx - Xr * cz) ** 2
        root = np.sqrt(dd2 * _col(r * r) - cross2)
        if (cc < 0).any():  # camera inside a sphere sees its far side
            root *= _col(np.where(cc < 0, _F32(-1.0), _F32(1.0)))
        hit = (b - root) / dd2
        hit[~(hit > _NEAR_M)] = np.inf  # also clears NaN from rays that miss
        return hit

    def _disc_shape(self, P: _Posed, idx, X, Y, dd2):
        return self._disc(P.point[idx], P.axes[idx, :, 2], P.radius[idx], X, Y, dd2)

    def _disc(self, c, n, r, X, Y, dd2):
        hit = _col(np.einsum("ki,ki->k", n, c)) / self._lin(n, X, Y)
        dist2 = hit * hit * dd2 - _F32(2.0) * hit * self._lin(c, X, Y) + _col(np.einsum("ki,ki->k", c, c))
        hit[~((hit > _NEAR_M) & (dist2 <= _col(r * r)))] = np.inf
        return hit

    def _cylinder(self, P: _Posed, idx, X, Y, dd2):
        base, a, r = P.point[idx], P.axes[idx, :, 2], P.radius[idx]
        length, capped = P.length[idx], P.capped[idx]
        wa = -np.einsum("ki,ki->k", base, a)          # camera's coordinate along each axis
        wp = -base - wa[:, None] * a                  # ... and its offset across it
        cc = np.einsum("ki,ki->k", wp, wp) - r * r
        da = self._lin(a, X, Y)
        B = self._lin(wp, X, Y)
        A = dd2 - da * da
        # B^2 - A cc rewritten as A r^2 - (d . (wp x a))^2: no cancellation for thin, far
        # cylinders (a 5 cm wire at 60 m) in float32
        m = self._lin(_cross(wp, a), X, Y)
        root = np.sqrt(A * _col(r * r) - m * m)
        hit = (-B - root) / A
        s = _col(wa) + hit * da
        hit[~((hit > _NEAR_M) & (s >= 0) & (s <= _col(length)))] = np.inf
        far = ~capped | (cc < 0)  # the far wall shows inside open tubes (or from within)
        if far.any():
            t1 = (root - B) / A
            s1 = _col(wa) + t1 * da
            ok = _col(far) & np.isinf(hit) & (t1 > _NEAR_M) & (s1 >= 0) & (s1 <= _col(length))
            np.copyto(hit, t1, where=ok)
        caps = np.flatnonzero(capped & ((wa < 0) | (wa > length)))
        if caps.size:
            top = wa[caps] > length[caps]
            centre = base[caps] + a[caps] * np.where(top, length[caps], 0)[:, None]
            cap = self._disc(centre, a[caps], r[caps], X, Y, dd2)
            hit[caps] = np.minimum(hit[caps], cap)
        return hit

    def _ground(self, g: Ground, R_cn: np.ndarray, o_ned: np.ndarray, fb: _Framebuffer) -> None:
        """The plane D = g.d_m: hit where the ray heads towards it, rows/columns culled by the
        horizon line (d . e_down changes sign along a straight line in the image)."""
        height = g.d_m - o_ned[2]
        n = R_cn[:, 2] * np.sign(height)  # ray component towards the plane
        if height == 0:
            return
        W, H = len(self._xs), len(self._ys)
        ends_u = self._xs[[0, W - 1]]
        ends_v = self._ys[[0, H - 1]]
        rows = np.flatnonzero((n[0] * ends_u[None, :] + (n[1] * self._ys + n[2])[:, None] > 0).any(axis=1))
        cols = np.flatnonzero((n[0] * self._xs[:, None] + (n[1] * ends_v + n[2])[None, :] > 0).any(axis=1))
        if rows.size == 0 or cols.size == 0:
            return
        v0, v1, u0, u1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        nd = self._lin(R_cn[None, :, 2].astype(_F32), self._xs[u0:u1], self._ys[v0:v1])[0]
        hit = _F32(height) / nd
        hit[~(hit > _NEAR_M)] = np.inf
        tag = fb.add_tags(0, np.array([g.textured]))
        fb.merge(v0, v1, u0, u1, hit, tag, 0)


class _Framebuffer:
    """Depth buffer with the owner (tag) of every pixel; tags map to drone ids and texture."""

    def __init__(self, h: int, w: int):
        self.depth = np.full((h, w), np.inf, dtype=_F32)
        self.owner = np.zeros((h, w), dtype=np.int32)  # 0 = nothing drawn
        self._drone: list[np.ndarray] = [np.zeros(1, np.uint16)]
        self._plain: list[np.ndarray] = [np.zeros(1, bool)]
        self.n_tags = 1
        self.cover: dict[int, np.ndarray] = {}  # drone id -> silhouette ignoring occluders

    def add_tags(self, drone_id: int, textured: np.ndarray) -> int:
        base = self.n_tags
        self._drone.append(np.full(len(textured), drone_id, np.uint16))
        self._plain.append(~np.asarray(textured, bool))
        self.n_tags += len(textured)
        return base

    def merge(self, v0, v1, u0, u1, t: np.ndarray, own, drone_id: int) -> None:
        """Z-buffer `t` (depths of rectangle v0:v1, u0:u1) with owner tags `own`."""
        zbuf = self.depth[v0:v1, u0:u1]
        closer = t < zbuf
        np.copyto(zbuf, t, where=closer)
        np.copyto(self.owner[v0:v1, u0:u1], own, where=closer)
        if drone_id:
            cover = self.cover.get(drone_id)
            if cover is None:
                cover = self.cover[drone_id] = np.zeros(self.depth.shape, bool)
            cover[v0:v1, u0:u1] |= np.isfinite(t)

    def finish(self, camera: CameraModel, pose: Pose, drones: Sequence[DroneInstance],
               spans: list) -> RenderedFrame:
        plain = np.concatenate(self._plain)
        textureless = (np.take(plain, self.owner) if plain.any()
                       else np.zeros(self.depth.shape, bool))
        seg = np.zeros(self.depth.shape, np.uint16)
        truths = []
        for k, (d, (first, end, rect)) in enumerate(zip(drones, spans, strict=True), start=1):
            center = ned_to_cam(camera, pose, np.asarray(d.p_ned_m, float))
            if rect is None:
                truths.append(DroneTruth(d.model, None, center, 0, 0.0))
                continue
            v0, v1, u0, u1 = rect
            own = self.owner[v0:v1, u0:u1]
            mine = (own >= first) & (own < end)
            seg[v0:v1, u0:u1][mine] = k
            visible = int(np.count_nonzero(mine))
            silhouette = int(np.count_nonzero(self.cover[k][v0:v1, u0:u1])) if k in self.cover else 0
            bbox = None
            if visible:
                rows = np.flatnonzero(mine.any(axis=1))
                cols = np.flatnonzero(mine.any(axis=0))
                bbox = (u0 + int(cols[0]), v0 + int(rows[0]), u0 + int(cols[-1]) + 1, v0 + int(rows[-1]) + 1)
            occluded = 1.0 - visible / silhouette if silhouette else 0.0
            truths.append(DroneTruth(d.model, bbox, center, visible, float(occluded)))
        return RenderedFrame(self.depth, seg, textureless, tuple(truths))
