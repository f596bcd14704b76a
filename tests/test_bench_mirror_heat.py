"""bench/mirror_heat.py: the network read also on the mirrored input, its outputs merged back."""

from __future__ import annotations

import json

import numpy as np
import pytest
from bench_scripts import load_bench

from companion.types import DepthFrame


def _bench():
    return load_bench("mirror_heat")


def test_a_mirror_symmetric_reading_merges_to_itself_and_the_padding_is_left_alone():
    rng = np.random.default_rng(0)
    heat = rng.random((3, 6))
    reg = rng.random((4, 3, 6))
    # the mirrored input's reading of the same scene, over the 4 valid cells
    heat_m, reg_m = heat.copy(), reg.copy()
    heat_m[:, :4] = heat[:, :4][:, ::-1]
    reg_m[:, :, :4] = reg[:, :, :4][:, :, ::-1]
    reg_m[0, :, :4] = 1.0 - reg_m[0, :, :4]
    for how in ("max", "mean"):
        h, r = _bench().merge_mirrored(heat, reg, heat_m, reg_m, 4, how)
        np.testing.assert_allclose(h, heat)
        np.testing.assert_allclose(r, reg)


def test_merges_take_the_larger_or_the_mean_heat_cell_by_cell():
    heat = np.array([[0.1, 0.8, 0.3]])
    heat_m = np.array([[0.5, 0.2, 0.9]])  # mirrored back: 0.9, 0.2, 0.5
    reg = np.zeros((4, 1, 3))
    h_max, r = _bench().merge_mirrored(heat, reg, heat_m, reg.copy(), 3, "max")
    np.testing.assert_allclose(h_max, [[0.9, 0.8, 0.5]])
    np.testing.assert_allclose(r[0], [[0.5, 0.5, 0.5]])  # dx 0 and its mirror 1 - 0
    h_mean, _ = _bench().merge_mirrored(heat, reg, heat_m, reg.copy(), 3, "mean")
    np.testing.assert_allclose(h_mean, [[0.5, 0.5, 0.4]])
    with pytest.raises(ValueError, match="merge"):
        _bench().merge_mirrored(heat, reg, heat_m, reg, 3, "median")


def test_the_merged_reading_of_a_mirrored_frame_is_the_mirror_image(tmp_path):
    from companion.frameset import iter_frames, read_camera
    from sitl.dataset import make_frameset

    make_frameset(tmp_path, frames=2, seed=5, progress=False)
    cam, _ = read_camera(tmp_path)
    det = _bench().MirroredDetector(None, intra_op_threads=1)
    for f in iter_frames(tmp_path):
        for scale in det.scales:
            heat, reg, grid = det.raw(DepthFrame(0, f.depth_m, cam, 0), scale)
            heat_m, reg_m, _ = det.raw(DepthFrame(0, np.ascontiguousarray(f.depth_m[:, ::-1]), cam, 0), scale)
            w = cam.width // grid.pool // det.stride  # valid cells (ZED VGA: whole cells at both scales)
            np.testing.assert_allclose(heat_m[:, :w][:, ::-1], heat[:, :w], atol=1e-6)
            np.testing.assert_allclose(1.0 - reg_m[0, :, :w][:, ::-1], reg[0, :, :w], atol=1e-5)
            np.testing.assert_allclose(reg_m[1:, :, :w][:, :, ::-1], reg[1:, :, :w], atol=1e-5)


def test_main_scores_each_way_and_writes_predictions(tmp_path, capsys):
    from sitl.dataset import make_frameset

    d = tmp_path / "fs"
    make_frameset(d, frames=4, seed=5, progress=False)
    assert _bench().main(["--frames", str(d), "--merge", "max", "mean", "--out", str(tmp_path / "p")]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    row = out["sets"][str(d)]
    assert set(row) == {"once", "max", "mean"}
    for way in row.values():
        assert 0.0 <= way["ap50"] <= 1.0 and way["median_ms"] > 0
        assert len(json.loads(open(way["predictions"]).read())["frames"]) == 4  # every frame, boxes or not
