"""FRAMESET v1 on disk (../shared/FRAMESET.md): labelled depth frames and predictions files.

Keep to the format exactly: other tools read these files. Depth is a 16-bit PNG in
camera.json's `depth_unit_m`, 0 = no depth; labels are per-frame JSON; segmentation is an
optional 8/16-bit PNG with 0 = not a drone and k = drone k (1-based into "drones").
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from companion.types import CameraModel

log = logging.getLogger(__name__)

RANGE_BINS_M = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 20.0))


@dataclass(frozen=True)
class DroneLabel:
    bbox: tuple[int, int, int, int]
    center_m: tuple[float, float, float]
    model: str = "quad"


@dataclass(frozen=True)
class LabelledFrame:
    name: str
    depth_m: np.ndarray  # float32 HxW, 0 = no depth
    drones: tuple[DroneLabel, ...]
    seg: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def depth_to_png_u16(depth_m: np.ndarray, depth_unit_m: float) -> np.ndarray:
    """Metres -> uint16 units; invalid (0, NaN, inf, negative) -> 0; beyond range -> 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        u = np.where(ok, np.rint(d / depth_unit_m), 0.0)
    u[u > 65535] = 0
    return u.astype(np.uint16)


def write_camera(out_dir: str | Path, camera: CameraModel, depth_unit_m: float = 0.001) -> None:
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "camera.json").write_text(json.dumps(camera.to_json_dict(depth_unit_m), indent=1))


def write_frame(out_dir: str | Path, name: str, depth_m: np.ndarray, drones: list[DroneLabel],
                seg: np.ndarray | None = None, depth_unit_m: float = 0.001,
                extra: dict | None = None) -> None:
    frames = Path(out_dir) / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(frames / f"{name}.depth.png"), depth_to_png_u16(depth_m, depth_unit_m)):
        raise OSError(f"could not write {frames / f'{name}.depth.png'}")
    labels = {"drones": [{"bbox": [int(v) for v in d.bbox],
                          "center_m": [float(v) for v in d.center_m],
                          "model": d.model} for d in drones]}
    if extra:
        labels.update(extra)
    (frames / f"{name}.json").write_text(json.dumps(labels))
    if seg is not None:
        seg_u = seg.astype(np.uint8 if seg.max(initial=0) < 256 else np.uint16)
        cv2.imwrite(str(frames / f"{name}.seg.png"), seg_u)


def read_camera(dir_: str | Path) -> tuple[CameraModel, float]:
    path = Path(dir_) / "camera.json"
    if not path.is_file():
        raise FileNotFoundError(f"not a frame-set: {path} is missing")
    d = json.loads(path.read_text())
    return CameraModel.from_json_dict(d), float(d.get("depth_unit_m", 0.001))


def frame_names(dir_: str | Path) -> list[str]:
    return sorted(p.name[: -len(".depth.png")] for p in (Path(dir_) / "frames").glob("*.depth.png"))


def _parse_drones(labels: dict, where: str) -> tuple[DroneLabel, ...]:
    out = []
    for d in labels.get("drones", []):
        try:
            out.append(DroneLabel(tuple(int(v) for v in d["bbox"]),
                                  tuple(float(v) for v in d.get("center_m", (0, 0, 0))),
                                  str(d.get("model", "quad"))))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: bad drone label {d!r}: {e}") from e
    return tuple(out)


def read_frame(dir_: str | Path, name: str, depth_unit_m: float) -> LabelledFrame:
    frames = Path(dir_) / "frames"
    raw = cv2.imread(str(frames / f"{name}.depth.png"), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{frames / f'{name}.depth.png'}: not a single-channel depth PNG")
    depth_m = raw.astype(np.float32) * np.float32(depth_unit_m)
    label_path = frames / f"{name}.json"
    labels = json.loads(label_path.read_text()) if label_path.is_file() else {"drones": []}
    seg_path = frames / f"{name}.seg.png"
    seg = cv2.imread(str(seg_path), cv2.IMREAD_UNCHANGED) if seg_path.is_file() else None
    extra = {k: v for k, v in labels.items() if k != "drones"}
    return LabelledFrame(name, depth_m, _parse_drones(labels, str(label_path)), seg, extra)


def iter_frames(dir_: str | Path) -> Iterator[LabelledFrame]:
    """Yield every readable frame; unreadable ones are skipped with a logged reason."""
    _, unit = read_camera(dir_)
    for name in frame_names(dir_):
        try:
            yield read_frame(dir_, name, unit)
        except (ValueError, OSError, json.JSONDecodeError) as e:
            log.warning("skipping frame %s: %s", name, e)


def write_predictions(path: str | Path, frames: dict[str, list[dict]]) -> None:
    """`frames` maps frame name -> list of {"bbox": [...], "confidence": c, ["center_m": ...]}."""
    clean = {name: [{k: ([float(x) for x in v] if k == "center_m" else
                         [int(x) for x in v] if k == "bbox" else float(v))
                     for k, v in box.items() if k in ("bbox", "confidence", "center_m")}
                    for box in boxes] for name, boxes in frames.items()}
    Path(path).write_text(json.dumps({"frames": clean}))


def read_predictions(path: str | Path) -> dict[str, list[dict]]:
    d = json.loads(Path(path).read_text())
    if "frames" not in d or not isinstance(d["frames"], dict):
        raise ValueError(f"{path}: not a predictions file (no 'frames' object)")
    return d["frames"]


def range_bin(z_m: float) -> int | None:
    for i, (lo, hi) in enumerate(RANGE_BINS_M):
        if lo <= z_m < hi:
            return i
    return None


def range_bin_label(k: int) -> str:
    """"0-5" for bin 0 of `RANGE_BINS_M`, and so on: the key reports give a bin."""
    lo, hi = RANGE_BINS_M[k]
    return f"{lo:g}-{hi:g}"
