"""bench/detector_losses.py: the candidate / ranking breakdown on a small rendered frame-set."""

from __future__ import annotations

import json

from bench_scripts import load_bench


def _bench():
    return load_bench("detector_losses")


def test_fractions_are_consistent(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=12, seed=5, progress=False)
    assert _bench().main(["--frames", str(tmp_path / "fs"), "--threshold", "0.4"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    g = out["fractions"]["all"]
    assert out["depth_visible_drones"] == g["n"] > 0
    for k in ("candidate_iou50", "candidate_iou30", "final", "own_box", "own_box_reboxed_iou50",
              "own_box_verifier_alone", "network_at_threshold", "depth_blob_iou50"):
        assert 0.0 <= g[k] <= 1.0
    assert g["candidate_iou30"] >= g["candidate_iou50"]


def test_a_frameset_without_masks_is_refused(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=6, seed=5, progress=False)
    for seg in (tmp_path / "fs" / "frames").glob("*.seg.png"):
        seg.unlink()
    assert _bench().main(["--frames", str(tmp_path / "fs")]) == 2
    assert "segmentation" in capsys.readouterr().err


def test_the_depth_blob_box_spans_the_pixels_at_the_drones_disparity():
    import numpy as np

    bench = _bench()
    depth = np.full((40, 60), 30.0, np.float32)
    depth[10:20, 20:34] = 8.0           # the drone, at 8 m
    depth[12, 36] = 8.05                # a stray pixel at its disparity, inside the grown box
    depth[2, 2] = 8.0                   # one outside it
    assert bench.depth_blob_box(depth, (20, 10, 34, 20), 8.0, 350.0, 0.12) == (20, 10, 37, 20)
    assert bench.depth_blob_box(depth, (20, 10, 34, 20), 3.0, 350.0, 0.12) is None  # nothing at 3 m
