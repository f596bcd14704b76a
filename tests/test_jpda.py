"""JPDA pieces: gating, hypothesis weights, clusters, exact marginals, mixture update."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2, multivariate_normal

from companion import jpda
from companion.gating import gate, gate_threshold


def brute_force_marginals(log_miss: float, log_det: np.ndarray) -> np.ndarray:
    """Every assignment of each track to 'missed' or one gated measurement, used at most once."""
    n, m = log_det.shape
    beta = np.zeros((n, m + 1))
    total = 0.0
    for event in itertools.product(range(-1, m), repeat=n):
        taken = [j for j in event if j >= 0]
        if len(taken) != len(set(taken)) or any(j >= 0 and not np.isfinite(log_det[t, j])
                                               for t, j in enumerate(event)):
            continue
        w = np.exp(sum(log_miss if j < 0 else log_det[t, j] for t, j in enumerate(event)))
        total += w
        for t, j in enumerate(event):
            beta[t, j + 1] += w
    return beta / total


def random_scene(rng, n, m, spread=1.5):
    x = np.zeros((n, 6))
    x[:, :3] = rng.uniform(-spread, spread, (n, 3))
    x[:, 3:] = rng.normal(0, 1, (n, 3))
    A = rng.normal(0, 0.3, (n, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(6)
    z = rng.uniform(-spread, spread, (m, 3))
    B = rng.normal(0, 0.2, (m, 3, 3))
    R = B @ np.swapaxes(B, 1, 2) + 0.01 * np.eye(3)
    return x, P, z, R


def test_gate_threshold_is_the_chi_square_quantile():
    for p in (0.9, 0.95, 0.99, 0.999):
        assert gate_threshold(p) == pytest.approx(chi2.ppf(p, 3), rel=1e-12)
    with pytest.raises(ValueError):
        gate_threshold(1.0)


def test_gate_likelihoods_match_scipy():
    rng = np.random.default_rng(0)
    x, P, z, R = random_scene(rng, 3, 4)
    g = gate(x, P, z, R, np.inf)  # every pair exact
    for i, j in itertools.product(range(3), range(4)):
        S = P[i, :3, :3] + R[j]
        assert g.log_pdf[i, j] == pytest.approx(multivariate_normal(x[i, :3], S).logpdf(z[j]), rel=1e-10)
        d2 = (z[j] - x[i, :3]) @ np.linalg.solve(S, z[j] - x[i, :3])
        assert g.d2[i, j] == pytest.approx(d2, rel=1e-10)
        assert g.valid[i, j]


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 6), st.integers(0, 6), st.integers(0, 2**31 - 1), st.floats(0.5, 0.9999),
       st.floats(0.5, 30.0))
def test_coarse_gate_keeps_exactly_the_pairs_inside(n, m, seed, p_gate, spread):
    """The trace bound only drops pairs outside the gate: `valid`, and d2 / log_pdf of the
    gated pairs, equal the exact all-pairs computation."""
    x, P, z, R = random_scene(np.random.default_rng(seed), n, m, spread)
    thr = gate_threshold(p_gate)
    g, exact = gate(x, P, z, R, thr), gate(x, P, z, R, np.inf)
    np.testing.assert_array_equal(g.valid, exact.d2 <= thr)
    np.testing.assert_allclose(g.d2[g.valid], exact.d2[g.valid], rtol=1e-12)
    np.testing.assert_allclose(g.log_pdf[g.valid], exact.log_pdf[g.valid], rtol=1e-12)
    assert np.all(g.d2[~g.valid] > thr)
    sel = exact.valid & (exact.d2 <= thr)
    np.testing.assert_allclose(g.S_inv, exact.S_inv[sel[exact.valid]], rtol=1e-12)


def test_hypothesis_weights_follow_pda_convention():
    rng = np.random.default_rng(1)
    x, P, z, R = random_scene(rng, 2, 3)
    g = gate(x, P, z, R, gate_threshold(0.95))
    log_miss, log_det = jpda.hypothesis_log_weights(g, 0.8, 0.95, 1e-3)
    assert log_miss == pytest.approx(np.log(1 - 0.8 * 0.95))
    np.testing.assert_allclose(log_det[g.valid], np.log(0.8 * np.exp(g.log_pdf[g.valid]) / 1e-3))
    assert np.all(np.isneginf(log_det[~g.valid]))
    with pytest.raises(ValueError):
        jpda.hypothesis_log_weights(g, 0.8, 0.95, 0.0)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(0, 4), st.integers(0, 2**31 - 1), st.floats(0.3, 0.9))
def test_exact_marginals_equal_brute_force(n, m, seed, gate_fraction):
    rng = np.random.default_rng(seed)
    log_det = rng.normal(0, 3, (n, m))
    valid = rng.random((n, m)) < gate_fraction
    log_det[~valid] = -np.inf
    log_miss = float(np.log(rng.uniform(0.05, 0.9)))
    assoc = jpda.marginals(log_miss, log_det, valid)
    np.testing.assert_allclose(assoc.beta, brute_force_marginals(log_miss, log_det), atol=1e-12)
    np.testing.assert_allclose(assoc.beta.sum(axis=1), 1.0)
    assert np.all(assoc.beta[:, 1:][~valid] == 0.0)
    # each measurement is used at most once in every event, so its total probability <= 1
    assert np.all(assoc.beta[:, 1:].sum(axis=0) <= 1.0 + 1e-12)
    assert assoc.n_fallback == 0


def test_marginals_survive_extreme_weights():
    log_det = np.array([[800.0, 790.0], [795.0, -800.0]])
    assoc = jpda.marginals(np.log(0.1), log_det, np.ones((2, 2), bool))
    assert np.isfinite(assoc.beta).all()
    # the event (track 0 -> z1, track 1 -> z0) outweighs the next best by e^(1585 - 800) in
    # linear terms, which would overflow a float64; in log space it simply wins
    np.testing.assert_allclose(assoc.beta, [[0, 0, 1], [0, 1, 0]], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 8), st.integers(0, 8), st.integers(0, 2**31 - 1))
def test_clusters_partition_tracks_and_never_share_measurements(n, m, seed):
    valid = np.random.default_rng(seed).random((n, m)) < 0.25
    groups = jpda.clusters(valid)
    members = np.concatenate(groups).tolist() if groups else []
    assert len(members) == len(set(members)) and all(len(g) >= 2 for g in groups)
    used = [set(np.flatnonzero(valid[g].any(axis=0))) for g in groups]
    used += [set(np.flatnonzero(valid[i])) for i in range(n) if i not in members]  # singletons
    for a, b in itertools.combinations(used, 2):
        assert not a & b
    for g in groups:  # connected: grow from the first track through shared measurements
        reach, meas = {int(g[0])}, set()
        for _ in range(len(g)):
            meas |= set(np.flatnonzero(valid[sorted(reach)].any(axis=0)))
            reach |= set(np.flatnonzero(valid[:, sorted(meas)].any(axis=1))) if meas else set()
        assert reach == set(g.tolist())


def test_fallback_past_the_bound_is_per_track_pda():
    rng = np.random.default_rng(3)
    log_det = rng.normal(0, 1, (6, 6))
    valid = np.ones((6, 6), bool)
    exact = jpda.marginals(np.log(0.2), log_det, valid, max_joint_events=100_000)
    bounded = jpda.marginals(np.log(0.2), log_det, valid, max_joint_events=50)
    assert exact.n_fallback == 0 and bounded.n_fallback == 1
    np.testing.assert_allclose(bounded.beta, jpda.pda_marginals(np.log(0.2), log_det))
    assert np.abs(bounded.beta - exact.beta).max() > 1e-3


def test_one_hot_association_is_a_plain_kalman_update():
    rng = np.random.default_rng(4)
    x, P, z, R = random_scene(rng, 2, 3)
    g = gate(x, P, z, R, np.inf)
    beta = np.zeros((2, 4))
    beta[0, 2] = 1.0  # track 0 takes measurement 1
    beta[1, 0] = 1.0  # track 1 missed
    xp, Pp = jpda.mixture_update(x, P, g, beta)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P, kf.H = x[0].copy(), P[0].copy(), np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.update(z[1], R=R[1])
    np.testing.assert_allclose(xp[0], kf.x, atol=1e-10)
    np.testing.assert_allclose(Pp[0], kf.P, atol=1e-10)
    np.testing.assert_allclose(xp[1], x[1])
    np.testing.assert_allclose(Pp[1], P[1])


def test_mixture_update_is_moment_matching():
    rng = np.random.default_rng(5)
    x, P, z, R = random_scene(rng, 1, 3)
    g = gate(x, P, z, R, np.inf)
    beta = np.array([[0.1, 0.5, 0.3, 0.1]])
    xp, Pp = jpda.mixture_update(x, P, g, beta)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    comps = [(x[0], P[0])]
    for j in range(3):
        S = H @ P[0] @ H.T + R[j]
        K = P[0] @ H.T @ np.linalg.inv(S)
        comps.append((x[0] + K @ (z[j] - x[0, :3]), P[0] - K @ S @ K.T))
    mean = sum(b * c[0] for b, c in zip(beta[0], comps, strict=True))
    cov = sum(b * (c[1] + np.outer(c[0] - mean, c[0] - mean)) for b, c in zip(beta[0], comps, strict=True))
    np.testing.assert_allclose(xp[0], mean, atol=1e-10)
    np.testing.assert_allclose(Pp[0], cov, atol=1e-10)


def test_update_with_no_measurements_or_no_tracks():
    rng = np.random.default_rng(6)
    x, P, _, _ = random_scene(rng, 2, 0)
    res = jpda.update(x, P, np.zeros((0, 3)), np.zeros((0, 3, 3)), p_detect=0.9, p_gate=0.99,
                      clutter_density=1e-3)
    np.testing.assert_allclose(res.x, x)
    np.testing.assert_allclose(res.association.beta, np.ones((2, 1)))
    res = jpda.update(np.zeros((0, 6)), np.zeros((0, 6, 6)), rng.normal(size=(3, 3)),
                      np.stack([np.eye(3)] * 3), p_detect=0.9, p_gate=0.99, clutter_density=1e-3)
    assert res.x.shape == (0, 6) and res.valid.shape == (0, 3)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 5), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_depth_first_and_vectorised_enumerations_agree(n, m, seed):
    rng = np.random.default_rng(seed)
    log_det = rng.normal(0, 4, (n, m))
    log_det[rng.random((n, m)) < 0.3] = -np.inf
    small = jpda._exact_small(np.log(0.2), log_det)
    vec = jpda._exact_vectorised(np.log(0.2), log_det, max_events=10**6)
    np.testing.assert_allclose(small, vec, atol=1e-12)


def test_large_cluster_takes_the_vectorised_path_and_is_exact():
    rng = np.random.default_rng(8)
    log_det = rng.normal(0, 2, (5, 5))  # 6^5 candidate events > the depth-first limit
    assoc = jpda.marginals(np.log(0.3), log_det, np.ones((5, 5), bool))
    np.testing.assert_allclose(assoc.beta, brute_force_marginals(np.log(0.3), log_det), atol=1e-12)
