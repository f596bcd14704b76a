"""`companion quantize`: the detector network in 8-bit integers, for faster CPU inference.

Static post-training quantization with onnxruntime (QDQ format: QuantizeLinear /
DequantizeLinear pairs around each convolution, which the CPU provider fuses into integer
kernels): weights int8 (one scale per tensor by default), activations uint8 with ranges
calibrated on encoded training frames (entropy by default, on the full-scale inputs; minmax
on every scale the detector runs). The first two convolutions and the output convolution stay
float by default. `reduce_range` (7-bit weights) is on so that hosts without AVX512-VNNI, whose
uint8 x int8 kernels can saturate at full range, compute the same thing as hosts with it.

The int8 file keeps the float model's metadata (encoding, calibration, ...) and adds
`quantized_from_sha256` (the float file's hash, which pairs it with the float network's
verifier) and `quantization` (the settings, as JSON). Needs the `onnx` package (the `train`
extra), like training; running the int8 file needs only onnxruntime.

Assumes the float model is a `companion train` export: one input, outputs heat and reg, heat
through a sigmoid inside the graph.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from models import encoding as enc

log = logging.getLogger(__name__)

METHODS = ("minmax", "entropy", "percentile")


def calibration_inputs(frame_dirs: Sequence[str | Path], frames_per_dir: int, model_path: str | Path,
                       scales: Sequence[int] = (1, 2), start: int = 0) -> list[np.ndarray]:
    """Network inputs (1 x C x H x W float32) of frames `start` .. `start + frames_per_dir - 1` of
    each FRAMESET folder, encoded as `OnnxDetector` encodes them at every scale."""
    from companion.detector_onnx import OnnxDetector
    from companion.frameset import frame_names, read_camera, read_frame

    det = OnnxDetector(model_path, intra_op_threads=1, verifier=None)
    out = []
    for d in frame_dirs:
        camera, unit = read_camera(d)
        names = frame_names(d)[start:start + frames_per_dir]
        if len(names) < frames_per_dir:
            raise ValueError(f"{d}: {len(names)} frames from index {start}, {frames_per_dir} asked for")
        pool = det.pool_for(camera.fx)
        for name in names:
            depth = read_frame(d, name, unit).depth_m
            inv = enc.inverse_depth(depth)
            out += [enc.encode(depth, det.encoding, pool * s, det.multiple, inv)[None] for s in scales]
    return out


class _Reader:
    """onnxruntime's CalibrationDataReader over a list of inputs."""

    def __init__(self, input_name: str, inputs: Sequence[np.ndarray]):
        self._name = input_name
        self._inputs = list(inputs)
        self.rewind()

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._items, None)
        return None if x is None else {self._name: x}

    def rewind(self) -> None:
        self._items: Iterator[np.ndarray] = iter(self._inputs)


def float_nodes(model, *, head: bool, first: int) -> list[str]:
    """Names of the convolutions to keep float: the `first` convolutions in graph order (ONNX
    nodes are topologically sorted, so the first reads the input: 8-bit input would round the
    inverse depth, a step of about 0.018 in 2 m / Z over its range, 0.9 m at 10 m; keeping the
    second float too keeps the stride-2 features float, where 8 bits cost the most, session 20);
    with `head`, those whose output reaches a graph output through no other convolution (the
    heat logits and box regression)."""
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    names = [n.name for n in convs[:max(0, int(first))]]
    if head:
        producer = {o: n for n in model.graph.node for o in n.output}
        for out in model.graph.output:
            todo, seen = [out.name], set()
            while todo:  # walk back through non-convolution nodes to the convolution(s) feeding them
                node = producer.get(todo.pop())
                if node is None or node.name in seen:
                    continue
                seen.add(node.name)
                if node.op_type == "Conv":
                    names.append(node.name)
                else:
                    todo += list(node.input)
    return sorted(set(names))


def quantize_network(src: str | Path, dst: str | Path, inputs: Sequence[np.ndarray], *,
                     method: str = "entropy", per_channel: bool = False, float_head: bool = True,
                     float_first: int = 2, reduce_range: bool = True) -> dict:
    """Writes the int8 form of the float network `src` to `dst`, activation ranges calibrated on
    `inputs`; returns the settings stored in its `quantization` metadata. The defaults are the
    variant that followed the float network most closely on training frames (session 20,
    models/HISTORY.md). The histogram methods (entropy, percentile) need inputs of one shape."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from companion.detector_onnx import model_sha256

    if method not in METHODS:
        raise ValueError(f"unknown calibration method {method!r}; known: {', '.join(METHODS)}")
    if not inputs:
        raise ValueError("no calibration inputs")
    if method != "minmax" and len({x.shape for x in inputs}) > 1:
        raise ValueError(f"the {method} calibration needs inputs of one shape (one scale), "
                         f"got {sorted({x.shape for x in inputs})}")
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise FileNotFoundError(f"float model not found: {src}")
    calib = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
             "percentile": CalibrationMethod.Percentile}[method]
    dst.parent.mkdir(parents=True, exist_ok=True)
    model = onnx.load(str(src))
    input_name = model.graph.input[0].name
    keep = float_nodes(model, head=float_head, first=float_first)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        # the input's height and width are symbolic: onnx's own shape inference suffices
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), _Reader(input_name, inputs), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        per_channel=per_channel, reduce_range=reduce_range, calibrate_method=calib,
                        nodes_to_exclude=keep)
    settings = {"method": method, "per_channel": per_channel, "float_head": float_head,
                "float_first": float_first, "reduce_range": reduce_range, "float_nodes": keep,
                "calibration_inputs": len(inputs)}
    q = onnx.load(str(dst))
    meta = {p.key: p.value for p in model.metadata_props}  # the float model's, whatever the tool kept
    meta.update({"quantized_from_sha256": model_sha256(src), "quantization": json.dumps(settings)})
    del q.metadata_props[:]
    for k, v in meta.items():
        q.metadata_props.add(key=k, value=v)
    onnx.save(q, str(dst))
    return settings


def fidelity(float_path: str | Path, int8_path: str | Path, inputs: Sequence[np.ndarray],
             raw_floor: float) -> dict:
    """How closely the int8 network follows the float one on `inputs`: at the float network's
    3 x 3 heat peaks at or above `raw_floor`, the mean and 99th percentile |logit difference| of
    the heat, and the mean |difference| of the regression channels there."""
    import onnxruntime as ort

    from companion.detector import logit
    from companion.detector_onnx import session_options

    sf, sq = (ort.InferenceSession(str(p), session_options(1), providers=["CPUExecutionProvider"])
              for p in (float_path, int8_path))
    name = sf.get_inputs()[0].name
    d_logit, d_reg = [], []
    for x in inputs:
        hf, rf = sf.run(None, {name: x})
        hq, rq = sq.run(None, {name: x})
        peak = enc.local_peaks(hf[0, 0], raw_floor)
        d_logit.append(np.abs(logit(hq[0, 0][peak]) - logit(hf[0, 0][peak])))
        d_reg.append(np.abs(rq[0][:, peak[0], peak[1]] - rf[0][:, peak[0], peak[1]]).ravel())
    dl, dr = np.concatenate(d_logit), np.concatenate(d_reg)
    if dl.size == 0:
        raise ValueError("no heat peak at or above the floor in these inputs")
    return {"peaks": int(dl.size), "logit_abs_mean": float(dl.mean()),
            "logit_abs_p99": float(np.percentile(dl, 99)), "reg_abs_mean": float(dr.mean())}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion quantize", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=None, help="float network (default: the shipped float one)")
    p.add_argument("--out", type=Path, required=True, help="where the int8 network is written")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="FRAMESET folders whose frames calibrate the activation ranges (training data)")
    p.add_argument("--frames", type=int, default=60, help="frames per folder (default 60)")
    p.add_argument("--method", choices=METHODS, default="entropy",
                   help="activation range calibration (default entropy; the histogram methods "
                        "calibrate on the full-scale inputs only, minmax on every scale)")
    p.add_argument("--per-channel", action="store_true", help="one weight scale per output channel")
    p.add_argument("--int8-head", action="store_true", help="quantize the output convolution too")
    p.add_argument("--float-first", type=int, default=2,
                   help="how many of the first convolutions stay float (default 2)")
    return p


def main(argv: list[str] | None = None) -> int:
    import sys

    from companion.detector_onnx import FLOAT_MODEL, ModelError

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = _parser().parse_args(argv)
    try:
        import onnx  # noqa: F401
    except ImportError:
        print("companion quantize needs the onnx package: pip install -e '.[train]'", file=sys.stderr)
        return 2
    model = args.model or FLOAT_MODEL
    scales = (1, 2) if args.method == "minmax" else (1,)
    try:
        inputs = calibration_inputs(args.data, args.frames, model, scales)
        settings = quantize_network(model, args.out, inputs, method=args.method,
                                    per_channel=args.per_channel, float_head=not args.int8_head,
                                    float_first=args.float_first)
    except (OSError, ValueError, ModelError) as e:  # a missing folder or model, too few frames
        print(f"companion quantize: {e}", file=sys.stderr)
        return 2
    log.info("wrote %s (%s)", args.out, json.dumps(settings))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
