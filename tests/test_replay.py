"""Replay: a recorded lockstep flight replays exactly, a changed detector is a visible diff."""

from __future__ import annotations

import json
import shutil
from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidance.planner import Avoider
from companion.app import Companion, CompanionConfig, Perceived, TrackSet
from companion.camera_sim import ScenarioClock, SimCameraSource
from companion.detector_classical import ClassicalDetector, ClassicalDetectorConfig
from companion.flightlog import FlightLogReader, FlightLogWriter, decode_depth_png, encode_depth_png
from companion.handover import Handover
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.mission_client import arm_and_takeoff, start_mission, upload_mission
from companion.replay import build_replay_companion, compare, main, replay, session_info
from companion.session import loop_confidence, make_detector
from companion.tracker import Tracker
from companion.types import Detection, Target, VehicleState
from sitl.lockstep import LockstepOptions, LockstepWorld
from sitl.scenario import IntruderPath, Scenario, default_scene

NS = 1_000_000_000


def _close_head_on() -> Scenario:
    """head-on, but the intruder starts 14 m ahead so it is seen from the first frame."""
    alt = 4.0
    intruder = IntruderPath(model="quad", t_s=(0.0, 20.0),
                            p_ned_m=((14.0, 0.0, -alt), (-26.0, 0.0, -alt)))
    return Scenario(name="close-head-on", scene=default_scene(np.random.default_rng(3)),
                    takeoff_alt_m=alt, mission_ned_m=((40.0, 0.0, -alt),), cruise_speed_m_s=2.0,
                    intruders=(intruder,), duration_s=20.0)


def _to_millimetres(frame):
    """What the log keeps of a frame; recording it live makes live and replay see the same depth."""
    if frame is None:
        return None
    return replace(frame, depth_m=decode_depth_png(encode_depth_png(frame.depth_m)))


def record_lockstep(log_dir, *, seconds: float, seed: int = 0, detector: str = "classical") -> Companion:
    """Fly `seconds` of the encounter after mission start, as sitl.lockstep does (camera
    15 Hz, 0.12 s perception latency, avoidance and output 20 Hz, the newest track set cueing
    the detector), recording a flight log."""
    scenario = _close_head_on()
    opts = LockstepOptions(detector=detector)
    world = LockstepWorld(scenario, opts)
    link = world.link
    clock = ScenarioClock()
    source = SimCameraSource(scenario=scenario, pose_at=link.pose_at, clock=clock,
                             rng=np.random.default_rng(seed))
    info = session_info(detector=detector, model_path=None, output="velocity", camera_hz=15.0,
                        avoidance=opts.avoidance, mission_ned_m=list(scenario.mission_ned_m),
                        cruise_speed_m_s=scenario.cruise_speed_m_s,
                        confidence=loop_confidence(detector, None))
    recorder = FlightLogWriter(log_dir, session=info, rotate_s=1.0, drop_frames=False)
    link.add_raw_tap(recorder.raw_tap)
    comp = Companion(link=link, capture=lambda t: _to_millimetres(source.capture(t)),
                     detector=make_detector(detector), localizer=Localizer(), tracker=Tracker(),
                     avoider=Avoider(opts.avoidance), handover=Handover(autopilot="px4"),
                     intent=MissionIntent(list(scenario.mission_ned_m),
                                          cruise_speed_m_s=scenario.cruise_speed_m_s),
                     config=CompanionConfig(output="velocity", avoidance=opts.avoidance),
                     clock_ns=lambda: world.t_ns, recorder=recorder)
    assert link.wait_heartbeat(timeout_s=5.0)
    upload_mission(link, list(scenario.mission_ned_m), speed_m_s=scenario.cruise_speed_m_s)
    arm_and_takeoff(link, scenario.takeoff_alt_m)
    start_mission(link)
    t_end = world.t_ns + int(seconds * NS)
    cam_dt, step_dt, latency = NS // 15, NS // 20, int(0.12 * NS)
    next_cam = next_step = world.t_ns
    pending: deque = deque()
    trackset: TrackSet | None = None
    decision = None
    while world.t_ns < t_end:
        t = world.t_ns
        vehicle = link.vehicle
        clock.observe(vehicle, t)
        if t >= next_cam:
            next_cam += cam_dt
            frame = comp.capture(t)
            cue_tracks = trackset.tracks if trackset is not None else ()
            p = comp.perceive(frame, cue_tracks) if frame is not None else None
            if p is not None:
                pending.append((t + latency, p))
        while pending and pending[0][0] <= t:
            trackset = comp.track(pending.popleft()[1])
        if vehicle is not None and t >= next_step:
            next_step += step_dt
            decision = comp.decide(t, vehicle, trackset)
            comp.act(t, vehicle, decision)
        world.advance(opts.physics_dt_s)
    recorder.close()
    return comp


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("flight") / "log"
    comp = record_lockstep(log_dir, seconds=2.0)
    return log_dir, comp


def test_replay_reproduces_the_recorded_flight_exactly(flight):
    log_dir, live = flight
    result = replay(str(log_dir), diff=True, rtol=0.0, atol=0.0)
    assert result.n_differences == 0, [str(d) for d in result.differences[:5]]
    s = result.summary
    assert s["files"] >= 2  # rotated at 1 s: the replay crosses a file boundary
    assert s["frames"] == live.counters.frames > 20
    assert s["detections"] == live.counters.detections > 0
    assert s["confirmed_tracks"] >= 1 and s["max_confirmed_tracks"] == live.counters.max_confirmed_tracks
    assert s["threat_decisions"] == live.counters.threat_decisions > 0
    assert s["setpoints"] == live.counters.setpoints_sent > 0
    assert s["missing_inputs"] == 0 and s["log_damage"] == 0


def test_a_cued_onnx_flight_replays_exactly_on_its_recorded_cues(tmp_path):
    log_dir = tmp_path / "log"
    live = record_lockstep(log_dir, seconds=2.0, detector="onnx")
    cues = [m.value.cues for m in FlightLogReader(log_dir) if m.topic == "/detections"]
    assert cues and all(c is not None for c in cues)
    assert sum(bool(c) for c in cues) > len(cues) // 2  # the intruder's track cued most frames
    result = replay(str(log_dir), diff=True, rtol=0.0, atol=0.0)
    assert result.n_differences == 0, [str(d) for d in result.differences[:5]]
    assert result.summary["detections"] == live.counters.detections > 0
    assert result.summary["frames_without_detections_record"] == 0


def test_a_replay_written_as_a_log_replays_bit_exactly_again(flight, tmp_path):
    log_dir, _ = flight
    first = replay(str(log_dir), write_dir=str(tmp_path / "ref"))
    again = replay(str(tmp_path / "ref"), diff=True, rtol=0.0, atol=0.0)
    assert again.n_differences == 0
    assert again.summary["frames"] == first.summary["frames"]
    recorded = [m.value for m in FlightLogReader(log_dir).messages(["/tracks"])]
    rewritten = [m.value for m in FlightLogReader(tmp_path / "ref").messages(["/tracks"])]
    assert len(recorded) == len(rewritten) > 0
    for a, b in zip(recorded, rewritten, strict=True):
        assert a.t_ns == b.t_ns and [t.track_id for t in a.tracks] == [t.track_id for t in b.tracks]
        for ta, tb in zip(a.tracks, b.tracks, strict=True):
            np.testing.assert_array_equal(ta.x_ned, tb.x_ned)


def test_diff_flags_a_changed_detector_threshold(flight):
    log_dir, _ = flight
    strict = ClassicalDetector(config=replace(ClassicalDetectorConfig(), k_sigma=100.0))
    result = replay(str(log_dir), detector=strict, diff=True)
    assert result.n_differences > 0
    assert result.differences_by_topic["/detections"] > 0
    assert result.summary["detections"] == 0
    assert any(d.topic == "/detections" for d in result.differences)


def test_cli_exit_status_says_whether_behaviour_changed(flight, capsys):
    log_dir, _ = flight
    assert main([str(log_dir), "--diff", "--json", "--rtol", "0", "--atol", "0"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["diff"]["differences"] == 0 and out["frames"] > 0
    assert main([str(log_dir)]) == 0
    assert "replayed" in capsys.readouterr().out
    assert main([str(log_dir / "missing")]) == 2


def test_cli_diff_exits_1_on_a_change(flight, capsys, monkeypatch):
    log_dir, _ = flight
    import companion.replay as replay_mod

    real = replay_mod.build_replay_companion

    def stricter(session, **kw):
        comp, set_vehicle = real(session, **kw)
        comp.detector = ClassicalDetector(config=replace(ClassicalDetectorConfig(), k_sigma=100.0))
        return comp, set_vehicle

    monkeypatch.setattr(replay_mod, "build_replay_companion", stricter)
    assert main([str(log_dir), "--diff"]) == 1
    assert "differences" in capsys.readouterr().out


def test_replay_of_a_truncated_log_runs_to_the_damage(flight, tmp_path):
    log_dir, _ = flight
    damaged = tmp_path / "damaged"
    shutil.copytree(log_dir, damaged)
    last = sorted(damaged.glob("*.mcap"))[-1]
    with open(last, "r+b") as f:
        f.truncate(last.stat().st_size // 2)
    result = replay(str(damaged), diff=True, rtol=0.0, atol=0.0)
    assert result.summary["log_damage"] == 1 and result.log_skipped
    assert 0 < result.summary["frames"]
    # what was read replays as recorded: the damage loses data, it does not change behaviour
    assert result.n_differences == 0


def test_compare_tolerance_ignored_keys_and_non_finite():
    assert compare({"a": 1.0, "b": [1, 2]}, {"a": 1.0 + 1e-9, "b": [1, 2]}) == []
    assert compare({"a": 1.0}, {"a": 1.1}) == [(".a", 1.0, 1.1)]
    assert compare({"a": 1.0}, {"a": 1.1}, atol=0.2) == []
    assert compare({"x": "inf"}, {"x": "inf"}) == [] and compare({"x": "nan"}, {"x": "nan"}) == []
    assert compare({"x": "inf"}, {"x": 3.0}) == [(".x", "inf", 3.0)]
    assert compare([1, 2], [1, 2, 3]) == [("[len]", 2, 3)]
    assert compare({"text": "a"}, {"text": "b"}) == []  # free text is for people
    assert compare({"v": None}, {"v": [1.0]}) == [(".v", None, [1.0])]
    assert compare({"k": True}, {"k": 1}) == [(".k", True, 1)]
    assert compare({"a": 1}, {}) == [(".a", 1, "<missing>")]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=4),
    max_leaves=10)


@settings(max_examples=40, deadline=None)
@given(json_values)
def test_compare_finds_nothing_between_a_value_and_itself(v):
    assert compare(v, v, rtol=0.0, atol=0.0) == []


def _synthetic_session() -> dict:
    from avoidance.planner import AvoidanceConfig

    return session_info(detector="classical", model_path=None, output="velocity", camera_hz=15.0,
                        avoidance=AvoidanceConfig(), mission_ned_m=[[40.0, 0.0, -4.0]],
                        cruise_speed_m_s=2.0)


def _airborne(t_ns: int) -> VehicleState:
    return VehicleState(t_ns, np.array([2.0 * t_ns / NS, 0.0, -4.0]), np.array([2.0, 0.0, 0.0]), np.eye(3),
                        armed=True, landed=False, mode="AUTO.MISSION", autopilot="px4")


def test_an_output_step_stamped_before_its_decision_acts_on_it(tmp_path):
    """Threads: the output step reads the clock, then a decision stamped later lands in its slot."""
    session = _synthetic_session()
    comp, _ = build_replay_companion(session)
    with FlightLogWriter(tmp_path / "log", session=session) as w:
        comp.recorder = w
        for i in range(10):
            t_decide = i * 50_000_000 + 10_000_000
            v = _airborne(t_decide)
            d = comp.decide(t_decide, v, None)
            t_act = t_decide - 5_000_000
            w.write_act(t_act, v, comp.handover.step(t_act, v, d.command), command=d.command)
    result = replay(str(tmp_path / "log"), diff=True, rtol=0.0, atol=0.0)
    assert result.n_differences == 0
    assert result.summary["output_steps"] == 10 and result.summary["missing_inputs"] == 0
    assert result.summary["setpoints"] > 0  # PX4: the vehicle's velocity streams while idle


def test_a_tracker_update_whose_frame_was_dropped_gets_the_recorded_targets(tmp_path):
    session = _synthetic_session()
    comp, _ = build_replay_companion(session)
    with FlightLogWriter(tmp_path / "log", session=session) as w:
        comp.recorder = w
        for i in range(8):  # a target closing in; the frames themselves never reached the log
            t = i * 67_000_000
            p_ned = np.array([20.0 - 0.3 * i, 0.5, -4.0])
            target = Target(t, np.array([0.5, 0.0, 20.0 - 0.3 * i]), np.eye(3) * 0.05,
                            Detection((10, 10, 20, 16), 0.9), p_ned, np.eye(3) * 0.05)
            w.write_targets(t, i, [target])
            comp.track(Perceived(t, (target,), 1))
    result = replay(str(tmp_path / "log"), diff=True, rtol=0.0, atol=0.0)
    assert result.n_differences == 0
    assert result.summary["tracker_fed_recorded_targets"] == 8 and result.summary["confirmed_tracks"] == 1


def test_frames_whose_detections_record_is_lost_are_still_perceived(tmp_path):
    from companion.types import DepthFrame, Pose, camera_preset

    cam = camera_preset("zed-vga")
    depth = np.full((cam.height, cam.width), 30.0, np.float32)
    depth[180:200, 320:350] = 5.0
    with FlightLogWriter(tmp_path / "log", session=_synthetic_session(), drop_frames=False) as w:
        for i in range(40):  # frames alone: their /detections records never reached the log
            t = i * 67_000_000
            w.write_frame(DepthFrame(t, depth, cam, Pose(t, np.zeros(3), np.eye(3)), seq=i))
    result = replay(str(tmp_path / "log"))
    assert result.summary["frames"] == 40
    assert result.summary["frames_without_detections_record"] == 40
    assert result.summary["detections"] > 0


def test_a_session_log_holds_what_replay_rebuilds_the_companion_from(tmp_path):
    from avoidance.planner import AvoidanceConfig
    from companion.session import SessionOptions, make_recorder

    scenario = _close_head_on()
    world = LockstepWorld(scenario, LockstepOptions())
    opts = SessionOptions(output="obstacle-distance", detector="classical", seed=4,
                          avoidance=AvoidanceConfig(safety_radius_m=3.0), log_dir=str(tmp_path / "log"))
    recorder = make_recorder(world.link, scenario, opts)
    assert world.link.wait_heartbeat(timeout_s=5.0)  # the tap sees the autopilot's bytes
    recorder.write_tracks(world.t_ns, [])
    recorder.close()
    reader = FlightLogReader(tmp_path / "log")
    assert reader.session["detector"] == "classical" and reader.session["seed"] == 4
    comp, _ = build_replay_companion(reader.session)
    assert comp.config.output == "obstacle-distance"
    assert comp.avoider.config.safety_radius_m == 3.0
    assert comp.intent.cruise_speed_m_s == scenario.cruise_speed_m_s
    assert (tmp_path / "log" / "mavlink.tlog").stat().st_size > 0
    assert make_recorder(world.link, scenario, SessionOptions()) is None


@pytest.mark.slow
def test_companion_sim_log_replays_with_the_same_commands(tmp_path, capsys):
    """The threaded program end to end: record `companion sim`, replay it. Depth is logged
    to the millimetre, so numbers may differ slightly; the hand-over's actions should not."""
    from companion.sim_cli import main as sim_main

    log_dir = tmp_path / "log"
    assert sim_main(["--detector", "classical", "--log", str(log_dir), "--json", "--plot", ""]) == 0
    live = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    result = replay(str(log_dir), diff=True, rtol=1e-3, atol=1e-3)
    assert result.summary["missing_inputs"] == 0
    assert result.summary["threat_decisions"] == live["threat_decisions"]
    assert result.summary["setpoints"] == live["setpoints_sent"]
