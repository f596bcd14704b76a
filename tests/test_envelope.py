"""Physical envelope: known cases of the avoidability formulas and the detectability check."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidance.envelope import (
    closing_speed_table,
    detectable_in_time,
    detection_range_m,
    encounter_avoidable,
    lateral_displacement_m,
    max_closing_speed,
    time_available_s,
    time_for_lateral_m,
)
from companion.types import camera_preset

LIM = dict(max_accel_m_s2=3.0, max_speed_m_s=4.0)
ENC = dict(safety_radius_m=2.0, latency_s=0.25, **LIM)


def test_lateral_displacement_piecewise():
    assert lateral_displacement_m(0.0, **LIM) == 0.0
    assert lateral_displacement_m(-1.0, **LIM) == 0.0
    assert lateral_displacement_m(1.0, **LIM) == pytest.approx(1.5)          # a t^2 / 2
    # Saturates at 4 m/s after 4/3 s, having covered 8/3 m; then 4 m/s.
    assert lateral_displacement_m(2.0, **LIM) == pytest.approx(8 / 3 + 4 * (2 - 4 / 3))


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 20.0), st.floats(0.5, 10.0), st.floats(0.5, 15.0))
def test_property_inverse_of_lateral_displacement(t, a, v):
    s = lateral_displacement_m(t, max_accel_m_s2=a, max_speed_m_s=v)
    assert time_for_lateral_m(s, max_accel_m_s2=a, max_speed_m_s=v) == pytest.approx(t, abs=1e-9)


def test_head_on_known_case():
    # R_det 20 m, v_c 6 m/s: t = 18 / 6 - 0.25 = 2.75 s -> 8/3 + 4 (2.75 - 4/3) m sideways, 2 needed.
    assert time_available_s(20.0, 6.0, 2.0, 0.25) == pytest.approx(2.75)
    ok, margin = encounter_avoidable(20.0, 6.0, **ENC)
    assert ok and margin == pytest.approx(8 / 3 + 4 * (2.75 - 4 / 3) - 2.0)


def test_too_fast_is_not_avoidable():
    ok, margin = encounter_avoidable(10.0, 20.0, **ENC)
    # t = 8 / 20 - 0.25 = 0.15 s -> 1.5 * 0.15^2 m sideways.
    assert not ok and margin == pytest.approx(1.5 * 0.15**2 - 2.0)


def test_partial_miss_needs_less():
    _, m0 = encounter_avoidable(10.0, 10.0, **ENC)
    _, m1 = encounter_avoidable(10.0, 10.0, miss_distance_m=1.5, **ENC)
    assert m1 == pytest.approx(m0 + 1.5)
    assert encounter_avoidable(10.0, 50.0, miss_distance_m=2.5, **ENC) == (True, np.inf)


def test_max_closing_speed_is_the_boundary():
    # d = 2 m < 8/3 m: t* = sqrt(2 d / a) = sqrt(4/3); v = 18 / (t* + 0.25).
    v = max_closing_speed(20.0, **ENC)
    assert v == pytest.approx(18.0 / (np.sqrt(4 / 3) + 0.25))
    assert encounter_avoidable(20.0, v, **ENC)[1] == pytest.approx(0.0, abs=1e-9)
    assert encounter_avoidable(20.0, v * 0.99, **ENC)[0]
    assert not encounter_avoidable(20.0, v * 1.01, **ENC)[0]
    assert max_closing_speed(1.5, **ENC) == 0.0
    assert max_closing_speed(20.0, miss_distance_m=3.0, **ENC) == np.inf


def test_closing_speed_table_rows():
    rows = closing_speed_table([10.0, 20.0], [0.1, 0.5], safety_radius_m=2.0, **LIM)
    assert len(rows) == 4
    assert rows[0]["max_closing_speed_m_s"] > rows[1]["max_closing_speed_m_s"]   # more latency, slower
    assert rows[2]["max_closing_speed_m_s"] > rows[0]["max_closing_speed_m_s"]   # more range, faster


def check(p_i, v_i, fov=(-43.6, 43.6), v_h=(4.0, 0.0, 0.0), **kw):
    args = dict(fov_deg_body=fov, detection_range_m=20.0, dt_s=0.01, **ENC)
    args.update(kw)
    return detectable_in_time(np.zeros(3), np.array(v_h), np.array(p_i), np.array(v_i), **args)


def test_head_on_detected_at_range_matches_formula():
    c = check((40.0, 0.0, 0.0), (-2.0, 0.0, 0.0))
    assert c.conflict and c.detected
    assert c.range_at_detect_m == pytest.approx(20.0, abs=0.07)
    assert c.closing_speed_m_s == pytest.approx(6.0)
    ok, margin = encounter_avoidable(c.range_at_detect_m, 6.0, **ENC)
    assert c.avoidable == ok and c.margin_m == pytest.approx(margin, abs=1e-6)


def test_constant_bearing_crossing_outside_fov_is_never_seen():
    # Collision course at a constant 45 deg bearing: just outside a +-43.6 deg camera.
    c = check((20.0, 20.0, 0.0), (0.0, -4.0, 0.0))
    assert c.conflict and not c.detected and not c.avoidable
    wide = check((20.0, 20.0, 0.0), (0.0, -4.0, 0.0), fov=(-60.0, 60.0))
    assert wide.detected and wide.avoidable
    assert wide.t_detect_s == pytest.approx(5.0 - 20.0 / (4 * np.sqrt(2)), abs=0.011)
    assert wide.time_available_s == pytest.approx(18.0 / (4 * np.sqrt(2)) - 0.25, abs=0.05)


def test_overtaken_from_behind_is_not_seen():
    c = check((-30.0, 0.0, 0.0), (8.0, 0.0, 0.0))
    assert c.conflict and not c.detected and not c.avoidable


def test_late_detection_short_range_not_avoidable():
    c = check((40.0, 0.0, 0.0), (-12.0, 0.0, 0.0), detection_range_m=5.0)
    assert c.detected and not c.avoidable and c.margin_m < 0


def test_no_conflict_is_trivially_fine():
    c = check((40.0, 10.0, 0.0), (-2.0, 0.0, 0.0))
    assert not c.conflict and c.avoidable


def test_vertical_fov_limits_detection():
    # Diving onto the host on a collision course from 33.7 deg above the horizon: a constant
    # elevation, never inside a 30 deg vertical field of view, always inside a 90 deg one.
    c = check((15.0, 0.0, -10.0), (-2.0, 0.0, 4.0), vfov_deg=30.0)
    assert c.conflict and not c.detected
    wide = check((15.0, 0.0, -10.0), (-2.0, 0.0, 4.0), vfov_deg=90.0)
    assert wide.detected and wide.t_detect_s == 0.0


def test_detection_range_from_pixels_and_depth_cap():
    cam = camera_preset("zed-vga")  # fx 350.4, usable to 25 m
    assert detection_range_m(cam, 0.5, 10.0) == pytest.approx(350.4 * 0.5 / 10.0)
    assert detection_range_m(cam, 0.5, 2.0) == 25.0
    with pytest.raises(ValueError):
        detection_range_m(cam, 0.5, 0.0)
