"""Track prediction, covariance growth and bubble inflation."""

import numpy as np
import pytest

from avoidance.prediction import predict_tracks, ramp_state, uncertainty_inflation_m, usable_tracks
from companion.types import Track


def track(x, P=None, t_ns=0, confirmed=True, tid=1):
    return Track(tid, t_ns, np.array(x, float), np.eye(6) * 0.01 if P is None else P, confirmed)


def test_constant_velocity_prediction_and_covariance_growth():
    P = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    pred = predict_tracks([track([1, 2, -3, 1, -1, 0.5], P)], 2_000_000_000, accel_sigma_m_s2=0.5)
    np.testing.assert_allclose(pred.p_ned_m[0], [3, 0, -2])
    # Ppp + dt^2 Pvv + q dt^3 / 3 with dt = 2 s, q = 0.25 (no cross terms).
    np.testing.assert_allclose(np.diag(pred.cov_p_ned_m2[0]), np.array([0.1, 0.2, 0.3])
                               + 4 * np.array([0.01, 0.02, 0.03]) + 0.25 * 8 / 3)


def test_unconfirmed_and_non_finite_tracks_skipped():
    trs = [track([0, 0, 0, 0, 0, 0], confirmed=False), track([np.nan, 0, 0, 0, 0, 0], tid=2),
           track([1, 0, 0, 0, 0, 0], tid=3)]
    assert [t.track_id for t in usable_tracks(trs)] == [3]
    assert len(usable_tracks(trs, confirmed_only=False)) == 2
    assert predict_tracks([], 0).p_ned_m.shape == (0, 3)


def test_inflation_uses_largest_eigenvalue_and_cap():
    cov = np.stack([np.diag([0.01, 0.04, 0.0]), np.diag([100.0, 0, 0]), np.full((3, 3), np.nan)])
    infl = uncertainty_inflation_m(cov, k_sigma=2.0, cap_m=1.5)
    np.testing.assert_allclose(infl, [0.4, 1.5, 1.5])


def test_bad_covariance_gets_the_cap():
    pred = predict_tracks([track([0] * 6, P=np.eye(3))], 0)
    assert np.all(np.isnan(pred.cov_p_ned_m2[0]))
    assert uncertainty_inflation_m(pred.cov_p_ned_m2, 2.0, 1.0)[0] == 1.0


def test_ramp_state_reaches_target_then_cruises():
    p, v = ramp_state(np.zeros(3), np.zeros(3), np.array([3.0, 0, 0]), 3.0, 2.0)
    np.testing.assert_allclose(v, [3, 0, 0])
    np.testing.assert_allclose(p, [1.5 + 3.0, 0, 0])  # 1 s ramp (1.5 m), 1 s at 3 m/s
    p, v = ramp_state(np.zeros(3), np.zeros(3), np.array([0, 6.0, 0]), 3.0, 1.0)
    np.testing.assert_allclose(v, [0, 3, 0])
    np.testing.assert_allclose(p, [0, 1.5, 0])
    p, v = ramp_state(np.ones(3), np.ones(3), np.zeros(3), 3.0, 0.0)
    np.testing.assert_allclose(p, 1.0)


def test_backward_prediction_grows_covariance_too():
    pred = predict_tracks([track([0, 0, 0, 1, 0, 0], t_ns=1_000_000_000)], 0)
    assert pred.p_ned_m[0, 0] == pytest.approx(-1.0)
    assert np.all(np.diag(pred.cov_p_ned_m2[0]) > 0.01)
