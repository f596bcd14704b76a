"""Stereo depth noise on top of a rendered true depth map.

The model works in disparity, where a stereo matcher makes its errors, then converts back:

1. d = f B / Z for every surface pixel; sky (Z = inf) has no match and ends as 0, except
   for the foreground fattening of step 2.
2. Edges: where the disparity inside a (2w+1)^2 window (w = `edge_band_px`) jumps by more
   than `edge_jump_px` (a depth discontinuity), a block matcher's window straddles the edge.
   Between two surfaces a share `edge_mix_prob` of the band's pixels take
   d_bg + a (d_fg - d_bg), a ~ U(0, 1) (flying pixels). Against sky, whose only texture in
   the window is the foreground's, a share `edge_fatten_prob` of the sky pixels in the band
   take d_fg: the object grows by up to w pixels, as in real stereo depth.
3. Matching noise: white Gaussian N(0, sigma_d^2) plus optional spatially correlated noise
   (Gaussian field at 1/`correlated_scale_px` resolution, bilinearly upsampled), so
   sigma_Z ~= Z^2 sigma_d / (f B). Normals come from a 16-bit inverse-CDF table (exact
   quantiles, tails cut at 4.3 sigma), which is several times cheaper than float draws.
4. Sub-pixel quantisation to steps of `quantisation_px` (1/16 for SGBM-style matchers).
5. Optional median post-filter (`median_px` 3 or 5, as SGBM/ZED post-processing does):
   it rounds corners and erases structures thinner than about half the window (rotor arms).
   Optional streaks: short row runs that copy their first disparity or drop out, like the
   scanline artefacts of semi-global matching.
6. Holes: textureless surfaces drop out with `textureless_hole_prob` (in blobs about
   `hole_blob_px` across when it is > 0, since matchers fail in patches, not single pixels),
   any pixel with `speckle_prob`; then Z = f B / d, and Z outside the [min, max] range (the
   camera's by default) -> 0.

The output is float32 metres with 0 = no depth. For a given rng state it is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist

import cv2
import numpy as np

from companion.types import CameraModel
from sitl.render import RenderedFrame


@dataclass(frozen=True)
class StereoNoiseModel:
    """Parameters of the stereo error model (see the module docstring for the steps).

    Defaults are a plausible clean matcher, not a fit to one camera: sigma_d 0.08 px as the
    camera presets assume, 1/16 px SGBM steps, a 1 px edge band. `edge_jump_px` = 0.75 sits
    well above the ground's smooth disparity gradient (about 0.02 px per row seen from 6 m
    with the ZED) and below the jump of a drone against the sky (2.1 px at 20 m).
    """

    disparity_sigma_px: float = 0.08
    quantisation_px: float = 1.0 / 16.0
    edge_band_px: int = 1
    edge_jump_px: float = 0.75
    edge_mix_prob: float = 0.5
    edge_fatten_prob: float = 0.5
    textureless_hole_prob: float = 0.9
    speckle_prob: float = 0.002
    correlated_sigma_px: float = 0.02
    correlated_scale_px: int = 24
    streaks_per_100_rows: float = 0.0
    hole_blob_px: int = 0
    median_px: int = 0
    min_depth_m: float | None = None
    max_depth_m: float | None = None

    def __post_init__(self) -> None:
        probs = (self.edge_mix_prob, self.edge_fatten_prob, self.textureless_hole_prob, self.speckle_prob)
        if any(not 0.0 <= p <= 1.0 for p in probs):
            raise ValueError("probabilities must lie in [0, 1]")
        if min(self.disparity_sigma_px, self.quantisation_px, self.correlated_sigma_px,
               self.streaks_per_100_rows, self.edge_jump_px) < 0 or self.edge_band_px < 0:
            raise ValueError("noise magnitudes, band width and streak rate must be >= 0")
        if self.correlated_scale_px < 1 or self.hole_blob_px < 0:
            raise ValueError("correlated_scale_px must be >= 1 and hole_blob_px >= 0")
        if self.median_px not in (0, 3, 5):
            raise ValueError("median_px must be 0 (off), 3 or 5")

    @property
    def effective_sigma_px(self) -> float:
        """RMS disparity error on a flat textured surface: white, correlated and rounding
        (without the median filter, which lowers it)."""
        return float(np.sqrt(self.disparity_sigma_px ** 2 + self.correlated_sigma_px ** 2
                             + self.quantisation_px ** 2 / 12.0))

    @classmethod
    def randomised(cls, rng: np.random.Generator) -> StereoNoiseModel:
        """Varied, mostly harsher parameters, so a detector trained on them copes with real
        matchers (ZED, RealSense, SGBM): stronger noise, wider flying-pixel bands, streaks,
        more holes."""
        return cls(
            disparity_sigma_px=float(rng.uniform(0.05, 0.35)),
            quantisation_px=float(rng.choice([1 / 32, 1 / 16, 1 / 8, 1 / 4])),
            edge_band_px=int(rng.integers(1, 4)),
            edge_jump_px=float(rng.uniform(0.4, 1.5)),
            edge_mix_prob=float(rng.uniform(0.2, 0.9)),
            edge_fatten_prob=float(rng.uniform(0.0, 1.0)),
            textureless_hole_prob=float(rng.uniform(0.5, 1.0)),
            speckle_prob=float(rng.uniform(0.0, 0.03)),
            correlated_sigma_px=float(rng.uniform(0.0, 0.15)),
            correlated_scale_px=int(rng.integers(8, 64)),
            streaks_per_100_rows=float(rng.uniform(0.0, 6.0)),
            hole_blob_px=int(rng.choice([0, 4, 8, 16])),
            median_px=int(rng.choice([0, 3, 5])),
        )

    def apply(self, rendered: RenderedFrame | np.ndarray, camera: CameraModel,
              rng: np.random.Generator) -> np.ndarray:
        """Noisy depth (float32 metres, 0 = none) from a rendered frame or a true depth map
        (inf/NaN/<= 0 = no surface; a plain array carries no textureless mask)."""
        if isinstance(rendered, RenderedFrame):
            depth, textureless = rendered.depth_m, rendered.textureless
        else:
            depth, textureless = np.asarray(rendered), None
        if depth.shape != (camera.height, camera.width):
            raise ValueError(f"depth is {depth.shape}, camera {camera.name} is "
                             f"{(camera.height, camera.width)}")
        fb = np.float32(camera.fx * camera.baseline_m)
        with np.errstate(divide="ignore", invalid="ignore"):
            disp = fb / depth.astype(np.float32, copy=False)  # sky (inf) -> 0
            surface = (disp > 0) & (disp < np.inf)
            disp = np.where(surface, disp, np.float32(0.0))
        disp, surface = self._edges(disp, surface, rng)
        self._matching_noise(disp, rng)
        if self.quantisation_px > 0:
            np.round(disp * np.float32(1.0 / self.quantisation_px), out=disp)
            disp *= np.float32(self.quantisation_px)
        if self.median_px:
            disp = cv2.medianBlur(disp, self.median_px)
        if self.streaks_per_100_rows > 0:
            self._streaks(disp, rng)
        hole = self._holes(surface, textureless, rng)
        with np.errstate(divide="ignore"):
            out = fb / disp  # disparity <= 0 gives inf or < 0: out of range below
        z_min = camera.min_depth_m if self.min_depth_m is None else self.min_depth_m
        z_max = camera.max_depth_m if self.max_depth_m is None else self.max_depth_m
        hole |= out < np.float32(z_min)
        hole |= ~(out <= np.float32(z_max))
        out[hole] = 0.0
        return out

    # --- steps ------------------------------------------------------------------------------

    def _edges(self, disp: np.ndarray, surface: np.ndarray,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Flying pixels between two surfaces, foreground fattening into the sky (in place)."""
        if self.edge_band_px == 0 or (self.edge_mix_prob == 0 and self.edge_fatten_prob == 0):
            return disp, surface
        k = np.ones((2 * self.edge_band_px + 1,) * 2, np.uint8)
        d_fg = cv2.dilate(disp, k).reshape(-1)
        d_bg = cv2.erode(disp, k).reshape(-1)
        band = np.flatnonzero((d_fg - d_bg) > np.float32(self.edge_jump_px))
        if band.size == 0:
            return disp, surface
        flat, surf = disp.reshape(-1), surface.reshape(-1)
        bg = d_bg[band]
        # a window straddling two surfaces matches somewhere between them
        mix = band[(bg > 0) & (rng.random(band.size) < self.edge_mix_prob)]
        a = rng.random(mix.size, dtype=np.float32)
        flat[mix] = d_bg[mix] + a * (d_fg[mix] - d_bg[mix])
        # against untextured sky the window matches the foreground's texture: it bleeds out
        sky = band[(bg == 0) & ~surf[band] & (rng.random(band.size) < self.edge_fatten_prob)]
        flat[sky] = d_fg[sky]
        surf[sky] = True
        return disp, surface

    def _matching_noise(self, disp: np.ndarray, rng: np.random.Generator) -> None:
        table = _normal_table() * np.float32(self.disparity_sigma_px)  # 64 k entries: cheap
        disp += np.take(table, _u16(rng, disp.shape))
        if self.correlated_sigma_px > 0:
            field = _unit_field(disp.shape, self.correlated_scale_px, rng)
            field *= np.float32(self.correlated_sigma_px)
            disp += field

    def _holes(self, surface: np.ndarray, textureless: np.ndarray | None,
               rng: np.random.Generator) -> np.ndarray:
        """No match on sky, speckle anywhere, and (clustered if `hole_blob_px`) dropouts on
        textureless surfaces."""
        hole = ~surface
        plain = textureless is not None and self.textureless_hole_prob > 0 and textureless.any()
        if self.speckle_prob > 0 or (plain and self.hole_blob_px == 0):
            u = _u16(rng, surface.shape)
            hole |= u < _u16_threshold(self.speckle_prob)
        if plain:
            if self.hole_blob_px > 0:
                # threshold a unit Gaussian field at the quantile of the hole probability
                p = min(max(self.textureless_hole_prob, 1e-9), 1 - 1e-9)
                g = _unit_field(surface.shape, self.hole_blob_px, rng)
                hole |= textureless & (g < np.float32(NormalDist().inv_cdf(p)))
            else:
                hole |= textureless & (u < _u16_threshold(self.textureless_hole_prob))
        return hole

    def _streaks(self, disp: np.ndarray, rng: np.random.Generator) -> None:
        h, w = disp.shape
        n = int(rng.poisson(self.streaks_per_100_rows * h / 100.0))
        rows = rng.integers(0, h, n)
        starts = rng.integers(0, w, n)
        lengths = rng.integers(8, 80, n)
        drop = rng.random(n) < 0.5
        for v, u, n_px, dr in zip(rows, starts, lengths, drop, strict=True):
            disp[v, u:u + n_px] = 0.0 if dr else disp[v, u]


def _u16(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.integers(0, 1 << 16, size=shape, dtype=np.uint16)


def _u16_threshold(p: float) -> np.uint32:
    """`u16 < threshold` happens with probability p (to 1/65536) for uniform 16-bit u."""
    return np.uint32(round(p * (1 << 16)))


@lru_cache(maxsize=1)
def _normal_table() -> np.ndarray:
    """N(0, 1) by inverse CDF of a uniform 16-bit draw: the 65536 mid-quantiles, so the
    distribution is exact to 1/65536 in probability with tails cut at 4.3 sigma. Several
    times cheaper than drawing float normals, which dominated the noise step."""
    nd = NormalDist(0.0, 1.0)
    q = np.array([nd.inv_cdf((i + 0.5) / (1 << 16)) for i in range(1 << 16)])
    table = q.astype(np.float32)
    table.flags.writeable = False
    return table


def _unit_field(shape: tuple[int, int], scale_px: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth Gaussian noise with unit variance at every pixel: white noise on a grid
    `scale_px` apart, bilinearly upsampled, divided by the interpolation's own spread."""
    h, w = shape
    ny, nx = -(-h // scale_px) + 1, -(-w // scale_px) + 1
    coarse = rng.standard_normal((ny, nx), dtype=np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
    field *= _field_gain(h, w, scale_px)
    return field


@lru_cache(maxsize=16)
def _field_gain(h: int, w: int, scale_px: int) -> np.ndarray:
    """1 / std of the upsampled field per pixel (separable: product of per-axis sums of
    squared interpolation weights, found by upsampling unit impulses)."""
    ny, nx = -(-h // scale_px) + 1, -(-w // scale_px) + 1
    wx = cv2.resize(np.eye(nx, dtype=np.float32), (w, nx), interpolation=cv2.INTER_LINEAR)
    wy = cv2.resize(np.eye(ny, dtype=np.float32), (h, ny), interpolation=cv2.INTER_LINEAR)
    vy = (wy.astype(np.float64) ** 2).sum(axis=0)
    vx = (wx.astype(np.float64) ** 2).sum(axis=0)
    var = vy[:, None] * vx[None, :]
    gain = (1.0 / np.sqrt(var)).astype(np.float32)
    gain.flags.writeable = False
    return gain
