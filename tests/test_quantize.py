"""models/quantize.py (`companion quantize`): the int8 network keeps the float one's metadata,
pairs with its verifier, follows its outputs, and bad input gets a clear error."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from companion.detector_onnx import FLOAT_MODEL, INT8_MODEL, OnnxDetector
from companion.types import DepthFrame, camera_preset

onnx = pytest.importorskip("onnx")

from models import quantize  # noqa: E402  (needs onnx)


@pytest.fixture(scope="module")
def frameset(tmp_path_factory):
    from sitl.dataset import make_frameset

    d = tmp_path_factory.mktemp("q") / "fs"
    make_frameset(d, frames=6, seed=5, progress=False)
    return d


@pytest.fixture(scope="module")
def int8_model(frameset, tmp_path_factory):
    out = tmp_path_factory.mktemp("q8") / "net-int8.onnx"
    assert quantize.main(["--model", str(FLOAT_MODEL), "--out", str(out), "--data", str(frameset),
                          "--frames", "4"]) == 0
    return out


def test_the_int8_file_keeps_the_metadata_and_names_its_source(int8_model):
    float_meta = {p.key: p.value for p in onnx.load(str(FLOAT_MODEL)).metadata_props}
    meta = {p.key: p.value for p in onnx.load(str(int8_model)).metadata_props}
    assert all(meta[k] == v for k, v in float_meta.items())
    assert meta["quantized_from_sha256"] == hashlib.sha256(FLOAT_MODEL.read_bytes()).hexdigest()
    settings = json.loads(meta["quantization"])
    assert settings["method"] == "entropy" and settings["reduce_range"]
    # the head and the first two convolutions (input and stride-2 features) stay float
    assert settings["float_nodes"] == ["/net/head/out/Conv", "/net/s2/s2.0/Conv", "/net/s4/s4.0/s4.0.0/Conv"]
    assert settings["calibration_inputs"] == 4  # one scale for the histogram methods
    ops = {n.op_type for n in onnx.load(str(int8_model)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops


def test_it_pairs_with_the_float_networks_verifier_and_follows_its_output(int8_model, frameset, caplog):
    from companion.verifier import DEFAULT_VERIFIER

    with caplog.at_level("WARNING", logger="companion.detector_onnx"):
        det = OnnxDetector(int8_model, intra_op_threads=1, verifier=DEFAULT_VERIFIER)
    assert "another network" not in caplog.text
    inputs = quantize.calibration_inputs([frameset], 2, FLOAT_MODEL, start=4)  # not calibrated on
    fid = quantize.fidelity(FLOAT_MODEL, int8_model, inputs, raw_floor=0.05)
    assert fid["peaks"] > 0 and fid["logit_abs_mean"] < 0.5 and fid["reg_abs_mean"] < 0.2
    depth = np.full((376, 672), 30.0, np.float32)
    depth[170:190, 320:350] = 5.0
    out = det.detect_all(DepthFrame(t_ns=0, depth_m=depth, camera=camera_preset("zed-vga")), 0.05)
    assert all(0.05 <= d.confidence <= 1.0 for d in out)


def test_the_float_nodes_are_found_by_structure():
    model = onnx.load(str(FLOAT_MODEL))
    assert quantize.float_nodes(model, head=False, first=0) == []
    assert quantize.float_nodes(model, head=False, first=1) == ["/net/s2/s2.0/Conv"]  # reads the input
    assert quantize.float_nodes(model, head=True, first=0) == ["/net/head/out/Conv"]  # gives heat, reg


def test_bad_input_gets_a_clear_error(tmp_path, frameset):
    x = quantize.calibration_inputs([frameset], 1, FLOAT_MODEL)  # two scales: two shapes
    with pytest.raises(ValueError, match="one shape"):
        quantize.quantize_network(FLOAT_MODEL, tmp_path / "q.onnx", x, method="entropy")
    with pytest.raises(ValueError, match="no calibration inputs"):
        quantize.quantize_network(FLOAT_MODEL, tmp_path / "q.onnx", [])
    with pytest.raises(FileNotFoundError, match="nothere"):
        quantize.quantize_network(tmp_path / "nothere.onnx", tmp_path / "q.onnx", x, method="minmax")
    with pytest.raises(ValueError, match="unknown calibration method"):
        quantize.quantize_network(FLOAT_MODEL, tmp_path / "q.onnx", x, method="kl")
    with pytest.raises(ValueError, match="frames from index"):
        quantize.calibration_inputs([frameset], 100, FLOAT_MODEL)


def test_the_command_names_what_is_wrong(tmp_path, frameset, capsys):
    out = ["--out", str(tmp_path / "q.onnx")]
    assert quantize.main([*out, "--data", str(tmp_path / "nothere")]) == 2
    assert "nothere" in capsys.readouterr().err
    assert quantize.main([*out, "--data", str(frameset), "--frames", "100"]) == 2
    assert "frames from index" in capsys.readouterr().err
    assert quantize.main([*out, "--data", str(frameset), "--model", str(tmp_path / "none.onnx")]) == 2
    assert "none.onnx" in capsys.readouterr().err
    assert not (tmp_path / "q.onnx").exists()


def test_the_shipped_int8_network_is_made_from_the_shipped_float_one():
    if not INT8_MODEL.is_file():
        pytest.skip("no int8 network shipped")
    meta = {p.key: p.value for p in onnx.load(str(INT8_MODEL)).metadata_props}
    assert meta["quantized_from_sha256"] == hashlib.sha256(FLOAT_MODEL.read_bytes()).hexdigest()
    assert OnnxDetector(INT8_MODEL, intra_op_threads=1).verifier is not None  # "auto" pairs it


def test_the_default_network_is_int8_on_cpu_and_float_for_gpu_providers():
    from companion.detector_onnx import default_model

    if not INT8_MODEL.is_file():
        pytest.skip("no int8 network shipped")
    assert default_model(("CPUExecutionProvider",)) == INT8_MODEL
    assert OnnxDetector(intra_op_threads=1).model_path == INT8_MODEL
    gpu = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    assert default_model(gpu) == FLOAT_MODEL
    # an unavailable GPU provider is skipped: the float network then runs on the CPU
    det = OnnxDetector(providers=("CUDAExecutionProvider", "CPUExecutionProvider"), intra_op_threads=1)
    assert det.model_path == FLOAT_MODEL and det.verifier is not None
