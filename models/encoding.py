"""Depth-map input encodings and the output-grid geometry shared by training and runtime.

numpy only (the runtime detector imports this module; torch must never be needed here).

An *encoding* turns one full-resolution depth map (metres along the optical axis; 0, NaN,
inf or negative = no depth) into the network's input tensor (C x H x W float32) at a reduced
resolution. The reduction factor `pool` is chosen from the camera's focal length so that a
drone at a given range covers about the same number of input pixels on every camera
(`REFERENCE_FX_PX` focal length per input pixel; ZED VGA at fx 350 px -> pool 2).

Encodings (compared in models/MODEL_CARD.md):
- ``inv1``: one float channel, ``INV_SCALE_M / Z`` clipped to ``INV_CLIP``; pixels without
  depth are marked ``INVALID_VALUE`` (below every real value). The reduction is a max-pool
  of this value, so a near object a few pixels wide (a drone at 20 m) survives and isolated
  stereo holes are filled by their valid neighbours.
- ``invs2d``: the same inverse depth kept at full resolution (after a max-pool by
  ``pool // 2`` on cameras with more pixels per radian); the network's first operation folds
  each 2 x 2 block into 4 channels (space-to-depth, `fold` = 2). Nothing is lost to the
  reduction, so the edges of a box 2-3 pixels tall (a level quad at 20 m) stay where they
  are, while the convolutions run at half resolution and cost about what ``inv1`` costs.
  The fold runs inside the ONNX graph, where it is cheaper than a numpy transpose.
- ``u8x3``: the paper's encoding: depth linearly to 8 bits over [0, ``U8_RANGE_M``] m
  (0 = no depth), three identical channels, reduced by area averaging like an image
  pipeline would, then scaled to [0, 1].

The *grid* maps between input pixels and the network's output cells (stride
``GridSpec.stride`` input pixels per cell) and holds the CenterNet-style target encoding
(`encode_targets`) and its inverse (`decode_heatmap`), so both sides agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

REFERENCE_FX_PX = 175.0
INV_SCALE_M = 2.0
INV_CLIP = 4.0
INVALID_VALUE = -0.5
U8_RANGE_M = 20.0
ENCODINGS = ("inv1", "invs2d", "u8x3")
_F32_TINY = float(np.finfo(np.float32).smallest_subnormal)
_F32_MAX = float(np.finfo(np.float32).max)


def channels(encoding: str) -> int:
    """Channels of the encoded tensor (before any fold inside the network)."""
    if encoding in ("inv1", "invs2d"):
        return 1
    if encoding == "u8x3":
        return 3
    raise ValueError(f"unknown encoding {encoding!r}; known: {', '.join(ENCODINGS)}")


def pool_for(fx_px: float) -> int:
    """Integer reduction factor that brings focal length `fx_px` near `REFERENCE_FX_PX`."""
    if not np.isfinite(fx_px) or fx_px <= 0:
        raise ValueError(f"focal length must be positive, got {fx_px}")
    return max(1, int(round(fx_px / REFERENCE_FX_PX)))


def fold(encoding: str) -> int:
    """Space-to-depth factor the network applies first to this encoding's tensor."""
    channels(encoding)
    return 2 if encoding == "invs2d" else 1


def input_pool(encoding: str, pool: int) -> int:
    """Full-resolution pixels per pixel of the encoded tensor, for a total reduction `pool`
    (``invs2d`` leaves a factor 2 to the network's fold; a total of 1 becomes 2)."""
    return max(1, pool // fold(encoding))


def input_shape(height: int, width: int, pool: int, multiple: int) -> tuple[int, int]:
    """Network input (H, W): the image reduced by `pool` (ceil) and padded up to `multiple`."""
    h = -(-height // pool)
    w = -(-width // pool)
    return -(-h // multiple) * multiple, -(-w // multiple) * multiple


def _valid(depth_m: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0)


def _pad_to(a: np.ndarray, h: int, w: int, value: float) -> np.ndarray:
    """Pad the last two axes at the bottom/right to (h, w) with `value` (`a` itself if no pad);
    one copy into a fresh array, faster than np.pad on a frame."""
    ph, pw = h - a.shape[-2], w - a.shape[-1]
    if ph < 0 or pw < 0:
        raise ValueError(f"cannot pad {a.shape} down to {(h, w)}")
    if ph == 0 and pw == 0:
        return a
    out = np.empty(a.shape[:-2] + (h, w), dtype=a.dtype)
    out[..., :a.shape[-2], :a.shape[-1]] = a
    out[..., a.shape[-2]:, :] = value
    out[..., :a.shape[-2], a.shape[-1]:] = value
    return out


def inverse_depth(depth_m: np.ndarray) -> np.ndarray:
    """``INV_SCALE_M / Z`` clipped to [0, INV_CLIP], float32; no depth -> INVALID_VALUE.

    "Depth" is 0 < Z < inf after the cast to float32 (NaN, 0, negatives and inf are none). On a
    2-D image the mask comes from OpenCV's inRange over [smallest subnormal, largest float32]
    and an OpenCV masked copy, the same pixels as `np.isfinite(Z) & (Z > 0)` without numpy's
    slow boolean and `where=` passes, and the values are the same float32 divisions
    (`inverse_depth_reference` is the plain numpy form the tests hold it to).
    """
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2 or d.size == 0:
        return inverse_depth_reference(d)
    ok = cv2.inRange(d, _F32_TINY, _F32_MAX)  # 255 where 0 < Z < inf; NaN fails both bounds
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        r = np.float32(INV_SCALE_M) / d
    np.minimum(r, np.float32(INV_CLIP), out=r)
    out = np.full(d.shape, INVALID_VALUE, dtype=np.float32)
    return cv2.copyTo(r, ok, out)


def inverse_depth_reference(depth_m: np.ndarray) -> np.ndarray:
    """`inverse_depth` in plain numpy, for any shape (and the definition it is tested against)."""
    d = np.asarray(depth_m, dtype=np.float32)
    ok = _valid(d)
    out = np.full(d.shape, INVALID_VALUE, dtype=np.float32)
    with np.errstate(over="ignore"):  # a subnormal depth: 2 / Z overflows to inf, clipped below
        np.divide(np.float32(INV_SCALE_M), d, out=out, where=ok)
    np.minimum(out, np.float32(INV_CLIP), out=out)
    return out


def max_pool(a: np.ndarray, pool: int, fill: float) -> np.ndarray:
    """Max over `pool` x `pool` blocks (ceil: a partial last block is padded with `fill`).

    Assumes `a` holds no NaN (an inverse depth never does): on float32 the block maximum is
    OpenCV's dilation by a `pool` x `pool` kernel anchored at its top-left corner, sampled at
    every block's corner, which equals `max_pool_reference` there and is faster; other dtypes
    take the reference.
    """
    if pool == 1:
        return a
    if a.dtype != np.float32 or a.ndim != 2:
        return max_pool_reference(a, pool, fill)
    h, w = a.shape
    a = _pad_to(a, -(-h // pool) * pool, -(-w // pool) * pool, fill)
    # each sampled corner's window lies inside the padded image, so the border never counts
    grown = cv2.dilate(a, np.ones((pool, pool), np.uint8), anchor=(0, 0))
    return np.ascontiguousarray(grown[0::pool, 0::pool])


def max_pool_reference(a: np.ndarray, pool: int, fill: float) -> np.ndarray:
    """`max_pool` in plain numpy: an elementwise maximum of the pool^2 strided sub-images (a
    numpy reduction over the block axes of a reshaped array is about 20x slower)."""
    if pool == 1:
        return a
    h, w = a.shape
    hp, wp = -(-h // pool) * pool, -(-w // pool) * pool
    a = _pad_to(a, hp, wp, fill)
    out = a[0::pool, 0::pool].copy()
    for dy in range(pool):
        for dx in range(pool):
            if dy or dx:
                np.maximum(out, a[dy::pool, dx::pool], out=out)
    return out


def encode(depth_m: np.ndarray, encoding: str, pool: int, multiple: int,
           inv: np.ndarray | None = None) -> np.ndarray:
    """Full-resolution depth (H x W metres) -> network input (C x H' x W' float32).

    `pool` is the total reduction (see `pool_for`), `multiple` what H' and W' are padded to.
    `inv`: `inverse_depth(depth_m)` when the caller already has it (the inverse-depth
    encodings then skip recomputing it: one frame encoded at several scales).
    """
    d = np.asarray(depth_m)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty 2-D array, got shape {d.shape}")
    pool = input_pool(encoding, pool)
    hin, win = input_shape(d.shape[0], d.shape[1], pool, multiple)
    if encoding in ("inv1", "invs2d"):
        x = max_pool(inverse_depth(d) if inv is None else inv, pool, INVALID_VALUE)
        return _pad_to(x, hin, win, INVALID_VALUE)[None]
    if encoding == "u8x3":
        d = np.asarray(d, dtype=np.float32)
        ok = _valid(d)
        u8 = np.zeros(d.shape, dtype=np.uint8)
        u8[ok] = np.clip(np.rint(d[ok] * (255.0 / U8_RANGE_M)), 1, 255).astype(np.uint8)
        h, w = -(-d.shape[0] // pool), -(-d.shape[1] // pool)
        small = u8 if pool == 1 else cv2.resize(u8, (w, h), interpolation=cv2.INTER_AREA)
        x = _pad_to(small.astype(np.float32) * np.float32(1.0 / 255.0), hin, win, 0.0)
        return np.repeat(x[None], 3, axis=0)
    raise ValueError(f"unknown encoding {encoding!r}; known: {', '.join(ENCODINGS)}")


@dataclass(frozen=True)
class GridSpec:
    """Output grid of a network: `stride` pixels of its input tensor per cell, that tensor
    being the image reduced by `pool` (see `input_pool`).

    Boxes are in full-resolution pixels (x0, y0 inclusive, x1, y1 exclusive). A box's cell
    is the one holding its centre; the regression channels are the centre's sub-cell offset
    (0..1) and log width/height in input pixels.
    """

    pool: int
    stride: int

    def to_grid(self, bbox: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """Full-res box -> (centre x, centre y) in cells and (w, h) in input pixels."""
        x0, y0, x1, y1 = bbox
        s = self.pool * self.stride
        return ((x0 + x1) / 2.0 / s, (y0 + y1) / 2.0 / s,
                (x1 - x0) / self.pool, (y1 - y0) / self.pool)


def gaussian_sigma_cells(w_in: float, h_in: float, stride: int) -> float:
    """Spread of a box's heat peak: about a sixth of its smaller side, at least 0.8 cell.

    The floor matters for drones about a cell wide: their centre often lies near a cell
    border, and a narrow peak would punish the neighbour cell as a negative, teaching the
    network to split its confidence between the two (peaks near 0.5). At 0.8 the neighbour
    target is ~0.46 and nearly unpunished; decoding keeps one of the two (local maximum, NMS).
    """
    return max(0.8, min(w_in, h_in) / stride / 6.0)


def encode_targets(boxes: list[tuple[float, float, float, float]], grid: GridSpec,
                   out_hw: tuple[int, int], ignore: list[tuple[float, float, float, float]] = ()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CenterNet-style targets for one image.

    Returns ``heat`` (Hg x Wg, 1 at each box centre cell with a Gaussian falloff), ``reg``
    (4 x Hg x Wg: dx, dy, log w, log h), ``reg_mask`` (Hg x Wg, 1 where ``reg`` is set) and
    ``weight`` (Hg x Wg, 0 over `ignore` boxes, which are neither positives nor negatives:
    drones too small or too occluded to demand a detection of).
    """
    hg, wg = out_hw
    heat = np.zeros((hg, wg), np.float32)
    reg = np.zeros((4, hg, wg), np.float32)
    reg_mask = np.zeros((hg, wg), np.float32)
    weight = np.ones((hg, wg), np.float32)
    ys, xs = np.mgrid[0:hg, 0:wg].astype(np.float32)
    s = grid.pool * grid.stride
    for b in ignore:
        gx0, gy0 = int(np.floor(b[0] / s)), int(np.floor(b[1] / s))
        gx1, gy1 = int(np.ceil(b[2] / s)), int(np.ceil(b[3] / s))
        weight[max(0, gy0 - 1):max(0, gy1 + 1), max(0, gx0 - 1):max(0, gx1 + 1)] = 0.0
    for b in boxes:
        cx, cy, w_in, h_in = grid.to_grid(b)
        ix, iy = int(np.floor(cx)), int(np.floor(cy))
        if not (0 <= ix < wg and 0 <= iy < hg) or w_in <= 0 or h_in <= 0:
            continue
        sig = gaussian_sigma_cells(w_in, h_in, grid.stride)
        g = np.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2.0 * sig * sig))
        np.maximum(heat, g, out=heat)
        heat[iy, ix] = 1.0
        reg[:, iy, ix] = (cx - ix, cy - iy, np.log(w_in), np.log(h_in))
        reg_mask[iy, ix] = 1.0
        weight[iy, ix] = 1.0
    return heat, reg, reg_mask, weight


def local_peaks(heat: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of cells that are the maximum of their 3x3 neighbourhood and >= floor."""
    h = np.asarray(heat, dtype=np.float32)
    dil = cv2.dilate(h, np.ones((3, 3), np.uint8))
    rows, cols = np.nonzero((h >= dil) & (h >= floor))
    return rows, cols


def decode_heatmap(heat: np.ndarray, reg: np.ndarray, grid: GridSpec, floor: float,
                   image_wh: tuple[int, int], max_boxes: int = 50
                   ) -> list[tuple[tuple[int, int, int, int], float]]:
    """Inverse of `encode_targets`: (bbox full-res px, confidence) at every heat peak >= floor.

    Boxes are clipped to the image; empty ones are dropped. Highest confidence first.
    """
    rows, cols = local_peaks(heat, floor)
    conf = heat[rows, cols]
    order = np.argsort(-conf, kind="stable")[:max_boxes]
    rows, cols, conf = rows[order], cols[order], conf[order]
    s = grid.pool * grid.stride
    r = reg[:, rows, cols].astype(np.float64)
    cx, cy = (cols + r[0]) * s, (rows + r[1]) * s
    # np.minimum/np.maximum rather than np.clip: the same values, without np.clip's ~10 us a call
    w = np.exp(np.minimum(np.maximum(r[2], -5), 8)) * grid.pool
    h = np.exp(np.minimum(np.maximum(r[3], -5), 8)) * grid.pool
    width, height = image_wh
    x0 = np.minimum(np.maximum(np.rint(cx - w / 2), 0), width).astype(int)
    y0 = np.minimum(np.maximum(np.rint(cy - h / 2), 0), height).astype(int)
    x1 = np.minimum(np.maximum(np.rint(cx + w / 2), 0), width).astype(int)
    y1 = np.minimum(np.maximum(np.rint(cy + h / 2), 0), height).astype(int)
    keep = (x1 > x0) & (y1 > y0)
    return [((int(a), int(b), int(c), int(d)), float(p))
            for a, b, c, d, p, k in zip(x0, y0, x1, y1, conf, keep, strict=True) if k]
