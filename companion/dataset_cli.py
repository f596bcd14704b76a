"""`companion dataset make|import|export`: labelled depth frame-sets (../shared/FRAMESET.md).

- ``make OUT --frames N --seed S [--models ...] [--camera ...] [--depth model|sgbm|bm] [--distractors ...]``:
  randomised frames from the simulator (sitl.dataset); ``--depth sgbm`` matches a rendered
  stereo pair with OpenCV SGBM instead of the parametric noise model, ``--depth bm`` with
  OpenCV's block matcher (in no training set: a held-out matcher).
- ``import SRC OUT --camera ...``: a folder of depth and segmentation images from another
  simulator (AirSim-style): ``SRC/depth/<stem>.{png,pfm,npy}`` and ``SRC/seg/<stem>.png``.
  Drone pixels are those whose segmentation value (grey level or id) is in ``--drone-ids``, or
  whose RGB colour is one of ``--drone-colors``; every 8-connected blob of at least
  ``--min-px`` pixels is one drone. Its box is the blob's extent, its centre the pixel
  centroid back-projected at the blob's median depth.
- ``export DIR OUT --yolo``: the usual YOLO layout (``images/NAME.png`` as the paper's 8-bit
  3-channel depth, ``labels/NAME.txt`` with ``0 cx cy w h`` normalised, ``classes.txt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

from companion.frameset import DroneLabel, iter_frames, read_camera, write_camera, write_frame
from companion.types import CAMERA_PRESETS, CameraModel, camera_preset
from sitl.stereo_sgbm import DEPTH_SOURCES

log = logging.getLogger(__name__)

DEPTH_SUFFIXES = (".png", ".pfm", ".npy")


def _camera(spec: str) -> CameraModel:
    """A preset name or a camera.json path."""
    if spec in CAMERA_PRESETS:
        return camera_preset(spec)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--camera {spec!r} is neither a preset ({', '.join(CAMERA_PRESETS)}) nor a file")
    return CameraModel.load(path)


def read_pfm(path: Path) -> np.ndarray:
    """A single-channel PFM image (AirSim's float depth) as float32, top row first."""
    with path.open("rb") as f:
        kind = f.readline().strip()
        if kind != b"Pf":
            raise ValueError(f"{path}: not a single-channel PFM (header {kind!r})")
        w, h = (int(v) for v in f.readline().split())
        scale = float(f.readline().strip())
        data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4", count=w * h)
    if data.size != w * h:
        raise ValueError(f"{path}: truncated PFM")
    return np.flipud(data.reshape(h, w)).astype(np.float32)


def read_depth_m(path: Path, png_unit_m: float) -> np.ndarray:
    """Depth in metres from a 16-bit PNG (in `png_unit_m`), a PFM or a .npy (metres)."""
    if path.suffix == ".pfm":
        return read_pfm(path)
    if path.suffix == ".npy":
        d = np.load(path)
        if d.ndim != 2:
            raise ValueError(f"{path}: depth array must be 2-D, got {d.shape}")
        return d.astype(np.float32)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{path}: not a single-channel depth PNG")
    return raw.astype(np.float32) * np.float32(png_unit_m)


def drone_mask(seg: np.ndarray, ids: list[int], colors: list[tuple[int, int, int]]) -> np.ndarray:
    """Pixels of drones in a segmentation image (ids for grey/id images, RGB for colour)."""
    if seg.ndim == 2:
        return np.isin(seg, ids) if ids else seg > 0
    rgb = seg[..., :3][..., ::-1]  # OpenCV reads BGR
    mask = np.zeros(seg.shape[:2], bool)
    for c in colors:
        mask |= np.all(rgb == np.asarray(c, dtype=rgb.dtype), axis=-1)
    return mask


def labels_from_mask(mask: np.ndarray, depth_m: np.ndarray, camera: CameraModel, min_px: int,
                     model: str) -> tuple[list[DroneLabel], np.ndarray]:
    """One drone per 8-connected blob of >= `min_px` pixels; returns labels and an id image."""
    n, lab, stats, cent = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    labels: list[DroneLabel] = []
    seg = np.zeros(mask.shape, np.uint16)
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < min_px:
            continue
        z = depth_m[lab == k]
        with np.errstate(invalid="ignore"):
            z = z[np.isfinite(z) & (z > 0)]
        if z.size == 0:
            log.warning("drone blob at (%d, %d) has no valid depth; skipped", x, y)
            continue
        zm = float(np.median(z))
        u, v = cent[k]
        centre = ((u - camera.cx) / camera.fx * zm, (v - camera.cy) / camera.fy * zm, zm)
        labels.append(DroneLabel((x, y, x + w, y + h), centre, model))
        seg[lab == k] = len(labels)
    return labels, seg


def import_folder(src: Path, out: Path, camera: CameraModel, depth_unit_m: float, ids: list[int],
                  colors: list[tuple[int, int, int]], min_px: int, model: str) -> int:
    """Convert `src` into a frame-set at `out`; returns the number of frames written."""
    ddir, sdir = src / "depth", src / "seg"
    if not ddir.is_dir() or not sdir.is_dir():
        raise ValueError(f"{src} must hold depth/ and seg/ folders")
    depth_files = sorted(p for p in ddir.iterdir() if p.suffix in DEPTH_SUFFIXES)
    write_camera(out, camera)
    n = 0
    for p in depth_files:
        seg_path = sdir / f"{p.stem}.png"
        try:
            depth = read_depth_m(p, depth_unit_m)
            seg = cv2.imread(str(seg_path), cv2.IMREAD_UNCHANGED)
            if seg is None:
                raise ValueError(f"{seg_path}: missing or unreadable")
            if depth.shape != (camera.height, camera.width) or seg.shape[:2] != depth.shape:
                raise ValueError(f"size {depth.shape}/{seg.shape[:2]} does not match the camera "
                                 f"({camera.height}, {camera.width})")
        except (ValueError, OSError) as e:
            log.warning("skipping %s: %s", p.name, e)
            continue
        labels, ids_img = labels_from_mask(drone_mask(seg, ids, colors), depth, camera, min_px, model)
        write_frame(out, f"{n:06d}", depth, labels, seg=ids_img, extra={"source": p.name})
        n += 1
    return n


def export_yolo(dir_: Path, out: Path) -> int:
    """Write the YOLO layout of a frame-set; returns the number of frames."""
    from models.encoding import U8_RANGE_M

    camera, _ = read_camera(dir_)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / "classes.txt").write_text("drone\n")
    n = 0
    for f in iter_frames(dir_):
        d = f.depth_m
        u8 = np.zeros(d.shape, np.uint8)
        ok = np.isfinite(d) & (d > 0)
        u8[ok] = np.clip(np.rint(d[ok] * (255.0 / U8_RANGE_M)), 1, 255).astype(np.uint8)
        cv2.imwrite(str(out / "images" / f"{f.name}.png"), cv2.merge([u8, u8, u8]))
        rows = []
        for lab in f.drones:
            x0, y0, x1, y1 = lab.bbox
            rows.append(f"0 {(x0 + x1) / 2 / camera.width:.6f} {(y0 + y1) / 2 / camera.height:.6f} "
                        f"{(x1 - x0) / camera.width:.6f} {(y1 - y0) / camera.height:.6f}")
        (out / "labels" / f"{f.name}.txt").write_text("".join(r + "\n" for r in rows))
        n += 1
    return n


def _color(s: str) -> tuple[int, int, int]:
    parts = [int(v) for v in s.split(",")]
    if len(parts) != 3 or not all(0 <= v <= 255 for v in parts):
        raise argparse.ArgumentTypeError(f"colour must be R,G,B in 0-255, got {s!r}")
    return parts[0], parts[1], parts[2]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion dataset", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="randomised frames from the simulator")
    m.add_argument("out", type=Path)
    m.add_argument("--frames", type=int, required=True)
    m.add_argument("--seed", type=int, required=True)
    m.add_argument("--models", nargs="+", default=None, help="drone models (default: the training model; "
                   "quad-varied: the training quad with varied proportions, labelled quad; "
                   "wide-airframes: procedural tricopters, Y6, X8, H-frames, helicopters and "
                   "flying wings, none of them a held-out airframe, labelled by family (256 variants); "
                   "wide-airframes-more: 768 other variants of the same families; "
                   "wide-airframes-val: 256 further variants, in no training set)")
    m.add_argument("--camera", default="zed-vga", choices=CAMERA_PRESETS)
    m.add_argument("--depth", default="model", choices=DEPTH_SOURCES,
                   help="depth source: parametric stereo noise (model), or OpenCV SGBM or block "
                        "matching (bm: in no training set) on a rendered pair")
    m.add_argument("--distractors", nargs="+", default=None, metavar="KIND",
                   help="distractor kinds drawn, repeat one to weight it (default: the training kinds; "
                        "lamp sign bag disc are never in training frames; panel is a hard negative)")
    m.add_argument("--workers", type=int, default=1, help="processes rendering frames (same files)")
    m.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("import", help="depth + segmentation images from another simulator")
    i.add_argument("src", type=Path)
    i.add_argument("out", type=Path)
    i.add_argument("--camera", required=True, help="preset name or camera.json of the source")
    i.add_argument("--depth-unit", type=float, default=0.001, help="metres per PNG depth unit")
    i.add_argument("--drone-ids", type=int, nargs="*", default=[], help="segmentation ids of drones")
    i.add_argument("--drone-colors", type=_color, nargs="*", default=[], help="R,G,B of drone pixels")
    i.add_argument("--min-px", type=int, default=4)
    i.add_argument("--model", default="unknown", help="model name written into the labels")
    e = sub.add_parser("export", help="export a frame-set")
    e.add_argument("dir", type=Path)
    e.add_argument("out", type=Path)
    e.add_argument("--yolo", action="store_true", required=True, help="YOLO txt layout (the only one)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        if args.cmd == "make":
            from sitl.dataset import make_frameset

            make_frameset(args.out, frames=args.frames, seed=args.seed, models=args.models,
                          camera=args.camera, progress=not args.no_progress, depth_source=args.depth,
                          workers=args.workers, distractors=args.distractors)
            summary = {"out": str(args.out), "frames": args.frames}
        elif args.cmd == "import":
            n = import_folder(args.src, args.out, _camera(args.camera), args.depth_unit,
                              args.drone_ids, args.drone_colors, args.min_px, args.model)
            summary = {"out": str(args.out), "frames": n}
        else:
            summary = {"out": str(args.out), "frames": export_yolo(args.dir, args.out)}
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"dataset {args.cmd}: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
