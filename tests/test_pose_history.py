"""PoseHistory: interpolation of two separately stamped streams, windows, extrapolation."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import R_from_euler, euler_from_R
from companion.pose_history import PoseHistory
from companion.types import Pose

MS = 1_000_000


def yaw_R(yaw: float) -> np.ndarray:
    return R_from_euler(0.0, 0.0, yaw)


def test_empty_and_one_stream_only_give_none():
    h = PoseHistory()
    assert h.pose_at(0) is None and h.latest() is None and h.span_ns() is None
    h.add_position(0, [0, 0, 0])
    assert h.pose_at(0) is None  # no attitude yet


def test_streams_at_different_rates_are_interpolated_at_each_others_stamps():
    h = PoseHistory()
    for k in range(11):  # position at 10 Hz moving north at 1 m/s
        h.add_position(k * 100 * MS, [k * 0.1, 0.0, -5.0])
    for k in range(41):  # attitude at 40 Hz, yawing at 0.4 rad/s, offset by 3 ms
        h.add_attitude(k * 25 * MS + 3 * MS, yaw_R(0.4 * (k * 0.025 + 0.003)))
    pose = h.pose_at(512 * MS)
    np.testing.assert_allclose(pose.p_ned_m, [0.512, 0, -5], atol=1e-9)
    assert euler_from_R(pose.R_ned_body)[2] == pytest.approx(0.4 * 0.512, abs=1e-7)  # slerp's nlerp branch


def test_before_window_and_far_future_are_none_short_extrapolation_allowed():
    h = PoseHistory(max_extrapolation_ns=100 * MS)
    h.add_position(1000 * MS, [0, 0, 0], v_ned_m_s=[2.0, 0, 0])
    h.add_position(1100 * MS, [0.2, 0, 0], v_ned_m_s=[2.0, 0, 0])
    h.add_attitude(1000 * MS, yaw_R(0.0))
    h.add_attitude(1100 * MS, yaw_R(0.1))
    assert h.pose_at(999 * MS) is None
    ahead = h.pose_at(1150 * MS)
    np.testing.assert_allclose(ahead.p_ned_m, [0.3, 0, 0], atol=1e-9)  # by the measured velocity
    assert euler_from_R(ahead.R_ned_body)[2] == pytest.approx(0.15, abs=1e-9)  # rate continued
    assert h.pose_at(1201 * MS) is None


def test_gap_longer_than_max_gap_is_not_interpolated():
    h = PoseHistory(max_gap_ns=500 * MS)
    h.add_attitude(0, yaw_R(0.0))
    h.add_attitude(2000 * MS, yaw_R(0.0))
    h.add_position(0, [0, 0, 0])
    h.add_position(2000 * MS, [10, 0, 0])
    assert h.pose_at(1000 * MS) is None
    assert h.pose_at(2000 * MS) is not None


def test_window_drops_old_samples_and_max_len_bounds_memory():
    h = PoseHistory(window_ns=1000 * MS, max_len=50)
    for k in range(200):
        h.add_position(k * 20 * MS, [k, 0, 0])
        h.add_attitude(k * 20 * MS, yaw_R(0.0))
    assert len(h) == 50
    t0, t1 = h.span_ns()
    assert t1 == 199 * 20 * MS and t1 - t0 <= 1000 * MS
    assert h.pose_at(10 * 20 * MS) is None


def test_clock_reset_backwards_starts_afresh():
    h = PoseHistory()
    h.add_position(50_000 * MS, [1, 1, 1])
    h.add_attitude(50_000 * MS, yaw_R(0.0))
    h.add_position(10 * MS, [2, 2, 2])
    h.add_attitude(10 * MS, yaw_R(0.0))
    assert h.pose_at(50_000 * MS) is None
    np.testing.assert_allclose(h.pose_at(10 * MS).p_ned_m, [2, 2, 2])


def test_out_of_order_samples_are_sorted_and_bad_input_raises():
    h = PoseHistory()
    for t in (300, 100, 200):
        h.add_position(t * MS, [t, 0, 0])
        h.add_attitude(t * MS, yaw_R(0.0))
    np.testing.assert_allclose(h.pose_at(150 * MS).p_ned_m, [150, 0, 0])
    with pytest.raises(ValueError):
        h.add_position(0, [np.nan, 0, 0])
    with pytest.raises(ValueError):
        h.add_attitude(0, np.eye(2))


def test_quaternion_input_either_sign_interpolates_the_short_way():
    h = PoseHistory()
    h.add_position(0, [0, 0, 0])
    h.add_position(100 * MS, [0, 0, 0])
    a, b = 0.2, 0.4
    h.add_attitude_quat(0, [np.cos(a / 2), 0, 0, np.sin(a / 2)])
    h.add_attitude_quat(100 * MS, [-np.cos(b / 2), 0, 0, -np.sin(b / 2)])  # same rotation as +q
    assert euler_from_R(h.pose_at(50 * MS).R_ned_body)[2] == pytest.approx(0.3, abs=1e-6)
    with pytest.raises(ValueError):
        h.add_attitude_quat(0, [0, 0, 0, 0])


def test_add_pose_and_latest():
    h = PoseHistory()
    h.add_pose(Pose(5 * MS, np.array([1.0, 2.0, 3.0]), yaw_R(0.3)))
    p = h.latest()
    assert p.t_ns == 5 * MS and euler_from_R(p.R_ned_body)[2] == pytest.approx(0.3)


def test_concurrent_writers_and_readers():
    h = PoseHistory(max_len=500)
    errors: list[BaseException] = []

    def writer() -> None:
        for k in range(2000):
            h.add_position(k * MS, [k * 1e-3, 0, 0])
            h.add_attitude(k * MS, yaw_R(k * 1e-4))

    def reader() -> None:
        try:
            for _ in range(2000):
                span = h.span_ns()
                if span is not None:
                    h.pose_at((span[0] + span[1]) // 2)
        except BaseException as e:  # noqa: BLE001 - any failure must surface in the test
            errors.append(e)

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(h) == 500


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 80), min_size=2, max_size=30),
       st.lists(st.integers(1, 80), min_size=2, max_size=30),
       st.floats(-3.0, 3.0), st.floats(-1.0, 1.0), st.floats(0.0, 1.0))
def test_linear_motion_is_reproduced_exactly_inside_the_window(dt_pos, dt_att, v_n, yaw_rate, frac):
    """Whatever the two sampling patterns, constant-velocity motion and constant yaw rate are
    recovered at any time inside the span both streams cover."""
    h = PoseHistory(max_gap_ns=10**12)
    t_pos = np.cumsum(dt_pos) * MS
    t_att = np.cumsum(dt_att) * MS
    for t in t_pos:
        h.add_position(int(t), [v_n * t * 1e-9, 0.0, -2.0])
    for t in t_att:
        h.add_attitude(int(t), yaw_R(yaw_rate * t * 1e-9))
    span = h.span_ns()
    if span is None:  # the two streams do not overlap in time
        assert h.pose_at(int(t_pos[0])) is None or t_att[0] <= t_pos[0] <= t_att[-1] + 100 * MS
        return
    t = int(span[0] + frac * (span[1] - span[0]))
    pose = h.pose_at(t)
    assert pose is not None and pose.t_ns == t
    np.testing.assert_allclose(pose.p_ned_m, [v_n * t * 1e-9, 0.0, -2.0], atol=1e-9)
    assert euler_from_R(pose.R_ned_body)[2] == pytest.approx(yaw_rate * t * 1e-9, abs=1e-6)
    np.testing.assert_allclose(pose.R_ned_body @ pose.R_ned_body.T, np.eye(3), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10**12), st.integers(-200, 200))
def test_queries_outside_data_never_crash(t0, offset_ms):
    h = PoseHistory()
    h.add_position(t0, [0, 0, 0])
    h.add_attitude(t0, np.eye(3))
    q = t0 + offset_ms * MS
    pose = h.pose_at(q)
    if offset_ms < 0 or offset_ms * MS > h.max_extrapolation_ns:
        assert pose is None
    else:
        np.testing.assert_allclose(pose.p_ned_m, 0.0)
