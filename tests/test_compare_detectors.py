"""bench/compare_detectors.py: the paired bootstrap of two detectors' predictions files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_scripts import load_bench

from companion.frameset import iter_frames, write_predictions


def _bench():
    return load_bench("compare_detectors")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from sitl.dataset import make_frameset

    d = tmp_path_factory.mktemp("cmp") / "fs"
    make_frameset(d, frames=10, seed=5, progress=False)
    return d


def _files(frames: Path, tmp: Path) -> dict[str, Path]:
    """Predictions: every drone found (perfect), nothing found, and half the drones found."""
    perfect, empty, half = {}, {}, {}
    k = 0
    for f in iter_frames(frames):
        perfect[f.name] = [{"bbox": list(d.bbox), "confidence": 0.95} for d in f.drones]
        empty[f.name] = []
        half[f.name] = []
        for d in f.drones:
            if k % 2 == 0:
                half[f.name].append({"bbox": list(d.bbox), "confidence": 0.9})
            k += 1
    out = {}
    for name, boxes in (("perfect", perfect), ("empty", empty), ("half", half)):
        out[name] = tmp / f"{name}.json"
        write_predictions(out[name], boxes)
    return out


def _run(capsys, *argv: str) -> dict:
    assert _bench().main(list(argv)) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_a_detector_against_itself_differs_by_nothing(frames, tmp_path, capsys):
    f = _files(frames, tmp_path)
    r = _run(capsys, "--frames", str(frames), "--a", str(f["half"]), "--b", str(f["half"]), "--n", "50")
    assert r["ap50"]["b_minus_a"] == 0 and r["ap50"]["ci95"] == [0, 0]
    assert r["ap50"]["share_not_better"] == 1.0


def test_a_perfect_detector_beats_an_empty_one_in_every_resample(frames, tmp_path, capsys):
    f = _files(frames, tmp_path)
    r = _run(capsys, "--frames", str(frames), str(frames), "--a", str(f["empty"]), str(f["half"]),
             "--b", str(f["perfect"]), str(f["perfect"]), "--n", "100")
    assert r["ap50"]["b"] == pytest.approx(1.0) and r["recall"]["b"] == pytest.approx(1.0)
    assert r["precision"]["a"] == r["precision"]["b"] == 1.0  # no false box; nothing found counts 1
    assert r["ap50"]["a"] == pytest.approx(r["recall"]["a"])  # half found at 0.9, no false box
    lo, hi = r["ap50"]["ci95"]
    assert 0 < lo <= r["ap50"]["b_minus_a"] <= hi <= 1.0
    assert r["ap50"]["share_not_better"] == 0.0


def test_the_ap_is_eval_detectors_on_its_own_predictions(frames, tmp_path, capsys):
    from companion import eval_detector

    pred = tmp_path / "onnx.json"
    assert eval_detector.main([str(frames), "--json", "--predictions", str(pred), "--threads", "1",
                               "--plot", str(tmp_path / "pr.png")]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    r = _run(capsys, "--frames", str(frames), "--a", str(pred), "--b", str(pred), "--n", "5")
    assert r["ap50"]["a"] == pytest.approx(report["ap50"], abs=1e-4)
    assert r["recall"]["a"] == pytest.approx(report["recall"], abs=1e-4)
    precision = 1.0 if report["precision"] is None else report["precision"]
    assert r["precision"]["a"] == pytest.approx(precision, abs=1e-4)


def test_bad_input_is_refused_with_a_message(frames, tmp_path, capsys):
    f = _files(frames, tmp_path)
    assert _bench().main(["--frames", str(frames), "--a", str(tmp_path / "missing.json"),
                          "--b", str(f["half"])]) == 2
    assert "missing.json" in capsys.readouterr().err
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"frames": {}}))
    assert _bench().main(["--frames", str(frames), "--a", str(partial), "--b", str(f["half"])]) == 2
    assert "no entry for frame" in capsys.readouterr().err
    name = next(iter(json.loads(f["half"].read_text())["frames"]))
    for bad in ({"bbox": [1, 2, 3], "confidence": 0.9}, {"bbox": [1, 2, 3, 4]},
                {"bbox": [1, 2, 3, "x"], "confidence": 0.9},
                {"bbox": [1, 2, 3, 4], "confidence": float("nan")}):
        broken = json.loads(f["half"].read_text())
        broken["frames"][name] = [bad]
        partial.write_text(json.dumps(broken))
        assert _bench().main(["--frames", str(frames), "--a", str(partial), "--b", str(f["half"])]) == 2
        assert f"frame {name}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _bench().main(["--frames", str(frames), "--a", str(f["half"]), "--b"])
