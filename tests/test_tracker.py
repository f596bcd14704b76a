"""Tracker: initiation, confirmation, coasting, deletion, ids, bad input."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.motion import cv_process_noise, cv_transition, predict
from companion.tracker import Tracker, TrackerConfig, measurements_from_targets
from companion.types import Detection, Target

DET = Detection((0, 0, 1, 1), 0.9)
DT_NS = 100_000_000  # 10 Hz


def target(t_ns: int, p_ned: np.ndarray | None, sigma_m: float = 0.1) -> Target:
    cov = None if p_ned is None else np.eye(3) * sigma_m**2
    return Target(t_ns, np.zeros(3), np.eye(3), DET, p_ned, cov)


def run_line(tracker: Tracker, n: int, p0, v, rng, sigma_m=0.05, start=0):
    out = []
    for k in range(start, start + n):
        t = k * DT_NS
        p = np.asarray(p0, float) + np.asarray(v, float) * k * 0.1
        out = tracker.update(t, [target(t, p + rng.normal(0, sigma_m, 3), sigma_m)])
    return out


def test_process_noise_is_continuous_white_noise_acceleration():
    dt, q = 0.2, 3.0
    Q = cv_process_noise(dt, q)
    assert Q[0, 0] == pytest.approx(q * dt**3 / 3)
    assert Q[0, 3] == pytest.approx(q * dt**2 / 2)
    assert Q[3, 3] == pytest.approx(q * dt)
    assert Q[0, 1] == 0.0 and Q[0, 4] == 0.0
    F = cv_transition(dt)
    x, P = predict(np.array([[1.0, 2, 3, 1, -1, 0.5]]), np.eye(6)[None], dt, q)
    np.testing.assert_allclose(x[0], F @ [1.0, 2, 3, 1, -1, 0.5])
    np.testing.assert_allclose(P[0], F @ F.T + Q)


def test_confirms_after_m_of_n_and_estimates_velocity():
    rng = np.random.default_rng(1)
    tr = Tracker(TrackerConfig(confirm_m=3, confirm_n=5))
    tracks = run_line(tr, 2, [10, 0, -3], [0, 2, 0], rng)
    assert len(tracks) == 1 and not tracks[0].confirmed
    tracks = run_line(tr, 30, [10, 0, -3], [0, 2, 0], rng, start=2)
    assert len(tracks) == 1 and tracks[0].confirmed and tracks[0].track_id == 1
    sigma = np.sqrt(np.diag(tracks[0].P_ned))
    # errors consistent with the filter's own covariance (3 sigma)
    assert (np.abs(tracks[0].v_ned_m_s - [0, 2, 0]) < 3 * sigma[3:]).all()
    assert (np.abs(tracks[0].p_ned_m - [10, 0.2 * 31, -3]) < 3 * sigma[:3]).all()
    assert tracks[0].hits == 32 and tracks[0].misses == 0


def test_confirmed_track_coasts_then_is_deleted_after_k_misses():
    rng = np.random.default_rng(2)
    cfg = TrackerConfig(delete_after_misses=5, max_position_sigma_m=100.0)
    tr = Tracker(cfg)
    run_line(tr, 10, [10, 0, -3], [1, 0, 0], rng)
    for k in range(10, 14):
        tracks = tr.update(k * DT_NS, [])
    assert len(tracks) == 1 and tracks[0].misses == 4 and tracks[0].confirmed
    np.testing.assert_allclose(tracks[0].p_ned_m, [10 + 1.3, 0, -3], atol=0.3)  # coasting at 1 m/s
    assert tr.update(14 * DT_NS, []) == []


def test_deleted_when_position_covariance_too_large():
    rng = np.random.default_rng(3)
    tr = Tracker(TrackerConfig(delete_after_misses=1000, max_position_sigma_m=1.0, q_m2_s3=1.0))
    run_line(tr, 10, [10, 0, -3], [1, 0, 0], rng)
    k = 10
    while tr.tracks() and k < 200:
        tr.update(k * DT_NS, [])
        k += 1
    assert tr.tracks() == [] and k < 200


def test_tentative_clutter_track_is_dropped_and_ids_never_reused():
    tr = Tracker(TrackerConfig(confirm_m=3, confirm_n=4))
    tr.update(0, [target(0, np.array([5.0, 5.0, -2.0]))])
    assert [t.track_id for t in tr.tracks()] == [1]
    for k in range(1, 4):
        tracks = tr.update(k * DT_NS, [])
    assert tracks == []
    tracks = tr.update(4 * DT_NS, [target(4 * DT_NS, np.array([5.0, 5.0, -2.0]))])
    assert [t.track_id for t in tracks] == [2]


def test_two_separate_targets_get_two_tracks():
    rng = np.random.default_rng(4)
    tr = Tracker()
    for k in range(20):
        t = k * DT_NS
        tr.update(t, [target(t, np.array([10.0, -5.0, -3.0]) + rng.normal(0, 0.05, 3)),
                      target(t, np.array([10.0, 5.0, -3.0]) + rng.normal(0, 0.05, 3))])
    conf = tr.confirmed_tracks
    assert sorted(t.track_id for t in conf) == [1, 2]
    east = {t.track_id: t.p_ned_m[1] for t in conf}
    assert east[1] == pytest.approx(-5.0, abs=0.2) and east[2] == pytest.approx(5.0, abs=0.2)


def test_bad_targets_are_skipped_with_a_log(caplog):
    bad_cov = Target(0, np.zeros(3), np.eye(3), DET, np.array([1.0, 2, 3]), -np.eye(3))
    nan_p = Target(0, np.zeros(3), np.eye(3), DET, np.array([np.nan, 2, 3]), np.eye(3))
    wrong_shape = Target(0, np.zeros(3), np.eye(3), DET, np.array([1.0, 2]), np.eye(3))
    with caplog.at_level(logging.DEBUG, logger="companion.tracker"):
        tracks = Tracker().update(0, [bad_cov, nan_p, wrong_shape, target(0, None), "not a target"])
    assert tracks == []
    assert "input 4 is a str, not a Target" in caplog.text
    assert "target 2 has a malformed" in caplog.text and "target 3 has no NED" in caplog.text
    assert "2 target(s) with a non-finite position or a covariance" in caplog.text


def test_time_going_backwards_is_skipped(caplog):
    tr = Tracker()
    tr.update(DT_NS, [target(DT_NS, np.array([1.0, 2, 3]))])
    with caplog.at_level(logging.WARNING, logger="companion.tracker"):
        tracks = tr.update(0, [target(0, np.array([9.0, 9, 9]))])
    assert len(tracks) == 1 and tracks[0].t_ns == DT_NS and "older" in caplog.text


def test_config_rejects_nonsense():
    with pytest.raises(ValueError):
        TrackerConfig(confirm_m=4, confirm_n=3)
    with pytest.raises(ValueError):
        TrackerConfig(p_gate=1.0)
    with pytest.raises(ValueError):
        TrackerConfig(clutter_density_per_m3=0.0)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-20, 0),
                          st.floats(0.01, 3.0)), max_size=12),
       st.integers(0, 3))
def test_any_scene_gives_finite_symmetric_tracks_and_unique_ids(points, n_steps):
    tr = Tracker()
    seen: set[int] = set()
    for k in range(n_steps + 1):
        t = k * DT_NS
        tracks = tr.update(t, [target(t, np.array(p[:3]), p[3]) for p in points])
        ids = [tk.track_id for tk in tracks]
        assert len(ids) == len(set(ids))
        seen |= set(ids)
        for tk in tracks:
            assert np.isfinite(tk.x_ned).all()
            np.testing.assert_allclose(tk.P_ned, tk.P_ned.T, atol=1e-9)
            assert np.linalg.eigvalsh(tk.P_ned)[0] > -1e-9
    assert seen == set(range(1, len(seen) + 1))


def test_measurements_from_targets_stacks_and_symmetrises():
    cov = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    z, R = measurements_from_targets([Target(0, np.zeros(3), np.eye(3), DET, np.array([1.0, 2, 3]), cov)])
    assert z.shape == (1, 3) and R.shape == (1, 3, 3)
    np.testing.assert_allclose(R[0], R[0].T)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(-1.0, 1.0))
def test_positive_definite_check_agrees_with_eigenvalues(seed, shift):
    from companion.tracker import _positive_definite3

    A = np.random.default_rng(seed).normal(0, 1, (8, 3, 3))
    R = A @ np.swapaxes(A, 1, 2) + shift * np.eye(3)
    expected = np.linalg.eigvalsh(R)[:, 0] > 1e-12
    got = _positive_definite3(R)
    clear = np.abs(np.linalg.eigvalsh(R)[:, 0]) > 1e-9  # leave round-off ties out
    assert (got[clear] == expected[clear]).all()


def test_cluster_past_the_event_bound_falls_back_and_logs(caplog):
    rng = np.random.default_rng(5)
    tr = Tracker(TrackerConfig(max_joint_events=1, merge_mahalanobis=0.0))  # keep both: it is about JPDA
    with caplog.at_level(logging.INFO, logger="companion.tracker"):
        for k in range(12):  # two drones 0.3 m apart share every measurement
            t = k * DT_NS
            tr.update(t, [target(t, np.array([10.0, 0.0, -3.0]) + rng.normal(0, 0.05, 3)),
                          target(t, np.array([10.0, 0.3, -3.0]) + rng.normal(0, 0.05, 3))])
    assert tr.last_association is not None and tr.last_association.n_fallback >= 1
    assert "used per-track PDA" in caplog.text
    assert all(np.isfinite(t.x_ned).all() for t in tr.tracks())


def test_repeated_timestamp_updates_without_prediction():
    tr = Tracker()
    tr.update(0, [target(0, np.array([5.0, 1.0, -2.0]))])
    tracks = tr.update(0, [target(0, np.array([5.0, 1.0, -2.0]))])
    assert len(tracks) == 1 and tracks[0].hits == 2 and tracks[0].t_ns == 0


def test_two_boxes_on_one_drone_end_as_one_track():
    """Two measurements of one drone in every frame (e.g. two detector boxes on it) would give two
    tracks sharing every measurement; they are merged into the one with more hits, then the older."""
    rng = np.random.default_rng(5)
    tr = Tracker()
    for k in range(20):
        t = k * DT_NS
        p = np.array([10.0, 0.2 * k * 0.1, -3.0])
        tr.update(t, [target(t, p + rng.normal(0, 0.05, 3)), target(t, p + rng.normal(0, 0.05, 3))])
    conf = tr.confirmed_tracks
    assert [t.track_id for t in conf] == [1]
    never = Tracker(TrackerConfig(merge_mahalanobis=0.0))
    for k in range(20):
        t = k * DT_NS
        p = np.array([10.0, 0.2 * k * 0.1, -3.0])
        never.update(t, [target(t, p + rng.normal(0, 0.05, 3)), target(t, p + rng.normal(0, 0.05, 3))])
    assert len(never.confirmed_tracks) == 2, "without merging the duplicate survives (the test is real)"


def test_two_close_but_distinct_drones_are_not_merged():
    """Merging tests the whole state: two drones 1 m apart, crossing at 2 m/s, stay two tracks."""
    rng = np.random.default_rng(6)
    tr = Tracker()
    for k in range(30):
        t = k * DT_NS
        a = np.array([10.0, -1.5 + 0.2 * k * 0.1, -3.0])
        b = np.array([10.0, 1.5 - 0.2 * k * 0.1, -2.0])
        tr.update(t, [target(t, a + rng.normal(0, 0.05, 3)), target(t, b + rng.normal(0, 0.05, 3))])
    assert len(tr.confirmed_tracks) == 2


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 12), spread=st.floats(0.05, 3.0))
def test_merge_pre_test_keeps_exactly_the_brute_force_result(seed, n, spread):
    """The position pre-test only skips pairs the exact 6-D test would reject."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0, spread, (n, 6))
    A = rng.normal(0, 0.3, (n, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(6)
    hits = rng.integers(1, 5, n)
    tr = Tracker()
    tr._x, tr._P = x.copy(), P.copy()
    tr._book = np.zeros((n, 5), dtype=np.int64)
    tr._book[:, 0] = np.arange(1, n + 1)
    tr._book[:, 1] = hits
    tr._merge_duplicates()
    drop = np.zeros(n, bool)
    for a in range(n):
        for c in range(a + 1, n):
            dx = x[a] - x[c]
            if drop[a] or drop[c] or dx @ np.linalg.solve(P[a] + P[c], dx) >= 1.0:
                continue
            drop[c if (hits[a], -a) >= (hits[c], -c) else a] = True
    np.testing.assert_array_equal(tr._x, x[~drop])
