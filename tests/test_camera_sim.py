"""The simulated camera's depth sources: the noise model, or real stereo matching of a rendered pair."""

from __future__ import annotations

import numpy as np
import pytest

from companion.camera_sim import ScenarioClock, SimCameraSource
from companion.frames import R_from_euler
from companion.types import Pose
from sitl.scenario import IntruderPath, Scenario, default_scene
from sitl.stereo_sgbm import DEPTH_SOURCES

ALT_M = 4.0
AHEAD_M = 6.0
BELOW_M = 1.5  # the textured ground lies behind it
SEED = 6  # a camera (matcher settings, textures) that matches this drone: of seeds 5-10, 1 of 6
# SGBM and 1 of 6 BM settings lost it entirely (a speckle window larger than the drone's blob, a wide
# block), as a real matcher can


def _scenario() -> Scenario:
    """An intruder hovering 6 m north of the host and 1.5 m below it, over the default scene."""
    intruder = IntruderPath(model="quad", t_s=(0.0,), p_ned_m=((AHEAD_M, 0.0, -ALT_M + BELOW_M),))
    return Scenario(name="hover-ahead", scene=default_scene(np.random.default_rng(3)), takeoff_alt_m=ALT_M,
                    mission_ned_m=((40.0, 0.0, -ALT_M),), cruise_speed_m_s=2.0, intruders=(intruder,),
                    duration_s=10.0)


def _source(depth_source: str, seed: int = SEED, yaw_deg: float = 0.0, **kw) -> SimCameraSource:
    pose = Pose(0, np.array([0.0, 0.0, -ALT_M]), R_from_euler(0.0, 0.0, np.deg2rad(yaw_deg)))  # 0: nose north
    clock = ScenarioClock()
    clock.start_at(0)
    return SimCameraSource(scenario=_scenario(), pose_at=lambda t: pose, clock=clock,
                           rng=np.random.default_rng(seed), depth_source=depth_source, **kw)


def _drone_pixels_m(frame) -> np.ndarray:
    """Depths within a metre of the intruder's range in a window around where it projects."""
    cam = frame.camera
    v, u = int(cam.cy + cam.fy * BELOW_M / AHEAD_M), int(cam.cx)
    win = frame.depth_m[v - 8:v + 8, u - 30:u + 30]
    return win[(win > AHEAD_M - 1.0) & (win < AHEAD_M + 1.0)]


@pytest.mark.parametrize("depth_source", DEPTH_SOURCES)
def test_every_source_sees_the_intruder_at_its_range(depth_source):
    frame = _source(depth_source).capture(1)
    cam = frame.camera
    assert frame.depth_m.shape == (cam.height, cam.width) and frame.depth_m.dtype == np.float32
    assert np.all(np.isfinite(frame.depth_m)) and np.all(frame.depth_m >= 0)
    drone = _drone_pixels_m(frame)
    assert drone.size > 50  # the quad spans about 120 px here; a matcher fattens it
    # its near face is a little closer than its centre; a matcher's depth is within a few %
    assert AHEAD_M - 0.5 < np.median(drone) < AHEAD_M + 0.3


@pytest.mark.parametrize("depth_source", ["sgbm", "bm"])
def test_a_matcher_source_is_deterministic_per_seed_and_unlike_the_noise_model(depth_source):
    a, b = _source(depth_source).capture(1), _source(depth_source).capture(1)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    other_seed = _source(depth_source, seed=SEED + 1).capture(1)
    assert not np.array_equal(a.depth_m, other_seed.depth_m)  # another camera's settings and noise
    model = _source("model").capture(1)
    assert np.mean((a.depth_m > 0) != (model.depth_m > 0)) > 0.01  # matchers lose other pixels


def test_the_noise_model_keeps_its_rng_stream():
    """Choosing a source draws nothing for "model": recorded seeds give the frames they gave."""
    pose = Pose(0, np.array([0.0, 0.0, -ALT_M]), R_from_euler(0.0, 0.0, 0.0))
    clock = ScenarioClock()
    clock.start_at(0)
    plain = SimCameraSource(scenario=_scenario(), pose_at=lambda t: pose, clock=clock,
                            rng=np.random.default_rng(SEED))
    np.testing.assert_array_equal(plain.capture(1).depth_m, _source("model").capture(1).depth_m)


def test_an_unknown_source_is_a_clear_error():
    with pytest.raises(ValueError, match="model, sgbm, bm"):
        _source("lidar")


def test_depth_reaches_sim_run_and_campaign_and_the_flight_log():
    from avoidance.planner import AvoidanceConfig
    from companion.replay import build_replay_companion, session_info
    from companion.run_cli import parse_args as run_args
    from companion.sim_cli import parse_args as sim_args
    from sitl import campaign

    assert sim_args([]).depth == "model"
    assert sim_args(["--depth", "sgbm"]).depth == "sgbm"
    assert run_args(["--mavlink", "udpin:0.0.0.0:14540", "--depth", "bm"]).depth == "bm"
    with pytest.raises(SystemExit):
        sim_args(["--depth", "lidar"])
    jobs = campaign.make_jobs(campaign.parse_args(["--runs", "2", "--mode", "velocity", "--depth", "sgbm"]))
    assert [j["depth_source"] for j in jobs] == ["sgbm", "sgbm"]
    default = campaign.make_jobs(campaign.parse_args(["--runs", "1", "--mode", "none"]))
    assert default[0]["depth_source"] == "model"
    info = session_info(detector="classical", model_path=None, output="velocity", camera_hz=10.0,
                        avoidance=AvoidanceConfig(), mission_ned_m=[[10.0, 0.0, -5.0]], cruise_speed_m_s=2.0,
                        depth_source="sgbm")
    assert info["depth_source"] == "sgbm"
    build_replay_companion(info)  # an extra key the replay does not need is no error


@pytest.mark.parametrize("depth_source", DEPTH_SOURCES)
def test_the_source_says_whether_the_intruder_was_depth_visible(depth_source):
    src = _source(depth_source, judge_visibility=True)
    assert src.last_intruder_visible == []  # nothing captured yet
    src.capture(1)
    assert src.last_intruder_visible == [True]
    behind = _source(depth_source, yaw_deg=180.0, judge_visibility=True)
    behind.capture(1)
    assert behind.last_intruder_visible == [None]  # not in the image: not judged
    near = _source(depth_source, judge_visibility=True, visibility_range_m=3.0)
    near.capture(1)
    assert near.last_intruder_visible == [None]  # beyond the range judged


class _BlindCamera:
    """A depth source that returns no depth at all (in place of the noise model)."""

    def apply(self, rendered, camera, rng):
        return np.zeros(rendered.depth_m.shape, np.float32)


def test_a_sensor_that_lost_the_intruder_is_told_apart():
    src = _source("model", judge_visibility=True, noise=_BlindCamera())
    src.capture(1)
    assert src.last_intruder_visible == [False]


def test_judging_visibility_changes_no_frame():
    a = _source("model").capture(1)
    b = _source("model", judge_visibility=True).capture(1)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert _source("model").last_intruder_visible == []  # off by default
