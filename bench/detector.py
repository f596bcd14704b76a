"""Latency of the shipped ONNX detector against a Tiny YOLOv2 of the paper's shape.

Both run in this one process, with the same onnxruntime thread count and session options
(idle threads sleep rather than spin, as in `companion.detector_onnx`), on the same depth
frames, interleaved frame by frame so that load from other processes hits both alike. Until
session 13 Tiny YOLOv2 kept onnxruntime's default, spinning idle threads, which then took
CPU from the frame timed after it (`--yolo-spinning` reproduces that).

- shipped: `OnnxDetector.detect` end to end (encoding, inference, decoding, box refinement,
  the second-stage verifier, NMS) on the 672 x 376 frame; `also_ms.without_verifier` is the
  same detector without the verifier, `also_ms["verifier:PATH"]` the same with another
  verifier (`--also-verifier PATH ...`, e.g. a candidate's); with an int8 network (the CPU
  default), `also_ms.float_network` is the same detector with the float network it was made
  from, and `float_over_int8_median` their ratio; `--verifier` sets the verifier of `--model`
  and `--also` ("auto": a verifier only with the network it was trained on; a path: e.g. the
  shipped verifier with a candidate network), reported in `verifier` and `also_verifier`;
- paper: Tiny YOLOv2 (VOC layout: 16-512 channel 3x3 convolutions with 2x2 max-pools, a
  stride-1 max-pool, two 1024-channel 3x3 convolutions, a 1x1 to 5 anchors x 6 outputs for
  one class) at 672 x 672 with random weights (batch norm folded), fed the paper's 8-bit
  3-channel depth letterboxed into 672 x 672. Its box decoding is not timed (it would only
  add to its time).

Prints one JSON object as the last line. Needs the `onnx` package (train extra) to build the
Tiny YOLOv2 graph. Usage: python bench/detector.py [--frames DIR] [--n 60] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from companion.detector_onnx import FLOAT_MODEL, OnnxDetector, session_options
from companion.types import DepthFrame, camera_preset
from models import encoding as enc

TINY_YOLO_V2 = (16, 32, 64, 128, 256, 512)


def tiny_yolo_v2_onnx(size: int, rng: np.random.Generator) -> bytes:
    """Serialized Tiny YOLOv2 (VOC layout, one class) with random He-initialised weights."""
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []

    def conv(x: str, name: str, c_in: int, c_out: int, k: int, leaky: bool) -> str:
        w = (rng.standard_normal((c_out, c_in, k, k)) * np.sqrt(2.0 / (c_in * k * k))).astype(np.float32)
        b = np.zeros(c_out, np.float32)
        inits.extend([numpy_helper.from_array(w, f"{name}_w"), numpy_helper.from_array(b, f"{name}_b")])
        nodes.append(helper.make_node("Conv", [x, f"{name}_w", f"{name}_b"], [f"{name}_y"],
                                      kernel_shape=[k, k], pads=[k // 2] * 4))
        out = f"{name}_y"
        if leaky:
            nodes.append(helper.make_node("LeakyRelu", [out], [f"{name}_a"], alpha=0.1))
            out = f"{name}_a"
        return out

    x, c = "input", 3
    for i, c_out in enumerate(TINY_YOLO_V2):
        y = conv(x, f"c{i}", c, c_out, 3, True)
        c, x = c_out, f"p{i}"
        # Darknet's sixth max-pool has stride 1 (padded right/bottom): the grid stays 21 x 21.
        nodes.append(helper.make_node("MaxPool", [y], [x], kernel_shape=[2, 2],
                                      strides=[2, 2] if i < 5 else [1, 1],
                                      pads=[0, 0, 0, 0] if i < 5 else [0, 0, 1, 1]))
    x = conv(x, "c6", 512, 1024, 3, True)
    x = conv(x, "c7", 1024, 1024, 3, True)
    x = conv(x, "c8", 1024, 30, 1, False)
    inp = helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, size, size])
    out = helper.make_tensor_value_info(x, TensorProto.FLOAT, None)
    graph = helper.make_graph(nodes, "tiny_yolo_v2", [inp], [out], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def letterbox_u8x3(depth_m: np.ndarray, size: int) -> np.ndarray:
    """The paper's input: 8-bit depth in 3 channels, letterboxed (centred) into size x size."""
    h, w = depth_m.shape
    s = size / max(h, w)
    import cv2

    x = enc.encode(depth_m, "u8x3", 1, 1)
    small = cv2.resize(x.transpose(1, 2, 0), (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    out = np.full((size, size, 3), 0.5, np.float32)
    y0, x0 = (size - small.shape[0]) // 2, (size - small.shape[1]) // 2
    out[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
    return out.transpose(2, 0, 1)[None].copy()


def _frames(dir_: Path | None, n: int) -> list[np.ndarray]:
    if dir_ is not None:
        from companion.frameset import iter_frames

        out = []
        for f in iter_frames(dir_):
            out.append(f.depth_m)
            if len(out) >= n:
                break
        return out
    from sitl.dataset import sample_frame
    from sitl.drones import HELDOUT_MODELS
    from sitl.render import DepthRenderer

    r = DepthRenderer(camera_preset("zed-vga"))
    return [sample_frame(np.random.default_rng([424242, i]), r, HELDOUT_MODELS).depth_m for i in range(n)]


def _stats(ms: np.ndarray) -> dict:
    return {"median": round(float(np.median(ms)), 3), "p99": round(float(np.percentile(ms, 99)), 3)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None, help="ONNX network (default: the shipped one on CPU)")
    p.add_argument("--frames", type=Path, default=None, help="FRAMESET folder (default: generated)")
    p.add_argument("--n", type=int, default=60)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--size", type=int, default=672, help="Tiny YOLOv2 input side")
    p.add_argument("--also", type=Path, nargs="*", default=[], help="more ONNX detectors to time alike")
    p.add_argument("--verifier", default="auto",
                   help="verifier of --model and --also: auto (the shipped one with the shipped "
                        "network, none with another), none, or a path (e.g. the shipped verifier "
                        "with a candidate network)")
    p.add_argument("--yolo-spinning", action="store_true",
                   help="let Tiny YOLOv2's idle threads spin (onnxruntime's default; this benchmark "
                        "before session 13): they then take CPU from the frame timed after it")
    p.add_argument("--also-verifier", type=Path, nargs="*", default=[],
                   help="the shipped detector with these verifiers instead, timed alike")
    args = p.parse_args(argv)

    import onnxruntime as ort

    cam = camera_preset("zed-vga")
    depths = _frames(args.frames, args.n)
    verifier = None if args.verifier == "none" else args.verifier
    det = OnnxDetector(args.model, intra_op_threads=args.threads, verifier=verifier)
    args.model = det.model_path
    so = session_options(args.threads, allow_spinning=args.yolo_spinning)  # the shipped detector's
    yolo = ort.InferenceSession(tiny_yolo_v2_onnx(args.size, np.random.default_rng(0)), so,
                                providers=["CPUExecutionProvider"])
    others = {str(m): OnnxDetector(m, intra_op_threads=args.threads, verifier=verifier) for m in args.also}
    if det.verifier is not None:  # the same detector without its second stage, for the verifier's cost
        others["without_verifier"] = OnnxDetector(args.model, intra_op_threads=args.threads, verifier=None)
    if "quantized_from_sha256" in det.metadata and FLOAT_MODEL.is_file():  # what int8 buys
        others["float_network"] = OnnxDetector(FLOAT_MODEL, intra_op_threads=args.threads)
    for v in args.also_verifier:
        others[f"verifier:{v}"] = OnnxDetector(args.model, intra_op_threads=args.threads, verifier=v)
    frames = [DepthFrame(t_ns=i, depth_m=d, camera=cam, seq=i) for i, d in enumerate(depths)]
    det.detect(frames[0])
    yolo.run(None, {"input": letterbox_u8x3(depths[0], args.size)})
    for o in others.values():
        o.detect(frames[0])
    t_ours, t_yolo = [], []
    t_others: dict[str, list[float]] = {k: [] for k in others}
    for f in frames:
        t0 = time.perf_counter()
        det.detect(f)
        t1 = time.perf_counter()
        yolo.run(None, {"input": letterbox_u8x3(f.depth_m, args.size)})
        t2 = time.perf_counter()
        t_ours.append(t1 - t0)
        t_yolo.append(t2 - t1)
        for k, o in others.items():
            t3 = time.perf_counter()
            o.detect(f)
            t_others[k].append(time.perf_counter() - t3)
    ours, paper = 1000 * np.asarray(t_ours), 1000 * np.asarray(t_yolo)
    result = {
        "frames": len(frames), "threads": args.threads, "image": [cam.width, cam.height],
        "yolo_spinning": args.yolo_spinning,
        "model": str(args.model), "model_bytes": args.model.stat().st_size,
        "verifier": str(det.verifier.path) if det.verifier else None,
        "verifier_bytes": det.verifier.path.stat().st_size if det.verifier else 0,
        "shipped_ms": _stats(ours),
        "tiny_yolo_v2_ms": {**_stats(paper), "input": [args.size, args.size]},
        "speedup_median": round(float(np.median(paper) / np.median(ours)), 2),
    }
    if others:
        result["also_ms"] = {k: _stats(1000 * np.asarray(v)) for k, v in t_others.items()}
        result["also_verifier"] = {k: str(o.verifier.path) if o.verifier else None for k, o in others.items()}
    if "float_network" in t_others:
        ratio = np.median(t_others["float_network"]) / np.median(t_ours)
        result["float_over_int8_median"] = round(float(ratio), 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
