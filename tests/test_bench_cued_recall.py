"""bench/cued_recall.py: what a track's cue buys the detector and what a false cue costs."""

from __future__ import annotations

import json

import numpy as np
from bench_scripts import load_bench

from companion.frameset import DroneLabel
from companion.types import Detection, camera_preset

CAM = camera_preset("zed-vga")


def _bench():
    return load_bench("cued_recall")


def test_true_cues_hold_their_drone_and_false_cues_avoid_every_drone():
    b, rng = _bench(), np.random.default_rng(0)
    z = 10.0
    u0, v0 = 200.0, 150.0
    drone = DroneLabel((190, 145, 210, 155), ((u0 - CAM.cx) * z / CAM.fx, (v0 - CAM.cy) * z / CAM.fy, z))
    (cue,) = b.true_cues([drone], CAM, 0.0, rng, b.DEFAULT_CUES)
    assert cue[0] <= u0 <= cue[2] and cue[1] <= v0 <= cue[3]
    false = b.false_cues([drone], CAM, 5, 0.5, rng, b.DEFAULT_CUES)
    assert len(false) == 5
    for c in false:
        x0, y0, x1, y1 = drone.bbox
        assert not (c[0] < x1 and x0 < c[2] and c[1] < y1 and y0 < c[3])


def test_the_filter_reads_boxes_as_detect_cued_does():
    b = _bench()
    cue = (0, 0, 100, 100)
    dets = [Detection((210, 10, 230, 20), 0.3), Detection((10, 10, 20, 20), 0.15),
            Detection((12, 12, 22, 22), 0.12), Detection((200, 10, 220, 20), 0.15),
            Detection((30, 30, 40, 40), 0.05)]
    kept = b.cued_filter(dets, [cue], 0.2, 0.5)  # the cue's best weak box; none outside it
    assert [k[0] for k in kept] == [(210, 10, 230, 20), (10, 10, 20, 20)]
    assert b.as_reported(kept, 0.2) == [((210, 10, 230, 20), 0.3), ((10, 10, 20, 20), 0.2)]
    strong = [Detection((50, 50, 60, 60), 0.5), *dets]  # a cue with a reported box gets no other
    assert [k[0] for k in b.cued_filter(strong, [cue], 0.2, 0.5)] == [(50, 50, 60, 60), (210, 10, 230, 20)]


def test_runs_on_a_frameset_and_cues_never_lose_a_drone(tmp_path, capsys):
    from sitl.dataset import make_frameset

    d = tmp_path / "fs"
    make_frameset(d, frames=6, seed=5, progress=False)
    assert _bench().main(["--frames", str(d), "--n", "6", "--sigma-m", "0.3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["frames"] == 6 and out["false_cues"] == 6 and out["true_cues"] <= out["drones"]
    for th in ("0.2", "0.7"):
        plain, cued = out["no_cues"][th]["recall"], out["true_cues_on"][th]["recall"]
        if plain is not None:
            assert cued >= plain
        assert out["false_positive_per_false_cue"][th] >= 0.0
    assert set(out["median_ms"]) == {"none", "true", "false"}


def test_not_a_frameset_is_exit_2(tmp_path, capsys):
    assert _bench().main(["--frames", str(tmp_path)]) == 2
    assert "not a frame-set" in capsys.readouterr().err
