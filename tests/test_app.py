"""The Companion's stage steps without threads: bad frames are skipped with a reason, a
decision becomes MAVLink, and the threaded loop survives a stage that throws."""

import time

import numpy as np

from avoidance.planner import Avoider
from companion.app import Companion, CompanionConfig, TrackSet
from companion.detector_classical import ClassicalDetector
from companion.frames import R_from_euler
from companion.handover import Handover
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.tracker import Tracker
from companion.types import DepthFrame, Pose, Track, VehicleState, camera_preset

CAM = camera_preset("zed-vga")


class FakeLink:
    def __init__(self):
        self.sent = []
        self.vehicle = VehicleState(0, np.array([0.0, 0, -6]), np.array([2.0, 0, 0]),
                                    R_from_euler(0, 0, 0), armed=True, landed=False,
                                    mode="AUTO.MISSION", autopilot="px4")

    def __getattr__(self, name):
        if name.startswith("send_") or name == "set_mode_async":
            return lambda *a, **k: self.sent.append((name, a, k))
        raise AttributeError(name)


def _companion(link, capture=lambda t: None, output="velocity"):
    return Companion(link=link, capture=capture, detector=ClassicalDetector(), localizer=Localizer(),
                     tracker=Tracker(), avoider=Avoider(), handover=Handover(autopilot="px4"),
                     intent=MissionIntent([(60, 0, -6)]), config=CompanionConfig(output=output))


def _frame(depth):
    return DepthFrame(1, depth, CAM, Pose(1, np.zeros(3), np.eye(3)))


def test_bad_frames_are_skipped_with_a_reason():
    c = _companion(FakeLink())
    bad = [np.zeros((10, 10), np.float32), np.full((376, 672), np.nan, np.float32),
           np.zeros((376, 672), np.float32), np.zeros((376, 672, 3), np.float32),
           np.full((376, 672), "x", dtype=object)]
    for d in bad:
        assert c.perceive(_frame(d)) is None
    assert c.counters.frames_skipped == len(bad)
    assert len(c.counters.skip_reasons) == len(bad)
    assert c.counters.frames == 0


def test_good_frame_with_a_close_blob_is_detected_and_localized():
    depth = np.full((376, 672), 30.0, np.float32)
    depth[180:200, 320:350] = 5.0
    p = _companion(FakeLink()).perceive(_frame(depth))
    assert p is not None and p.n_detections >= 1
    z = [t.p_cam_m[2] for t in p.targets]
    assert min(abs(np.array(z) - 5.0)) < 0.5


def test_head_on_track_becomes_setpoints_sectors_and_notices():
    link = FakeLink()
    c = _companion(link)
    track = Track(1, 0, np.array([12.0, 0, -6, -2, 0, 0]), np.eye(6) * 0.05, confirmed=True, hits=10)
    ts = TrackSet(0, (track,))
    for k in range(40):  # 2 s at 20 Hz: beyond the PX4 pre-stream
        t = k * 50_000_000
        c.act(t, link.vehicle, c.decide(t, link.vehicle, ts))
    names = [s[0] for s in link.sent]
    assert "send_obstacle_distance" in names
    assert "send_velocity_ned" in names
    assert ("set_mode_async", ("OFFBOARD",), {}) in link.sent
    assert "send_collision" in names
    texts = [s[1][0] for s in link.sent if s[0] == "send_statustext"]
    assert any("threat 1" in t for t in texts)
    od = next(s for s in link.sent if s[0] == "send_obstacle_distance")
    assert od[1][0][0] < 1200  # the intruder ahead is in sector 0, closer than 12 m


def test_threads_survive_a_capture_that_throws():
    calls = {"n": 0}

    def capture(t):
        calls["n"] += 1
        raise RuntimeError("camera unplugged")

    c = _companion(FakeLink(), capture=capture)
    c.start()
    time.sleep(0.5)
    c.stop()
    errors = c.summary()["stage_errors"]
    assert calls["n"] >= 2 and errors["camera"] == calls["n"]
    assert all(v == 0 for k, v in errors.items() if k != "camera")


def test_frame_without_pose_is_localized_with_the_pose_at_capture_time():
    link = FakeLink()
    asked = []

    def pose_at(t_ns):
        asked.append(t_ns)
        return Pose(t_ns, np.array([100.0, 0, -6]), np.eye(3))

    link.pose_at = pose_at
    depth = np.full((376, 672), 30.0, np.float32)
    depth[180:200, 320:350] = 5.0
    frame = DepthFrame(123_000_000, depth, CAM, None)
    p = _companion(link).perceive(frame)
    assert asked == [123_000_000]
    # camera looks along body x = north with identity attitude: 5 m ahead of N = 100
    assert any(abs(t.p_ned_m[0] - 105.0) < 0.6 for t in p.targets)


def test_field_of_view_follows_the_camera_and_its_mount():
    from companion.frames import R_from_euler

    c = _companion(FakeLink())
    assert c._fov_deg() == (-45.0, 45.0)  # camera unknown
    c.camera = CAM
    left, right = c._fov_deg()
    assert abs(left + 43.8) < 0.1 and abs(right - 43.8) < 0.1  # ZED VGA: atan(336 / 350.4)
    yawed = CAM.with_mount(R_from_euler(0, 0, np.deg2rad(90)) @ CAM.R_body_cam, np.zeros(3))
    c.camera = yawed  # looking right
    left, right = c._fov_deg()
    assert abs(left - 46.2) < 0.1 and abs(right - 133.8) < 0.1


class CueRecorder(ClassicalDetector):
    """A classical detector that also takes cues and remembers what it was given."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def detect_cued(self, frame, cues):
        self.calls.append(list(cues))
        return self.detect(frame)


def _cued_companion(detector, cued=True, recorder=None):
    return Companion(link=FakeLink(), capture=lambda t: None, detector=detector, localizer=Localizer(),
                     tracker=Tracker(), avoider=Avoider(), handover=Handover(autopilot="px4"),
                     intent=MissionIntent([(60, 0, -6)]), recorder=recorder,
                     config=CompanionConfig(output="velocity", cued_detection=cued))


def test_live_tracks_cue_the_detector_in_the_next_frame():
    depth = np.full((376, 672), 30.0, np.float32)
    depth[180:200, 320:350] = 5.0
    ahead = Track(1, 1, np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.eye(6) * 0.05, hits=1)
    det = CueRecorder()
    c = _cued_companion(det)
    c.perceive(_frame(depth), cue_tracks=[ahead])
    ((cue,),) = det.calls  # one track, one cue, around the image centre (the track is dead ahead)
    assert cue[0] < CAM.cx < cue[2] and cue[1] < CAM.cy < cue[3]
    c.perceive(_frame(depth), cue_tracks=[])  # no track, no cue: the plain detector
    assert len(det.calls) == 1
    c.tracksets.put(TrackSet(1, (ahead,)))  # as the threads run: the newest track set cues
    c.perceive(_frame(depth))
    assert len(det.calls) == 2
    c.perceive(_frame(depth), cues=[(0, 0, 10, 10)])  # given cues (a replay's) are used as they are
    assert det.calls[-1] == [(0, 0, 10, 10)]


def test_cues_can_be_turned_off_and_a_plain_detector_is_never_cued():
    depth = np.full((376, 672), 30.0, np.float32)
    ahead = Track(1, 1, np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.eye(6) * 0.05, hits=1)
    det = CueRecorder()
    _cued_companion(det, cued=False).perceive(_frame(depth), cue_tracks=[ahead])
    assert det.calls == []
    plain = _cued_companion(ClassicalDetector())
    assert plain.cues_for(_frame(depth), _frame(depth).pose, [ahead]) == []
