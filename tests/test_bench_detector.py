"""bench/detector.py: both detectors timed, and the extra detectors it is asked for. Builds the
Tiny YOLOv2 graph with the `onnx` package (the `train` extra): skipped without it."""

from __future__ import annotations

import json

import pytest
from bench_scripts import load_bench

from companion.verifier import DEFAULT_VERIFIER


def test_it_times_the_shipped_detector_the_paper_net_and_another_verifier(tmp_path, capsys):
    pytest.importorskip("onnx")
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=3, seed=5, progress=False)
    mod = load_bench("detector")
    assert mod.main(["--frames", str(tmp_path / "fs"), "--n", "3", "--threads", "1", "--size", "96",
                     "--also-verifier", str(DEFAULT_VERIFIER)]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["frames"] == 3 and r["shipped_ms"]["median"] > 0 and r["speedup_median"] > 0
    assert set(r["also_ms"]) >= {"without_verifier", f"verifier:{DEFAULT_VERIFIER}"}
    if "float_network" in r["also_ms"]:  # the shipped default is the int8 network
        assert r["float_over_int8_median"] > 0
    assert r["yolo_spinning"] is False  # Tiny YOLOv2 gets the shipped detector's session options
    assert mod.main(["--frames", str(tmp_path / "fs"), "--n", "2", "--threads", "1", "--size", "96",
                     "--yolo-spinning"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["yolo_spinning"] is True


def test_verifier_flag_sets_the_verifier_of_the_model_and_the_others(tmp_path, capsys):
    """A candidate network is timed with the shipped verifier only when asked (`--verifier`):
    "auto" pairs a verifier with its own network alone."""
    pytest.importorskip("onnx")
    from companion.detector_onnx import FLOAT_MODEL
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=2, seed=5, progress=False)
    mod = load_bench("detector")
    base = ["--frames", str(tmp_path / "fs"), "--n", "2", "--threads", "1", "--size", "96",
            "--also", str(FLOAT_MODEL)]
    assert mod.main([*base, "--verifier", "none"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["verifier"] is None and r["also_verifier"][str(FLOAT_MODEL)] is None
    assert mod.main([*base, "--verifier", str(DEFAULT_VERIFIER)]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["verifier"] == str(DEFAULT_VERIFIER)
    assert r["also_verifier"][str(FLOAT_MODEL)] == str(DEFAULT_VERIFIER)
