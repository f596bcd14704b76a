"""Classical depth-discontinuity detector and the shared frame checks, on synthetic depth."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.detector import Detector, iou, non_max_suppression, validate_frame
from companion.detector_classical import ClassicalDetector, ClassicalDetectorConfig, max_pool
from companion.types import DepthFrame, Detection, camera_preset
from sitl.stereo import StereoNoiseModel

CAM = camera_preset("zed-vga")
H, W = CAM.height, CAM.width
V = np.arange(H, dtype=np.float64)[:, None]
U = np.arange(W, dtype=np.float64)[None, :]


def ground(altitude_m: float = 5.0) -> np.ndarray:
    """A level camera `altitude_m` above flat ground: sky (0) above the horizon."""
    with np.errstate(divide="ignore"):
        z = np.where(V > CAM.cy + 0.5, CAM.fy * altitude_m / (V - CAM.cy), 0.0) * np.ones((1, W))
    z[z > CAM.max_depth_m] = 0.0
    return z


def add_blob(depth: np.ndarray, z_m: float, uc: float, vc: float, size_m: float = 0.5
             ) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """A drone-like blob (size_m wide, half as tall) at depth z_m; returns depth and its box."""
    r = CAM.fx * size_m / 2 / z_m
    m = (np.abs(U - uc) < r) & (np.abs(V - vc) < r * 0.5)
    out = depth.copy()
    out[m] = z_m
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    return out, (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)


def noisy(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The simulator's stereo model (flying pixels, fattening into the sky, noise, holes);
    0 in `depth` is sky."""
    return StereoNoiseModel().apply(np.where(depth > 0, depth, np.inf), CAM, rng)


def frame(depth: np.ndarray) -> DepthFrame:
    return DepthFrame(0, np.asarray(depth, np.float32), CAM)


@pytest.mark.parametrize("z_m, uc, vc", [(2.0, 300, 150), (5.0, 200, 100), (10.0, 400, 200),
                                         (18.0, 500, 250), (3.0, 336, 300)])
def test_finds_a_blob_over_ground_and_sky(z_m, uc, vc):
    depth, box = add_blob(ground(), z_m, uc, vc)
    dets = ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(1))))
    assert len(dets) == 1
    assert iou(dets[0].bbox, box) >= 0.5
    assert 0.0 < dets[0].confidence <= 1.0


def test_finds_a_blob_in_front_of_a_wall():
    depth, box = add_blob(np.full((H, W), 15.0), 6.0, 250, 200, size_m=0.4)
    dets = ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(2))))
    assert len(dets) == 1 and iou(dets[0].bbox, box) >= 0.5


def test_finds_a_close_large_drone_at_the_coarse_scale():
    depth, box = add_blob(ground(), 1.2, 336, 120, size_m=0.6)  # 175 px wide
    dets = ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(4))))
    assert len(dets) == 1 and iou(dets[0].bbox, box) >= 0.5


def test_two_blobs_give_two_boxes():
    depth, box_a = add_blob(ground(), 4.0, 150, 120)
    depth, box_b = add_blob(depth, 9.0, 500, 140)
    dets = ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(5))))
    assert len(dets) == 2
    assert {max(range(2), key=lambda i: iou(d.bbox, (box_a, box_b)[i])) for d in dets} == {0, 1}


@pytest.mark.parametrize("seed", range(3))
def test_nothing_on_plain_plane_or_ground_only(seed):
    rng = np.random.default_rng(seed)
    det = ClassicalDetector()
    assert det.detect(frame(noisy(np.full((H, W), 8.0), rng))) == []
    assert det.detect(frame(noisy(ground(), rng))) == []
    assert det.detect(frame(noisy(ground(1.5), rng))) == []


def test_rejects_a_pole_and_a_wire():
    depth = ground()
    depth[60:376, 200:206] = 7.0  # a pole 6 px wide (12 cm at 7 m) from the ground up
    depth[80:83, 50:600] = 9.0    # a wire across the view
    assert ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(6)))) == []


def test_rejects_a_dashed_wire():
    # A wire thinner than a pixel is drawn as a staircase of short runs with gaps: each run
    # alone looks like a small far object, the chain is a line.
    depth = np.zeros((H, W))
    for k in range(12):
        u0 = 150 + 17 * k  # 9 px runs, 8 px gaps (too far apart to touch rings), one row down
        depth[100 + k, u0: u0 + 9] = 12.0
    f = frame(noisy(depth, np.random.default_rng(7)))
    unchained = ClassicalDetector(config=ClassicalDetectorConfig(group_gap_px=0)).detect(f)
    assert len(unchained) == 12
    assert ClassicalDetector().detect(f) == []
    single = np.zeros((H, W))
    single[100, 150:159] = 12.0  # one run alone is not rejected by the chain test
    cfg = ClassicalDetectorConfig(min_confidence=0.0)
    assert len(ClassicalDetector(config=cfg).detect(frame(single))) == 1


def test_ignores_speckle_at_the_range_limit():
    # Beyond max_depth a surface's noisy pixels straddle the limit: valid islands in holes.
    rng = np.random.default_rng(8)
    depth = np.zeros((H, W))
    depth[150:260] = np.where(rng.random((110, W)) < 0.3, CAM.max_depth_m - 0.1, 0.0)
    assert ClassicalDetector().detect(frame(depth)) == []


def test_finds_a_wing_shaped_drone():
    # A 1.6 m quadplane seen from the front is mostly wing: 8:1 but drone-sized.
    depth = np.zeros((H, W))
    depth[200:205, 300:340] = 12.0
    depth[196:209, 318:322] = 12.0  # fuselage / tail
    dets = ClassicalDetector().detect(frame(noisy(depth, np.random.default_rng(9))))
    assert len(dets) == 1 and iou(dets[0].bbox, (300, 196, 340, 209)) >= 0.5


def test_sky_fattening_is_undone():
    depth = np.zeros((H, W))
    depth[99:106, 199:216] = 10.0  # a 17 x 7 px object fattened by 1 px into the sky
    [d] = ClassicalDetector().detect(frame(depth))
    assert d.bbox == (200, 100, 215, 105)
    [d] = ClassicalDetector(config=ClassicalDetectorConfig(sky_fattening_px=0)).detect(frame(depth))
    assert d.bbox == (199, 99, 216, 106)


def test_a_shape_far_too_large_for_a_drone_scores_low():
    depth = np.full((H, W), 18.0)
    depth[100:140, 100:180] = 4.0  # 80 x 40 px at 4 m = 0.9 x 0.46 m: plausible
    big = np.full((H, W), 18.0)
    big[20:90, 300:390] = 16.0  # 90 x 70 px at 16 m = 4 x 3 m: a building, not a drone
    cfg = ClassicalDetectorConfig(min_confidence=0.0)
    ok = ClassicalDetector(config=cfg).detect(frame(depth))
    building = ClassicalDetector(config=cfg).detect(frame(big))
    assert ok and ok[0].confidence > 0.5
    assert all(d.confidence < 0.1 for d in building)


def test_is_a_detector():
    assert isinstance(ClassicalDetector(), Detector)


@pytest.mark.parametrize("depth, reason", [
    (np.zeros((H, W, 2), np.float32), "2-D"),
    (np.zeros((10, 10), np.float32), "does not match"),
    (np.full((H, W), np.nan, np.float32), "all NaN"),
    (np.zeros((H, W), np.float32), "all zero"),
    (np.full((H, W), 100.0, np.float32), "no pixel has valid depth"),
    (np.full((H, W), "a"), "dtype"),
    ([[1.0]], "numpy array"),
])
def test_skip_reasons_for_bad_frames(depth, reason, caplog):
    f = DepthFrame(0, depth, CAM)
    assert reason in validate_frame(f)
    with caplog.at_level(logging.WARNING, logger="companion.detector_classical"):
        assert ClassicalDetector().detect(f) == []
    assert reason in caplog.text


def test_good_frame_has_no_skip_reason():
    assert validate_frame(frame(ground())) is None
    assert validate_frame(DepthFrame(0, np.full((H, W), 5, np.uint16), CAM)) is None


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.floats(0.0, 0.5))
def test_never_crashes_and_boxes_stay_inside(seed, bad_fraction):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.1, 30.0, (H, W)).astype(np.float32)
    bad = rng.random((H, W)) < bad_fraction
    depth[bad] = rng.choice(np.array([0.0, np.nan, np.inf, -np.inf, -3.0], np.float32), bad.sum())
    for d in ClassicalDetector().detect(frame(depth)):
        x0, y0, x1, y1 = d.bbox
        assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
        assert 0.0 <= d.confidence <= 1.0


def test_max_pool_is_the_block_maximum():
    a = np.random.default_rng(0).random((37, 50)).astype(np.float32)
    for s in (1, 2, 3, 8):
        h, w = 37 // s, 50 // s
        ref = a[: h * s, : w * s].reshape(h, s, w, s).max(axis=(1, 3))
        np.testing.assert_array_equal(max_pool(a, s), ref)


def test_nms_and_iou():
    a, b, c = Detection((0, 0, 10, 10), 0.9), Detection((1, 1, 11, 11), 0.5), Detection((50, 50, 60, 60), 0.7)
    assert iou(a.bbox, a.bbox) == 1.0 and iou(a.bbox, c.bbox) == 0.0
    assert non_max_suppression([b, a, c]) == [a, c]


def test_bad_config_is_rejected():
    with pytest.raises(ValueError):
        ClassicalDetectorConfig(scales=(2,), background_window_px=(96, 320))
    with pytest.raises(ValueError):
        ClassicalDetectorConfig(object_size_m=(1.0, 0.3))


def test_coarse_background_still_finds_the_blob():
    depth, box = add_blob(ground(), 6.0, 250, 120)
    det = ClassicalDetector(config=ClassicalDetectorConfig(background_pool=2))
    dets = det.detect(frame(noisy(depth, np.random.default_rng(11))))
    assert len(dets) == 1 and iou(dets[0].bbox, box) >= 0.5


def test_a_component_spanning_two_depths_keeps_its_near_layer():
    small = np.zeros((40, 60), np.float32)
    small[5:30, 10:40] = 1.0 / 30.0   # a far structure (building) ...
    small[12:20, 36:48] = 1.0 / 5.0   # ... touched by a near drone
    mask = (small > 0).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    assert n == 2
    labels2, stats2, n2 = ClassicalDetector()._split_by_depth(small, labels.copy(), stats.copy(), n)
    assert n2 == 3 and stats2[1, cv2.CC_STAT_AREA] == 0
    assert np.array_equal(labels2 == 2, small == np.float32(1.0 / 5.0))
    assert tuple(stats2[2, :4]) == (36, 12, 12, 8)
    off = ClassicalDetector(config=ClassicalDetectorConfig(split_depth_ratio=1.0))
    assert off._split_by_depth(small, labels.copy(), stats.copy(), n)[2] == 2
