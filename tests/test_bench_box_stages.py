"""bench/box_stages.py: both forms timed, the same boxes, the detector's functions restored."""

from __future__ import annotations

import json

from bench_scripts import load_bench

from companion import box_refine, verifier


def test_it_times_both_forms_and_restores_what_it_swapped(tmp_path, capsys):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=4, seed=5, progress=False)
    mod = load_bench("box_stages")
    before = [getattr(m, name) for m, name, _ in mod.SWAPS]
    assert before[0] is verifier.crop_features and before[1] is box_refine.nearest_dense_depth
    assert mod.main(["--frames", str(tmp_path / "fs"), "--n", "4", "--threads", "1"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    whole = r["whole_detector"]
    assert r["frames"] == 4 and whole["same_boxes"] is True
    assert whole["fast_ms"]["median"] > 0 and whole["plain_ms"]["median"] > 0
    for row in r["per_box_by_window"].values():
        assert row["boxes"] > 0 and row["crop_ms"] > 0 and row["refine_plain_ms"] > 0
    assert [getattr(m, name) for m, name, _ in mod.SWAPS] == before
