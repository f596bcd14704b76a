"""bench/reliability.py: precision by confidence bin and recall at fixed precision."""

from __future__ import annotations

import json

import numpy as np
from bench_scripts import load_bench

from companion.frameset import iter_frames, write_predictions


def _bench():
    return load_bench("reliability")


def test_bins_count_boxes_and_their_precision():
    conf = np.array([0.06, 0.08, 0.5, 0.55, 0.95])
    tp = np.array([False, False, True, False, True])
    bins = _bench().precision_by_bin(conf, tp, [0.05, 0.3, 0.9])
    assert bins == [{"from": 0.05, "boxes": 2, "precision": 0.0},
                    {"from": 0.3, "boxes": 2, "precision": 0.5},
                    {"from": 0.9, "boxes": 1, "precision": 1.0}]


def test_recall_at_precision_takes_the_best_threshold():
    conf = np.array([0.9, 0.8, 0.7, 0.6])
    tp = np.array([True, True, False, True])
    r = _bench().recall_at_precision(conf, tp, n_drones=4, levels=(0.99, 0.75, 0.5))
    assert r["0.99"] == {"recall": 0.5, "threshold": 0.8}
    assert r["0.75"] == {"recall": 0.75, "threshold": 0.6}  # 3 of 4 boxes right at 0.6
    assert _bench().recall_at_precision(np.array([0.5]), np.array([False]), 1, (0.5,)) == {"0.5": None}


def test_boxes_of_equal_confidence_are_kept_together():
    """A threshold cannot keep the true half of two boxes scored alike."""
    r = _bench().recall_at_precision(np.array([0.8, 0.8]), np.array([True, False]), 1, (0.9, 0.5))
    assert r == {"0.9": None, "0.5": {"recall": 1.0, "threshold": 0.8}}


def test_a_missing_predictions_file_is_a_clear_error(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=1, seed=5, progress=False)
    assert _bench().main(["--frames", str(tmp_path / "fs"), "--pred", str(tmp_path / "none.json")]) == 2
    assert "none.json" in capsys.readouterr().err


def test_it_scores_a_frameset(tmp_path, capsys):
    from sitl.dataset import make_frameset

    d = tmp_path / "fs"
    make_frameset(d, frames=6, seed=5, progress=False)
    frames = list(iter_frames(d))
    perfect = {f.name: [{"bbox": list(x.bbox), "confidence": 0.95} for x in f.drones] for f in frames}
    write_predictions(tmp_path / "p.json", perfect)
    assert _bench().main(["--frames", str(d), "--pred", str(tmp_path / "p.json")]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    n = sum(len(f.drones) for f in frames)
    assert r["drones"] == n == r["boxes"] > 0
    assert r["bins"][-1] == {"from": 0.9, "boxes": n, "precision": 1.0}
    assert r["recall_at_precision"]["0.99"] == {"recall": 1.0, "threshold": 0.95}
