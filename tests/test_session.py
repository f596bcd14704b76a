"""Session wiring: the detector's operating point in the loop, and that replays rebuild it."""

from avoidance.planner import AvoidanceConfig
from companion.replay import build_replay_companion, session_info
from companion.session import TRACKING_CONFIDENCE, make_detector


def test_onnx_detector_in_the_loop_runs_at_the_tracking_confidence():
    assert make_detector("onnx").confidence == TRACKING_CONFIDENCE
    assert make_detector("onnx", confidence=0.55).confidence == 0.55


def test_replay_rebuilds_the_recorded_confidence():
    info = session_info(detector="onnx", model_path=None, confidence=0.33, output="velocity", camera_hz=10.0,
                        avoidance=AvoidanceConfig(), mission_ned_m=[[10.0, 0.0, -5.0]], cruise_speed_m_s=2.0)
    comp, _ = build_replay_companion(info)
    assert comp.detector.confidence == 0.33


def test_providers_reach_the_detector_and_pick_its_network():
    import argparse

    import pytest

    from companion.detector_onnx import FLOAT_MODEL, default_model, parse_providers
    from companion.session import add_detector_arguments

    ap = argparse.ArgumentParser()
    add_detector_arguments(ap)
    assert ap.parse_args([]).providers == ("CPUExecutionProvider",)
    gpu = ap.parse_args(["--providers", "CUDAExecutionProvider, CPUExecutionProvider"]).providers
    assert gpu == ("CUDAExecutionProvider", "CPUExecutionProvider")
    with pytest.raises(argparse.ArgumentTypeError, match="at least one"):
        parse_providers(" , ")
    det = make_detector("onnx", providers=gpu)  # CUDA absent here: skipped, the float network on CPU
    assert det.providers == gpu and det.model_path == FLOAT_MODEL
    assert make_detector("onnx").model_path == default_model()


def test_no_cues_reaches_the_companion_config():
    import argparse

    from companion.session import SessionOptions, add_detector_arguments

    ap = argparse.ArgumentParser()
    add_detector_arguments(ap)
    assert ap.parse_args([]).cued_detection is True
    assert ap.parse_args(["--no-cues"]).cued_detection is False
    assert SessionOptions().cued_detection is True


def test_a_flight_log_records_the_threshold_the_detector_ran_at(tmp_path):
    """A default threshold is written out, so a replay after the default changes runs the same."""
    from companion.session import SessionOptions, make_recorder
    from sitl.scenario import get_scenario

    scenario = get_scenario("head-on", 1)
    for opts, want in ((SessionOptions(log_dir=str(tmp_path / "a")), TRACKING_CONFIDENCE),
                       (SessionOptions(confidence=0.55, log_dir=str(tmp_path / "b")), 0.55),
                       (SessionOptions(detector="classical", log_dir=str(tmp_path / "c")), None)):
        recorder = make_recorder(object(), scenario, opts)
        try:
            assert recorder.session["confidence"] == want
            assert recorder.session["depth_source"] == "model"
        finally:
            recorder.close()
