"""OBSTACLE_DISTANCE sector map and OBSTACLE_DISTANCE_3D points from tracks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidance.sectors import UINT16_MAX, obstacle_points_3d, obstacle_sectors
from companion.frames import R_from_euler
from companion.types import Track, VehicleState

FOV = (-43.6, 43.6)
T0 = 1_000_000_000


def vehicle(yaw_deg=0.0, p=(0.0, 0.0, -10.0), v=(0.0, 0.0, 0.0), roll_deg=0.0, t_ns=T0):
    R = R_from_euler(np.radians(roll_deg), 0.0, np.radians(yaw_deg))
    return VehicleState(t_ns, np.array(p), np.array(v), R, armed=True, landed=False)


def track(p, v=(0.0, 0.0, 0.0), t_ns=T0, confirmed=True, tid=1):
    return Track(tid, t_ns, np.r_[np.array(p, float), np.array(v, float)], np.eye(6) * 0.01, confirmed)


def sectors(tracks, veh, t_ns=T0, **kw):
    args = dict(fov_deg_body=FOV, min_distance_cm=30, max_distance_cm=2000)
    args.update(kw)
    return obstacle_sectors(tracks, veh, t_ns, **args)


def bearing_track(bearing_deg, rng_m, yaw_deg=0.0):
    a = np.radians(bearing_deg + yaw_deg)
    return track((rng_m * np.cos(a), rng_m * np.sin(a), -10.0))


def test_empty_map_free_in_fov_unknown_outside():
    m = sectors([], vehicle())
    d = m.distances_cm
    assert d.dtype == np.uint16 and d.shape == (72,)
    assert d[0] == 2001 and d[8] == 2001 and d[-8] == 2001  # 0, +40, -40 deg
    assert d[9] == UINT16_MAX and d[36] == UINT16_MAX and d[-9] == UINT16_MAX  # +45, 180, -45 deg


def test_track_straight_ahead_in_sector_0_with_radius_subtracted():
    m = sectors([bearing_track(0.0, 10.0)], vehicle(), object_radius_m=0.5)
    assert m.distances_cm[0] == 950
    # Half-width asin(0.5 / 10) = 2.9 deg spills into the neighbours' spans ([2.5, 7.5) deg).
    assert m.distances_cm[1] == 950 and m.distances_cm[71] == 950
    assert m.distances_cm[2] == 2001 and m.distances_cm[70] == 2001


def test_track_right_at_30_deg_in_sector_6():
    m = sectors([bearing_track(30.0, 15.0)], vehicle(), object_radius_m=0.3)
    hit = np.flatnonzero(m.distances_cm < 2001)
    assert list(hit) == [6]
    assert m.distances_cm[6] == 1470


def test_current_heading_is_used():
    # Intruder due east; host nose east -> dead ahead; host nose north -> 90 deg right (out of FOV).
    tr = [track((0.0, 12.0, -10.0))]
    assert sectors(tr, vehicle(yaw_deg=90.0)).distances_cm[0] == 1150
    m = sectors(tr, vehicle(yaw_deg=0.0))
    assert m.distances_cm[18] == 1150 and m.distances_cm[0] == 2001


def test_roll_does_not_move_a_horizontal_bearing():
    tr = [bearing_track(30.0, 15.0)]
    np.testing.assert_array_equal(sectors(tr, vehicle(roll_deg=25.0)).distances_cm,
                                  sectors(tr, vehicle()).distances_cm)


def test_prediction_to_send_time():
    # Track at 20 m closing at 4 m/s, stamped 1 s before the send time: 16 m then.
    tr = [track((20.0, 0.0, -10.0), v=(-4.0, 0.0, 0.0), t_ns=T0 - 1_000_000_000)]
    assert sectors(tr, vehicle(), object_radius_m=0.0).distances_cm[0] == 1600


def test_touching_and_far_are_clipped():
    near = [bearing_track(0.0, 0.4)]
    assert sectors(near, vehicle()).distances_cm[0] == 30
    assert sectors(near, vehicle(), zero_when_touching=True).distances_cm[0] == 0
    # Inside the object radius every direction is covered.
    assert np.all(sectors(near, vehicle()).distances_cm == 30)
    far = [bearing_track(0.0, 40.0)]
    assert sectors(far, vehicle()).distances_cm[0] == 2000


def test_track_outside_fov_still_fills_and_nearest_wins():
    tr = [bearing_track(180.0, 8.0), bearing_track(0.0, 12.0), bearing_track(0.0, 6.0)]
    d = sectors(tr, vehicle(), object_radius_m=0.5).distances_cm
    assert d[36] == 750
    assert d[0] == 550


def test_unconfirmed_ignored_by_default():
    tr = [track((10.0, 0.0, -10.0), confirmed=False)]
    assert sectors(tr, vehicle()).distances_cm[0] == 2001
    assert sectors(tr, vehicle(), confirmed_only=False).distances_cm[0] == 950


def test_vertical_band_drops_high_tracks():
    tr = [track((10.0, 0.0, -30.0))]
    assert sectors(tr, vehicle()).distances_cm[0] < 2001
    assert sectors(tr, vehicle(), vertical_band_m=5.0).distances_cm[0] == 2001


def test_coarse_increment_leaves_tail_unknown():
    m = sectors([], vehicle(), increment_deg=10.0, fov_deg_body=(-180.0, 180.0))
    assert np.all(m.distances_cm[:36] == 2001)
    assert np.all(m.distances_cm[36:] == UINT16_MAX)
    np.testing.assert_allclose(m.sector_angles_deg()[:3], [0.0, 10.0, 20.0])


@pytest.mark.parametrize("kw", [dict(min_distance_cm=100, max_distance_cm=50),
                                dict(increment_deg=0.0), dict(fov_deg_body=(10.0, -10.0)),
                                dict(object_radius_m=-1.0)])
def test_bad_arguments_raise(kw):
    with pytest.raises(ValueError):
        sectors([], vehicle(), **kw)


def test_points_3d_in_body_frd():
    # Host yawed 90 deg (nose east); intruder 10 m east and 2 m above -> ahead and up (-z).
    pts = obstacle_points_3d([track((0.0, 10.0, -12.0))], vehicle(yaw_deg=90.0), T0)
    assert len(pts) == 1
    np.testing.assert_allclose(pts[0], [10.0, 0.0, -2.0], atol=1e-9)


def test_points_3d_radius_and_range_filter():
    tr = [track((10.0, 0.0, -10.0)), track((50.0, 0.0, -10.0), tid=2)]
    pts = obstacle_points_3d(tr, vehicle(), T0, object_radius_m=0.5, max_distance_m=20.0)
    assert len(pts) == 1
    np.testing.assert_allclose(pts[0], [9.5, 0.0, 0.0], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(-179.0, 179.0), st.floats(1.0, 19.0), st.floats(-180.0, 180.0))
def test_property_bearing_sector_holds_the_range(bearing_deg, rng_m, yaw_deg):
    m = sectors([bearing_track(bearing_deg, rng_m, yaw_deg)], vehicle(yaw_deg=yaw_deg), object_radius_m=0.5)
    i = int(np.round((bearing_deg % 360.0) / 5.0)) % 72
    assert m.distances_cm[i] == max(30, int(np.round((rng_m - 0.5) * 100)))
    # Every other entry is either that same distance (the track's angular extent) or untouched.
    others = np.delete(m.distances_cm, i)
    assert np.all(np.isin(others, [m.distances_cm[i], 2001, UINT16_MAX]))


def test_non_finite_vehicle_reports_unknown():
    bad = VehicleState(T0, np.array([np.nan, 0.0, -10.0]), np.zeros(3), np.eye(3), True, False)
    m = sectors([bearing_track(0.0, 10.0)], bad)
    assert np.all(m.distances_cm == UINT16_MAX)
    assert obstacle_points_3d([bearing_track(0.0, 10.0)], bad, T0) == []
