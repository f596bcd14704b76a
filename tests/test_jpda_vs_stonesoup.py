"""Our JPDA posterior against Stone Soup's JPDA / JPDAwithEHM on the same scenario.

Same CV motion model (CombinedLinearGaussianTransitionModel of ConstantVelocity per
axis), same linear-Gaussian position measurements each with its own covariance, same
detections (targets missed with 1 - P_D, plus uniform clutter), same P_D, clutter density
and gate. A fixed set of tracks with known priors: no initiation or deletion here.

Stone Soup orders its state [x, vx, y, vy, z, vz]; ours is [pN, pE, pD, vN, vE, vD].
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import jpda
from companion.motion import predict

ss = pytest.importorskip("stonesoup")
from stonesoup.dataassociator.probability import JPDA, PDA, JPDAwithEHM  # noqa: E402
from stonesoup.functions import gm_reduce_single  # noqa: E402
from stonesoup.hypothesiser.probability import PDAHypothesiser  # noqa: E402
from stonesoup.models.measurement.linear import LinearGaussian  # noqa: E402
from stonesoup.models.transition.linear import (  # noqa: E402
    CombinedLinearGaussianTransitionModel,
    ConstantVelocity,
)
from stonesoup.predictor.kalman import KalmanPredictor  # noqa: E402
from stonesoup.types.array import StateVectors  # noqa: E402
from stonesoup.types.detection import Detection  # noqa: E402
from stonesoup.types.state import GaussianState  # noqa: E402
from stonesoup.types.track import Track  # noqa: E402
from stonesoup.types.update import GaussianStateUpdate  # noqa: E402
from stonesoup.updater.kalman import KalmanUpdater  # noqa: E402

SS_FROM_OURS = np.array([0, 3, 1, 4, 2, 5])  # ss_state = ours[SS_FROM_OURS]
OURS_FROM_SS = np.argsort(SS_FROM_OURS)
EPOCH = dt.datetime(2026, 1, 1)


def to_ss(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return x[SS_FROM_OURS], P[np.ix_(SS_FROM_OURS, SS_FROM_OURS)]


def from_ss(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(P, float)
    return np.asarray(x, float).ravel()[OURS_FROM_SS], P[np.ix_(OURS_FROM_SS, OURS_FROM_SS)]


class StoneSoupJPDA:
    """Stone Soup's JPDA (or JPDAwithEHM, or PDA) step on a fixed set of tracks, the
    posterior merged by moment matching as in Stone Soup's JPDA tutorial."""

    def __init__(self, x0: np.ndarray, P0: np.ndarray, *, q: float, p_detect: float, p_gate: float,
                 clutter_density: float, associator: type = JPDA) -> None:
        transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q)] * 3)
        self.predictor = KalmanPredictor(transition)
        self.updater = KalmanUpdater(measurement_model=None)
        hyp = PDAHypothesiser(predictor=self.predictor, updater=self.updater,
                              clutter_spatial_density=clutter_density, prob_detect=p_detect,
                              prob_gate=p_gate)
        self.associator = associator(hypothesiser=hyp)
        self.tracks = []
        for x, P in zip(x0, P0, strict=True):
            xs, Ps = to_ss(x, P)
            self.tracks.append(Track([GaussianState(xs.reshape(-1, 1), Ps, timestamp=EPOCH)]))

    def step(self, t_s: float, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ts = EPOCH + dt.timedelta(seconds=t_s)
        dets = {Detection(zj.reshape(-1, 1), timestamp=ts,
                          measurement_model=LinearGaussian(ndim_state=6, mapping=(0, 2, 4), noise_covar=Rj))
                for zj, Rj in zip(z, R, strict=True)}
        hypotheses = self.associator.associate(self.tracks, dets, ts)
        xs, Ps = [], []
        for track in self.tracks:
            means, covs, weights = [], [], []
            for h in hypotheses[track]:
                post = self.updater.update(h) if h else h.prediction
                means.append(post.state_vector)
                covs.append(post.covar)
                weights.append(h.probability)
            mean, cov = gm_reduce_single(StateVectors(means), np.stack(covs, axis=2),
                                         np.asarray(weights, dtype=float))
            track.append(GaussianStateUpdate(mean, cov, hypotheses[track], timestamp=ts))
            x, P = from_ss(mean, cov)
            xs.append(x)
            Ps.append(P)
        return np.stack(xs), np.stack(Ps)


def scenario(rng: np.random.Generator, n_targets: int, n_steps: int, dt_s: float, p_detect: float,
             clutter_per_scan: float, spread_m: float):
    """Targets converging on a point in a 20 m box ahead, detections with range-like
    anisotropic noise, missed with prob 1 - P_D, plus Poisson clutter in the box."""
    p0 = np.column_stack([rng.uniform(8, 12, n_targets), rng.uniform(-spread_m, spread_m, n_targets),
                          rng.uniform(-4, -2, n_targets)])
    v = (np.array([10.0, 0.0, -3.0]) - p0) / (n_steps * dt_s) + rng.normal(0, 0.2, (n_targets, 3))
    lo, hi = np.array([0.0, -10.0, -8.0]), np.array([20.0, 10.0, 0.0])
    scans = []
    for k in range(1, n_steps + 1):
        truth = p0 + v * k * dt_s
        zs, Rs = [], []
        for p in truth:
            if rng.random() < p_detect:
                A = rng.normal(0, 1, (3, 3))
                R = 0.01 * np.eye(3) + 0.02 * A @ A.T
                zs.append(rng.multivariate_normal(p, R))
                Rs.append(R)
        for _ in range(rng.poisson(clutter_per_scan)):
            zs.append(rng.uniform(lo, hi))
            Rs.append(np.diag(rng.uniform(0.01, 0.2, 3)))
        order = rng.permutation(len(zs))
        z = np.array(zs).reshape(-1, 3)[order]
        R = np.array(Rs).reshape(-1, 3, 3)[order]
        scans.append((k * dt_s, z, R))
    x0 = np.column_stack([p0 + rng.normal(0, 0.1, p0.shape), v])
    P0 = np.stack([np.diag([0.05, 0.05, 0.05, 0.3, 0.3, 0.3])] * n_targets)
    return x0, P0, scans


PARAMS = dict(q=0.5, p_detect=0.9, p_gate=0.99, clutter_density=1 / 3200.0)


def run_both(seed: int, n_targets: int, associator: type, max_joint_events: int = 20_000,
             spread_m: float = 2.0, clutter_per_scan: float = 3.0, n_steps: int = 12):
    rng = np.random.default_rng(seed)
    dt_s = 0.1
    x0, P0, scans = scenario(rng, n_targets, n_steps, dt_s, PARAMS["p_detect"], clutter_per_scan, spread_m)
    peer = StoneSoupJPDA(x0, P0, associator=associator, **PARAMS)
    x, P = x0.copy(), P0.copy()
    n_multi = 0
    for t_s, z, R in scans:
        x, P = predict(x, P, dt_s, PARAMS["q"])
        res = jpda.update(x, P, z, R, p_detect=PARAMS["p_detect"], p_gate=PARAMS["p_gate"],
                          clutter_density=PARAMS["clutter_density"], max_joint_events=max_joint_events)
        x, P = res.x, res.P
        n_multi += res.association.n_clusters < n_targets
        xs, Ps = peer.step(t_s, z, R)
        np.testing.assert_allclose(x, xs, rtol=0, atol=1e-6)
        np.testing.assert_allclose(P, Ps, rtol=0, atol=1e-6)
    return n_multi


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_stonesoup_jpda_every_step(seed):
    n_multi = run_both(seed, n_targets=3, associator=JPDA)
    assert n_multi > 0  # the scenario really has tracks sharing measurements


def test_matches_stonesoup_jpda_with_ehm_on_five_targets():
    n_multi = run_both(7, n_targets=5, associator=JPDAwithEHM, n_steps=10)
    assert n_multi > 0


def test_fallback_equals_stonesoup_pda():
    """Past the joint-event bound the cluster uses per-track PDA: compare with Stone Soup's PDA."""
    run_both(3, n_targets=3, associator=PDA, max_joint_events=1)


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 4), st.floats(0.5, 4.0), st.floats(0.0, 6.0))
def test_matches_stonesoup_jpda_on_random_scenes(seed, n_targets, spread_m, clutter_per_scan):
    run_both(seed, n_targets, JPDA, spread_m=spread_m, clutter_per_scan=clutter_per_scan, n_steps=6)
