"""Setpoints in flight between decision and acting time."""

import numpy as np
import pytest

from avoidance.pipeline import SetpointPipeline

MS = 1_000_000


def test_setpoint_in_force_after_latency():
    pl = SetpointPipeline(250 * MS)
    default = np.array([4.0, 0, 0])
    pl.record(0, np.array([0, 1.0, 0]))
    pl.record(100 * MS, np.array([0, 2.0, 0]))
    np.testing.assert_allclose(pl.in_force(200 * MS, default), default)
    np.testing.assert_allclose(pl.in_force(250 * MS, default), [0, 1, 0])
    np.testing.assert_allclose(pl.in_force(400 * MS, default), [0, 2, 0])


def test_host_follows_pipeline_piecewise():
    # Hovering; a 1 m/s east setpoint issued at t=0 acts from 0.25 s; large accel = instant.
    pl = SetpointPipeline(250 * MS)
    pl.record(0, np.array([0, 1.0, 0]))
    p, v = pl.host_at(np.zeros(3), np.zeros(3), 0, 1000 * MS, 1e6, np.zeros(3))
    np.testing.assert_allclose(v, [0, 1, 0])
    assert p[1] == pytest.approx(0.75, abs=1e-5)


def test_empty_pipeline_follows_default():
    pl = SetpointPipeline(250 * MS)
    p, v = pl.host_at(np.zeros(3), np.zeros(3), 0, 1000 * MS, 3.0, np.array([3.0, 0, 0]))
    np.testing.assert_allclose(v, [3, 0, 0])
    np.testing.assert_allclose(p, [1.5, 0, 0])


def test_old_entries_pruned_and_backwards_time_clears():
    pl = SetpointPipeline(250 * MS)
    for k in range(10):
        pl.record(k * 100 * MS, np.array([k, 0.0, 0]))
    pl.host_at(np.zeros(3), np.zeros(3), 900 * MS, 1000 * MS, 3.0, np.zeros(3))
    assert len(pl) <= 4
    pl.record(0, np.zeros(3))
    assert len(pl) == 1
    with pytest.raises(ValueError):
        SetpointPipeline(-1)
