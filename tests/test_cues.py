"""Track cues: where the tracker expects its drones in the next frame (companion.cues)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.cues import CueConfig, cue_box, predicted_position, track_cues
from companion.frames import cam_to_ned
from companion.types import Pose, Track, camera_preset

CAM = camera_preset("zed-vga")
LEVEL = Pose(0, np.array([0.0, 0.0, -5.0]), np.eye(3))  # body = NED, camera looking north


def _track(p_ned, v_ned=(0.0, 0.0, 0.0), t_ns=0, sigma_m=0.2) -> Track:
    P = np.diag([sigma_m**2] * 3 + [0.5**2] * 3)
    return Track(1, t_ns, np.array([*p_ned, *v_ned], float), P, hits=1)


def test_a_point_on_the_optical_axis_is_cued_at_the_principal_point():
    box = cue_box(np.array([0.0, 0.0, 10.0]), 0.0, CAM, CueConfig(half_span_m=0.5, min_half_px=0))
    half = CAM.fx * 0.5 / 10.0
    assert box == (int(np.floor(CAM.cx - half)), int(np.floor(CAM.cy - half)),
                   int(np.ceil(CAM.cx + half)), int(np.ceil(CAM.cy + half)))


def test_the_cue_grows_with_uncertainty_and_shrinks_with_range():
    def width(z, s):
        b = cue_box(np.array([0.0, 0.0, z]), s, CAM)
        return b[2] - b[0]

    assert width(10.0, 1.0) > width(10.0, 0.0)
    assert width(5.0, 0.2) > width(15.0, 0.2)
    cfg = CueConfig()
    assert width(14.9, 0.0) >= 2 * cfg.min_half_px  # never smaller than the floor
    assert width(0.6, 5.0) <= 2 * cfg.max_half_frac * CAM.width + 2  # nor larger than the cap


def test_no_cue_behind_too_near_too_far_or_outside_the_image():
    assert cue_box(np.array([0.0, 0.0, -5.0]), 0.1, CAM) is None
    assert cue_box(np.array([0.0, 0.0, 0.2]), 0.1, CAM) is None
    assert cue_box(np.array([0.0, 0.0, 16.0]), 0.1, CAM) is None  # beyond max_range_m
    assert cue_box(np.array([50.0, 0.0, 10.0]), 0.1, CAM) is None  # far to the right
    assert cue_box(np.array([np.nan, 0.0, 10.0]), 0.1, CAM) is None


def test_prediction_moves_the_track_at_its_velocity_and_widens_it():
    tr = _track((10.0, 0.0, -5.0), (2.0, -1.0, 0.0), t_ns=0, sigma_m=0.2)
    p, s = predicted_position(tr, 500_000_000)
    np.testing.assert_allclose(p, [11.0, -0.5, -5.0])
    assert s > 0.2
    p0, s0 = predicted_position(tr, 0)
    np.testing.assert_allclose(p0, tr.p_ned_m)
    assert s0 == pytest.approx(0.2)


def test_a_track_ahead_of_the_host_is_cued_where_it_projects():
    # 10 m north and 1 m east of a level host looking north: right of the image centre
    tr = _track((10.0, 1.0, -5.0))
    (box,) = track_cues([tr], 0, CAM, LEVEL)
    u = CAM.cx + CAM.fx * 1.0 / 10.0
    assert box[0] < u < box[2] and box[1] < CAM.cy < box[3]


def test_tracks_without_a_pose_behind_the_host_or_stale_get_no_cue():
    ahead, behind = _track((10.0, 0.0, -5.0)), _track((-10.0, 0.0, -5.0))
    assert track_cues([ahead], 0, CAM, None) == []
    assert track_cues([behind], 0, CAM, LEVEL) == []
    assert track_cues([ahead], 2_000_000_000, CAM, LEVEL) == []  # not updated for 2 s
    assert len(track_cues([ahead, behind], 0, CAM, LEVEL)) == 1


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError):
        CueConfig(min_range_m=5.0, max_range_m=2.0)
    with pytest.raises(ValueError):
        CueConfig(max_half_frac=0.0)


@settings(max_examples=60, deadline=None)
@given(u=st.floats(0, CAM.width - 1), v=st.floats(0, CAM.height - 1), z=st.floats(0.6, 14.9),
       sigma=st.floats(0.0, 3.0), yaw=st.floats(-3.1, 3.1))
def test_the_cue_of_any_point_in_view_holds_its_projection(u, v, z, sigma, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    pose = Pose(0, np.array([3.0, -2.0, -8.0]), np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    p_cam = np.array([(u - CAM.cx) * z / CAM.fx, (v - CAM.cy) * z / CAM.fy, z])
    tr = _track(cam_to_ned(CAM, pose, p_cam), sigma_m=sigma)
    (box,) = track_cues([tr], 0, CAM, pose)
    assert box[0] <= u <= box[2] and box[1] <= v <= box[3]
    assert 0 <= box[0] < box[2] <= CAM.width and 0 <= box[1] < box[3] <= CAM.height


def test_a_track_with_too_few_hits_gets_no_cue():
    tr = _track((10.0, 0.0, -5.0))
    assert len(track_cues([tr], 0, CAM, LEVEL, CueConfig(min_hits=1))) == 1
    assert track_cues([tr], 0, CAM, LEVEL, CueConfig(min_hits=2)) == []
