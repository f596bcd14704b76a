"""Second-stage verifier: re-score and re-box each detector box from a scale-normalised depth crop.

The single-stage network boxes most drones (on its validation set 70-88 % of them at IoU >= 0.5
above confidence 0.05) but ranks them poorly against clutter: it sees a drone at 3 m as 50 px
and at 18 m as 9 px, with one small receptive field for both. The verifier sees every
candidate at one size: a square window twice the box's larger side, resampled to a small
square patch, with depth expressed relative to the object's own depth (so a drone
at 3 m and one at 18 m look alike apart from the noise, whose level it is told by `log Z`).

Crop encoding (`crop_features`, the one home for it; models.train_verifier uses it too):
- channel 0 (`patch_px` square, 24 by default): z_ref / Z clipped to [0, 3] (1 = at the
  object's depth, < 1 behind it, > 1 in front of it), 0 where there is no depth or outside
  the image;
- channel 1: 1 valid depth, 0 no depth, -1 outside the image (a drone cut by the frame edge);
- channel 2 (relief, session 8): (Z - z_ref) / s clipped to [-1, 1], s being the box's larger
  side in metres at z_ref; 1 where there is no depth or outside the image. Channel 0 squeezes
  an object's own depth relief into a few hundredths (a 0.3 m ball at 10 m spans 1 to 0.985);
  here it spans the channel whatever the range, so a dome, a flat frame and rotors above arms
  differ where the depth noise allows (near). A verifier exported with 2 channels (sessions
  4-7) is given channels 0 and 1 only;
- scalars: log(z_ref / 10 m), the box's fraction of valid pixels, and whether the box touches
  the image edge. Not the box's size in pixels or metres: trained on one airframe, a size
  input would teach the quad's size.

z_ref is the box's nearest dense depth (`box_refine.nearest_dense_depth`). The verifier gives
a logit and the object's box as fractions of the window (`box_to_window`); the box replaces
the detector's. The final confidence combines the detector's calibrated confidence and the
verifier's logit by a logistic map fitted on validation frames (models.train_verifier),
stored in the verifier's metadata as ``{"w_det", "w_ver", "b"}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from companion.box_refine import box_reference_depth
from companion.detector import logit
from companion.types import CameraModel

PATCH_PX = 24  # default patch side; a verifier's own is read from its ONNX input shape
CONTEXT = 2.0  # window side / the box's larger side
MIN_WINDOW_PX = 12
N_SCALARS = 3
PATCH_CHANNELS = 3  # what crop_features computes; a verifier's own count is read from its ONNX input
DEFAULT_VERIFIER = Path(__file__).resolve().parent.parent / "models" / "verifier.onnx"


def crop_window(bbox: tuple[float, float, float, float]) -> tuple[int, int, int]:
    """(x0, y0, side) in image px of the square window the verifier sees around `bbox`."""
    x0, y0, x1, y1 = (float(v) for v in bbox)
    side = max(MIN_WINDOW_PX, CONTEXT * max(x1 - x0, y1 - y0))
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return int(round(cx - side / 2)), int(round(cy - side / 2)), int(round(side))


def mirror_window_box(frac: np.ndarray) -> np.ndarray:
    """Boxes as window fractions (n x 4: x0, y0, x1, y1) of a left-right mirrored window, in
    the unmirrored window's fractions (and back: the map is its own inverse)."""
    frac = np.asarray(frac)
    return np.stack([1 - frac[:, 2], frac[:, 1], 1 - frac[:, 0], frac[:, 3]], axis=1)


def box_to_window(bbox, window: tuple[int, int, int]) -> np.ndarray:
    """A box in image px as fractions of `window` (0 = its left/top edge, 1 = its right/bottom)."""
    wx0, wy0, n = window
    return np.array([(bbox[0] - wx0) / n, (bbox[1] - wy0) / n, (bbox[2] - wx0) / n, (bbox[3] - wy0) / n],
                    np.float32)


def window_to_px(frac: np.ndarray, window: tuple[int, int, int]) -> np.ndarray:
    """Inverse of `box_to_window`, unrounded: the box (x0, y0, x1, y1) in image px."""
    wx0, wy0, n = window
    f = np.asarray(frac, np.float64)
    return np.array([wx0 + f[0] * n, wy0 + f[1] * n, wx0 + f[2] * n, wy0 + f[3] * n])


def px_box_clipped(px: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """A box in image px rounded and clipped to the image; None if nothing is left."""
    x0, x1 = (min(max(round(float(v)), 0), width) for v in (px[0], px[2]))
    y0, y1 = (min(max(round(float(v)), 0), height) for v in (px[1], px[3]))
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def box_from_window(frac: np.ndarray, window: tuple[int, int, int], width: int, height: int
                    ) -> tuple[int, int, int, int] | None:
    """Inverse of `box_to_window`, rounded and clipped to the image; None if nothing is left."""
    return px_box_clipped(window_to_px(frac, window), width, height)


def scale_box(bbox, k: float) -> tuple[int, int, int, int]:
    """`bbox` (image px) scaled by `k` about its centre, rounded to px; k = 1 gives it back."""
    if k == 1.0:
        return tuple(int(v) for v in bbox)
    x0, y0, x1, y1 = (float(v) for v in bbox)
    cx, cy, hw, hh = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * k / 2, (y1 - y0) * k / 2
    return int(round(cx - hw)), int(round(cy - hh)), int(round(cx + hw)), int(round(cy + hh))


# the three channels' values outside the image (inverse depth, state, relief)
_OUTSIDE = (0.0, -1.0, 1.0)
# Windows wider than this many patch sides are resampled from their image part alone
# (`_area_resample_inside`); smaller ones by OpenCV's INTER_AREA on the whole window.
LARGE_WINDOW_PATCHES = 12


def _channels(win: np.ndarray, ok: np.ndarray, ref: np.float32, side_m: float) -> list[np.ndarray]:
    """The image part of a window as three h x w float32 channels: ref / Z in [0, 3] (0 without
    depth), valid (1 / 0), relief (Z - ref) / side_m in [-1, 1] (1 without depth). The
    divisions run unmasked (IEEE division gives the same numbers wherever a mask would have let
    it run) and the pixels without depth are set after, faster than numpy's `where=`."""
    mask = ok.view(np.uint8)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = np.asarray(ref / win, np.float32)
        relief = np.asarray((win - ref) / np.float32(side_m), np.float32)
    np.clip(inv, 0.0, 3.0, out=inv)
    np.clip(relief, -1.0, 1.0, out=relief)
    inv = cv2.copyTo(inv, mask, np.zeros_like(inv))
    relief = cv2.copyTo(relief, mask, np.ones_like(relief))
    return [inv, ok.astype(np.float32), relief]


def _area_weights(n: int, patch_px: int, lo: int, hi: int) -> np.ndarray:
    """(patch_px x (hi - lo)) weights of window pixels lo..hi-1 (of n) in each output pixel of
    an area resampling of n pixels to patch_px: the overlap of pixel j's [j, j + 1) with output
    k's [k n / p, (k + 1) n / p), over n / p (what INTER_AREA computes)."""
    step = n / patch_px
    edges = np.arange(patch_px + 1) * step
    j = np.arange(lo, hi, dtype=np.float64)
    overlap = np.minimum(edges[1:, None], j[None, :] + 1) - np.maximum(edges[:-1, None], j[None, :])
    return (np.clip(overlap, 0.0, None) / step).astype(np.float32)


def _area_resample_inside(inside: list[np.ndarray], offset_yx: tuple[int, int], n: int, patch_px: int
                          ) -> np.ndarray:
    """Area resampling of an n x n window to patch_px x patch_px x 3 from its image part
    `inside` (its channels, at `offset_yx` in the window) alone: separable weights on the image part, and
    the constant outside values times the weight the image part leaves. The same sums as
    INTER_AREA in another order (equal to within float rounding, tested), at a cost that does
    not grow with the window: a drone at 2 m has a window of 1000+ px, mostly off the image."""
    oy, ox = offset_yx
    h, w = inside[0].shape
    wy = _area_weights(n, patch_px, oy, oy + h)  # p x h
    wx = _area_weights(n, patch_px, ox, ox + w)  # p x w
    left = 1.0 - np.outer(wy.sum(axis=1), wx.sum(axis=1))  # weight of the window off the image
    patch = [wy @ c @ wx.T + np.float32(v) * left for c, v in zip(inside, _OUTSIDE, strict=True)]
    return np.stack(patch, axis=-1).astype(np.float32)


def _area_resample(window: np.ndarray, patch_px: int) -> np.ndarray:
    """OpenCV INTER_AREA of a whole n x n x 3 window to patch_px x patch_px x 3. One 3-channel
    resize gives each channel what resizing it alone gives (tested), except on the exact 2x
    reduction, whose fast path rounds 3 channels differently by an ulp: per channel there, so
    that every crop matches the crops the shipped verifier was trained on."""
    if window.shape[0] == 2 * patch_px:
        return np.stack([cv2.resize(np.ascontiguousarray(window[..., c]), (patch_px, patch_px),
                                    interpolation=cv2.INTER_AREA) for c in range(PATCH_CHANNELS)], axis=-1)
    return cv2.resize(window, (patch_px, patch_px), interpolation=cv2.INTER_AREA)


def crop_features(depth_m: np.ndarray, bbox: tuple[int, int, int, int], camera: CameraModel,
                  patch_px: int = PATCH_PX) -> tuple[np.ndarray, np.ndarray]:
    """(PATCH_CHANNELS x patch_px x patch_px float32 patch, N_SCALARS float32 scalars) for one box.

    Up to LARGE_WINDOW_PATCHES patch sides, the window is built whole (the image part by
    `_channels`, the rest by an OpenCV constant border) and resampled by `_area_resample`:
    the numbers of the plain per-channel form to the bit (`tests/test_verifier.py`). Larger
    windows (boxes over 144 px with the default patch) are resampled from their image part
    alone (`_area_resample_inside`), equal to within float rounding."""
    height, width = depth_m.shape
    wx0, wy0, n = crop_window(bbox)
    x0, y0, x1, y1 = bbox
    z_ref, valid_frac = box_reference_depth(depth_m, bbox, camera)
    sx0, sy0, sx1, sy1 = max(0, wx0), max(0, wy0), min(width, wx0 + n), min(height, wy0 + n)
    if sx1 > sx0 and sy1 > sy0:
        ref = np.float32(z_ref if z_ref is not None else 1.0)
        side_m = max(1, x1 - x0, y1 - y0) * float(ref) / camera.fx
        win = depth_m[sy0:sy1, sx0:sx1]
        inside = _channels(win, camera.valid_depth(win), ref, side_m)
        if n > LARGE_WINDOW_PATCHES * patch_px:
            patch = _area_resample_inside(inside, (sy0 - wy0, sx0 - wx0), n, patch_px)
        else:
            window = cv2.copyMakeBorder(cv2.merge(inside), sy0 - wy0, wy0 + n - sy1, sx0 - wx0, wx0 + n - sx1,
                                        cv2.BORDER_CONSTANT, value=_OUTSIDE)
            patch = _area_resample(window, patch_px)
    elif n > LARGE_WINDOW_PATCHES * patch_px:  # a window wholly off the image
        patch = np.broadcast_to(np.asarray(_OUTSIDE, np.float32), (patch_px, patch_px, PATCH_CHANNELS))
    else:  # resampled all the same: OpenCV's sums of a constant round it by an ulp
        window = np.empty((n, n, PATCH_CHANNELS), np.float32)
        window[...] = _OUTSIDE
        patch = _area_resample(window, patch_px)
    edge = float(x0 <= 0 or y0 <= 0 or x1 >= width or y1 >= height)
    log_z = float(np.log((z_ref if z_ref is not None else 10.0) / 10.0))
    return np.ascontiguousarray(patch.transpose(2, 0, 1)), np.array([log_z, valid_frac, edge], np.float32)


def crop_batch(depth_m: np.ndarray, boxes: Sequence[tuple[int, int, int, int]], camera: CameraModel,
               patch_px: int = PATCH_PX) -> tuple[np.ndarray, np.ndarray]:
    """`crop_features` of every box, stacked: (n x PATCH_CHANNELS x P x P, n x N_SCALARS)."""
    feats = [crop_features(depth_m, b, camera, patch_px) for b in boxes]
    if not feats:
        return (np.zeros((0, PATCH_CHANNELS, patch_px, patch_px), np.float32),
                np.zeros((0, N_SCALARS), np.float32))
    return np.stack([f[0] for f in feats]), np.stack([f[1] for f in feats])


def combine(det_conf: np.ndarray, ver_logit: np.ndarray, w_det: float, w_ver: float, b: float) -> np.ndarray:
    """Final confidence: sigmoid(w_det logit(det_conf) + w_ver ver_logit + b)."""
    z = w_det * logit(det_conf) + w_ver * np.asarray(ver_logit, np.float64) + b
    return 1.0 / (1.0 + np.exp(-z))


class Verifier:
    """onnxruntime session around a verifier exported by models.train_verifier: inputs
    ``patch`` (n x C x P x P: the first C of `crop_features`' channels, C = 2 or 3) and ``scalars``
    (n x N_SCALARS), outputs ``logit`` (n) and ``box``
    (n x 4, the object's box as fractions of the crop window, see `box_to_window`).

    Views (metadata, read at load): ``scale_average`` (a JSON list of box scales, default [1])
    runs the verifier on every candidate's box scaled about its centre by each factor
    (`scale_box`; its window scales with it), and ``flip_average`` true also runs every such
    crop mirrored left to right (its training flips crops so). All views go through the net
    in one batch; a candidate's logit is the mean of its views' logits and its box the mean of
    their boxes in image px (a mirrored box mapped back first)."""

    def __init__(self, path: str | Path = DEFAULT_VERIFIER, *, threads: int = 1,
                 providers: Sequence[str] = ("CPUExecutionProvider",)):
        from companion.detector_onnx import ModelError, _session

        self.path = Path(path)
        self._sess = _session(self.path, threads, providers)
        inputs = {i.name: i.shape for i in self._sess.get_inputs()}
        outs = [o.name for o in self._sess.get_outputs()]
        if sorted(inputs) != ["patch", "scalars"] or outs != ["logit", "box"]:
            raise ModelError(f"{self.path}: a verifier takes 'patch', 'scalars' and gives 'logit', 'box'; "
                             f"this one takes {sorted(inputs)} and gives {outs}")
        shape = inputs["patch"]
        if (len(shape) != 4 or not isinstance(shape[2], int) or shape[2] != shape[3]
                or shape[1] not in range(2, PATCH_CHANNELS + 1)):
            raise ModelError(f"{self.path}: 'patch' must be n x C x P x P with C 2..{PATCH_CHANNELS}, "
                             f"got {shape}")
        self.patch_px = int(shape[2])
        self.channels = int(shape[1])
        meta = self._sess.get_modelmeta().custom_metadata_map
        try:
            c = json.loads(meta["combine"])
            self.weights = (float(c["w_det"]), float(c["w_ver"]), float(c["b"]))
        except (KeyError, ValueError, TypeError) as e:
            raise ModelError(f"{self.path}: verifier metadata lacks or has a bad 'combine' map ({e})") from e
        if not all(np.isfinite(self.weights)) or self.weights[0] < 0 or self.weights[1] <= 0:
            raise ModelError(f"{self.path}: 'combine' must be non-decreasing in both scores, "
                             f"got {self.weights}")
        self.metadata = dict(meta)
        try:
            flip = json.loads(meta.get("flip_average", "false"))
        except ValueError as e:
            raise ModelError(f"{self.path}: metadata 'flip_average' must be true or false ({e})") from e
        if not isinstance(flip, bool):
            raise ModelError(f"{self.path}: metadata 'flip_average' must be true or false, got {flip!r}")
        self.flip_average = flip
        self.scales = _read_scales(self.path, meta)

    def run(self, depth_m: np.ndarray, boxes: Sequence[tuple[int, int, int, int]], camera: CameraModel
            ) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
        """The verifier's logit and its box (image px; the input box where the regressed one
        is empty) for each box, averaged over the views (see the class docstring)."""
        n = len(boxes)
        if n == 0:
            return np.zeros(0), []
        views = [scale_box(b, k) for k in self.scales for b in boxes]
        patch, scalars = crop_batch(depth_m, views, camera, self.patch_px)
        patch = np.ascontiguousarray(patch[:, :self.channels])
        if self.flip_average:
            patch, scalars = np.concatenate([patch, patch[..., ::-1]]), np.concatenate([scalars, scalars])
        logit, frac = self._sess.run(None, {"patch": patch, "scalars": scalars})
        if self.flip_average:
            m = len(views)
            frac = np.concatenate([frac[:m], mirror_window_box(frac[m:])])
            views = views + views
        px = np.stack([window_to_px(f, crop_window(b)) for f, b in zip(frac, views, strict=True)])
        px = px.reshape(-1, n, 4).mean(axis=0)
        h, w = depth_m.shape
        out = []
        for b, p in zip(boxes, px, strict=True):
            r = px_box_clipped(p, w, h)
            out.append(r if r is not None else tuple(b))
        return logit.reshape(-1, n).mean(axis=0).astype(np.float64), out

    def rescore(self, depth_m: np.ndarray, boxes: Sequence[tuple[int, int, int, int]],
                det_conf: np.ndarray, camera: CameraModel
                ) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
        """Final confidence and box of each detector box, from its confidence and its crop."""
        if len(boxes) == 0:
            return np.zeros(0), []
        logit, out = self.run(depth_m, boxes, camera)
        return combine(det_conf, logit, *self.weights), out


MAX_SCALES = 8


def _read_scales(path: Path, meta: dict) -> tuple[float, ...]:
    """The box scales of metadata ``scale_average``: 1 to MAX_SCALES distinct factors in
    [0.25, 4]; (1,) when absent. A bad value is a ModelError naming `path`."""
    from companion.detector_onnx import ModelError

    try:
        raw = json.loads(meta.get("scale_average", "[1]"))
    except ValueError as e:
        raise ModelError(f"{path}: metadata 'scale_average' must be a JSON list of numbers ({e})") from e
    ok = (isinstance(raw, list) and 1 <= len(raw) <= MAX_SCALES
          and all(isinstance(k, int | float) and not isinstance(k, bool) and 0.25 <= k <= 4 for k in raw)
          and len(set(raw)) == len(raw))
    if not ok:
        raise ModelError(f"{path}: metadata 'scale_average' must be 1..{MAX_SCALES} distinct numbers "
                         f"in [0.25, 4], got {raw!r}")
    return tuple(float(k) for k in raw)
