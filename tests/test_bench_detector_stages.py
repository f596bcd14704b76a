"""bench/detector_stages.py: every stage timed, the detector's functions restored after."""

from __future__ import annotations

import json

from bench_scripts import load_bench

import companion.detector_onnx as det_mod
from models import encoding as enc


def test_it_reports_every_stage_and_restores_what_it_wrapped(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=3, seed=5, progress=False)
    before = (det_mod.refine_box, enc.encode, det_mod.validate_frame)
    mod = load_bench("detector_stages")
    assert mod.main(["--frames", str(tmp_path / "fs"), "--n", "3", "--threads", "1"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["frames"] == 3 and r["detect_ms"]["median"] > 0
    want = {stage for _, _, stage in mod.STAGES} | {"network", "verifier_net", "other"}
    assert set(r["stages_ms"]) == want
    assert r["stages_ms"]["network"]["median"] > 0 and r["stages_ms"]["encode"]["median"] > 0
    timed = sum(v["mean"] for k, v in r["stages_ms"].items() if k != "other")
    assert timed <= r["detect_ms"]["mean"] + 0.01  # the stages do not nest (means rounded to 1 us)
    assert (det_mod.refine_box, enc.encode, det_mod.validate_frame) == before
