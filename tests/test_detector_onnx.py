"""The runtime ONNX detector with the shipped model (companion.detector_onnx)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.detector import Detector, iou, non_max_suppression
from companion.detector_onnx import DEFAULT_MODEL, ModelError, OnnxDetector, nms_boxes
from companion.frames import R_from_euler
from companion.types import DepthFrame, Detection, Pose, camera_preset
from sitl.drones import DroneInstance
from sitl.render import DepthRenderer
from sitl.scene import Ground
from sitl.stereo import StereoNoiseModel


@pytest.fixture(scope="module")
def detector():
    return OnnxDetector(DEFAULT_MODEL, intra_op_threads=1)


def _render(camera, model="hex", p_ned=(8.0, 0.5, -5.0), seed=0):
    """A host level at 5 m looking north over open ground; one drone of `model` (not trained on)."""
    r = DepthRenderer(camera)
    pose = Pose(0, np.array([0.0, 0.0, -5.0]), np.eye(3))
    drones = [DroneInstance(model, np.array(p_ned), R_from_euler(0.1, -0.1, 0.7))] if model else []
    f = r.render((Ground(0.0),), pose, drones)
    depth = StereoNoiseModel().apply(f, camera, np.random.default_rng(seed))
    return DepthFrame(t_ns=0, depth_m=depth, camera=camera), (f.drones[0].bbox if model else None)


def test_missing_model_names_the_path(tmp_path):
    with pytest.raises(ModelError, match=str(tmp_path / "none.onnx")):
        OnnxDetector(tmp_path / "none.onnx")


def test_corrupt_model_names_the_path(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x01garbage" * 10)
    with pytest.raises(ModelError, match="bad.onnx"):
        OnnxDetector(bad)


def test_unavailable_providers_are_a_clear_error():
    with pytest.raises(ModelError, match="execution providers"):
        OnnxDetector(DEFAULT_MODEL, providers=("NoSuchExecutionProvider",))


def test_implements_the_detector_interface_and_reads_metadata(detector):
    assert isinstance(detector, Detector)
    assert detector.encoding in ("inv1", "invs2d", "u8x3")
    assert detector.stride > 0 and detector.multiple % detector.stride == 0


def test_finds_the_training_model_against_the_sky(detector):
    frame, truth = _render(camera_preset("zed-vga"), model="quad")
    dets = detector.detect(frame)
    assert dets, "no detection of a quad at 8 m against the sky"
    best = max(dets, key=lambda d: iou(d.bbox, truth))
    assert iou(best.bbox, truth) >= 0.5 and best.confidence >= detector.confidence


def test_finds_a_held_out_model_at_a_lower_threshold(detector):
    # Held-out airframes score lower than the quad (see MODEL_CARD.md): a hex at 12 m.
    frame, truth = _render(camera_preset("zed-vga"), model="hex", p_ned=(12.0, 0.5, -5.5))
    dets = detector.detect_all(frame, 0.3)
    assert dets and max(iou(d.bbox, truth) for d in dets) >= 0.5


def test_no_drone_no_detection(detector):
    frame, _ = _render(camera_preset("zed-vga"), model=None)
    assert detector.detect(frame) == []


def test_other_camera_boxes_are_in_its_pixels(detector):
    cam = camera_preset("zed-hd720")
    frame, truth = _render(cam, model="quad", p_ned=(10.0, -1.0, -5.5))
    dets = detector.detect(frame)
    assert dets and max(iou(d.bbox, truth) for d in dets) >= 0.5
    assert all(0 <= d.bbox[0] < d.bbox[2] <= cam.width and 0 <= d.bbox[1] < d.bbox[3] <= cam.height
               for d in dets)


def test_floor_gives_a_superset_sorted_after_nms(detector):
    frame, _ = _render(camera_preset("zed-vga"))
    low = detector.detect_all(frame, 0.05)
    high = detector.detect(frame)
    assert {d.bbox for d in high} <= {d.bbox for d in low}
    assert all(d.confidence >= 0.05 for d in low)


@pytest.mark.parametrize("depth", [
    np.zeros((376, 672), np.float32),
    np.full((376, 672), np.nan, np.float32),
    np.zeros((10, 10), np.float32),
    np.ones((376, 672, 3), np.float32),
    np.full((376, 672), "x"),
])
def test_bad_frames_are_skipped_with_a_log(detector, depth, caplog):
    cam = camera_preset("zed-vga")
    with caplog.at_level(logging.WARNING, logger="companion.detector_onnx"):
        assert detector.detect(DepthFrame(t_ns=0, depth_m=depth, camera=cam)) == []
    assert "skipped" in caplog.text


def test_same_frame_same_boxes(detector):
    frame, _ = _render(camera_preset("zed-vga"), seed=3)
    assert detector.detect(frame) == detector.detect(frame)


def test_calibration_is_monotonic_and_optional(detector):
    p = np.linspace(0.01, 0.99, 50)
    q = detector.calibrate(p)
    assert np.all(np.diff(q) > 0) and np.all((q > 0) & (q < 1))
    raw = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1, calibrated=False)
    np.testing.assert_array_equal(raw.calibrate(p), p)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 60), st.integers(0, 60), st.integers(1, 30), st.integers(1, 30),
                          st.floats(0.01, 1.0)), max_size=25),
       st.sampled_from([0.3, 0.5, 0.7]))
def test_vectorised_nms_matches_the_shared_one(raw, thr):
    # Distinct confidences: ties may be broken differently, both answers being right.
    boxes = [((x, y, x + w, y + h), c + 1e-6 * i) for i, (x, y, w, h, c) in enumerate(raw)]
    ours = nms_boxes(boxes, thr)
    ref = non_max_suppression([Detection(b, c) for b, c in boxes], thr)
    assert [(d.bbox, d.confidence) for d in ref] == ours


def test_size_aware_calibration_is_increasing_in_score_and_its_raw_floor_is_safe(detector):
    """With a size term, confidence still rises with the heat peak at every size, and no peak below the
    raw floor can reach the confidence floor at any box size up to the whole image."""
    sized = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1)
    sized._cal = (2.5, -1.0, 0.4, 30.0)
    p = np.linspace(0.01, 0.99, 50)
    for size in (1.0, 10.0, 30.0, 300.0):
        assert np.all(np.diff(sized.calibrate(p, size)) > 0)
    assert sized.calibrate(np.array([0.3]), 200.0)[0] > sized.calibrate(np.array([0.3]), 20.0)[0]
    wh = (672, 376)
    for floor in (0.05, 0.4, 0.7):
        raw_floor = sized._raw_floor(floor, wh)
        just_below = np.nextafter(raw_floor, 0.0)
        assert sized.calibrate(np.array([just_below]), np.sqrt(wh[0] * wh[1]))[0] < floor + 1e-9
        assert sized.calibrate(np.array([raw_floor]), np.sqrt(wh[0] * wh[1]))[0] == pytest.approx(floor)


@pytest.mark.parametrize("model,seed", [("hex", 0), ("quad", 1), ("vtol", 2), ("octo", 3)])
def test_skipping_boxes_that_cannot_reach_the_floor_changes_no_output(detector, model, seed):
    frame, _ = _render(camera_preset("zed-vga"), model=model, p_ned=(6.0 + 2 * seed, 0.5, -5.0), seed=seed)
    every = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1)
    every._may_reach = lambda boxes, floors, wh: list(range(len(boxes)))  # refine every candidate
    for floor in (0.05, 0.3, 0.7):
        assert detector.candidates(frame, floor) == every.candidates(frame, floor)
        assert detector.detect_all(frame, floor) == every.detect_all(frame, floor)


# --- cues: regions where a track expects its drone (companion.cues) ---------------------------
def _grown(box, k=20):
    return (max(0, box[0] - k), max(0, box[1] - k), box[2] + k, box[3] + k)


def test_a_cued_detector_without_cues_is_the_detector(detector):
    from companion.detector import CuedDetector

    assert isinstance(detector, CuedDetector)
    frame, _ = _render(camera_preset("zed-vga"), model="hex", p_ned=(12.0, 0.5, -5.5))
    assert detector.detect_cued(frame, []) == detector.detect(frame)


def test_a_cue_away_from_the_drone_changes_nothing_outside_it(detector):
    from companion.detector_onnx import centred_in

    frame, _ = _render(camera_preset("zed-vga"), model="quad")
    cue = (0, 0, 120, 80)  # top left: sky
    plain = detector.detect(frame)
    cued = detector.detect_cued(frame, [cue])
    assert [d for d in cued if not centred_in(d.bbox, [cue])] == plain
    assert all(d.confidence >= detector.cue_confidence for d in cued)


def test_a_cue_on_the_drone_lets_a_weaker_box_through_and_keeps_every_plain_one():
    strict = OnnxDetector(DEFAULT_MODEL, intra_op_threads=1, confidence=0.999, cue_confidence=0.05)
    frame, truth = _render(camera_preset("zed-vga"), model="hex", p_ned=(12.0, 0.5, -5.5))
    assert not any(iou(d.bbox, truth) >= 0.5 for d in strict.detect(frame))
    cued = strict.detect_cued(frame, [_grown(truth)])
    assert any(iou(d.bbox, truth) >= 0.5 for d in cued)
    assert set(strict.detect(frame)) <= set(cued)


def test_cued_candidates_are_a_superset_searched_deeper_only_inside_the_cue(detector):
    frame, truth = _render(camera_preset("zed-vga"), model="hex", p_ned=(12.0, 0.5, -5.5))
    floor = detector.candidate_floor
    plain = detector.candidates(frame, floor)
    cue = _grown(truth)
    cued = detector.candidates(frame, floor, [cue], cue_floor=1e-4)
    assert set(plain) <= set(cued)
    extra = set(cued) - set(plain)
    assert all(c >= 1e-4 for _, c in extra)


def test_cue_cells_cover_the_cells_a_region_touches():
    from companion.detector_onnx import cue_cells
    from models.encoding import GridSpec

    grid = GridSpec(pool=2, stride=4)  # 8 px a cell
    inside = cue_cells((10, 20), grid, [(9, 0, 17, 8), (500, 500, 600, 600)])
    assert inside.sum() == 2 and inside[0, 1] and inside[0, 2]
    assert not cue_cells((10, 20), grid, []).any()


def test_a_cue_adds_its_best_weak_box_only_when_it_holds_no_reported_one():
    from companion.detector_onnx import cued_report

    cue_a, cue_b = (0, 0, 100, 100), (200, 0, 300, 100)
    dets = [Detection((210, 10, 230, 30), 0.6),  # reported, in cue b: b adds nothing
            Detection((10, 10, 30, 30), 0.15), Detection((12, 12, 32, 32), 0.12),  # cue a's weak ones
            Detection((220, 20, 240, 40), 0.15),  # weak, in cue b
            Detection((400, 10, 420, 30), 0.15),  # weak, in no cue
            Detection((50, 50, 60, 60), 0.05)]  # below the cue's threshold
    out = cued_report(dets, [cue_a, cue_b], 0.2, 0.1)
    assert out == [dets[0], dets[1]]
    assert cued_report(dets, [], 0.2, 0.1) == [dets[0]]
