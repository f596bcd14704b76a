"""Scoring rules of companion.eval_detector (FRAMESET.md) on hand-made frames and detectors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion import eval_detector as ev
from companion.frameset import DroneLabel, read_predictions, write_camera, write_frame
from companion.types import Detection, camera_preset

BOX_A = (100, 100, 120, 110)
BOX_B = (300, 200, 310, 205)


def _frame(name, gt, preds, ignore=(), distractors=False, depth=None):
    depth = np.full((376, 672), 30.0, np.float32) if depth is None else depth
    return ev.score_frame(name, depth, list(gt), list(preds), list(ignore), distractors)


def test_match_is_greedy_by_confidence_and_one_to_one():
    gt = [BOX_A]
    preds = [((100, 100, 119, 110), 0.6), ((101, 100, 120, 110), 0.9)]
    assert ev.match(gt, preds) == [None, 0]


def test_match_needs_iou_half():
    gt = [(0, 0, 10, 10)]
    assert ev.match(gt, [((5, 0, 15, 10), 0.9)]) == [None]  # IoU 1/3
    assert ev.match(gt, [((0, 0, 10, 20), 0.9)]) == [0]  # IoU 1/2


def test_summary_precision_recall_bins_and_models():
    frames = [
        _frame("a", [(BOX_A, 3.0, "quad"), (BOX_B, 17.0, "hex")], [(BOX_A, 0.95), (BOX_B, 0.5)]),
        _frame("b", [(BOX_A, 12.0, "hex")], [((400, 10, 420, 20), 0.8)]),
        _frame("c", [], [], distractors=True),
    ]
    s = ev.summarize(frames, 0.7)
    assert (s["tp"], s["fp"], s["drones"]) == (1, 1, 3)
    assert s["precision"] == 0.5 and s["recall"] == pytest.approx(1 / 3, abs=1e-4)
    assert s["by_range_m"]["0-5"] == {"drones": 1, "recall": 1.0, "precision": 1.0}
    assert s["by_range_m"]["15-20"]["recall"] == 0.0
    assert s["by_range_m"]["10-15"]["recall"] == 0.0
    # The false positive sits on 30 m background: outside every bin.
    assert s["by_range_m"]["10-15"]["precision"] is None
    assert s["by_model"] == {"hex": {"drones": 2, "recall": 0.0}, "quad": {"drones": 1, "recall": 1.0}}
    assert s["frame_precision"] == 0.5 and s["frame_recall"] == 0.5
    assert s["fp_per_negative_frame"] == 0.0 and s["negative_frames_with_distractors"] == 1
    # At a lower threshold the 0.5 box counts.
    assert ev.summarize(frames, 0.3)["by_range_m"]["15-20"]["recall"] == 1.0


def test_unmatched_box_takes_the_bin_of_its_depth():
    depth = np.full((376, 672), 30.0, np.float32)
    depth[10:20, 400:420] = 7.0
    f = _frame("b", [], [((400, 10, 420, 20), 0.8)], depth=depth)
    s = ev.summarize([f], 0.7)
    assert s["by_range_m"]["5-10"]["precision"] == 0.0
    assert s["fp_per_negative_frame"] == 1.0


def test_boxes_inside_ignore_regions_are_neither_tp_nor_fp():
    f = _frame("a", [], [((50, 50, 60, 60), 0.9)], ignore=[(48, 48, 62, 62)])
    s = ev.summarize([f], 0.7)
    assert s["fp"] == 0 and s["fp_per_negative_frame"] == 0.0


def test_average_precision_perfect_and_half():
    perfect = [_frame("a", [(BOX_A, 3.0, "quad")], [(BOX_A, 0.9)])]
    assert ev.average_precision(perfect)[0] == pytest.approx(1.0)
    # A false positive ranked above the only true positive: AP = 1/2.
    half = [_frame("a", [(BOX_A, 3.0, "quad")], [(BOX_A, 0.5), (BOX_B, 0.9)])]
    assert ev.average_precision(half)[0] == pytest.approx(0.5)
    assert ev.average_precision([_frame("a", [], [])])[0] == 0.0


class _Oracle:
    """Finds exactly the labelled boxes of a frame-set, looked up by depth fingerprint."""

    def __init__(self, boxes_by_key):
        self.boxes_by_key = boxes_by_key

    def detect(self, frame):
        key = round(float(frame.depth_m[0, 0]), 2)
        return [Detection(b, 0.9) for b in self.boxes_by_key.get(key, [])]


def _write_set(tmp_path):
    cam = camera_preset("zed-vga")
    write_camera(tmp_path, cam)
    boxes = {}
    for i in range(4):
        d = np.full((cam.height, cam.width), 10.0 + i, np.float32)
        labels = [DroneLabel(BOX_A, (0.0, 0.0, 4.0 + 4 * i), "hex")] if i < 3 else []
        write_frame(tmp_path, f"{i:06d}", d, labels, extra={"distractors": ["bird"]} if i == 3 else None)
        boxes[10.0 + i] = [BOX_A] if i < 3 else []
    return boxes


def test_evaluate_runs_a_detector_over_a_frameset(tmp_path):
    boxes = _write_set(tmp_path)
    preds: dict = {}
    r = ev.evaluate(tmp_path, _Oracle(boxes), predictions=preds)
    assert r["precision"] == 1.0 and r["recall"] == 1.0 and r["ap50"] == pytest.approx(1.0)
    assert r["negative_frames_with_distractors"] == 1
    assert r["latency_ms"]["median"] >= 0.0
    assert sorted(preds) == ["000000", "000001", "000002", "000003"] and preds["000003"] == []


def test_cli_writes_predictions_plot_and_json(tmp_path, capsys, monkeypatch):
    boxes = _write_set(tmp_path / "set")
    monkeypatch.setattr(ev, "_make_detector", lambda *a: _Oracle(boxes))
    pred_path, plot = tmp_path / "p.json", tmp_path / "pr.png"
    rc = ev.main([str(tmp_path / "set"), "--json", "--predictions", str(pred_path), "--plot", str(plot)])
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["recall"] == 1.0 and report["detector"] == "onnx"
    assert plot.stat().st_size > 1000
    assert read_predictions(pred_path)["000000"] == [{"bbox": list(BOX_A), "confidence": 0.9}]


def test_cli_reports_a_missing_frameset(tmp_path, capsys):
    assert ev.main([str(tmp_path / "nope"), "--detector", "classical"]) == 2
    assert "missing" in capsys.readouterr().err


def test_depth_visible_recall_counts_only_drones_the_depth_map_shows():
    frames = [
        ev.score_frame("a", np.full((376, 672), 30.0, np.float32),
                       [(BOX_A, 3.0, "quad"), (BOX_B, 12.0, "quad")], [(BOX_A, 0.9)], [], False,
                       [True, False]),
        _frame("b", [(BOX_A, 12.0, "quad")], []),  # no mask: not judged
    ]
    s = ev.summarize(frames, 0.7)
    assert s["recall"] == pytest.approx(1 / 3, abs=1e-4)
    dv = s["depth_visible"]
    assert (dv["judged"], dv["drones"], dv["visible_share"], dv["recall"]) == (2, 1, 0.5, 1.0)
    assert dv["by_range_m"]["0-5"] == {"drones": 1, "recall": 1.0}
    assert dv["by_range_m"]["10-15"] == {"drones": 0, "recall": None}
    assert "depth_visible" not in ev.summarize(frames[1:], 0.7)


def test_evaluate_judges_visibility_from_the_segmentation_mask(tmp_path):
    cam = camera_preset("zed-vga")
    write_camera(tmp_path, cam)
    x0, y0, x1, y1 = BOX_A
    for i, drone_depth in enumerate((4.0, 0.0)):  # frame 1: the drone left no depth
        d = np.zeros((cam.height, cam.width), np.float32)
        d[y0:y1, x0:x1] = drone_depth
        seg = np.zeros(d.shape, np.uint8)
        seg[y0:y1, x0:x1] = 1
        write_frame(tmp_path, f"{i:06d}", d, [DroneLabel(BOX_A, (0.0, 0.0, 4.0))], seg=seg)
    r = ev.evaluate(tmp_path, _Oracle({}))
    assert r["depth_visible"]["judged"] == 2 and r["depth_visible"]["drones"] == 1
    assert r["depth_visible"]["recall"] == 0.0


def test_providers_pick_the_network_it_scores():
    from companion.detector_onnx import FLOAT_MODEL, default_model
    from companion.eval_detector import _make_detector

    gpu = ("CUDAExecutionProvider", "CPUExecutionProvider")  # CUDA absent here: skipped
    assert _make_detector("onnx", None, 1, "auto", gpu).model_path == FLOAT_MODEL
    assert _make_detector("onnx", None, 1).model_path == default_model()


def test_the_report_names_the_files_it_scored(tmp_path, capsys):
    from companion.detector_onnx import default_model
    from companion.verifier import DEFAULT_VERIFIER
    from sitl.dataset import make_frameset

    make_frameset(tmp_path / "fs", frames=2, seed=5, progress=False)
    argv = [str(tmp_path / "fs"), "--json", "--threads", "1", "--plot", str(tmp_path / "pr.png")]
    assert ev.main(argv) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["model"] == str(default_model()) and report["verifier"] == str(DEFAULT_VERIFIER)
