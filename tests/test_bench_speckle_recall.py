"""bench/speckle_recall.py: recall binned by the share of a frame in small valid-depth islands."""

from __future__ import annotations

import json

import numpy as np
import pytest
from bench_scripts import load_bench

from companion.frameset import iter_frames, write_predictions


def _bench():
    return load_bench("speckle_recall")


def test_speckle_share_counts_only_islands_smaller_than_the_limit():
    d = np.zeros((100, 100), np.float32)
    d[60:, :] = 10.0  # ground: one island of 4000 px
    d[10, 10:15] = 20.0  # a 5-px streak
    d[20:22, 30:40] = 25.0  # a 20-px streak
    d[5, 90] = np.nan  # no depth, not an island
    share = _bench().speckle_share(d, speck_px=150)
    assert share == pytest.approx(25 / 10_000)
    assert _bench().speckle_share(d, speck_px=10) == pytest.approx(5 / 10_000)
    assert _bench().speckle_share(np.zeros((8, 8), np.float32)) == 0.0


def test_bin_labels_cover_everything():
    assert _bench().bin_labels([0.002, 0.01]) == ["0-0.002", "0.002-0.01", ">=0.01"]


def test_perfect_predictions_find_every_drone_in_every_bin(tmp_path, capsys):
    from sitl.dataset import make_frameset

    d = tmp_path / "fs"
    make_frameset(d, frames=8, seed=5, progress=False)
    perfect = {f.name: [{"bbox": list(x.bbox), "confidence": 0.9} for x in f.drones] for f in iter_frames(d)}
    empty = {name: [] for name in perfect}
    write_predictions(tmp_path / "p.json", perfect)
    write_predictions(tmp_path / "e.json", empty)
    assert _bench().main(["--frames", str(d), "--pred", f"p={tmp_path / 'p.json'}",
                          f"e={tmp_path / 'e.json'}", "--edges", "0.001"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    bins = out["bins"]
    assert sum(b["frames"] for b in bins.values()) == 8
    assert sum(b["drones"] for b in bins.values()) > 0
    for b in bins.values():
        if b["drones"]:
            assert b["recall"] == {"p": 1.0, "e": 0.0}


def test_a_predictions_file_missing_a_frame_is_an_error(tmp_path, capsys):
    from sitl.dataset import make_frameset

    d = tmp_path / "fs"
    make_frameset(d, frames=2, seed=5, progress=False)
    write_predictions(tmp_path / "p.json", {})
    assert _bench().main(["--frames", str(d), "--pred", f"p={tmp_path / 'p.json'}"]) == 2
    assert "no entry" in capsys.readouterr().err
