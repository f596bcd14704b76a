"""eval-tracker: GOSPA against Stone Soup, the measurement simulator, scenario scoring, CLI."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from companion import eval_tracker as E
from companion.types import camera_preset


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 5), st.integers(0, 5), st.integers(0, 2**31 - 1))
def test_gospa_matches_stonesoup(n_est, n_truth, seed):
    assume(n_est + n_truth > 0)  # Stone Soup needs one state to take the time from
    ospa = pytest.importorskip("stonesoup.metricgenerator.ospametric")
    from stonesoup.measures import Euclidean
    from stonesoup.types.state import State

    rng = np.random.default_rng(seed)
    est, tru = rng.uniform(-4, 4, (n_est, 3)), rng.uniform(-4, 4, (n_truth, 3))
    ts = dt.datetime(2026, 1, 1)
    metric = ospa.GOSPAMetric(c=5.0, p=2, measure=Euclidean())
    single, _ = metric.compute_gospa_metric([State(e.reshape(-1, 1), timestamp=ts) for e in est],
                                            [State(t.reshape(-1, 1), timestamp=ts) for t in tru])
    ref = single.value
    ours = E.gospa(est, tru)
    assert ours.distance == pytest.approx(ref["distance"], abs=1e-9)
    assert ours.localisation == pytest.approx(ref["localisation"], abs=1e-9)
    assert ours.missed == pytest.approx(ref["missed"], abs=1e-9)
    assert ours.false == pytest.approx(ref["false"], abs=1e-9)


def test_gospa_simple_cases():
    assert E.gospa(np.zeros((0, 3)), np.zeros((0, 3))).distance == 0.0
    g = E.gospa(np.zeros((1, 3)), np.array([[10.0, 0, 0]]))  # too far: one missed, one false
    assert (g.missed, g.false, g.localisation) == (12.5, 12.5, 0.0) and g.truth_to_track[0] == -1
    g = E.gospa(np.array([[1.0, 0, 0], [9.0, 9, 9]]), np.array([[0.0, 0, 0]]))
    assert g.localisation == pytest.approx(1.0) and g.false == 12.5 and g.truth_to_track.tolist() == [0]
    assert g.distance == pytest.approx(np.sqrt(13.5))


def test_simulated_noise_has_the_stated_covariance_and_stereo_depth_sigma():
    cam = camera_preset("zed-vga")
    sim = E.MeasurementSimulator(cam, np.random.default_rng(0), p_detect=1.0)
    pose = E.SCENARIOS["clutter"].host_pose(0.0)
    truth = np.array([[15.0, 2.0, -6.0]])
    samples = np.array([sim.observe(0, pose, truth, np.zeros(1, bool))[0].p_ned_m for _ in range(1500)])
    tgt = sim.observe(0, pose, truth, np.zeros(1, bool))[0]
    np.testing.assert_allclose(samples.mean(axis=0), truth[0], atol=0.05)
    np.testing.assert_allclose(np.cov(samples.T), tgt.cov_ned_m2, atol=0.1 * np.abs(tgt.cov_ned_m2).max())
    los = (truth[0] - pose.p_ned_m) / np.linalg.norm(truth[0] - pose.p_ned_m)
    z_cam = float(E.ned_to_cam(cam, pose, truth[0])[2])
    assert np.sqrt(los @ tgt.cov_ned_m2 @ los) == pytest.approx(float(cam.depth_sigma_m(z_cam)), rel=1e-6)


def test_clutter_is_poisson_and_inside_the_view():
    sim = E.MeasurementSimulator(camera_preset("zed-vga"), np.random.default_rng(1), clutter_per_frame=4.0)
    pose = E.SCENARIOS["clutter"].host_pose(1.0)
    frames = [sim.observe(0, pose, np.zeros((0, 3)), np.zeros(0, bool)) for _ in range(400)]
    counts = np.array([len(f) for f in frames])
    assert counts.mean() == pytest.approx(4.0, abs=0.3)
    pts = np.array([t.p_ned_m for f in frames for t in f])
    # drawn uniformly in the frustum, then perturbed by stereo noise: almost all stay inside
    assert sim.in_view(pose, pts).mean() > 0.95
    assert sim.clutter_density_per_m3() == pytest.approx(4.0 / sim.fov_volume_m3())


def test_hidden_and_out_of_view_intruders_are_not_detected():
    sim = E.MeasurementSimulator(camera_preset("zed-vga"), np.random.default_rng(2), p_detect=1.0)
    pose = E.SCENARIOS["clutter"].host_pose(0.0)
    truth = np.array([[10.0, 0.0, -5.0], [10.0, 0.0, -5.0], [-10.0, 0.0, -5.0], [40.0, 0.0, -5.0]])
    assert sim.in_view(pose, truth).tolist() == [True, True, False, False]
    assert len(sim.observe(0, pose, truth, np.array([False, True, False, False]))) == 1


def test_two_crossing_drones_keep_their_ids():
    for seed in range(3):
        score = E.run_scenario(E.SCENARIOS["two-crossing"], seed)
        assert score.id_switches == 0 and score.never_confirmed == 0
        assert score.gospa < 1.0


def test_cli_prints_json_last(capsys):
    assert E.main(["--scenario", "dropouts", "--runs", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    row = out["scenarios"]["dropouts"]
    for key in ("gospa_m", "gospa_localisation_m2", "gospa_missed_m2", "gospa_false_m2", "id_switches",
                "confirmation_delay_s_mean"):
        assert key in row
    assert out["gospa"] == {"c_m": 5.0, "p": 2, "alpha": 2.0}
