import numpy as np

from companion.frames import R_from_euler
from companion.intent import MissionIntent
from companion.types import VehicleState


def _v(p, v=(0, 0, 0)):
    return VehicleState(0, np.asarray(p, float), np.asarray(v, float), R_from_euler(0, 0, 0), True, False)


def test_intent_points_at_waypoint_at_cruise_speed_and_advances():
    it = MissionIntent([(20, 0, -5), (20, 20, -5)], cruise_speed_m_s=2.0)
    v = _v((0, 0, -5))
    it.observe(v, False)
    assert np.allclose(it.desired_velocity(v), [2, 0, 0])
    v2 = _v((19.5, 0, -5))
    it.observe(v2, False)
    d = it.desired_velocity(v2)
    assert d[1] > 1.9 and abs(d[0]) < 0.1


def test_intent_brakes_at_the_last_waypoint_and_stops_after():
    it = MissionIntent([(10, 0, -5)], cruise_speed_m_s=3.0)
    v = _v((9.5, 0, -5))
    it.observe(_v((0, 0, -5)), False)
    assert np.linalg.norm(it.desired_velocity(v)) < 1.01
    it.observe(_v((10, 0, -5)), False)
    assert np.allclose(it.desired_velocity(_v((10, 0, -5))), 0)


def test_intent_without_mission_latches_velocity_while_autopilot_flies():
    it = MissionIntent(None)
    it.observe(_v((0, 0, 0), (1.5, 0.5, 0)), companion_in_control=False)
    it.observe(_v((0, 0, 0), (0, 3, 0)), companion_in_control=True)
    assert np.allclose(it.desired_velocity(_v((0, 0, 0))), [1.5, 0.5, 0])
