"""Setpoints in flight between decision and acting time."""

import numpy as np
import pytest

from avoidance.setpoints import SetpointsInFlight

MS = 1_000_000


def test_setpoint_in_force_after_latency():
    sf = SetpointsInFlight(250 * MS)
    default = np.array([4.0, 0, 0])
    sf.record(0, np.array([0, 1.0, 0]))
    sf.record(100 * MS, np.array([0, 2.0, 0]))
    np.testing.assert_allclose(sf.in_force(200 * MS, default), default)
    np.testing.assert_allclose(sf.in_force(250 * MS, default), [0, 1, 0])
    np.testing.assert_allclose(sf.in_force(400 * MS, default), [0, 2, 0])


def test_host_follows_setpoints_piecewise():
    # Hovering; a 1 m/s east setpoint issued at t=0 acts from 0.25 s; large accel = instant.
    sf = SetpointsInFlight(250 * MS)
    sf.record(0, np.array([0, 1.0, 0]))
    p, v = sf.host_at(np.zeros(3), np.zeros(3), 0, 1000 * MS, 1e6, np.zeros(3))
    np.testing.assert_allclose(v, [0, 1, 0])
    assert p[1] == pytest.approx(0.75, abs=1e-5)


def test_no_setpoints_follows_default():
    sf = SetpointsInFlight(250 * MS)
    p, v = sf.host_at(np.zeros(3), np.zeros(3), 0, 1000 * MS, 3.0, np.array([3.0, 0, 0]))
    np.testing.assert_allclose(v, [3, 0, 0])
    np.testing.assert_allclose(p, [1.5, 0, 0])


def test_old_entries_pruned_and_backwards_time_clears():
    sf = SetpointsInFlight(250 * MS)
    for k in range(10):
        sf.record(k * 100 * MS, np.array([k, 0.0, 0]))
    sf.host_at(np.zeros(3), np.zeros(3), 900 * MS, 1000 * MS, 3.0, np.zeros(3))
    assert len(sf) <= 4
    sf.record(0, np.zeros(3))
    assert len(sf) == 1
    with pytest.raises(ValueError):
        SetpointsInFlight(-1)
