"""Depth from real stereo matching: a rendered, textured stereo pair through OpenCV's SGBM.

A second depth generator beside the parametric noise model of `sitl.stereo`: instead of
adding modelled errors to the true depth, it renders what a stereo camera sees and lets a
real matcher make the errors (holes on textureless surfaces, streaks, edge fattening,
speckles, mismatches, lost thin structures).

Per call:

1. True depth of the left camera and of the right one (the left shifted by `baseline_m`
   along optical x, same orientation: a rectified pair) from `sitl.render.DepthRenderer`.
   Both are rendered `num_disparities` columns wider on the left (the left one as an extra
   strip), so the matcher's search range is covered and the output has no dead left band.
2. Shading. Each surface pixel is back-projected to its world point; its normal comes from
   the depth map (one-sided differences, taking the side without a depth jump). The texture
   is solid, a function of the world point only, so both views see the same surface:
   a tileable pink-noise tile is projected along the normal's dominant NED axis (with a
   different offset per axis), mip-mapped by the pixel's footprint on the surface (so far
   and grazing surfaces lose contrast like a real pixel that integrates, instead of
   aliasing), plus a coarse layer of the same tile ~37x larger that breaks the fine tile's
   period. Albedo: a background value per frame, one per drone, and a flat value on
   `textured=False` surfaces (no texture at all there, so the matcher fails as it does on
   blurred rotor discs and white walls). Lambertian light from a random sun plus ambient;
   the sky is a gradient in elevation with faint clouds: a texture of the ray direction
   alone (a cube map of the same tile), so it sits at disparity 0 in both views, where a
   matcher finds nothing in range, instead of a featureless band it would fill with
   arbitrary matches.
3. Sensor: vignetting, a small exposure difference between the two cameras, Gaussian
   read noise, 8-bit rounding.
4. `cv2.StereoSGBM` (its own uniqueness test, left-right check `disp12MaxDiff` and speckle
   filter), disparity/16, depth Z = f B / d; d <= 0 and Z outside [min, max] (the camera's
   range) -> 0.

Assumptions: a pinhole pair without distortion or rolling shutter; opaque, matte surfaces;
the true depth of the left view is the ground truth the labels come from. Deterministic for
a given rng state (OpenCV's SGBM is deterministic).

What the matcher does with these images (ZED VGA, measured by bench/stereo_sgbm.py): on
textured ground 2-20 m away the disparity error is about 0.2 px RMS (0.23 px median over
`randomised` settings), with pixel locking (sub-pixel estimates pulled towards whole
pixels) as SGBM's Birchfield-Tomasi cost gives; a textureless wall keeps about 20% of its
pixels, filled with wrong disparities propagated along the scanlines; a featureless sky
(`sky_texture=0`) fills with streaks of arbitrary disparity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from companion.frames import R_ned_cam
from companion.types import CameraModel, Pose
from sitl.drones import DroneInstance
from sitl.render import DepthRenderer, RenderedFrame
from sitl.scene import Primitive

_F32 = np.float32
_TILE_PX = 1024          # fine texture tile, texels per side (a power of two)
_MIP_LEVELS = 8          # 1024 .. 8 texels
_COARSE_SCALE = 37.0     # coarse layer texel = fine texel x this (not a power of two)
_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


@dataclass(frozen=True)
class Appearance:
    """Scene look for one frame, drawn by `SgbmStereo.depth` from its rng."""

    sun_ned: np.ndarray          # unit vector towards the sun
    ambient: float               # share of light that does not depend on the normal
    background_albedo: float
    plain_albedo: float          # textureless surfaces
    drone_albedo: np.ndarray     # (n_drones + 1,), index k = k-th drone
    offsets_m: np.ndarray        # (3, 2) texture offsets per dominant axis
    sky_horizon: float
    sky_zenith: float
    right_gain: float            # right exposure / left exposure


@dataclass(frozen=True)
class StereoRender:
    """True depth of a stereo pair: the left camera's frame (labels), the left view widened
    by the pad on the left (depth, drone ids, textureless mask) and the right view (widened)."""

    pose: Pose
    n_drones: int
    left: RenderedFrame
    depth_wide_m: np.ndarray
    seg_wide: np.ndarray
    textureless_wide: np.ndarray
    right: RenderedFrame


class SgbmStereo:
    """Depth maps from a rendered stereo pair matched with OpenCV StereoSGBM.

    Matcher keywords follow `cv2.StereoSGBM_create` (P1/P2 as multiples of block_size^2,
    OpenCV's recommended 8 and 32 for one channel). `mode` is "3way" by default: the
    fastest in bench/stereo_sgbm.py (74 ms CPU per ZED VGA pair against 97 for MODE_SGBM and
    162 for MODE_HH4). Appearance keywords: `texture_contrast` (std of the albedo modulation),
    `texel_m` (world size of a fine texel), `noise_dn` (read noise, 8-bit levels),
    `vignetting` (relative fall-off at the image corner), `exposure_jitter` (std of the
    right/left gain ratio), `sky_texture` (std of the cloud modulation; 0 = a featureless
    sky, which SGBM fills with streaks of arbitrary disparity). One instance holds renderers
    with caches: use one per thread.
    """

    def __init__(self, camera: CameraModel, *, num_disparities: int = 64, block_size: int = 5,
                 p1: float = 8.0, p2: float = 32.0, uniqueness_ratio: int = 10,
                 speckle_window_px: int = 100, speckle_range: int = 2, disp12_max_diff: int = 1,
                 pre_filter_cap: int = 63, mode: str = "3way", texture_contrast: float = 0.35,
                 texel_m: float = 0.01, noise_dn: float = 1.5, vignetting: float = 0.2,
                 exposure_jitter: float = 0.03, sky_texture: float = 0.05, pad_left: bool = True):
        if num_disparities <= 0 or num_disparities % 16:
            raise ValueError("num_disparities must be a positive multiple of 16")
        if block_size < 1 or block_size % 2 == 0:
            raise ValueError("block_size must be odd and >= 1")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {', '.join(_MODES)}")
        if not 0 < p1 < p2:
            raise ValueError("need 0 < p1 < p2")
        if texel_m <= 0 or texture_contrast < 0 or noise_dn < 0 or not 0 <= vignetting < 1 \
                or exposure_jitter < 0 or sky_texture < 0:
            raise ValueError("texel_m must be > 0; contrast, noise, jitter >= 0; vignetting in [0, 1)")
        if camera.width <= 0 or camera.height <= 0 or camera.baseline_m <= 0:
            raise ValueError("camera needs a positive image size and baseline")
        self.camera = camera
        self.num_disparities = num_disparities
        self.block_size = block_size
        self.mode = mode
        self.texture_contrast = float(texture_contrast)
        self.texel_m = float(texel_m)
        self.noise_dn = float(noise_dn)
        self.vignetting = float(vignetting)
        self.exposure_jitter = float(exposure_jitter)
        self.sky_texture = float(sky_texture)
        self.pad = num_disparities if pad_left else 0
        area = block_size * block_size
        self._matcher = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
            P1=int(round(p1 * area)), P2=int(round(p2 * area)), disp12MaxDiff=int(disp12_max_diff),
            preFilterCap=int(pre_filter_cap), uniquenessRatio=int(uniqueness_ratio),
            speckleWindowSize=int(speckle_window_px), speckleRange=int(speckle_range),
            mode=_MODES[mode])
        wide = replace(camera, width=camera.width + self.pad, cx=camera.cx + self.pad)
        self._wide = wide
        self._left = DepthRenderer(camera)
        self._strip = (DepthRenderer(replace(camera, width=self.pad, cx=camera.cx + self.pad))
                       if self.pad else None)
        self._right = DepthRenderer(wide)
        self._xs = ((np.arange(wide.width) - wide.cx) / wide.fx).astype(_F32)
        self._ys = ((np.arange(wide.height) - wide.cy) / wide.fy).astype(_F32)
        r2 = ((self._xs * wide.fx / (camera.width / 2)) ** 2)[None, :] \
            + ((self._ys * wide.fy / (camera.height / 2)) ** 2)[:, None]
        self._vignette = (1.0 - self.vignetting * r2 / 2.0).astype(_F32)  # corner r2 = 2
        self._inv_ray_norm = (1.0 / np.sqrt(1.0 + self._xs[None, :] ** 2 + self._ys[:, None] ** 2)
                              ).astype(_F32)
        x, y = np.broadcast_arrays(self._xs[None, :], self._ys[:, None])
        self._x_flat, self._y_flat = x.ravel().copy(), y.ravel().copy()

    @classmethod
    def randomised(cls, camera: CameraModel, rng: np.random.Generator) -> SgbmStereo:
        """Varied matcher and sensor settings, so training data covers several matchers:
        window 3-9 px, smoothness penalties, uniqueness, speckle filter and left-right check
        on or off, weak to strong texture, clean to noisy sensors."""
        block = int(rng.choice([3, 5, 7, 9]))
        p1 = float(rng.uniform(4.0, 16.0))
        # keyword arguments are evaluated left to right: the look is drawn last, as it always was
        return cls(camera, num_disparities=int(rng.choice([64, 80])), block_size=block,
                   p1=p1, p2=p1 * float(rng.uniform(2.5, 8.0)),
                   uniqueness_ratio=int(rng.integers(3, 16)),
                   speckle_window_px=int(rng.choice([0, 50, 100, 200])),
                   speckle_range=int(rng.integers(1, 3)),
                   disp12_max_diff=int(rng.choice([-1, 0, 1, 2])),
                   pre_filter_cap=int(rng.integers(15, 64)),
                   mode=str(rng.choice(["3way", "3way", "sgbm"])), **random_look(rng))

    # --- public -----------------------------------------------------------------------------

    def depth(self, scene: Sequence[Primitive], pose: Pose, drones: Sequence[DroneInstance] = (),
              distractors: Sequence[Primitive] = (), *, rng: np.random.Generator
              ) -> tuple[np.ndarray, RenderedFrame]:
        """Matched depth (float32 metres, 0 = none, HxW of the camera) and the left camera's
        true RenderedFrame (the labels' source)."""
        pair = self.render(scene, pose, drones, distractors)
        img_l, img_r = self.images(pair, rng)
        return self.match(img_l, img_r), pair.left

    def render(self, scene: Sequence[Primitive], pose: Pose, drones: Sequence[DroneInstance] = (),
               distractors: Sequence[Primitive] = ()) -> StereoRender:
        """True depth of both views (step 1 of the module docstring)."""
        left = self._left.render(scene, pose, drones, distractors)
        if self._strip is None:
            wide = (left.depth_m, left.seg, left.textureless)
        else:
            strip = self._strip.render(scene, pose, drones, distractors)
            wide = (np.hstack([strip.depth_m, left.depth_m]), np.hstack([strip.seg, left.seg]),
                    np.hstack([strip.textureless, left.textureless]))
        shift = R_ned_cam(self.camera, pose) @ np.array([self.camera.baseline_m, 0.0, 0.0])
        moved = Pose(pose.t_ns, np.asarray(pose.p_ned_m, float) + shift, pose.R_ned_body)
        right = self._right.render(scene, moved, drones, distractors)
        return StereoRender(pose, len(drones), left, *wide, right)

    def images(self, pair: StereoRender, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The 8-bit left and right images of the widened camera (steps 2 and 3)."""
        look = self._appearance(pair.n_drones, rng)
        shift = R_ned_cam(self.camera, pair.pose) @ np.array([self.camera.baseline_m, 0.0, 0.0])
        sky = self._sky(R_ned_cam(self.camera, pair.pose), look)
        rad_l = self._shade(pair.pose, np.zeros(3), pair.depth_wide_m, pair.seg_wide,
                            pair.textureless_wide, look, sky)
        rad_r = self._shade(pair.pose, shift, pair.right.depth_m, pair.right.seg,
                            pair.right.textureless, look, sky)
        return self._sensor(rad_l, _F32(1.0), rng), self._sensor(rad_r, _F32(look.right_gain), rng)

    def match(self, img_l: np.ndarray, img_r: np.ndarray) -> np.ndarray:
        """SGBM on a widened 8-bit pair, cropped to the camera: depth in metres (step 4)."""
        if img_l.shape != (self._wide.height, self._wide.width) or img_r.shape != img_l.shape \
                or img_l.dtype != np.uint8 or img_r.dtype != np.uint8:
            raise ValueError(f"need two uint8 images of {(self._wide.height, self._wide.width)}")
        disp = self._disparity_16(img_l, img_r)[:, self.pad:].astype(_F32)
        return self.depth_from_disparity(disp * _F32(1.0 / 16.0))

    def _disparity_16(self, img_l: np.ndarray, img_r: np.ndarray) -> np.ndarray:
        """The matcher's fixed-point disparity (16 x pixels, int16) of the widened pair."""
        return self._matcher.compute(img_l, img_r)

    def depth_from_disparity(self, disp_px: np.ndarray) -> np.ndarray:
        """Z = f B / d in metres; d <= 0 (SGBM's invalid) or Z outside the camera's range -> 0."""
        cam = self.camera
        with np.errstate(divide="ignore"):
            z = _F32(cam.fx * cam.baseline_m) / disp_px
        bad = ~((disp_px > 0) & (z >= _F32(cam.min_depth_m)) & (z <= _F32(cam.max_depth_m)))
        z[bad] = 0.0
        return z

    # --- shading ----------------------------------------------------------------------------

    def _appearance(self, n_drones: int, rng: np.random.Generator) -> Appearance:
        el, az = rng.uniform(np.radians(15.0), np.radians(80.0)), rng.uniform(-np.pi, np.pi)
        sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
        return Appearance(
            sun_ned=sun, ambient=float(rng.uniform(0.25, 0.6)),
            background_albedo=float(rng.uniform(0.3, 0.8)),
            plain_albedo=float(rng.uniform(0.3, 0.95)),
            drone_albedo=rng.uniform(0.1, 0.9, n_drones + 1),
            offsets_m=rng.uniform(0.0, 500.0, (3, 2)),
            sky_horizon=float(rng.uniform(0.7, 0.95)), sky_zenith=float(rng.uniform(0.4, 0.75)),
            right_gain=float(1.0 + self.exposure_jitter * rng.standard_normal()))

    def _sky(self, R_nc: np.ndarray, look: Appearance) -> np.ndarray:
        """Sky radiance over the widened image: a gradient in elevation with clouds, both
        functions of the ray direction only, hence one image for both views. The clouds are
        textured at half resolution and upsampled (they need no finer detail to pin the sky
        at disparity 0)."""
        r = R_nc[2].astype(_F32)
        up = -(r[0] * self._xs[None, :] + (r[1] * self._ys + r[2])[:, None]) * self._inv_ray_norm
        sky = look.sky_horizon + (look.sky_zenith - look.sky_horizon) * np.clip(up, _F32(0.0), _F32(1.0))
        if self.sky_texture > 0:
            xs, ys = self._xs[::2], self._ys[::2]
            x, y = np.broadcast_arrays(xs[None, :], ys[:, None])
            d = _rotate(R_nc.astype(_F32), (x.ravel(), y.ravel(), np.ones(x.size, _F32)))
            # a point on the unit cube around the camera; 300 texels per face half-width
            scale = _F32(300.0) / np.maximum(np.maximum(np.abs(d[0]), np.abs(d[1])), np.abs(d[2]))
            p = tuple(c * scale for c in d)
            foot = np.full(x.size, _F32(600.0 / self.camera.fx))
            tex = self._texture(p, d, foot, look.offsets_m, texel_m=1.0).reshape(x.shape)
            tex = cv2.resize(tex, (sky.shape[1], sky.shape[0]), interpolation=cv2.INTER_LINEAR)
            tex *= _F32(self.sky_texture)
            tex += _F32(1.0)
            sky *= tex
        return sky.astype(_F32)

    def _shade(self, pose: Pose, shift_ned: np.ndarray, depth: np.ndarray, seg: np.ndarray,
               plain: np.ndarray, look: Appearance, sky: np.ndarray) -> np.ndarray:
        """Radiance in [0, ~1] (float32) of one view of the widened camera."""
        cam = self.camera
        R_nc = R_ned_cam(cam, pose)
        o_ned = np.asarray(pose.p_ned_m, float) + np.asarray(pose.R_ned_body, float) @ cam.t_body_cam_m
        out = sky.copy()
        surface = np.isfinite(depth) & (depth > 0)
        idx = np.flatnonzero(surface)
        if idx.size == 0:
            return out
        z = depth.reshape(-1)[idx]
        x, y = self._x_flat[idx], self._y_flat[idx]
        gu, gv = _slopes(np.where(surface, depth, _F32(1e6)))
        n_cam = _surface_normal_cam(z, gu.reshape(-1)[idx], gv.reshape(-1)[idx], x, y, cam.fx, cam.fy)
        inv_ray = self._inv_ray_norm.reshape(-1)[idx]
        cos = np.abs(n_cam[0] * x + n_cam[1] * y + n_cam[2]) * inv_ray
        foot_m = z / (_F32(cam.fx) * np.maximum(cos, _F32(0.2)))
        R = R_nc.astype(_F32)
        n = _rotate(R, n_cam)
        # World points relative to an origin wrapped by the coarse texture period (a whole
        # number of fine periods), so float32 keeps sub-texel precision far from home.
        period = self.texel_m * _COARSE_SCALE * _TILE_PX
        origin = np.mod(o_ned + shift_ned, period).astype(_F32)
        p = _rotate(R, (x * z, y * z, z))
        p = tuple(p[i] + origin[i] for i in range(3))
        tex = self._texture(p, n, foot_m, look.offsets_m)
        seg_f, plain_f = seg.reshape(-1)[idx], plain.reshape(-1)[idx]
        albedo = np.where(seg_f > 0, look.drone_albedo[np.minimum(seg_f, len(look.drone_albedo) - 1)],
                          look.background_albedo).astype(_F32)
        tex *= _F32(self.texture_contrast)
        tex += _F32(1.0)
        albedo *= np.clip(tex, _F32(0.05), _F32(2.0))
        albedo[plain_f] = look.plain_albedo
        sun = look.sun_ned.astype(_F32)
        lambert = np.clip(n[0] * sun[0] + n[1] * sun[1] + n[2] * sun[2], 0.0, 1.0)
        out.reshape(-1)[idx] = albedo * (_F32(look.ambient) + _F32(1.0 - look.ambient) * lambert)
        return out

    def _texture(self, p: tuple[np.ndarray, ...], n: tuple[np.ndarray, ...], foot_m: np.ndarray,
                 offsets_m: np.ndarray, texel_m: float | None = None) -> np.ndarray:
        """Zero-mean solid texture at world points `p` with normals `n` (component arrays
        N, E, D): the tile on the plane across the normal's dominant axis."""
        texel_m = self.texel_m if texel_m is None else texel_m
        an, ae, ad = np.abs(n[0]), np.abs(n[1]), np.abs(n[2])
        along_n = (an >= ae) & (an >= ad)
        along_d = ~along_n & (ad >= ae)
        # axis N -> plane (E, D), axis E -> (N, D), axis D -> (N, E)
        s = np.where(along_n, p[1], p[0])
        t = np.where(along_d, p[1], p[2])
        off = offsets_m.astype(_F32)
        s += np.where(along_n, off[0, 0], np.where(along_d, off[2, 0], off[1, 0]))
        t += np.where(along_n, off[0, 1], np.where(along_d, off[2, 1], off[1, 1]))
        k = _F32(1.0 / texel_m)
        fine = self._sample(s * k, t * k, foot_m * k)
        # the coarse layer's texels are ~37 pixel footprints wide even at the far limit, so
        # its finest level serves (no mip-mapping needed)
        k = _F32(1.0 / (texel_m * _COARSE_SCALE))
        coarse = _remap(_mip_atlas(_TILE_PX)[0], _wrap(s * k + _F32(0.5)), _wrap(t * k + _F32(0.5)))
        coarse *= _F32(0.6)
        coarse += fine
        return coarse

    def _sample(self, u: np.ndarray, v: np.ndarray, foot_texel: np.ndarray) -> np.ndarray:
        """Trilinear mip-mapped lookup of the tile at texel coordinates (u, v), the level from
        each pixel's footprint in texels (so a pixel averages what it covers): two bilinear
        lookups in the mip atlas, at the level below and above, blended."""
        atlas, scale, ox, oy = _mip_atlas(_TILE_PX)
        u, v = _wrap(u), _wrap(v)
        lod = np.clip(np.log2(np.maximum(foot_texel, _F32(1e-6))), _F32(0.0), _F32(_MIP_LEVELS - 1.001))
        lvl = lod.astype(np.intp)
        frac = lod - lvl
        k = np.take(scale, lvl)
        a = _remap(atlas, u * k + np.take(ox, lvl), v * k + np.take(oy, lvl))
        lvl += 1
        k *= _F32(0.5)
        b = _remap(atlas, u * k + np.take(ox, lvl), v * k + np.take(oy, lvl))
        b -= a
        b *= frac
        b += a
        return b

    def _sensor(self, radiance: np.ndarray, gain: np.float32, rng: np.random.Generator) -> np.ndarray:
        img = radiance * self._vignette * (gain * _F32(220.0))
        if self.noise_dn > 0:
            img += rng.standard_normal(img.shape, dtype=_F32) * _F32(self.noise_dn)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def random_look(rng: np.random.Generator) -> dict:
    """Appearance and sensor keywords of a randomised stereo pair: weak to strong texture,
    clean to noisy sensors (the same draws for every matcher)."""
    return {"texture_contrast": float(rng.uniform(0.12, 0.6)),
            "texel_m": float(np.exp(rng.uniform(np.log(0.004), np.log(0.03)))),
            "noise_dn": float(rng.uniform(0.5, 4.0)), "vignetting": float(rng.uniform(0.0, 0.4)),
            "exposure_jitter": float(rng.uniform(0.0, 0.06)),
            "sky_texture": float(rng.uniform(0.0, 0.2))}


class BmStereo(SgbmStereo):
    """The same rendered stereo pair matched by OpenCV's block matcher (`cv2.StereoBM`): no
    smoothness term, a texture threshold that leaves weakly textured windows empty, larger
    windows that fatten edges more, and a prefilter of its own. No training set uses it: a
    second real matcher, held out, to measure how the detector carries over to stereo errors it
    never saw (a ZED's or a RealSense's matcher is neither of ours).

    Keywords as `SgbmStereo` (p1, p2 and mode do not apply) plus `texture_threshold` and
    `prefilter` ("xsobel" or "normalized"); `block_size` odd in 5..255.

    The left-right check and the speckle filter run here, after the matcher, not inside
    `cv2.StereoBM`: OpenCV 5.1's own left-right check reads memory it did not initialise, so a
    few pixels of a frame (3-85 of 252 672 in ZED VGA frames) changed with the process's heap,
    from run to run. The right view's disparity comes from matching the mirrored pair (OpenCV
    derives it from its cost volume instead); a left pixel is dropped when the right view has no
    disparity where it lands, or one that differs by more than `disp12_max_diff` px (< 0 turns
    the check off); then speckles are removed with the arguments StereoBM gives
    `cv2.filterSpeckles`.
    """

    def __init__(self, camera: CameraModel, *, block_size: int = 15, texture_threshold: int = 10,
                 prefilter: str = "xsobel", prefilter_size: int = 9, **kwargs):
        if block_size < 5 or block_size % 2 == 0:
            raise ValueError("StereoBM needs an odd block_size >= 5")
        if prefilter not in ("xsobel", "normalized"):
            raise ValueError("prefilter must be xsobel or normalized")
        super().__init__(camera, block_size=block_size, **kwargs)
        bm = cv2.StereoBM_create(numDisparities=self.num_disparities, blockSize=block_size)
        bm.setPreFilterType(cv2.STEREO_BM_PREFILTER_XSOBEL if prefilter == "xsobel"
                            else cv2.STEREO_BM_PREFILTER_NORMALIZED_RESPONSE)
        bm.setPreFilterSize(int(prefilter_size))
        bm.setPreFilterCap(int(kwargs.get("pre_filter_cap", 31)))
        bm.setTextureThreshold(int(texture_threshold))
        bm.setUniquenessRatio(int(kwargs.get("uniqueness_ratio", 10)))
        bm.setSpeckleWindowSize(0)  # both after the matcher (`_disparity_16`)
        bm.setDisp12MaxDiff(-1)
        self._speckle_window_px = int(kwargs.get("speckle_window_px", 100))
        self._speckle_range = int(kwargs.get("speckle_range", 2))
        self._disp12_max_diff = int(kwargs.get("disp12_max_diff", 1))
        self._matcher = bm

    def _disparity_16(self, img_l: np.ndarray, img_r: np.ndarray) -> np.ndarray:
        """Block matching, then the left-right check and the speckle filter (class docstring)."""
        invalid = np.int16(-16)  # OpenCV's (minDisparity - 1) * 16
        disp = self._matcher.compute(img_l, img_r)
        if self._disp12_max_diff >= 0:
            disp = _left_right_checked(disp, self._matcher.compute(img_r[:, ::-1].copy(),
                                                                   img_l[:, ::-1].copy())[:, ::-1],
                                       self._disp12_max_diff, invalid)
        if self._speckle_window_px > 0:
            # OpenCV's StereoBM passes speckleRange as it is, in 1/16 px (SGBM scales it by 16)
            cv2.filterSpeckles(disp, int(invalid), self._speckle_window_px, self._speckle_range)
        return disp

    @classmethod
    def randomised(cls, camera: CameraModel, rng: np.random.Generator) -> BmStereo:
        """Varied block-matcher settings (window 7-21 px, texture threshold, uniqueness,
        speckle filter, left-right check, prefilter) and the same looks as SGBM's."""
        return cls(camera, num_disparities=int(rng.choice([64, 80])),
                   block_size=int(rng.choice([7, 9, 11, 15, 21])),
                   texture_threshold=int(rng.integers(3, 25)),
                   prefilter=str(rng.choice(["xsobel", "normalized"])),
                   prefilter_size=int(rng.choice([5, 9, 15])),
                   uniqueness_ratio=int(rng.integers(3, 20)),
                   speckle_window_px=int(rng.choice([0, 50, 100, 200])),
                   speckle_range=int(rng.integers(1, 4)),
                   disp12_max_diff=int(rng.choice([-1, 0, 1, 2])),
                   pre_filter_cap=int(rng.integers(15, 64)), **random_look(rng))


def _left_right_checked(disp_l16: np.ndarray, disp_r16: np.ndarray, max_diff_px: int,
                        invalid: np.int16) -> np.ndarray:
    """`disp_l16` (left view, 16 x px, int16) with `invalid` where the right view's disparity
    `disp_r16` at the matched pixel x - d is invalid or differs by more than `max_diff_px`."""
    d_px = np.where(disp_l16 >= 0, (disp_l16.astype(np.int32) + 8) >> 4, -1)
    x_r = np.arange(disp_l16.shape[1]) - d_px
    ok = (d_px >= 0) & (x_r >= 0)
    d_r = np.take_along_axis(disp_r16, np.where(ok, x_r, 0), axis=1).astype(np.int32)
    keep = ok & (d_r >= 0) & (np.abs(((d_r + 8) >> 4) - d_px) <= max_diff_px)
    return np.where(keep, disp_l16, invalid).astype(np.int16)


def _wrap(u: np.ndarray) -> np.ndarray:
    """Texel coordinates folded into [0, tile size) (cv2.remap needs them small)."""
    return u - np.floor(u * _F32(1.0 / _TILE_PX)) * _F32(_TILE_PX)


def _rotate(R: np.ndarray, v: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """R @ v for component arrays v = (x, y, z)."""
    return tuple(R[i, 0] * v[0] + R[i, 1] * v[1] + R[i, 2] * v[2] for i in range(3))


def _remap(tile: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup at pixel coordinates of `tile`. The points are laid out as rows of
    1024, since cv2.remap takes maps of under 32767 rows."""
    n = len(u)
    rows = -(-n // 1024)
    mu = np.zeros(rows * 1024, _F32)
    mv = np.zeros(rows * 1024, _F32)
    mu[:n] = u
    mv[:n] = v
    out = cv2.remap(tile, mu.reshape(rows, 1024), mv.reshape(rows, 1024), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


# Depth beyond which a surface's normal is worked out as if at this depth (a grazing ray-cast
# hit far past every camera's range); below it the normal is computed exactly as before.
_NORMAL_Z_MAX_M = _F32(1e6)


def _surface_normal_cam(z: np.ndarray, gu: np.ndarray, gv: np.ndarray, x: np.ndarray, y: np.ndarray,
                        fx: float, fy: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normal (camera frame, component arrays) of the surface Z(u, v) at depths `z` (m,
    float32) with slopes dZ/du `gu`, dZ/dv `gv` at normalised image coordinates `x`, `y`.

    Behind a pinhole, dP/du x dP/dv up to scale, facing the camera, is (f_x Z_u, f_y Z_v,
    -(Z + x f_x Z_u + y f_y Z_v)). Component arrays throughout: numpy is several times slower
    on (N, 3) rows. A pixel with sky or a jump on both sides has no slope to measure: it is
    capped at a surface seen at ~89 deg, so the normal stays finite; depths past
    `_NORMAL_Z_MAX_M` are clipped to it first, so the squares cannot overflow float32."""
    z = np.minimum(z, _NORMAL_Z_MAX_M)
    cap = _F32(100.0) * z
    fzu = _F32(fx) * np.clip(gu, -cap, cap)
    fzv = _F32(fy) * np.clip(gv, -cap, cap)
    nz = -(z + x * fzu + y * fzv)
    inv = _F32(1.0) / np.sqrt(fzu * fzu + fzv * fzv + nz * nz)
    return fzu * inv, fzv * inv, nz * inv


def _slopes(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dZ/du and dZ/dv as one-sided differences, taking the side with the smaller step, so
    pixels at a depth edge keep their own surface's slope instead of the jump."""
    def one(axis: int) -> np.ndarray:
        d = np.diff(depth, axis=axis)
        edge = d[:, :1] if axis == 1 else d[:1]
        last = d[:, -1:] if axis == 1 else d[-1:]
        fwd = np.concatenate([d, last], axis=axis)
        bwd = np.concatenate([edge, d], axis=axis)
        return np.where(np.abs(fwd) <= np.abs(bwd), fwd, bwd)

    return one(1), one(0)


@lru_cache(maxsize=2)
def _mip_pyramid(size: int, seed: int = 20180901) -> tuple[np.ndarray, ...]:
    """A tileable pink-noise tile (amplitude ~ 1/f, like natural images; unit std at full
    resolution) and its exact low-passed mip levels (halving in size, band-limited in the
    Fourier domain, so each level still tiles and carries what a coarser pixel averages)."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(size) * size
    f = np.hypot(k[:, None], k[None, :])
    f[0, 0] = 1.0
    spec = np.fft.fft2(rng.standard_normal((size, size))) / f
    spec[0, 0] = 0.0
    spec = np.fft.fftshift(spec)
    full = np.real(np.fft.ifft2(np.fft.ifftshift(spec)))
    scale = 1.0 / full.std()
    levels = []
    for level in range(_MIP_LEVELS + 1):
        n = size >> level
        c = size // 2
        crop = spec[c - n // 2:c + n // 2, c - n // 2:c + n // 2]
        img = np.real(np.fft.ifft2(np.fft.ifftshift(crop))) * (n / size) ** 2 * scale
        tile = img.astype(_F32)
        tile.flags.writeable = False
        levels.append(tile)
    return tuple(levels)


@lru_cache(maxsize=2)
def _mip_atlas(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All mip levels in one image, so that one remap serves pixels of every level: level 0
    on the left, the others stacked in a column to its right; each block repeats its first
    row and column after its last (bilinear lookups wrap). Returns the atlas and per level
    the coordinate scale (1 / 2^level) and the block's x and y offsets."""
    mips = _mip_pyramid(size)
    column = sum(t.shape[0] + 1 for t in mips[1:])
    atlas = np.zeros((max(size + 1, column), size + 1 + size // 2 + 1), _F32)
    ox, oy, y = [], [], 0
    for level, tile in enumerate(mips):
        n = tile.shape[0]
        x0, y0 = (0, 0) if level == 0 else (size + 1, y)
        atlas[y0:y0 + n + 1, x0:x0 + n + 1] = np.pad(tile, ((0, 1), (0, 1)), mode="wrap")
        if level:
            y += n + 1
        ox.append(x0)
        oy.append(y0)
    atlas.flags.writeable = False
    scale = np.array([0.5 ** k for k in range(len(mips))], _F32)
    return atlas, scale, np.array(ox, _F32), np.array(oy, _F32)


# Depth sources by name, as `companion dataset make --depth` and the simulated camera
# (`--depth` on `companion sim`, `run` and `campaign`) take them: "model" is the parametric
# noise model of `sitl.stereo`; the others match a rendered pair with these classes.
STEREO_MATCHERS: dict[str, type[SgbmStereo]] = {"sgbm": SgbmStereo, "bm": BmStereo}
DEPTH_SOURCES = ("model", *STEREO_MATCHERS)


def check_depth_source(depth_source: str) -> str:
    """`depth_source` if it names one of DEPTH_SOURCES, else a ValueError listing them."""
    if depth_source not in DEPTH_SOURCES:
        raise ValueError(f"depth source must be one of {', '.join(DEPTH_SOURCES)}, got {depth_source!r}")
    return depth_source


def randomised_matcher(depth_source: str, camera: CameraModel, rng: np.random.Generator
                       ) -> SgbmStereo | None:
    """A matcher of `depth_source` with settings drawn from `rng` (`randomised`); None, drawing
    nothing, for "model"."""
    cls = STEREO_MATCHERS.get(check_depth_source(depth_source))
    return None if cls is None else cls.randomised(camera, rng)
