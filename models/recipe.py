"""`companion make-model`: the shipped detector from nothing, in one command.

Stages, in order; each is skipped when its output is already complete, so a stopped run
resumes when rerun with the same arguments (the network stage also resumes from its
checkpoint, mid-training):

1. frame-sets of the training airframe (the paper's quad): `train` (noise model, seed 1),
   `val` (seed 2), `train-sgbm`, `train-sgbm-5` and `train-sgbm-6` (6000 frames of real
   semi-global matching on the renderer's stereo pair, seeds 3, 5, 6) and `val-sgbm` (seed 4);
   and, since session 12, `train-wide` and `train-wide-sgbm` (seeds 62, 63: procedural
   airframes of other families, `sitl.airframe_families`, none of them a held-out airframe,
   with drone-sized boards as hard negatives); since session 14, `train-wide-2` and
   `train-wide-2-sgbm` (seeds 74, 75: other variants of those families) and `train-quad-3`
   (seed 76: the training quad with the same distractors, so that it keeps its share of the
   verifier's crops); all under `--data-dir` (default data/recipe);
2. the network (`companion train`, from random weights, on the quad's sets), calibrated on `val`;
3. the verifier (`companion train-verifier`) mined on that network's candidates in every
   training set, marked to read each crop also mirrored, its combination fitted on `val` +
   `val-sgbm`;
4. since session 20, the network in int8 (`companion quantize`), its activation ranges
   calibrated on 60 frames each of `train` and `train-sgbm`: the CPU default at run time.

Writes `OUT_DIR/depthnet.onnx`, `OUT_DIR/depthnet-int8.onnx`, `OUT_DIR/verifier.onnx` and
`OUT_DIR/recipe.json` (every stage's command and wall time). The default `--out-dir models`
replaces the shipped files.

Needs the `train` extra (torch, onnx).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from models import train_extra_missing
from sitl.airframe_families import WIDE_AIRFRAMES, WIDE_AIRFRAMES_MORE, WIDE_RANGES

log = logging.getLogger("models.recipe")


@dataclass(frozen=True)
class FramesetSpec:
    name: str
    frames: int
    seed: int
    depth: str  # sitl.dataset depth source: "model" (noise model) or "sgbm"
    models: tuple[str, ...] = ()       # () = the training quad (`sitl.drones.TRAIN_MODELS`)
    distractors: tuple[str, ...] = ()  # () = the default kinds (`sitl.drones.DISTRACTOR_KINDS`)

    def make_flags(self) -> str:
        """The `companion dataset make` flags beyond frames, seed and depth."""
        flags = f" --models {' '.join(self.models)}" if self.models else ""
        return flags + (f" --distractors {' '.join(self.distractors)}" if self.distractors else "")


# the default kinds plus drone-sized boards three times over (hard negatives, session 10)
WIDE_DISTRACTORS = ("bird", "ball", "pole", "wire", "branch", "balloon", "kite", "panel", "panel", "panel")
FRAMESETS = (
    FramesetSpec("train", 5000, 1, "model"),
    FramesetSpec("val", 300, 2, "model"),
    FramesetSpec("train-sgbm", 3000, 3, "sgbm"),
    FramesetSpec("val-sgbm", 300, 4, "sgbm"),
    FramesetSpec("train-sgbm-5", 1500, 5, "sgbm"),
    FramesetSpec("train-sgbm-6", 1500, 6, "sgbm"),
    FramesetSpec("train-wide", 2000, 62, "model", (WIDE_AIRFRAMES,), WIDE_DISTRACTORS),
    FramesetSpec("train-wide-sgbm", 2000, 63, "sgbm", (WIDE_AIRFRAMES,), WIDE_DISTRACTORS),
    FramesetSpec("train-wide-2", 4000, 74, "model", (WIDE_AIRFRAMES_MORE,), WIDE_DISTRACTORS),
    FramesetSpec("train-wide-2-sgbm", 4000, 75, "sgbm", (WIDE_AIRFRAMES_MORE,), WIDE_DISTRACTORS),
    FramesetSpec("train-quad-3", 8000, 76, "model", (), WIDE_DISTRACTORS),
)
# the real-stereo training sets: half of the network's draws, and verifier mining data
SGBM_TRAIN = tuple(s.name for s in FRAMESETS if s.name.startswith("train-sgbm"))
# the other airframe families (sessions 12, 14): verifier mining data only
WIDE_TRAIN = tuple(s.name for s in FRAMESETS if set(WIDE_RANGES) & set(s.models))
# more frames of the training quad (session 14): verifier mining data only
QUAD_VERIFIER_TRAIN = ("train-quad-3",)


def _spec(name: str) -> FramesetSpec:
    return next(s for s in FRAMESETS if s.name == name)


def network_args(data: Path, out: Path, ckpt: Path, steps: int, threads: int) -> list[str]:
    """`companion train` arguments of the shipped network (see models/MODEL_CARD.md)."""
    train, val = _spec("train"), _spec("val")
    return ["--out", str(out), "--data", str(data / "train"), "--frames", str(train.frames),
            "--data-seed", str(train.seed), "--extra-data", *(str(data / n) for n in SGBM_TRAIN),
            "--extra-share", "0.5",
            "--val", str(data / "val"), "--val-frames", str(val.frames), "--val-seed", str(val.seed),
            "--arch", "depthnet", "--encoding", "inv1", "--steps", str(steps), "--batch", "16",
            "--lr", "3e-3", "--threads", str(threads), "--appendage-p", "0.5", "--zoom-max", "2.5",
            "--full-frame-p", "0.35", "--ignore-invisible",
            "--checkpoint", str(ckpt), "--checkpoint-every", "500"]


def verifier_args(data: Path, detector: Path, out: Path, cache: Path, threads: int, workers: int = 1
                  ) -> list[str]:
    """`companion train-verifier` arguments of the shipped verifier (each crop also read
    mirrored since session 9: `--flip-average`; mined on the other airframe families too
    since session 12, on more of them and more quad frames since session 14). `workers`
    mining processes change its time, not its crops."""
    return ["--detector", str(detector), "--out", str(out), "--cache", str(cache),
            "--data", str(data / "train"),
            *(str(data / n) for n in SGBM_TRAIN + WIDE_TRAIN + QUAD_VERIFIER_TRAIN),
            "--val", str(data / "val"), str(data / "val-sgbm"),
            "--passes", "3", "--flip-average", "--threads", str(threads), "--workers", str(workers)]


def quantize_args(data: Path, network: Path, out: Path) -> list[str]:
    """`companion quantize` arguments of the shipped int8 network (session 20)."""
    return ["--model", str(network), "--out", str(out),
            "--data", str(data / "train"), str(data / "train-sgbm"), "--frames", "60"]


def _frameset_done(dir_: Path, frames: int) -> bool:
    from companion.frameset import frame_names

    return (dir_ / "camera.json").is_file() and len(frame_names(dir_)) >= frames


def _onnx_metadata(path: Path) -> dict[str, str]:
    import onnxruntime as ort

    return dict(ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
                .get_modelmeta().custom_metadata_map)


def _network_done(path: Path) -> bool:
    """True when `path` is an exported network whose calibration was fitted (its last step)."""
    return path.is_file() and "calibration" in _onnx_metadata(path)


def _int8_done(path: Path, network: Path) -> bool:
    """True when `path` is the int8 form of the network file `network` as it is now."""
    from companion.detector_onnx import model_sha256

    if not path.is_file() or not network.is_file():
        return False
    return _onnx_metadata(path).get("quantized_from_sha256") == model_sha256(network)


def _verifier_done(path: Path) -> bool:
    """True when `path` is a verifier marked `flip_average` whose combination was fitted (its last
    step); an older run's verifier without the mark is trained again."""
    if not path.is_file():
        return False
    meta = _onnx_metadata(path)
    return "fitted_on" in json.loads(meta.get("combine", "{}")) and meta.get("flip_average") == "true"


def _train(done: Callable[[Path], bool], out: Path, trainer: Callable[[list[str]], int],
           argv: list[str]) -> str:
    """A training stage: "reused" when `out` is already complete, else run `trainer(argv)`
    (a command's `main`), which must write `out`; a failing command stops the recipe."""
    if done(out):
        return "reused"
    rc = trainer(argv)
    if rc != 0:
        raise SystemExit(rc)
    return "trained"


def _stage(record: dict, name: str, command: str, run) -> None:
    """Run one stage, timing it into `record` (a stage already done records 0 s and "reused")."""
    t0 = time.monotonic()
    status = run()
    record["stages"].append({"stage": name, "command": command, "status": status,
                             "wall_s": round(time.monotonic() - t0, 1)})
    log.info("stage %s: %s in %.0f s", name, status, time.monotonic() - t0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion make-model", description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", type=Path, default=Path("models"), help="where the ONNX pair goes")
    p.add_argument("--data-dir", type=Path, default=Path("data/recipe"),
                   help="where the frame-sets go (its own: older sets elsewhere are never reused)")
    p.add_argument("--work-dir", type=Path, default=Path("runs/make-model"),
                   help="checkpoint and mined crops (what a rerun resumes from)")
    p.add_argument("--steps", type=int, default=30000, help="network training steps")
    # 2 threads: 12.4 against 9.7 training steps/s with 1 on this 2-core machine
    p.add_argument("--threads", type=int, default=2, help="torch / onnxruntime threads")
    p.add_argument("--workers", type=int, default=2,
                   help="processes rendering the frame-sets and mining the verifier's crops")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if train_extra_missing("make-model"):
        return 2
    from models import quantize, train, train_verifier
    from sitl.dataset import make_frameset

    args.out_dir.mkdir(parents=True, exist_ok=True)
    args.work_dir.mkdir(parents=True, exist_ok=True)
    record: dict = {"stages": []}
    t0 = time.monotonic()
    for spec in FRAMESETS:
        dir_ = args.data_dir / spec.name
        cmd = f"companion dataset make {dir_} --frames {spec.frames} --seed {spec.seed} --depth {spec.depth}"
        cmd += f"{spec.make_flags()} --workers {args.workers}"

        def make(dir_=dir_, spec=spec) -> str:
            if _frameset_done(dir_, spec.frames):
                return "reused"
            make_frameset(dir_, frames=spec.frames, seed=spec.seed, depth_source=spec.depth,
                          workers=args.workers, models=list(spec.models) or None,
                          distractors=list(spec.distractors) or None)
            return "made"
        _stage(record, f"data {spec.name}", cmd, make)

    net_out = args.work_dir / "depthnet.onnx"
    net_argv = network_args(args.data_dir, net_out, args.work_dir / "depthnet.ckpt", args.steps, args.threads)

    _stage(record, "network", "companion train " + " ".join(net_argv),
           lambda: _train(_network_done, net_out, train.main, net_argv))

    ver_out = args.work_dir / "verifier.onnx"
    ver_argv = verifier_args(args.data_dir, net_out, ver_out, args.work_dir / "mined.npz", args.threads,
                             args.workers)

    _stage(record, "verifier", "companion train-verifier " + " ".join(ver_argv),
           lambda: _train(_verifier_done, ver_out, train_verifier.main, ver_argv))

    int8_out = args.work_dir / "depthnet-int8.onnx"
    q_argv = quantize_args(args.data_dir, net_out, int8_out)
    _stage(record, "int8", "companion quantize " + " ".join(q_argv),
           lambda: _train(lambda p: _int8_done(p, net_out), int8_out, quantize.main, q_argv))

    # the files go out together: a verifier and an int8 network belong to the network they came from
    shipped = ((net_out, "depthnet.onnx"), (int8_out, "depthnet-int8.onnx"), (ver_out, "verifier.onnx"))
    for src, name in shipped:
        (args.out_dir / name).write_bytes(src.read_bytes())
    record["total_wall_s"] = round(time.monotonic() - t0, 1)
    (args.out_dir / "recipe.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
