"""bench/detector_losses.py: the candidate / ranking breakdown on a small rendered frame-set."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "bench" / "detector_losses.py"


def _bench():
    spec = importlib.util.spec_from_file_location("detector_losses", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fractions_are_consistent(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=12, seed=5, progress=False)
    assert _bench().main(["--frames", str(tmp_path / "fs"), "--threshold", "0.4"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    g = out["fractions"]["all"]
    assert out["depth_visible_drones"] == g["n"] > 0
    for k in ("candidate_iou50", "candidate_iou30", "final", "own_box", "own_box_reboxed_iou50",
              "own_box_verifier_alone", "network_at_threshold"):
        assert 0.0 <= g[k] <= 1.0
    assert g["candidate_iou30"] >= g["candidate_iou50"]


def test_a_frameset_without_masks_is_refused(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=6, seed=5, progress=False)
    for seg in (tmp_path / "fs" / "frames").glob("*.seg.png"):
        seg.unlink()
    assert _bench().main(["--frames", str(tmp_path / "fs")]) == 2
    assert "segmentation" in capsys.readouterr().err
