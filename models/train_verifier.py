"""`companion train-verifier`: mine detector candidates, train and export the second-stage verifier.

1. Mining: the shipped network (calibrated, with its runtime post-processing:
   `OnnxDetector.candidates`) runs on augmented training frames (the network's own
   augmentation: flips, zoom, stretch, world scale, appendages, holes) at the candidate
   floor; each candidate not inside an "ignore" region becomes a crop with its best IoU with
   a drone and that drone's box. Drones that left no trace in the depth map
   (companion.visibility) are "ignore" regions too unless `--no-ignore-invisible`. Each drone
   also gives one jittered box (IoU >= 0.5), so the verifier sees drones the network boxed
   imprecisely or scored under the floor. `--workers N` runs the detector in N processes; the
   random draws stay in one, so the crops are the same for any N.
2. Training: `VerifierNet` on the crops of companion.verifier.crop_features. Class target:
   IoU >= 0.5 (the FRAMESET.md rule) 1, < 0.3 0, in between not scored; box target (L1, in
   window fractions) for every crop with IoU >= 0.3. AdamW with cosine decay, horizontal flips.
   With `--members K`, K such nets (seeds seed .. seed+K-1, the same crops) are exported as
   one ONNX that averages their logits and boxes: one training run's own spread is large.
   `--flip-average` marks the verifier to average each crop with its mirror at run time, and
   `--scale-average K...` to average each candidate over its box scaled by each K.
3. Combination: on validation frame-sets (never trained on), a logistic map of the network's
   calibrated logit and the verifier's logit to "is a true positive" after NMS, stored in the
   ONNX metadata (`combine`).

Deterministic for a seed. Needs the `train` extra (torch, onnx).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from companion.detector_onnx import MINING_FLOOR, model_sha256
from companion.verifier import (
    N_SCALARS,
    PATCH_CHANNELS,
    PATCH_PX,
    box_to_window,
    crop_batch,
    crop_window,
    mirror_window_box,
)
from models import train_extra_missing
from models.train import set_metadata

log = logging.getLogger("models.train_verifier")


@dataclass
class VerifierConfig:
    passes: int = 4
    epochs: int = 12
    batch: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    width: int = 24
    seed: int = 0
    jitter: float = 0.15
    candidate_floor: float = MINING_FLOOR
    patch_px: int = PATCH_PX
    channels: int = PATCH_CHANNELS  # the first this many of crop_features' channels (2: sessions 4-7)
    positive_iou: float = 0.5  # a crop whose box overlaps a drone this much is "a drone" (the eval's rule)
    negative_iou: float = 0.3  # ... this little, "no drone"; in between the class loss ignores it
    box_iou: float = 0.3  # crops overlapping a drone this much learn to re-box it
    box_weight: float = 5.0
    members: int = 1  # nets averaged in the exported ONNX, trained with seeds seed .. seed+members-1
    ignore_invisible: bool = True  # drones that left no trace in depth are ignore boxes (models.train)
    appendage_p: float = 0.5  # mining augmentation (models.train.TrainConfig): bars grown on drones
    aniso_max: float = 1.5  # ... and the largest anisotropic stretch
    fatten_p: float = 0.0  # ... and the share of frames with foreground fattening (train._fatten)


def _jitter_box(b, rng: np.random.Generator, amount: float, w: int, h: int):
    """A box near `b` (shift and scale up to `amount` of its size) with IoU >= 0.5, or None."""
    from companion.detector import iou

    bw, bh = b[2] - b[0], b[3] - b[1]
    for _ in range(5):
        cx = (b[0] + b[2]) / 2 + rng.uniform(-amount, amount) * bw
        cy = (b[1] + b[3]) / 2 + rng.uniform(-amount, amount) * bh
        sw, sh = bw * np.exp(rng.uniform(-amount, amount)), bh * np.exp(rng.uniform(-amount, amount))
        j = (int(max(0, cx - sw / 2)), int(max(0, cy - sh / 2)), int(min(w, cx + sw / 2 + 0.5)),
             int(min(h, cy + sh / 2 + 0.5)))
        if j[2] > j[0] and j[3] > j[1] and iou(j, tuple(int(v) for v in b)) >= 0.5:
            return j
    return None


def _mining_frames(frame_dirs: list[Path], cfg: VerifierConfig, limit: int | None):
    """Every augmented frame mining sees, in order: (folder, pass, index, camera, depth, drone
    boxes, ignore boxes, jittered drone boxes). All the randomness of mining is drawn here, from
    one generator seeded by cfg.seed, so the crops do not depend on where the detector runs."""
    from companion.frameset import read_camera
    from models.train import TrainConfig, augment, load_frameset

    # the v2/v3 network's training augmentation (appendages and stretch configurable)
    aug = TrainConfig(appendage_p=cfg.appendage_p, zoom_max=2.5, aniso_max=cfg.aniso_max,
                      fatten_p=cfg.fatten_p)
    rng = np.random.default_rng(cfg.seed)
    for dir_ in frame_dirs:
        camera, _ = read_camera(dir_)
        samples, _ = load_frameset(dir_, limit, cfg.ignore_invisible)
        for p in range(cfg.passes):
            for k, s in enumerate(samples):
                d, boxes, ignore = augment(s, aug, rng)
                gt = [tuple(int(round(v)) for v in b) for b in boxes]
                jittered = [j for j in (_jitter_box(b, rng, cfg.jitter, d.shape[1], d.shape[0]) for b in gt)
                            if j is not None]
                yield dir_, p, k, camera, d, gt, ignore, jittered


def _mine_frame(detector, job: tuple, floor: float, patch_px: int) -> tuple:
    """Crops of one augmented frame of `_mining_frames`: (its folder and pass, patches as float16,
    scalars, best IoU with a drone and that drone's box in window fractions per crop, whether
    it had no usable depth)."""
    from companion.detector import iou
    from companion.eval_detector import score_frame
    from companion.types import DepthFrame

    dir_, p, k, camera, d, gt, ignore, jittered = job
    frame = DepthFrame(t_ns=k, depth_m=d, camera=camera, seq=k)
    # a zoomed crop of open sky can leave no usable depth: nothing to detect there, so it is
    # counted (and reported by `mine`) instead of a detector warning per frame
    empty = not camera.has_valid_depth(d)
    preds = [] if empty else detector.candidates(frame, floor)
    r = score_frame("", d, [(b, 10.0, "") for b in gt], preds, ignore, False)
    kept = [b for (b, _), ign in zip(preds, r.pred_ignored, strict=True) if not ign] + jittered
    if not kept:
        return (dir_, p), None, None, [], [], empty
    pa, sc = crop_batch(d, kept, camera, patch_px)
    best_iou, targets = [], []
    for b in kept:
        overlap = [iou(b, g) for g in gt]
        j = int(np.argmax(overlap)) if overlap else -1
        best_iou.append(overlap[j] if j >= 0 else 0.0)
        targets.append(box_to_window(gt[j], crop_window(b)) if j >= 0 and overlap[j] > 0
                       else np.zeros(4, np.float32))
    return (dir_, p), pa.astype(np.float16), sc, best_iou, targets, empty


_WORKER_DETECTOR = None


def _worker_init(detector_args: dict) -> None:
    """A mining process's own detector (one onnxruntime thread), built like the parent's, on
    the same execution providers."""
    global _WORKER_DETECTOR
    from companion.detector_onnx import OnnxDetector

    _WORKER_DETECTOR = OnnxDetector(**detector_args, intra_op_threads=1, verifier=None)


def _worker_mine(args: tuple) -> tuple:
    job, floor, patch_px = args
    return _mine_frame(_WORKER_DETECTOR, job, floor, patch_px)


def detector_args(detector) -> dict:
    """What a mining process needs to build a detector whose candidates are `detector`'s."""
    return {"model_path": detector.model_path, "max_boxes": detector.max_boxes, "scales": detector.scales,
            "refine_boxes": detector.refine_boxes, "calibrated": detector.calibrated,
            "dedupe_iou": detector.dedupe_iou, "providers": detector.providers}


def _ordered_map(pool, fn, items, window: int):
    """`fn` over `items` in `pool`, results in order, at most `window` items in flight (Pool.imap
    would draw the whole iterable at once: here each item is a frame of about 1 MB)."""
    from collections import deque

    pending = deque()
    for item in items:
        pending.append(pool.apply_async(fn, (item,)))
        if len(pending) >= window:
            yield pending.popleft().get()
    while pending:
        yield pending.popleft().get()


def mine(frame_dirs: list[Path], detector, cfg: VerifierConfig, limit: int | None = None,
         workers: int = 1) -> dict[str, np.ndarray]:
    """Crops and labels from augmented frames of `frame_dirs` (see the module docstring).

    With `workers` > 1 the detector runs in that many processes (one onnxruntime thread each,
    built by `detector_args`), fed the frames in order: the crops are the same as with one."""
    patches, scalars, best_iou, targets = [], [], [], []
    n_frames = n_empty = 0
    t0 = time.time()
    jobs = _mining_frames(frame_dirs, cfg, limit)
    pool = None
    if workers > 1:
        import multiprocessing as mp

        # spawned, not forked: a forked onnxruntime (and torch) thread pool is not safe to use
        pool = mp.get_context("spawn").Pool(workers, _worker_init, (detector_args(detector),))
        results = _ordered_map(pool, _worker_mine, ((job, cfg.candidate_floor, cfg.patch_px) for job in jobs),
                               window=4 * workers)
    else:
        results = (_mine_frame(detector, job, cfg.candidate_floor, cfg.patch_px) for job in jobs)
    try:
        for (dir_, p), pa, sc, ious, boxes, empty in results:
            n_empty += empty
            if pa is not None:
                patches.append(pa)
                scalars.append(sc)
                best_iou += ious
                targets += boxes
            n_frames += 1
            if n_frames % 500 == 0:
                log.info("mined %d frames (%s pass %d), %d crops, %.0f s", n_frames, dir_, p,
                         len(best_iou), time.time() - t0)
    finally:
        if pool is not None:
            pool.terminate()
    if n_empty:
        log.info("%d of %d augmented frames had no usable depth (no candidates mined there)",
                 n_empty, n_frames)
    if not patches:
        raise ValueError(f"{[str(d) for d in frame_dirs]}: no candidates and no drones to learn from")
    return {"patch": np.concatenate(patches), "scalars": np.concatenate(scalars),
            "iou": np.asarray(best_iou, np.float32), "box": np.asarray(targets, np.float32)}


def build_net(width: int, channels: int = PATCH_CHANNELS):
    """A small CNN on the crop's first `channels` channels, with the scalars joined before the last
    layers; it gives a logit and the object's box as fractions of the window."""
    import torch
    from torch import nn

    from models.net import conv_bn

    class VerifierNet(nn.Module):
        def __init__(self):
            super().__init__()
            w = width
            self.body = nn.Sequential(conv_bn(channels, w), nn.MaxPool2d(2),      # P/2
                                      conv_bn(w, 2 * w), nn.MaxPool2d(2),         # P/4
                                      conv_bn(2 * w, 4 * w), nn.MaxPool2d(2),     # P/8
                                      conv_bn(4 * w, 4 * w))
            self.fc = nn.Sequential(nn.Linear(8 * w + N_SCALARS, 64), nn.ReLU(inplace=True), nn.Linear(64, 5))
            with torch.no_grad():  # start by keeping the input box (1/4 .. 3/4 of the window)
                self.fc[2].bias[1:] = torch.tensor([0.25, 0.25, 0.75, 0.75])

        def forward(self, patch: torch.Tensor, scalars: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            f = self.body(patch)
            g = self.fc(torch.cat([f.mean(dim=(2, 3)), f.amax(dim=(2, 3)), scalars], dim=1))
            return g[:, 0], g[:, 1:]

    return VerifierNet()


def average_nets(nets: list):
    """One module whose logit and box are the mean of `nets`' (each a `build_net` net)."""
    import torch
    from torch import nn

    class AveragedVerifier(nn.Module):
        def __init__(self):
            super().__init__()
            self.members = nn.ModuleList(nets)

        def forward(self, patch: torch.Tensor, scalars: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            outs = [m(patch, scalars) for m in self.members]
            return torch.stack([o[0] for o in outs]).mean(0), torch.stack([o[1] for o in outs]).mean(0)

    return AveragedVerifier().eval()


def train_members(data: dict[str, np.ndarray], cfg: VerifierConfig):
    """`cfg.members` nets trained by `train_net` with seeds cfg.seed, cfg.seed + 1, ...; the
    net itself when there is one (so a one-member export is the pre-ensemble graph)."""
    from dataclasses import replace

    nets = [train_net(data, replace(cfg, seed=cfg.seed + i)) for i in range(cfg.members)]
    return nets[0] if len(nets) == 1 else average_nets(nets)


def train_net(data: dict[str, np.ndarray], cfg: VerifierConfig):
    """Train `VerifierNet` on mined crops; returns the network (eval mode)."""
    import torch

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    # channels-last (NHWC) convolutions and pools: 1.6x faster a step on this CPU (bench/train_step.py)
    net = build_net(cfg.width, cfg.channels).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(data["iou"])
    steps = cfg.epochs * max(1, n // cfg.batch)
    pos = float((data["iou"] >= cfg.positive_iou).mean())
    log.info("training verifier on %d crops (%.1f %% positive), %d steps", n, 100 * pos, steps)
    t0 = time.time()
    net.train()
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        idx = rng.integers(0, n, cfg.batch)
        patch = data["patch"][idx, :cfg.channels].astype(np.float32)
        box = data["box"][idx].copy()
        flip = rng.random(cfg.batch) < 0.5
        patch[flip] = patch[flip][..., ::-1]
        box[flip] = mirror_window_box(box[flip])
        overlap = data["iou"][idx]
        y = torch.from_numpy((overlap >= cfg.positive_iou).astype(np.float32))
        clear = (overlap >= cfg.positive_iou) | (overlap < cfg.negative_iou)
        w_cls = torch.from_numpy(clear.astype(np.float32))
        w_box = torch.from_numpy((overlap >= cfg.box_iou).astype(np.float32))
        x = torch.from_numpy(np.ascontiguousarray(patch)).contiguous(memory_format=torch.channels_last)
        sc = torch.from_numpy(data["scalars"][idx])
        logit, pred = net(x, sc)
        cls = (torch.nn.functional.binary_cross_entropy_with_logits(logit, y, reduction="none") * w_cls).sum()
        cls = cls / w_cls.sum().clamp(min=1.0)
        reg = ((pred - torch.from_numpy(box)).abs().sum(dim=1) * w_box).sum() / w_box.sum().clamp(min=1.0)
        loss = cls + cfg.box_weight * reg
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == steps - 1:
            log.info("step %d/%d loss %.4f (class %.4f, box L1 %.4f) (%.0f s)", step, steps, loss.item(),
                     cls.item(), reg.item(), time.time() - t0)
    return net.to(memory_format=torch.contiguous_format).eval()  # exported as NCHW


def export(net, path: Path, metadata: dict, patch_px: int, channels: int = PATCH_CHANNELS) -> None:
    """ONNX with inputs patch (n x channels x P x P), scalars (n x N_SCALARS), outputs logit (n),
    box (n x 4)."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    example = (torch.zeros(1, channels, patch_px, patch_px), torch.zeros(1, N_SCALARS))
    torch.onnx.export(net, example, str(path),
                      input_names=["patch", "scalars"], output_names=["logit", "box"], opset_version=17,
                      dynamo=False, dynamic_axes={"patch": {0: "n"}, "scalars": {0: "n"}, "logit": {0: "n"},
                                                  "box": {0: "n"}})
    set_metadata(path, metadata)


def fit_combine(detector, verifier_path: Path, val_dirs: list[Path], floor: float) -> dict:
    """Fit the logistic map (detector logit, verifier logit) -> true positive on `val_dirs`
    (pooled)."""
    from companion.detector import logit as confidence_logit
    from companion.detector_onnx import nms_keep
    from companion.eval_detector import score_labelled
    from companion.frameset import iter_frames, read_camera
    from companion.types import DepthFrame
    from companion.verifier import Verifier
    from models.train import fit_logistic

    ver = Verifier(verifier_path)  # with the placeholder map export() wrote; only its logits are used
    xs, ys = [], []
    for val_dir in val_dirs:
        camera, _ = read_camera(val_dir)
        for k, f in enumerate(iter_frames(val_dir)):
            cands = detector.candidates(DepthFrame(t_ns=k, depth_m=f.depth_m, camera=camera, seq=k), floor)
            if not cands:
                continue
            logit, boxes = ver.run(f.depth_m, [b for b, _ in cands], camera)
            # scored as the runtime reports them: the verifier's boxes after NMS (ranked by the
            # verifier's logit, as the map to be fitted is not known yet); a duplicate NMS would
            # drop must not count as a false positive
            keep = nms_keep(boxes, logit, detector.nms_iou)
            preds = [(boxes[i], float(logit[i])) for i in keep]
            r = score_labelled(f, preds)
            det_logit = confidence_logit([cands[i][1] for i in keep])
            for lq, lv, j, ign in zip(det_logit, logit[keep], r.pred_match, r.pred_ignored, strict=True):
                if not ign:  # score_frame marks only unmatched boxes as ignored
                    xs.append((lq, lv))
                    ys.append(float(j is not None))
    if not ys or min(ys) == max(ys):
        raise ValueError(f"{val_dirs}: the combination needs both true and false positives")
    w_det, w_ver, b = fit_logistic(np.asarray(xs), np.asarray(ys))
    return {"w_det": max(0.0, float(w_det)), "w_ver": float(w_ver), "b": float(b), "boxes": len(ys),
            "true_positives": int(sum(ys)), "fitted_on": [str(d) for d in val_dirs]}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion train-verifier", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, nargs="+",
                   default=[Path(d) for d in ("data/train", "data/train-sgbm", "data/train-sgbm-5",
                                              "data/train-sgbm-6")],
                   help="training frame-set folders to mine")
    p.add_argument("--val", type=Path, nargs="+", default=[Path("data/val"), Path("data/val-sgbm")],
                   help="frame-sets the combination is fitted on")
    p.add_argument("--detector", type=Path, default=None,
                   help="detector ONNX (default: the shipped float network)")
    p.add_argument("--out", type=Path, default=Path("models/verifier.onnx"))
    p.add_argument("--limit", type=int, default=None, help="use only the first N frames of each folder")
    p.add_argument("--cache", type=Path, default=None,
                   help="npz of mined crops: reused if present, else written")
    p.add_argument("--add-crops", type=Path, nargs="+", default=[], metavar="NPZ",
                   help="crops mined earlier (another run's --cache) to train on as well, so that "
                        "new --data extends an earlier verifier's crops without mining them again")
    p.add_argument("--threads", type=int, default=1, help="torch and onnxruntime threads")
    p.add_argument("--workers", type=int, default=1,
                   help="mining: processes running the detector (one onnxruntime thread each); "
                        "the crops are the same for any count")
    p.add_argument("--refit", action="store_true", help="only refit the combination of the verifier at --out")
    for f in ("passes", "epochs", "batch", "width", "seed", "patch_px", "channels", "members"):
        p.add_argument(f"--{f}", type=int, default=getattr(VerifierConfig, f))
    p.add_argument("--lr", type=float, default=VerifierConfig.lr)
    p.add_argument("--appendage-p", type=float, default=VerifierConfig.appendage_p,
                   help="mining: probability of growing bars (wings, legs, arms) on a frame's drones")
    p.add_argument("--aniso-max", type=float, default=VerifierConfig.aniso_max,
                   help="mining: largest anisotropic stretch of a frame")
    p.add_argument("--fatten-p", type=float, default=VerifierConfig.fatten_p,
                   help="mining: share of frames with a window matcher's foreground fattening")
    p.add_argument("--box-weight", type=float, default=VerifierConfig.box_weight,
                   help="weight of the box L1 loss against the class loss")
    p.add_argument("--flip-average", action=argparse.BooleanOptionalAction, default=None,
                   help="mark the verifier at --out to average each crop with its mirror at run time "
                        "(before the combination is fitted; default: as the file has it, off when new)")
    p.add_argument("--scale-average", type=float, nargs="+", default=None, metavar="K",
                   help="mark the verifier at --out to run each candidate at these box scales and "
                        "average them (before the combination is fitted; default: as the file has it, "
                        "[1] when new)")
    p.add_argument("--ignore-invisible", action=argparse.BooleanOptionalAction,
                   default=VerifierConfig.ignore_invisible,
                   help="mine drones that left no trace in the depth map as ignore boxes")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    parser = _parser()
    args = parser.parse_args(argv)
    if args.members < 1:
        parser.error(f"--members must be at least 1, got {args.members}")
    if args.workers < 1:
        parser.error(f"--workers must be at least 1, got {args.workers}")
    if not 2 <= args.channels <= PATCH_CHANNELS:
        parser.error(f"--channels must be 2..{PATCH_CHANNELS} (crop_features' channels), got {args.channels}")
    if train_extra_missing("train-verifier"):
        return 2
    import torch

    torch.set_num_threads(args.threads)
    from companion.detector_onnx import FLOAT_MODEL, OnnxDetector

    cfg = VerifierConfig(passes=args.passes, epochs=args.epochs, batch=args.batch, width=args.width,
                         seed=args.seed, lr=args.lr, patch_px=args.patch_px, channels=args.channels,
                         box_weight=args.box_weight, members=args.members,
                         ignore_invisible=args.ignore_invisible, appendage_p=args.appendage_p,
                         aniso_max=args.aniso_max, fatten_p=args.fatten_p)
    det = OnnxDetector(args.detector or FLOAT_MODEL, intra_op_threads=args.threads, verifier=None)
    if not args.refit:
        data = _with_added(_crops(args, det, cfg), args.add_crops, cfg)
        net = train_members(data, cfg)
        meta = {"train_config": asdict(cfg), "trained_on": [str(d) for d in args.data],
                "added_crops": [str(p) for p in args.add_crops],
                "detector": det.model_path.name,
                "detector_sha256": model_sha256(det.model_path),
                "crops": int(len(data["iou"])),
                "positives": int((data["iou"] >= cfg.positive_iou).sum()),
                "combine": {"w_det": 1.0, "w_ver": 1.0, "b": 0.0}}
        export(net, args.out, meta, cfg.patch_px, cfg.channels)
    if args.flip_average is not None:
        set_metadata(args.out, {"flip_average": args.flip_average})
    if args.scale_average is not None:
        set_metadata(args.out, {"scale_average": args.scale_average})
    comb = fit_combine(det, args.out, args.val, cfg.candidate_floor)
    log.info("combination fitted on %s: %s", args.val, comb)
    set_metadata(args.out, {"combine": comb})
    print(json.dumps({"out": str(args.out), "combine": comb}))
    return 0


def _crops(args, det, cfg: VerifierConfig) -> dict[str, np.ndarray]:
    """Mined crops, from `--cache` when it exists (else mined, and cached there if asked)."""
    if args.cache is not None and args.cache.is_file():
        data = dict(np.load(args.cache))
        log.info("reusing %s (%d crops)", args.cache, len(data["iou"]))
        if data["patch"].shape[1] < cfg.channels:
            raise ValueError(f"{args.cache}: its crops have {data['patch'].shape[1]} channels, "
                             f"--channels {cfg.channels} needs more; mine again (another --cache)")
        return data
    data = mine(args.data, det, cfg, args.limit, args.workers)
    if args.cache is not None:
        args.cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.cache, **data)
    return data


def _with_added(data: dict[str, np.ndarray], paths: list[Path], cfg: VerifierConfig) -> dict[str, np.ndarray]:
    """`data` with the crops of each npz in `paths` appended (same keys, crop size and enough
    channels, else a ValueError naming the file)."""
    parts = [data]
    for path in paths:
        if not path.is_file():
            raise ValueError(f"{path}: no such crops file (--add-crops)")
        more = dict(np.load(path))
        if set(more) != set(data):
            raise ValueError(f"{path}: keys {sorted(more)}, expected {sorted(data)}")
        if more["patch"].shape[2:] != data["patch"].shape[2:] or more["patch"].shape[1] < cfg.channels:
            raise ValueError(f"{path}: crops of shape {more['patch'].shape[1:]}, these are "
                             f"{data['patch'].shape[1:]} (--channels {cfg.channels})")
        log.info("adding %s (%d crops)", path, len(more["iou"]))
        parts.append(more)
    if len(parts) == 1:
        return data
    c = min(p["patch"].shape[1] for p in parts)
    out = {k: np.concatenate([p[k] for p in parts]) for k in data if k != "patch"}
    out["patch"] = np.concatenate([p["patch"][:, :c] for p in parts])
    return out


if __name__ == "__main__":
    sys.exit(main())
