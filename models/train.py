"""`companion train` / `python -m models.train`: generate data, train, export the ONNX detector.

One command does it all and can be stopped and rerun: the frame-sets are generated only when
their folder has no frames yet, the checkpoint (model, optimiser, step, random state) is
saved every `--checkpoint-every` steps and on a time limit, and a rerun with the same
checkpoint path resumes where it stopped. The result depends on `--steps`, not on wall time,
so a resumed run ends where an uninterrupted one would (up to float non-associativity).

Needs the `train` extra (torch, onnx). Torch threads default to 2 (this project's CPU box).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from models import encoding as enc
from models import train_extra_missing

if TYPE_CHECKING:
    from companion.types import CameraModel

log = logging.getLogger("models.train")

# Boxes smaller than this (full-res px, either side) or mostly cut by a crop are "ignore":
# the network is neither rewarded nor punished there.
MIN_BOX_PX = 3
MIN_KEPT_AREA = 0.5


@dataclass
class Sample:
    """One labelled frame in memory: depth as uint16 in `unit_m`, boxes in full-res px."""

    depth_u16: np.ndarray
    unit_m: float
    boxes: list[tuple[float, float, float, float]]
    ignore: list[tuple[float, float, float, float]]


@dataclass
class TrainConfig:
    arch: str = "depthnet"
    encoding: str = "inv1"
    width: int = 16
    steps: int = 3000
    batch: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    zoom_min: float = 0.75
    zoom_max: float = 1.5
    holes_p: float = 0.5
    crop_h: int = 192
    crop_w: int = 320
    crop_on_drone_p: float = 0.7
    full_frame_p: float = 0.25
    positive_weight: float = 2.0
    aniso_p: float = 0.5
    aniso_max: float = 1.5
    world_scale_min: float = 0.8
    world_scale_max: float = 1.25
    appendage_p: float = 0.0
    fatten_p: float = 0.0  # share of frames whose nearer surfaces grow by 1..fatten_max_px (`_fatten`)
    fatten_max_px: int = 6
    sky_field_p: float = 0.0  # share of frames whose no-depth pixels get a real SGBM sky (`_paste_sky`)
    sky_fields: int = 128  # how many SGBM skies `make_sky_fields` matches for that
    ignore_invisible: bool = False
    extra: dict = field(default_factory=dict)


def load_frameset(dir_: str | Path, limit: int | None = None, ignore_invisible: bool = False
                  ) -> tuple[list[Sample], float]:
    """All frames of a FRAMESET folder as `Sample`s, and the camera's fx.

    With `ignore_invisible`, a drone its frame's segmentation mask shows to have left no trace
    in the depth map (companion.visibility) becomes an "ignore" box instead of a target: the
    network is neither taught to fire on the background there nor punished for doing so.
    Frames without a mask keep all their drones."""
    from companion.frameset import iter_frames, read_camera
    from companion.visibility import frame_visibility

    camera, unit = read_camera(dir_)
    out: list[Sample] = []
    n_hidden = 0
    for f in iter_frames(dir_):
        u16 = np.rint(np.nan_to_num(f.depth_m, nan=0.0, posinf=0.0) / unit).clip(0, 65535)
        ign = [tuple(float(v) for v in b) for b in f.extra.get("ignore", [])]
        boxes = [tuple(map(float, d.bbox)) for d in f.drones]
        if ignore_invisible and f.drones:
            seen = frame_visibility(f.depth_m, f.seg, f.drones, camera.fx, camera.baseline_m)
            ign += [b for b, v in zip(boxes, seen, strict=True) if v is False]
            n_hidden += sum(v is False for v in seen)
            boxes = [b for b, v in zip(boxes, seen, strict=True) if v is not False]
        out.append(Sample(u16.astype(np.uint16), unit, boxes, ign))
        if limit is not None and len(out) >= limit:
            break
    if not out:
        raise ValueError(f"{dir_}: no readable frames")
    if ignore_invisible:
        log.info("%s: %d drones not visible in depth set to ignore", dir_, n_hidden)
    return out, camera.fx


def _zoom(depth_m: np.ndarray, k: float, rng: np.random.Generator):
    """Zoom by `k` about a random point with geometry kept consistent: a scene seen k times
    larger is k times nearer, so depth is divided by k. Returns the depth and the box map."""
    h, w = depth_m.shape
    if k > 1.0:
        cw, ch = int(round(w / k)), int(round(h / k))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        out = cv2.resize(depth_m[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_NEAREST)
        sx, sy, ox, oy = w / cw, h / ch, -x0, -y0
    else:
        nw, nh = int(round(w * k)), int(round(h * k))
        small = cv2.resize(depth_m, (nw, nh), interpolation=cv2.INTER_NEAREST)
        out = np.zeros_like(depth_m)
        x0, y0 = int(rng.integers(0, w - nw + 1)), int(rng.integers(0, h - nh + 1))
        out[y0:y0 + nh, x0:x0 + nw] = small
        sx, sy = nw / w, nh / h
        ox, oy = x0 / sx, y0 / sy
    out = np.where(out > 0, out / np.float32(k), np.float32(0.0)).astype(np.float32)

    def move(b):
        return ((b[0] + ox) * sx, (b[1] + oy) * sy, (b[2] + ox) * sx, (b[3] + oy) * sy)
    return out, move


def _clip_boxes(boxes: list, w: int, h: int) -> tuple[list, list]:
    """Clip to the image; a box that lost more than half its area goes to the ignore list."""
    kept, cut = [], []
    for b in boxes:
        cb = (max(0.0, b[0]), max(0.0, b[1]), min(float(w), b[2]), min(float(h), b[3]))
        area = max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1])
        carea = max(0.0, cb[2] - cb[0]) * max(0.0, cb[3] - cb[1])
        if carea > 0:
            (kept if carea >= MIN_KEPT_AREA * area else cut).append(cb)
    return kept, cut


def _holes(depth_m: np.ndarray, rng: np.random.Generator) -> None:
    """Punch a few rectangular no-depth holes (stereo failures on textureless patches)."""
    h, w = depth_m.shape
    for _ in range(int(rng.integers(1, 6))):
        hw, hh = int(rng.integers(4, max(5, w // 8))), int(rng.integers(4, max(5, h // 8)))
        x, y = int(rng.integers(0, max(1, w - hw))), int(rng.integers(0, max(1, h - hh)))
        depth_m[y:y + hh, x:x + hw] = 0.0


def _fatten(depth_m: np.ndarray, rng: np.random.Generator, max_px: int) -> np.ndarray:
    """A window matcher's foreground fattening: every surface's depth spreads over 1..`max_px`
    pixels beyond its edges wherever it is nearer than what lies there (no depth loses to any
    depth), as block matching with a window of twice that does. The labels keep the true
    silhouette, so the nets learn that a blob is larger than its drone."""
    r = int(rng.integers(1, max_px + 1))
    z = np.where(depth_m > 0, depth_m, np.float32(np.inf)).astype(np.float32)
    grown = cv2.erode(z, np.ones((2 * r + 1, 2 * r + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return np.where(np.isfinite(grown), grown, np.float32(0.0)).astype(np.float32)


def make_sky_fields(camera: CameraModel, n: int, seed: int, min_valid: float = 0.01) -> np.ndarray:
    """`n` depth maps (float32 metres, 0 = none) of an empty sky matched by randomised SGBM
    matchers (`sitl.stereo_sgbm.SgbmStereo.randomised`, camera pitched up 0-30 deg), keeping only
    those with at least `min_valid` of their pixels given a depth: what a semi-global matcher
    makes of a sky with little texture (streaks and patches of arbitrary disparity). About a
    third of the draws qualify; 0.1 s each at ZED VGA. Deterministic per seed."""
    from companion.frames import R_from_euler
    from companion.types import Pose
    from sitl.stereo_sgbm import SgbmStereo

    rng = np.random.default_rng([seed, 2207])
    out = np.zeros((n, camera.height, camera.width), np.float32)
    k = 0
    for _ in range(50 * n):
        if k == n:
            break
        matcher = SgbmStereo.randomised(camera, rng)
        yaw, pitch = rng.uniform(0.0, 2.0 * np.pi), np.deg2rad(rng.uniform(0.0, 30.0))
        pose = Pose(0, np.array([0.0, 0.0, -10.0]), R_from_euler(0.0, pitch, yaw))
        depth, _ = matcher.depth([], pose, rng=rng)
        if float((depth > 0).mean()) >= min_valid:
            out[k] = depth
            k += 1
    if k < n:
        raise RuntimeError(f"only {k} of {n} sky fields had {min_valid:.0%} valid depth")
    return out


def _paste_sky(depth_m: np.ndarray, fields: np.ndarray, rng: np.random.Generator) -> None:
    """Fill the no-depth pixels of `depth_m` (in place) with one of `fields` (`make_sky_fields`),
    mirrored and shifted sideways at random: the streaks a semi-global matcher leaves in a sky
    without texture, around drones of any depth source. Session 22 found the network's heat on
    a drone in such a sky at 0.1 against 0.6 with the sky's pixels emptied; neither a 5000-step
    fine-tune of v10 nor a full 30000-step training with this in half the frames lifted recall
    in such frames beyond noise (models/HISTORY.md, "Session 22"), so no recipe uses it."""
    f = fields[int(rng.integers(len(fields)))]
    if f.shape != depth_m.shape:
        raise ValueError(f"sky field {f.shape} does not match the frame {depth_m.shape}")
    if rng.random() < 0.5:
        f = f[:, ::-1]
    f = np.roll(f, int(rng.integers(f.shape[1])), axis=1)
    np.copyto(depth_m, f, where=depth_m <= 0)


def _stretch(d: np.ndarray, boxes: list, ignore: list, cfg: TrainConfig, rng: np.random.Generator
             ) -> tuple[np.ndarray, list, list]:
    """Stretch the image along x or y by up to `aniso_max` (depth unchanged): objects wider or
    taller than they were modelled, so the network cannot lean on the training quad's exact
    aspect ratio (other airframes are rounder, flatter or winged)."""
    h, w = d.shape
    k = float(np.exp(rng.uniform(-np.log(cfg.aniso_max), np.log(cfg.aniso_max))))
    sx, sy = (k, 1.0) if rng.random() < 0.5 else (1.0, k)
    nw, nh = max(8, int(round(w * sx))), max(8, int(round(h * sy)))
    big = cv2.resize(d, (nw, nh), interpolation=cv2.INTER_NEAREST)
    out = np.zeros_like(d)
    # Centre crop or centre pad back to (h, w).
    ox, oy = (nw - w) // 2, (nh - h) // 2
    src = big[max(0, oy):max(0, oy) + min(h, nh), max(0, ox):max(0, ox) + min(w, nw)]
    ty, tx = max(0, -oy), max(0, -ox)
    out[ty:ty + src.shape[0], tx:tx + src.shape[1]] = src
    fx, fy = nw / w, nh / h

    def move(b):
        return (b[0] * fx - ox, b[1] * fy - oy, b[2] * fx - ox, b[3] * fy - oy)
    kept, cut = _clip_boxes([move(b) for b in boxes], w, h)
    ign, _ = _clip_boxes([move(b) for b in ignore], w, h)
    return out, kept, ign + cut


def _appendages(d: np.ndarray, boxes: list, rng: np.random.Generator) -> list:
    """Grow each drone (probability `appendage_p` per box, applied by the caller) by 1-3 bars
    at its own near depth -- wings, legs, extra arms, a mast -- and widen its box to the union.
    Airframes the network never saw differ from the training quad mostly in such parts, so
    this teaches "a compact object standing out of the background" rather than one outline.
    Works on `d` in place; returns the new boxes."""
    h, w = d.shape
    out = []
    for b in boxes:
        x0, y0, x1, y1 = (int(round(v)) for v in b)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        patch = d[y0:y1, x0:x1]
        valid = patch[patch > 0]
        if x1 - x0 < 3 or y1 - y0 < 3 or valid.size < 4:
            out.append(b)
            continue
        z = float(np.percentile(valid, 10))
        bw, bh = x1 - x0, y1 - y0
        nx0, ny0, nx1, ny1 = x0, y0, x1, y1
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.random()
            t = max(1, int(round(rng.uniform(0.08, 0.25) * min(bw, bh))))  # bar thickness
            if kind < 0.45:  # horizontal: wing or arm through the body
                cy = int(rng.integers(y0, y1))
                ext = int(round(rng.uniform(0.1, 0.6) * bw))
                ax0, ax1 = x0 - ext, x1 + ext
                ay0, ay1 = cy - t // 2, cy - t // 2 + t
            elif kind < 0.8:  # vertical, downwards: legs, landing gear, payload
                cx = int(rng.integers(x0, x1))
                ext = int(round(rng.uniform(0.2, 0.8) * bh))
                ax0, ax1 = cx - t // 2, cx - t // 2 + t
                ay0, ay1 = y1 - t, y1 + ext
            else:  # vertical, upwards: mast, GPS, tail
                cx = int(rng.integers(x0, x1))
                ext = int(round(rng.uniform(0.1, 0.5) * bh))
                ax0, ax1 = cx - t // 2, cx - t // 2 + t
                ay0, ay1 = y0 - ext, y0 + t
            ax0, ay0, ax1, ay1 = max(0, ax0), max(0, ay0), min(w, ax1), min(h, ay1)
            if ax1 <= ax0 or ay1 <= ay0:
                continue
            region = d[ay0:ay1, ax0:ax1]
            # Per-pixel matching noise and dropouts, like the rest of the frame: a clean bar
            # would be a shortcut the network could learn.
            bar = (z * rng.uniform(0.98, 1.02)
                   * (1.0 + rng.normal(0.0, rng.uniform(0.003, 0.03), region.shape))).astype(np.float32)
            bar[rng.random(region.shape) < rng.uniform(0.0, 0.2)] = np.inf
            # The bar hides what is behind it, not what is in front of it.
            np.copyto(region, bar, where=np.isfinite(bar) & ((region <= 0) | (region > bar)))
            nx0, ny0, nx1, ny1 = min(nx0, ax0), min(ny0, ay0), max(nx1, ax1), max(ny1, ay1)
        out.append((float(nx0), float(ny0), float(nx1), float(ny1)))
    return out


def augment(s: Sample, cfg: TrainConfig, rng: np.random.Generator, sky_fields: np.ndarray | None = None
            ) -> tuple[np.ndarray, list, list]:
    """Random flip, consistent zoom, stretch, world scale and holes (and, with `sky_fields`,
    SGBM skies: `_paste_sky`). Returns depth (m), boxes and ignore boxes."""
    d = s.depth_u16.astype(np.float32) * np.float32(s.unit_m)
    boxes, ignore = list(s.boxes), list(s.ignore)
    h, w = d.shape
    if rng.random() < 0.5:
        d = d[:, ::-1].copy()
        boxes = [(w - b[2], b[1], w - b[0], b[3]) for b in boxes]
        ignore = [(w - b[2], b[1], w - b[0], b[3]) for b in ignore]
    if cfg.appendage_p > 0 and boxes and rng.random() < cfg.appendage_p:
        boxes = _appendages(d, boxes, rng)
    cut: list = []
    if rng.random() < 0.6:
        k = float(np.exp(rng.uniform(np.log(cfg.zoom_min), np.log(cfg.zoom_max))))
        d, move = _zoom(d, k, rng)
        boxes, cut = _clip_boxes([move(b) for b in boxes], w, h)
        ignore, _ = _clip_boxes([move(b) for b in ignore], w, h)
    if rng.random() < cfg.aniso_p:
        d, boxes, ignore = _stretch(d, boxes, ignore, cfg, rng)
    if rng.random() < 0.5:
        # A world scaled by s: every depth times s at the same pixels, i.e. drones (and
        # everything else) 1/s times their modelled size. Varies the training quad's size.
        d *= np.float32(rng.uniform(cfg.world_scale_min, cfg.world_scale_max))
    if cfg.fatten_p > 0 and rng.random() < cfg.fatten_p:  # no draw at all when off
        d = _fatten(d, rng, cfg.fatten_max_px)
    if cfg.sky_field_p > 0 and sky_fields is not None and rng.random() < cfg.sky_field_p:
        _paste_sky(d, sky_fields, rng)
    if rng.random() < cfg.holes_p:
        _holes(d, rng)
    small = [b for b in boxes if (b[2] - b[0]) < MIN_BOX_PX or (b[3] - b[1]) < MIN_BOX_PX]
    boxes = [b for b in boxes if b not in small]
    return d, boxes, ignore + cut + small


def crop(d: np.ndarray, boxes: list, ignore: list, cfg: TrainConfig, rng: np.random.Generator
         ) -> tuple[np.ndarray, list, list]:
    """A random `crop_h` x `crop_w` window (the network is fully convolutional, so it trains on
    windows and runs on whole frames), usually around a drone: four times less compute per
    sample and more positives per step. 0 = no crop."""
    h, w = d.shape
    ch, cw = min(cfg.crop_h or h, h), min(cfg.crop_w or w, w)
    if (ch, cw) == (h, w):
        return d, boxes, ignore
    if boxes and rng.random() < cfg.crop_on_drone_p:
        b = boxes[int(rng.integers(len(boxes)))]
        cx = (b[0] + b[2]) / 2 + rng.uniform(-cw / 3, cw / 3)
        cy = (b[1] + b[3]) / 2 + rng.uniform(-ch / 3, ch / 3)
        x0, y0 = int(np.clip(cx - cw / 2, 0, w - cw)), int(np.clip(cy - ch / 2, 0, h - ch))
    else:
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))

    def move(bs: list) -> list:
        return [(b[0] - x0, b[1] - y0, b[2] - x0, b[3] - y0) for b in bs]
    kept, cut = _clip_boxes(move(boxes), cw, ch)
    ign, _ = _clip_boxes(move(ignore), cw, ch)
    return d[y0:y0 + ch, x0:x0 + cw], kept, ign + cut


def make_batch(samples: list[Sample], idx: np.ndarray, cfg: TrainConfig, pool: int, stride: int,
               multiple: int, rng: np.random.Generator, full: bool = False,
               sky_fields: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Augmented, encoded inputs and CenterNet targets for the samples at `idx` (whole
    frames when `full`, else crops)."""
    grid = enc.GridSpec(pool=enc.input_pool(cfg.encoding, pool), stride=stride)
    xs, heats, regs, masks, weights = [], [], [], [], []
    for i in idx:
        d, boxes, ignore = augment(samples[int(i)], cfg, rng, sky_fields)
        if not full:
            d, boxes, ignore = crop(d, boxes, ignore, cfg, rng)
        x = enc.encode(d, cfg.encoding, pool, multiple)
        hg, wg = x.shape[1] // stride, x.shape[2] // stride  # exact: shapes are padded to multiple
        heat, reg, mask, weight = enc.encode_targets(boxes, grid, (hg, wg), ignore)
        xs.append(x)
        heats.append(heat)
        regs.append(reg)
        masks.append(mask)
        weights.append(weight)
    return {"x": np.stack(xs), "heat": np.stack(heats), "reg": np.stack(regs),
            "reg_mask": np.stack(masks), "weight": np.stack(weights)}


def _lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up over 3 % of the steps, then cosine decay to 2 % of the peak."""
    warm = max(1, int(0.03 * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * t)))


def draw_probabilities(samples: list[Sample], positive_weight: float, groups: np.ndarray | None = None,
                       extra_share: float = 0.0) -> np.ndarray:
    """Per-sample probability of being drawn into a batch.

    Frames with a drone are drawn `positive_weight` times as often as frames without. When
    `groups` marks samples from the extra frame-sets (1, else 0) and `extra_share` > 0, those
    get that share of all draws together, whatever their count (e.g. a few SGBM frames mixed
    into many parametric-noise ones)."""
    has = np.array([bool(s.boxes) for s in samples], dtype=np.float64)
    w = 1.0 + (positive_weight - 1.0) * has
    if groups is not None and extra_share > 0.0 and 0 < groups.sum() < len(groups):
        extra = groups.astype(bool)
        w[extra] *= extra_share / w[extra].sum()
        w[~extra] *= (1.0 - extra_share) / w[~extra].sum()
    return w / w.sum()


def train(samples: list[Sample], cfg: TrainConfig, pool: int, checkpoint: Path | None,
          checkpoint_every: int = 100, max_minutes: float | None = None,
          progress: bool = True, groups: np.ndarray | None = None,
          sky_fields: np.ndarray | None = None):
    """Train a network on `samples`; resumes from `checkpoint` when it exists and matches.
    `sky_fields` (`make_sky_fields`) are pasted into `cfg.sky_field_p` of the frames.

    `groups` (1 for frames of the extra frame-sets) with ``cfg.extra["extra_share"]`` sets
    how often extra frames are drawn (`draw_probabilities`).

    Returns (net, finished, steps done). `finished` is False when `max_minutes` stopped it
    early (the checkpoint then holds the state to resume from).
    """
    import torch
    from tqdm import tqdm

    from models.net import build, detection_loss, freeze_batch_norms, load_folded_onnx

    torch.manual_seed(cfg.seed)
    net = build(cfg.arch, enc.channels(cfg.encoding), cfg.width, enc.fold(cfg.encoding))
    # channels-last (NHWC) convolutions: 1.3x faster a step on this CPU (bench/train_step.py);
    # the same arithmetic in another order, so not the NCHW run's weights to the bit
    net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    step = 0
    init = cfg.extra.get("init")
    frozen_bn = bool(init) and str(init).endswith(".onnx")
    if init and not (checkpoint is not None and checkpoint.is_file()):
        if frozen_bn:
            load_folded_onnx(net, Path(init))
        else:
            net.load_state_dict(torch.load(init, weights_only=False)["net"])
        log.info("initialised from the weights in %s", init)
    if checkpoint is not None and checkpoint.is_file():
        state = torch.load(checkpoint, weights_only=False)
        if state["config"] != asdict(cfg):
            raise ValueError(f"{checkpoint} was made with another configuration; delete it or "
                             f"pass another --checkpoint ({state['config']} != {asdict(cfg)})")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        step = int(state["step"])
        log.info("resumed from %s at step %d", checkpoint, step)

    def save() -> None:
        if checkpoint is None:
            return
        tmp = checkpoint.with_suffix(".tmp")
        torch.save({"config": asdict(cfg), "net": net.state_dict(), "opt": opt.state_dict(),
                    "rng": rng.bit_generator.state, "step": step}, tmp)
        tmp.replace(checkpoint)

    share = float(cfg.extra.get("extra_share", 0.0))
    p_draw = draw_probabilities(samples, cfg.positive_weight, groups, share)
    t_start = time.monotonic()
    net.train()
    if frozen_bn:
        freeze_batch_norms(net)
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, mininterval=5.0,
               file=sys.stderr, desc=f"train {cfg.arch}/{cfg.encoding}")
    finished = True
    while step < cfg.steps:
        # Some batches are whole frames (a quarter as many): drones near enough to overflow a
        # crop are then seen whole, with all their context.
        full = bool(rng.random() < cfg.full_frame_p)
        idx = rng.choice(len(samples), size=max(1, cfg.batch // 4) if full else cfg.batch, p=p_draw)
        b = make_batch(samples, idx, cfg, pool, net.stride, net.multiple, rng, full, sky_fields)
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, cfg)
        out = net(torch.from_numpy(b["x"]).contiguous(memory_format=torch.channels_last))
        loss, parts = detection_loss(out, *(torch.from_numpy(b[k]) for k in
                                             ("heat", "reg", "reg_mask", "weight")))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.3f}", **{k: f"{v:.3f}" for k, v in parts.items()})
        if step % checkpoint_every == 0 or step == cfg.steps:
            save()
            log.info("step %d loss %.4f %s", step, float(loss), parts)
        if max_minutes is not None and (time.monotonic() - t_start) > 60.0 * max_minutes:
            save()
            finished = step >= cfg.steps
            break
    bar.close()
    net = net.to(memory_format=torch.contiguous_format).eval()  # exported and saved as NCHW
    return net, finished, step


def export_onnx(net, cfg: TrainConfig, path: Path, metadata: dict) -> None:
    """Write the ONNX model (dynamic H, W) with everything the runtime needs in its metadata."""
    import torch

    from models.net import Exported

    c = enc.channels(cfg.encoding)
    x = torch.zeros(1, c, *enc.input_shape(376, 672, enc.input_pool(cfg.encoding, 2), net.multiple))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(Exported(net).eval(), x, str(path), input_names=["input"],
                      output_names=["heat", "reg"], opset_version=17, dynamo=False,
                      dynamic_axes={"input": {2: "h", 3: "w"}, "heat": {2: "hg", 3: "wg"},
                                    "reg": {2: "hg", 3: "wg"}})
    set_metadata(path, {"encoding": cfg.encoding, "stride": str(net.stride), "multiple": str(net.multiple),
                        "reference_fx_px": str(enc.REFERENCE_FX_PX), "arch": cfg.arch,
                        "train_config": json.dumps(asdict(cfg)), **{k: str(v) for k, v in metadata.items()}})


def set_metadata(path: Path, props: dict) -> None:
    """Set (add or replace) metadata entries of the ONNX file at `path`; values that are not
    strings are stored as JSON."""
    import onnx

    model = onnx.load(str(path))
    values = {k: v if isinstance(v, str) else json.dumps(v) for k, v in props.items()}
    kept = [p for p in model.metadata_props if p.key not in values]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    for k, v in values.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(model, str(path))


def fit_logistic(x: np.ndarray, y: np.ndarray, iters: int = 50, l2: float = 1e-3) -> np.ndarray:
    """Weights w (features..., bias) maximising the likelihood of P(y = 1 | x) = sigmoid(x w + bias)
    (Newton steps, small L2); `x` is (n,) or (n, k)."""
    X = np.column_stack([np.asarray(x, dtype=np.float64).reshape(len(y), -1), np.ones(len(y))])
    w = np.zeros(X.shape[1])
    w[0] = 1.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(X @ w)))
        g = X.T @ (p - y) + l2 * w
        H = (X * (p * (1 - p))[:, None]).T @ X + l2 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def calibrate(model_path: Path, val_dir: Path, threads: int) -> dict:
    """Fit confidence calibration on a validation frame-set and store it in the model.

    The heat peak is a ranking score, not a probability (the focal loss leaves it low on
    wide boxes whose centre falls between cells). A logistic map of its logit and of the log
    of the box's size (sqrt of its area, px), fitted to whether each box is a true positive by
    the FRAMESET.md rules, makes "confidence 0.7" mean what it says. The size term is there
    because the network, trained mostly on small far drones, under-scores near ones it boxes
    well (v2 on 400 held-out frames: AP50 0.247 -> 0.274, recall 0-5 m at 0.7 2 -> 12 %, with the
    map fitted on the training airframe's validation set). Increasing in the score for every size.
    """

    from companion.detector_onnx import SIZE_REF_PX, OnnxDetector, box_size_px, calibration_features
    from companion.eval_detector import score_frame
    from companion.frameset import iter_frames, read_camera
    from companion.types import DepthFrame

    det = OnnxDetector(model_path, intra_op_threads=threads, calibrated=False, verifier=None)
    camera, _ = read_camera(val_dir)
    xs, ys = [], []
    for k, f in enumerate(iter_frames(val_dir)):
        dets = det.detect_all(DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k), 0.02)
        preds = [(d.bbox, d.confidence) for d in dets]
        r = score_frame(f.name, f.depth_m, [(d.bbox, d.center_m[2], d.model) for d in f.drones], preds,
                        [tuple(b) for b in f.extra.get("ignore", [])], False)
        kept = [(box, c, j) for (box, c), j, ign in zip(preds, r.pred_match, r.pred_ignored, strict=True)
                if not ign]
        if kept:
            sizes = box_size_px([b for b, _, _ in kept])
            logit, log_size = calibration_features([c for _, c, _ in kept], sizes)
            xs += list(zip(logit, log_size, strict=True))
            ys += [1.0 if j is not None else 0.0 for *_, j in kept]
    if not xs or min(ys) == max(ys):
        raise ValueError(f"{val_dir}: calibration needs both true and false positives")
    a, c, b = fit_logistic(np.asarray(xs), np.asarray(ys))
    cal = {"a": float(a), "b": float(b), "c_log_size": float(c), "size_ref_px": SIZE_REF_PX,
           "boxes": len(xs), "true_positives": int(sum(ys)), "fitted_on": str(val_dir)}
    set_metadata(model_path, {"calibration": cal})
    return cal


def ensure_frameset(dir_: Path, frames: int, seed: int, models: list[str] | None, camera: str) -> None:
    """Generate the frame-set unless `dir_` already holds frames (a rerun reuses them)."""
    from companion.frameset import frame_names

    if (dir_ / "camera.json").is_file() and len(frame_names(dir_)) >= frames:
        log.info("reusing %s (%d frames)", dir_, len(frame_names(dir_)))
        return
    from sitl.dataset import make_frameset

    make_frameset(dir_, frames=frames, seed=seed, models=models, camera=camera)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion train", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("models/depthnet.onnx"), help="ONNX file to write")
    p.add_argument("--data", type=Path, default=Path("data/train"), help="training frame-set folder")
    p.add_argument("--extra-data", type=Path, nargs="+", default=[],
                   help="more frame-sets to mix in (e.g. `companion dataset make --depth sgbm`)")
    p.add_argument("--extra-share", type=float, default=0.3, help="share of draws from --extra-data")
    p.add_argument("--frames", type=int, default=3000, help="frames to generate when --data is empty")
    p.add_argument("--data-seed", type=int, default=1, help="seed of the generated training frames")
    p.add_argument("--models", nargs="+", default=None, help="drone models (default: TRAIN_MODELS)")
    p.add_argument("--camera", default="zed-vga")
    p.add_argument("--limit", type=int, default=None, help="use only the first N training frames")
    p.add_argument("--val", type=Path, default=None, help="frame-set to score the exported model on")
    p.add_argument("--val-frames", type=int, default=300)
    p.add_argument("--val-seed", type=int, default=2)
    p.add_argument("--arch", default="depthnet", choices=("depthnet", "tinyyolov2"))
    p.add_argument("--encoding", default="inv1", choices=enc.ENCODINGS)
    p.add_argument("--width", type=int, default=16, help="DepthNet base width")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--appendage-p", type=float, default=0.0,
                   help="probability per frame of growing bars (wings, legs, masts) on its drones")
    p.add_argument("--zoom-max", type=float, default=1.5, help="largest consistent zoom (nearer drones)")
    p.add_argument("--fatten-p", type=float, default=0.0,
                   help="share of frames with a window matcher's foreground fattening (1-6 px)")
    p.add_argument("--sky-field-p", type=float, default=0.0,
                   help="share of frames whose no-depth pixels get an SGBM-matched empty sky")
    p.add_argument("--full-frame-p", type=float, default=0.25, help="share of whole-frame steps")
    p.add_argument("--ignore-invisible", action="store_true",
                   help="drones that left no trace in the depth map (segmentation mask) are ignore boxes")
    p.add_argument("--init", type=Path, default=None,
                   help="start from the weights of this checkpoint, or of an exported DepthNet .onnx "
                        "(its batch norms folded: they stay frozen); fresh optimiser and schedule")
    p.add_argument("--seed", type=int, default=0, help="training seed (init, sampling, augmentation)")
    p.add_argument("--checkpoint", type=Path, default=None, help="default: checkpoints/<out stem>.ckpt")
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--max-minutes", type=float, default=None, help="stop (resumable) after this long")
    p.add_argument("--export-partial", action="store_true",
                   help="on --max-minutes, export the weights reached so far (metadata says so)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--results", type=Path, default=None, help="append a JSON line of results here")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-calibrate", action="store_true", help="skip the confidence calibration on --val")
    p.add_argument("--calibrate-only", action="store_true",
                   help="only fit the calibration of --out on --val (no training)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if train_extra_missing("train"):
        return 2
    import torch

    torch.set_num_threads(args.threads)
    if args.calibrate_only:
        if args.val is None:
            print("--calibrate-only needs --val", file=sys.stderr)
            return 2
        print(json.dumps(calibrate(args.out, args.val, args.threads)))
        return 0
    ensure_frameset(args.data, args.frames, args.data_seed, args.models, args.camera)
    samples, fx = load_frameset(args.data, args.limit, args.ignore_invisible)
    groups = [0] * len(samples)
    for extra_dir in args.extra_data:
        more, fx_more = load_frameset(extra_dir, ignore_invisible=args.ignore_invisible)
        if abs(fx_more - fx) > 1e-6:
            raise ValueError(f"{extra_dir}: camera fx {fx_more} differs from {args.data}'s {fx}")
        samples += more
        groups += [1] * len(more)
    pool = enc.pool_for(fx)
    cfg = TrainConfig(arch=args.arch, encoding=args.encoding, width=args.width, steps=args.steps,
                      batch=args.batch, lr=args.lr, seed=args.seed, appendage_p=args.appendage_p,
                      zoom_max=args.zoom_max, full_frame_p=args.full_frame_p,
                      ignore_invisible=args.ignore_invisible, fatten_p=args.fatten_p,
                      sky_field_p=args.sky_field_p)
    if args.init is not None:
        cfg.extra["init"] = str(args.init)
    if args.extra_data:
        cfg.extra["extra_data"] = [str(d) for d in args.extra_data]
        cfg.extra["extra_share"] = args.extra_share
    ckpt = args.checkpoint or Path("checkpoints") / f"{args.out.stem}.ckpt"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    sky = None
    if cfg.sky_field_p > 0:
        from companion.frameset import read_camera

        sky = make_sky_fields(read_camera(args.data)[0], cfg.sky_fields, cfg.seed)
        log.info("matched %d SGBM skies for --sky-field-p", len(sky))
    net, finished, steps_done = train(samples, cfg, pool, ckpt, args.checkpoint_every, args.max_minutes,
                                      progress=not args.no_progress, groups=np.array(groups),
                                      sky_fields=sky)
    train_s = time.monotonic() - t0
    if not finished:
        log.info("time limit reached at step %d; rerun the same command to resume from %s", steps_done, ckpt)
        if not args.export_partial:
            return 3
    train_data = " ".join(map(str, [args.data, *args.extra_data]))
    meta = {"train_data": train_data, "train_frames": len(samples), "data_seed": args.data_seed,
            "steps_done": steps_done, "finished": finished,
            "command": "companion train " + " ".join(argv if argv is not None else sys.argv[1:])}
    export_onnx(net, cfg, args.out, meta)
    log.info("wrote %s (%.1f kB)", args.out, args.out.stat().st_size / 1e3)
    result = {"out": str(args.out), "config": asdict(cfg), "train_frames": len(samples),
              "train_s_this_run": round(train_s, 1), "steps_done": steps_done, "finished": finished}
    if args.val is not None:
        ensure_frameset(args.val, args.val_frames, args.val_seed, args.models, args.camera)
        if not args.no_calibrate:
            result["calibration"] = calibrate(args.out, args.val, args.threads)
            log.info("calibration %s", result["calibration"])
        from companion.detector_onnx import OnnxDetector
        from companion.eval_detector import evaluate

        report = evaluate(args.val, OnnxDetector(args.out, intra_op_threads=args.threads))
        result["val"] = {k: v for k, v in report.items() if k != "pr_curve"}
        log.info("validation on %s: %s", args.val, json.dumps(result["val"]))
    if args.results is not None:
        with args.results.open("a") as f:
            f.write(json.dumps(result) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
