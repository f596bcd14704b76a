"""Closest point of approach: known geometries and properties."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidance.cpa import closest_approach, ramped_closest_approach, separation_at, time_to_breach


def test_head_on_meets_at_zero_distance():
    t, d = closest_approach(np.array([20.0, 0, 0]), np.array([-4.0, 0, 0]))
    assert t == pytest.approx(5.0)
    assert d == pytest.approx(0.0)


def test_head_on_with_offset_misses_by_the_offset():
    t, d = closest_approach(np.array([20.0, 3.0, 0]), np.array([-4.0, 0, 0]))
    assert t == pytest.approx(5.0)
    assert d == pytest.approx(3.0)


def test_crossing_at_right_angles():
    # Other starts 10 m north, 10 m east, flying west at 2 m/s; host flies north at 2 m/s.
    p = np.array([10.0, 10.0, 0.0])
    v = np.array([0.0, -2.0, 0.0]) - np.array([2.0, 0.0, 0.0])
    t, d = closest_approach(p, v)
    assert t == pytest.approx(5.0)
    assert d == pytest.approx(0.0, abs=1e-12)


def test_parallel_same_velocity_keeps_current_distance():
    t, d = closest_approach(np.array([3.0, 4.0, 0.0]), np.zeros(3))
    assert t == 0.0
    assert d == pytest.approx(5.0)


def test_receding_cpa_is_now():
    t, d = closest_approach(np.array([10.0, 0, 0]), np.array([1.0, 0.5, 0]))
    assert t == 0.0
    assert d == pytest.approx(10.0)


def test_horizon_clips_a_late_cpa():
    t, d = closest_approach(np.array([100.0, 0, 0]), np.array([-2.0, 0, 0]), horizon_s=8.0)
    assert t == pytest.approx(8.0)
    assert d == pytest.approx(84.0)


def test_vectorised_over_tracks_and_broadcast_horizon():
    p = np.array([[20.0, 0, 0], [10.0, 0, 0], [0, 5.0, 0]])
    v = np.array([[-4.0, 0, 0], [1.0, 0, 0], [0, 0, 0]])
    t, d = closest_approach(p, v, np.array([8.0, 8.0, 8.0]))
    np.testing.assert_allclose(t, [5.0, 0.0, 0.0])
    np.testing.assert_allclose(d, [0.0, 10.0, 5.0], atol=1e-12)


def test_bad_shapes_and_negative_horizon_raise():
    with pytest.raises(ValueError):
        closest_approach(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError):
        closest_approach(np.zeros(3), np.zeros(3), horizon_s=-1.0)


vec = st.lists(st.floats(-50, 50, allow_nan=False), min_size=3, max_size=3).map(np.array)


@settings(max_examples=200, deadline=None)
@given(vec, vec, st.floats(0, 30))
def test_property_cpa_no_further_than_now_and_in_window(p, v, horizon):
    t, d = closest_approach(p, v, horizon)
    assert 0.0 <= t <= horizon
    assert d <= np.linalg.norm(p) + 1e-9
    # The CPA really is the minimum: no sampled time in the window comes closer.
    ts = np.linspace(0.0, horizon, 50)
    assert d <= separation_at(p, v, ts).min() + 1e-9


def test_time_to_breach_head_on_and_never():
    assert time_to_breach(np.array([20.0, 0, 0]), np.array([-4.0, 0, 0]), 2.0) == pytest.approx(4.5)
    assert time_to_breach(np.array([20.0, 5.0, 0]), np.array([-4.0, 0, 0]), 2.0) == np.inf
    assert time_to_breach(np.array([1.0, 0, 0]), np.array([1.0, 0, 0]), 2.0) == 0.0


def test_ramp_with_no_velocity_change_equals_plain_cpa():
    p = np.array([[20.0, 1.0, 0.0], [5.0, -5.0, 1.0]])
    vo = np.array([[-2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    v0 = np.array([2.0, 0.0, 0.0])
    d, t, d_end = ramped_closest_approach(p, vo, v0, v0[None], 3.0, 8.0)
    t_ref, d_ref = closest_approach(p, vo - v0, 8.0)
    np.testing.assert_allclose(d[0], d_ref, atol=1e-9)
    np.testing.assert_allclose(t[0], t_ref, atol=1e-9)
    np.testing.assert_allclose(d_end[0], separation_at(p, vo - v0, 8.0), atol=1e-9)


def test_ramp_matches_dense_simulation():
    rng = np.random.default_rng(3)
    p = rng.uniform(-15, 15, (4, 3))
    vo = rng.uniform(-3, 3, (4, 3))
    v0 = np.array([3.0, 0.0, 0.0])
    vc = rng.uniform(-3, 3, (6, 3))
    a, horizon = 3.0, 8.0
    d, _, _ = ramped_closest_approach(p, vo, v0, vc, a, horizon)
    ts = np.linspace(0, horizon, 8001)
    for m in range(len(vc)):
        dv = vc[m] - v0
        tau = np.linalg.norm(dv) / a
        tr = np.minimum(ts, tau)[:, None]
        host = v0 * tr + dv * tr**2 / (2 * tau) + vc[m] * (ts[:, None] - tr)
        rel = p[None] + vo[None] * ts[:, None, None] - host[:, None, :]
        d_sim = np.linalg.norm(rel, axis=-1).min(axis=0)
        # Chord error bound a (tau / 3)^2 / 8 plus the sampling step of the reference.
        np.testing.assert_allclose(d[m], d_sim, atol=a * (tau / 3) ** 2 / 8 + 0.01)
