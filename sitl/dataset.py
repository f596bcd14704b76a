"""Randomised labelled depth frames for training and scoring detectors (FRAMESET v1 on disk).

Every frame is drawn independently from `numpy.random.default_rng([seed, index])`, so a
frame-set is deterministic per seed, can be resumed after an interruption (existing frames
are kept) and two seeds never share a frame. Per frame:

- a scene: ``outdoor`` (ground, buildings, trees, poles), ``indoor`` (a room or hall with
  walls, ceiling, pillars and furniture) or ``open`` (ground and sky only);
- a host pose: height, roll/pitch up to ~30 deg, any heading;
- 0-3 drones from `models` (`quad-varied`: each one of `sitl.drones.QUAD_VARIANTS` proportions
  of the training quad, labelled `quad`; `wide-airframes`: each one of the
  `sitl.airframe_families` procedural airframes, labelled with its family), ranges drawn
  over 0.7-25 m with extra weight on 10-20 m, centres anywhere in the image and a little
  beyond (so some are cut by the frame edge), any attitude (mostly near level, sometimes
  steep), sometimes behind a deliberate occluder;
- 0-4 distractors (`sitl.drones.DISTRACTOR_KINDS` unless other kinds are asked for, e.g. the
  `HELDOUT_DISTRACTOR_KINDS` that training frames never hold) in view;
- stereo noise from `StereoNoiseModel.randomised` (a different matcher every frame), or with
  ``depth_source="sgbm"`` depth matched by OpenCV SGBM on a rendered textured stereo pair
  (`sitl.stereo_sgbm.SgbmStereo.randomised`, a different matcher setting every frame; such
  frames carry ``"depth": "sgbm"`` in their extra keys), or with ``depth_source="bm"`` by
  OpenCV's block matcher on the same kind of pair (`BmStereo.randomised`; ``"depth": "bm"``),
  which no training set uses: a held-out matcher for evaluation.

Labels: a drone with at least `MIN_VISIBLE_PX` visible pixels, at most `MAX_OCCLUDED`
hidden and Z <= the camera's max depth is a labelled drone; any other drone with a visible
box goes to the frame's ``"ignore"`` list (neither a miss nor a false alarm when scored).
Frames also record ``"distractors"`` (kinds in view), ``"scene"`` and ``"models"`` keys,
which other tools ignore.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.frames import R_from_euler, R_ned_cam
from companion.frameset import DroneLabel, write_camera, write_frame
from companion.types import CameraModel, Pose, camera_preset
from sitl.airframe_families import WIDE_RANGES
from sitl.drones import (
    ALL_DISTRACTOR_KINDS,
    DISTRACTOR_KINDS,
    QUAD_VARIANTS,
    QUAD_VARIED,
    TRAIN_MODELS,
    DroneInstance,
    base_model,
    distractor_primitives,
)
from sitl.render import DepthRenderer
from sitl.scene import Box, Cylinder, Ground, Primitive, Sphere
from sitl.stereo import StereoNoiseModel
from sitl.stereo_sgbm import STEREO_MATCHERS, check_depth_source, randomised_matcher

log = logging.getLogger(__name__)

MIN_VISIBLE_PX = 8
# dataset-only model names: each drone draws one of the fixed variants `prefix~k`, lo <= k < hi
DRAWN_MODELS: dict[str, tuple[str, int, int]] = {
    QUAD_VARIED: ("quad", 0, QUAD_VARIANTS),
    **{name: ("wide", lo, hi) for name, (lo, hi) in WIDE_RANGES.items()},
}
MAX_OCCLUDED = 0.75
SCENE_KINDS = ("outdoor", "indoor", "open")


@dataclass(frozen=True)
class SampledFrame:
    """What one draw produced: noisy depth, labels, ignore boxes, seg and the extra keys."""

    depth_m: np.ndarray
    drones: list[DroneLabel]
    ignore: list[tuple[int, int, int, int]]
    seg: np.ndarray
    extra: dict


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def outdoor_scene(rng: np.random.Generator) -> tuple[Primitive, ...]:
    """Ground, buildings, trees and poles scattered around the origin out to ~90 m."""
    prims: list[Primitive] = [Ground(0.0)]
    for _ in range(int(rng.integers(2, 14))):
        r, a = _u(rng, 8, 90), _u(rng, -np.pi, np.pi)
        w, d, h = _u(rng, 3, 20), _u(rng, 3, 20), _u(rng, 3, 30)
        prims.append(Box((r * np.cos(a), r * np.sin(a), -h / 2), (w, d, h), _u(rng, 0, np.pi),
                         textured=bool(rng.random() < 0.7)))
    for _ in range(int(rng.integers(0, 16))):
        r, a = _u(rng, 4, 60), _u(rng, -np.pi, np.pi)
        n, e, h = r * np.cos(a), r * np.sin(a), _u(rng, 2, 10)
        prims.append(Cylinder((n, e, 0.0), (0.0, 0.0, -1.0), _u(rng, 0.1, 0.4), h))
        prims.append(Sphere((n, e, -h), _u(rng, 0.8, 3.0)))
    for _ in range(int(rng.integers(0, 5))):
        r, a = _u(rng, 5, 50), _u(rng, -np.pi, np.pi)
        prims.append(Cylinder((r * np.cos(a), r * np.sin(a), 0.0), (0.0, 0.0, -1.0),
                              _u(rng, 0.05, 0.25), _u(rng, 3, 12)))
    return tuple(prims)


def indoor_scene(rng: np.random.Generator) -> tuple[tuple[Primitive, ...], float]:
    """A room or hall centred on the origin, with furniture; returns (scene, ceiling height)."""
    L, W, H = _u(rng, 8, 60), _u(rng, 6, 40), _u(rng, 2.6, 15)
    t = 0.3
    tex = bool(rng.random() < 0.6)  # bare painted walls are textureless for a stereo matcher
    prims: list[Primitive] = [
        Ground(0.0),
        Box((0.0, 0.0, -H - t / 2), (L + 2 * t, W + 2 * t, t), textured=tex),
        Box((L / 2 + t / 2, 0.0, -H / 2), (t, W, H), textured=tex),
        Box((-L / 2 - t / 2, 0.0, -H / 2), (t, W, H), textured=tex),
        Box((0.0, W / 2 + t / 2, -H / 2), (L, t, H), textured=tex),
        Box((0.0, -W / 2 - t / 2, -H / 2), (L, t, H), textured=tex),
    ]
    for _ in range(int(rng.integers(0, 12))):
        w, d, h = _u(rng, 0.4, 3.0), _u(rng, 0.4, 2.0), _u(rng, 0.4, min(2.5, H - 0.2))
        n, e = _u(rng, -L / 2 + 1, L / 2 - 1), _u(rng, -W / 2 + 1, W / 2 - 1)
        prims.append(Box((n, e, -h / 2), (w, d, h), _u(rng, 0, np.pi), textured=bool(rng.random() < 0.5)))
    for _ in range(int(rng.integers(0, 6))):
        n, e = _u(rng, -L / 2 + 1, L / 2 - 1), _u(rng, -W / 2 + 1, W / 2 - 1)
        prims.append(Cylinder((n, e, 0.0), (0.0, 0.0, -1.0), _u(rng, 0.15, 0.5), H))
    return tuple(prims), H


def _host_pose(rng: np.random.Generator, kind: str, ceiling_m: float) -> Pose:
    if kind == "indoor":
        alt = _u(rng, 0.8, max(1.0, ceiling_m - 0.6))
    else:
        alt = float(np.exp(rng.uniform(np.log(1.0), np.log(40.0))))
    tilt = np.radians(30.0)
    R = R_from_euler(float(np.clip(rng.normal(0, 0.35 * tilt), -tilt, tilt)),
                     float(np.clip(rng.normal(0, 0.35 * tilt), -tilt, tilt)), _u(rng, -np.pi, np.pi))
    return Pose(0, np.array([0.0, 0.0, -alt]), R)


def _range_m(rng: np.random.Generator) -> float:
    """0.7-25 m: half uniform over the whole span, half over 10-20 m where detection is hard."""
    return _u(rng, 10.0, 20.0) if rng.random() < 0.5 else _u(rng, 0.7, 25.0)


def _point_in_view(rng: np.random.Generator, camera: CameraModel, pose: Pose, z_m: float,
                   margin_px: float) -> np.ndarray:
    """NED point at optical depth `z_m` behind a pixel drawn over the image (plus a margin)."""
    u = _u(rng, -margin_px, camera.width + margin_px)
    v = _u(rng, -margin_px, camera.height + margin_px)
    p_cam = np.array([(u - camera.cx) / camera.fx * z_m, (v - camera.cy) / camera.fy * z_m, z_m])
    o = pose.p_ned_m + pose.R_ned_body @ camera.t_body_cam_m
    return o + R_ned_cam(camera, pose) @ p_cam


def _drone_attitude(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.8:
        r, p = rng.normal(0.0, np.radians(15.0), 2)
    else:  # aggressive manoeuvres, tumbling, inverted
        r, p = rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi / 2, np.pi / 2)
    return R_from_euler(float(r), float(p), _u(rng, -np.pi, np.pi))


def _occluder(rng: np.random.Generator, host: np.ndarray, target: np.ndarray) -> Primitive:
    """A post, branch-like bar or box part-way along the line of sight to a drone."""
    a = _u(rng, 0.3, 0.9)
    c = host + a * (target - host) + rng.normal(0.0, 0.15, 3)
    if rng.random() < 0.5:
        return Cylinder((float(c[0]), float(c[1]), float(c[2] - 1.5)), (0.0, 0.0, 1.0),
                        _u(rng, 0.03, 0.3), 3.0)
    s = _u(rng, 0.1, 1.0)
    return Box(tuple(float(x) for x in c), (s, s, s), _u(rng, 0, np.pi))


MIN_VALID_FRACTION = 0.01


def sample_frame(rng: np.random.Generator, renderer: DepthRenderer, models: tuple[str, ...],
                 depth_source: str = "model", distractors: tuple[str, ...] = DISTRACTOR_KINDS
                 ) -> SampledFrame:
    """Draw and render one labelled frame (see the module docstring).

    A draw whose noisy depth has under `MIN_VALID_FRACTION` usable pixels (camera in the sky,
    or facing a textureless wall that the matcher wholly drops) carries nothing to learn or
    score, and a detector rejects it as invalid input: it is drawn again from the same rng.
    """
    for _ in range(20):
        f = _draw(rng, renderer, models, depth_source, distractors)
        if np.count_nonzero(f.depth_m) >= MIN_VALID_FRACTION * f.depth_m.size:
            return f
    return f


def _draw(rng: np.random.Generator, renderer: DepthRenderer, models: tuple[str, ...],
          depth_source: str = "model", distractors: tuple[str, ...] = DISTRACTOR_KINDS) -> SampledFrame:
    cam = renderer.camera
    kind = str(rng.choice(SCENE_KINDS, p=(0.5, 0.3, 0.2)))
    ceiling = np.inf
    if kind == "outdoor":
        scene = outdoor_scene(rng)
    elif kind == "indoor":
        scene, ceiling = indoor_scene(rng)
    else:
        scene = (Ground(0.0),)
    pose = _host_pose(rng, kind, ceiling)
    o = pose.p_ned_m + pose.R_ned_body @ cam.t_body_cam_m

    n_drones = int(rng.choice(4, p=(0.25, 0.4, 0.2, 0.15)))
    drones, extra_prims = [], []
    for _ in range(n_drones):
        p = _point_in_view(rng, cam, pose, _range_m(rng), margin_px=20.0)
        if kind == "indoor":
            p[2] = min(p[2], -0.3)
        model = str(rng.choice(models))
        if model in DRAWN_MODELS:
            prefix, lo, hi = DRAWN_MODELS[model]
            model = f"{prefix}~{int(rng.integers(lo, hi))}"
        drones.append(DroneInstance(model, p, _drone_attitude(rng)))
        if rng.random() < 0.15:
            extra_prims.append(_occluder(rng, o, p))
    kinds = []
    for _ in range(int(rng.choice(5, p=(0.35, 0.25, 0.2, 0.1, 0.1)))):
        k = str(rng.choice(distractors))
        p = _point_in_view(rng, cam, pose, _u(rng, 1.0, 25.0), margin_px=0.0)
        p[2] = min(p[2], -0.2)
        extra_prims.extend(distractor_primitives(k, p, rng))
        kinds.append(k)

    matcher = randomised_matcher(depth_source, cam, rng)
    if matcher is not None:
        depth, rendered = matcher.depth(scene, pose, drones, tuple(extra_prims), rng=rng)
    else:
        rendered = renderer.render(scene, pose, drones, tuple(extra_prims))
        depth = StereoNoiseModel.randomised(rng).apply(rendered, cam, rng)
    labels, ignore = [], []
    seg = np.zeros(rendered.seg.shape, np.uint8)
    for k, t in enumerate(rendered.drones, start=1):
        if t.bbox is None:
            continue
        if t.visible_px >= MIN_VISIBLE_PX and t.occluded_fraction <= MAX_OCCLUDED \
                and 0 < t.center_cam_m[2] <= cam.max_depth_m:
            labels.append(DroneLabel(tuple(int(v) for v in t.bbox),
                                     tuple(float(v) for v in t.center_cam_m), base_model(t.model)))
            seg[rendered.seg == k] = len(labels)
        else:
            ignore.append(tuple(int(v) for v in t.bbox))
    extra = {"ignore": [list(b) for b in ignore], "distractors": kinds, "scene": kind,
             "models": [d.model for d in drones]}
    if depth_source in STEREO_MATCHERS:
        extra["depth"] = depth_source
    return SampledFrame(depth, labels, ignore, seg, extra)


def make_frameset(out_dir: str | Path, *, frames: int, seed: int, models: list[str] | None = None,
                  camera: str | CameraModel = "zed-vga", progress: bool = True,
                  depth_source: str = "model", workers: int = 1,
                  distractors: list[str] | None = None) -> Path:
    """Write `frames` frames to `out_dir` (FRAMESET v1); frames already there are kept.
    `depth_source`: "model" (parametric stereo noise) or "sgbm" (real matching). Frame i draws
    from its own generator (seed, i), so `workers` processes write the same files as one.
    `distractors`: the kinds drawn (default: the training kinds, `sitl.drones.DISTRACTOR_KINDS`;
    `HELDOUT_DISTRACTOR_KINDS` are never in training frames)."""
    from tqdm import tqdm

    if frames < 0:
        raise ValueError("frames must be >= 0")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_depth_source(depth_source)
    cam = camera_preset(camera) if isinstance(camera, str) else camera
    models_t = tuple(models) if models else TRAIN_MODELS
    kinds_t = tuple(distractors) if distractors else DISTRACTOR_KINDS
    unknown = [k for k in kinds_t if k not in ALL_DISTRACTOR_KINDS]
    if unknown:
        raise ValueError(f"unknown distractor kinds {unknown}; known: {', '.join(ALL_DISTRACTOR_KINDS)}")
    for m in models_t:
        if m not in DRAWN_MODELS:
            DroneInstance(m, np.zeros(3), np.eye(3))  # fail early, with the list of known models
    out = Path(out_dir)
    write_camera(out, cam)
    todo = [i for i in range(frames) if not (out / "frames" / f"{i:06d}.json").is_file()]
    bar = tqdm(total=frames, initial=frames - len(todo), disable=not progress, desc=f"dataset {out.name}",
               file=sys.stderr, mininterval=2.0)
    if workers == 1 or len(todo) < 2:
        job = _FrameJob(out, models_t, depth_source, seed, DepthRenderer(cam), kinds_t)
        for i in todo:
            job(i)
            bar.update(1)
    else:
        from concurrent.futures import ProcessPoolExecutor

        job = _FrameJob(out, models_t, depth_source, seed, distractors=kinds_t)
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(cam,)) as pool:
            for _ in pool.map(job, todo, chunksize=8):
                bar.update(1)
    bar.close()
    return out


_worker_renderer: DepthRenderer | None = None  # a pool worker's own renderer (_init_worker)


def _init_worker(cam: CameraModel) -> None:
    global _worker_renderer
    _worker_renderer = DepthRenderer(cam)


@dataclass
class _FrameJob:
    """Renders and writes frame i of a frame-set, with `renderer` or, in a pool worker, the
    worker's own one (a renderer is built once per process: it keeps caches)."""

    out: Path
    models: tuple[str, ...]
    depth_source: str
    seed: int
    renderer: DepthRenderer | None = None
    distractors: tuple[str, ...] = DISTRACTOR_KINDS

    def __call__(self, i: int) -> None:
        renderer = self.renderer or _worker_renderer
        f = sample_frame(np.random.default_rng([self.seed, i]), renderer, self.models, self.depth_source,
                         self.distractors)
        # The depth PNG is written before the labels, so a frame counts only once complete.
        write_frame(self.out, f"{i:06d}", f.depth_m, f.drones, seg=f.seg, extra=f.extra)
