"""Encounter generator: specs and scenarios are deterministic, in range, and real threats."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.encounters import (
    GEOMETRIES,
    MIN_HOST_SPEED_M_S,
    conflict_leg_start_s,
    host_nominal_n,
    make_scenario,
    make_spec,
)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_spec_ranges_and_intruder_count(geometry):
    spec = make_spec(geometry, 12)
    assert MIN_HOST_SPEED_M_S <= spec.host_speed_m_s <= 3.0
    assert all(0.0 <= s <= 3.0 for s in spec.intruder_speeds_m_s)
    assert len(spec.intruder_speeds_m_s) == {"two": 2, "three": 3}.get(geometry, 1)


def test_unknown_geometry_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown geometry"):
        make_spec("loop-the-loop", 1)


def test_same_seed_same_scenario_other_seed_differs():
    a, b = make_scenario(make_spec("three", 5)), make_scenario(make_spec("three", 5))
    assert a == b
    assert make_scenario(make_spec("three", 6)) != a


def test_nominal_path_accelerates_then_cruises():
    assert host_nominal_n(0.0, 2.0) == 0.0
    assert host_nominal_n(5.0, 0.0) == 0.0
    t_acc = 2.0 / 3.0
    assert host_nominal_n(t_acc, 2.0) == pytest.approx(0.5 * 3.0 * t_acc ** 2)
    assert host_nominal_n(t_acc + 1.0, 2.0) - host_nominal_n(t_acc, 2.0) == pytest.approx(2.0)


@settings(max_examples=25, deadline=None)
@given(geometry=st.sampled_from(GEOMETRIES), seed=st.integers(0, 10**6))
def test_mission_flies_the_drawn_speed(geometry, seed):
    """The intruders aim at the nominal path at the drawn speed, so the mission must fly exactly
    that speed (a slower floor once turned collision courses into 1.5 m misses)."""
    spec = make_spec(geometry, seed)
    sc = make_scenario(spec)
    assert sc.cruise_speed_m_s == pytest.approx(spec.host_speed_m_s)
    # longer than the autopilots' 2 m acceptance radius, so it is not over before it starts
    assert sc.mission_ned_m[-1][0] >= 3.0


@settings(max_examples=25, deadline=None)
@given(geometry=st.sampled_from(GEOMETRIES), seed=st.integers(0, 10**6))
def test_every_intruder_crosses_the_nominal_path(geometry, seed):
    """Unavoided, each intruder comes within 1 m of where the host will be (a real threat)."""
    spec = make_spec(geometry, seed)
    sc = make_scenario(spec)
    ts = np.arange(0.0, sc.duration_s, 0.05)
    host = np.stack([[host_nominal_n(t, spec.host_speed_m_s), 0.0, -sc.takeoff_alt_m] for t in ts])
    for path in sc.intruders:
        intr = np.stack([path.position(t) for t in ts])
        assert np.min(np.linalg.norm(intr - host, axis=1)) < 1.0
        assert np.all(intr[:, 2] <= -1.0 + 1e-9)  # never below 1 m above ground


def test_conflict_leg_starts_after_the_turn():
    sc = make_scenario(make_spec("turning", 3))
    path = sc.intruders[0]
    spec = make_spec("turning", 3)
    assert len(path.t_s) == 4  # start, turn, conflict, end
    assert conflict_leg_start_s(path, spec.host_speed_m_s, sc.takeoff_alt_m) == path.t_s[1]
    sc = make_scenario(make_spec("descending", 3))
    spec = make_spec("descending", 3)
    assert conflict_leg_start_s(sc.intruders[0], spec.host_speed_m_s, sc.takeoff_alt_m) == 0.0
