"""Torch-free parts of models.train_verifier: jittered boxes and candidate mining. (Training
the verifier needs torch and is not run in CI.)"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.detector import iou
from companion.detector_onnx import OnnxDetector
from companion.verifier import PATCH_CHANNELS, PATCH_PX, box_from_window, box_to_window, crop_window
from models import train_verifier as tv


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 600), st.integers(0, 330), st.integers(3, 120), st.integers(3, 60),
       st.integers(0, 10_000))
def test_jittered_boxes_overlap_their_drone_and_stay_in_the_image(x0, y0, w, h, seed):
    b = (x0, y0, min(672, x0 + w), min(376, y0 + h))
    j = tv._jitter_box(b, np.random.default_rng(seed), 0.15, 672, 376)
    if j is not None:
        assert iou(j, b) >= 0.5
        assert 0 <= j[0] < j[2] <= 672 and 0 <= j[1] < j[3] <= 376


def test_mining_labels_every_crop_and_targets_the_drone(tmp_path):
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=6, seed=5, progress=False)
    det = OnnxDetector(intra_op_threads=1, verifier=None)
    cfg = tv.VerifierConfig(passes=1)
    data = tv.mine([tmp_path / "fs"], det, cfg)
    n = len(data["iou"])
    assert n > 0 and data["patch"].shape == (n, PATCH_CHANNELS, PATCH_PX, PATCH_PX)
    assert data["box"].shape == (n, 4)
    assert np.all((data["iou"] >= 0) & (data["iou"] <= 1)) and np.all(np.isfinite(data["scalars"]))
    # the jittered boxes alone make positives in frames with drones; a positive's target is a
    # box inside (or near) its window
    pos = data["iou"] >= cfg.positive_iou
    assert pos.any()
    assert np.all(data["box"][pos] > -1.0) and np.all(data["box"][pos] < 2.0)
    assert np.all(data["box"][pos][:, 2] > data["box"][pos][:, 0])


def test_a_window_target_maps_back_to_the_drone_box():
    drone = (100, 50, 130, 62)
    cand = (104, 52, 128, 60)
    win = crop_window(cand)
    assert box_from_window(box_to_window(drone, win), win, 672, 376) == drone


def test_a_channel_count_the_crops_lack_is_refused(capsys):
    for bad in ("1", str(PATCH_CHANNELS + 1)):
        with pytest.raises(SystemExit):
            tv.main(["--channels", bad])
        assert "--channels must be" in capsys.readouterr().err
