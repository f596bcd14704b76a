"""The point-mass multicopter: response, limits, attitude from acceleration, guidance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import R_from_quat, euler_from_R
from sitl.vehicle import Vehicle, VehicleLimits, stopping_speed, wrap_pi

DT = 0.01


def airborne(alt: float = 10.0, **kw) -> Vehicle:
    v = Vehicle(p_ned_m=(0.0, 0.0, -alt), **kw)
    v.motors_on = True
    v.hold()
    return v


def fly(v: Vehicle, seconds: float) -> list[np.ndarray]:
    vel = []
    for _ in range(int(round(seconds / DT))):
        v.step(DT)
        vel.append(v.v_ned_m_s.copy())
    return vel


def test_velocity_has_first_order_response_and_settles():
    v = airborne()
    v.set_velocity(np.array([0.5, 0.0, 0.0]))  # small step: not acceleration-limited
    vel = fly(v, 3.0)
    tau = v.limits.tau_v_s
    k = int(round(tau / DT))
    assert abs(vel[k - 1][0] - 0.5 * (1 - math.exp(-1))) < 0.02
    assert abs(vel[-1][0] - 0.5) < 1e-3


def test_speed_and_acceleration_limits():
    v = airborne(30.0)
    lim = v.limits
    v.set_velocity(np.array([40.0, 40.0, -20.0]))
    vel = np.array(fly(v, 8.0))
    h = np.hypot(vel[:, 0], vel[:, 1])
    assert h.max() <= lim.max_speed_h_m_s + 1e-9 and h[-1] > lim.max_speed_h_m_s - 0.01
    assert vel[:, 2].min() >= -lim.max_climb_m_s - 1e-9
    acc = np.diff(vel, axis=0) / DT
    assert np.hypot(acc[:, 0], acc[:, 1]).max() <= lim.max_accel_h_m_s2 + 1e-9
    assert np.abs(acc[:, 2]).max() <= lim.max_accel_v_m_s2 + 1e-9
    v.set_velocity(np.array([0.0, 0.0, 10.0]))
    vel = np.array(fly(v, 3.0))
    assert vel[:, 2].max() <= lim.max_descent_m_s + 1e-9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-6, 6)), min_size=1, max_size=4))
def test_limits_hold_for_any_command_sequence(cmds):
    v = airborne(200.0)
    lim = v.limits
    prev = v.v_ned_m_s.copy()
    for c in cmds:
        v.set_velocity(np.array(c))
        for _ in range(60):
            v.step(DT)
            a = (v.v_ned_m_s - prev) / DT
            prev = v.v_ned_m_s.copy()
            assert math.hypot(*v.v_ned_m_s[:2]) <= lim.max_speed_h_m_s + 1e-9
            assert -lim.max_climb_m_s - 1e-9 <= v.v_ned_m_s[2] <= lim.max_descent_m_s + 1e-9
            assert math.hypot(*a[:2]) <= lim.max_accel_h_m_s2 + 1e-6
            assert math.hypot(v.roll_rad, v.pitch_rad) <= lim.max_tilt_rad + 1e-9


def test_tilt_follows_acceleration():
    v = airborne()
    v.set_velocity(np.array([5.0, 0.0, 0.0]))
    fly(v, 0.6)  # acceleration-limited for > 1 s: the attitude lag has settled
    assert v.pitch_rad < -0.2 and abs(v.roll_rad) < 1e-9  # speeding up north: nose down
    # the thrust axis matches a - g
    a = v.a_ned_m_s2
    z_body = R_from_quat(v.q_ned_body)[:, 2]
    expect = (np.array([0, 0, 9.80665]) - a) / np.linalg.norm(np.array([0, 0, 9.80665]) - a)
    assert np.allclose(z_body, expect, atol=2e-3)
    v2 = airborne(yaw_rad=math.pi / 2)
    v2.set_velocity(np.array([0.0, -5.0, 0.0]), yaw_rad=math.pi / 2)  # facing east, move west
    fly(v2, 0.6)
    assert v2.pitch_rad > 0.2  # braking backwards: nose up
    roll, pitch, yaw = euler_from_R(v2.R_ned_body)
    assert abs(yaw - math.pi / 2) < 1e-6 and abs(pitch - v2.pitch_rad) < 1e-9


def test_body_rates_stay_plausible_for_a_step_command():
    v = airborne()
    rates = []
    for cmd in ([8.0, 0.0, 0.0], [-8.0, 3.0, 0.0], [0.0, 0.0, 0.0]):
        v.set_velocity(np.array(cmd))
        for _ in range(300):
            v.step(DT)
            rates.append(math.hypot(v.roll_rate_rad_s, v.pitch_rate_rad_s))
    assert max(rates) <= v.limits.max_tilt_rate_rad_s + 1e-9  # MC_ROLLRATE_MAX 220 deg/s


def test_steady_flight_is_level():
    v = airborne()
    v.set_velocity(np.array([3.0, 1.0, 0.0]))
    fly(v, 10.0)
    assert abs(v.roll_rad) < 1e-3 and abs(v.pitch_rad) < 1e-3


def test_yaw_rate_limit_and_yaw_hold():
    v = airborne()
    v.set_velocity(np.zeros(3), yaw_rad=math.pi * 0.9)
    rates = []
    for _ in range(100):
        v.step(DT)
        rates.append(v.yaw_rate_rad_s)
    assert max(abs(r) for r in rates) <= v.limits.max_yaw_rate_rad_s + 1e-12
    fly(v, 10.0)
    assert abs(wrap_pi(v.yaw_rad - math.pi * 0.9)) < 1e-3
    v.set_velocity(np.array([2.0, 0.0, 0.0]))  # no yaw given: hold it
    fly(v, 3.0)
    assert abs(wrap_pi(v.yaw_rad - math.pi * 0.9)) < 1e-6


def test_yaw_to_travel_turns_the_nose():
    v = airborne()
    v.set_velocity(np.array([0.0, -2.0, 0.0]), yaw_to_travel=True)
    fly(v, 6.0)
    assert abs(wrap_pi(v.yaw_rad + math.pi / 2)) < 0.01


def test_goto_arrives_and_brakes_without_overshoot():
    v = airborne(5.0)
    v.goto(np.array([20.0, 0.0, -5.0]), 4.0)
    n = []
    for _ in range(2000):
        v.step(DT)
        n.append(v.p_ned_m[0])
    assert max(n) <= 20.0 + 0.05
    assert abs(n[-1] - 20.0) < 0.02 and np.linalg.norm(v.v_ned_m_s) < 0.01
    assert max(np.diff(n)) / DT <= 4.0 + 1e-6


def test_goto_keeps_a_straight_line_when_climbing():
    v = airborne(2.0)
    v.goto(np.array([10.0, 0.0, -12.0]), 12.0)
    off = []
    for _ in range(1500):
        v.step(DT)
        p = v.p_ned_m
        off.append(abs((-p[2] - 2.0) - p[0]))  # the line N = climb
    assert max(off) < 0.6
    assert v.distance_to(np.array([10.0, 0.0, -12.0])) < 0.05


def test_hold_brakes_to_a_stop():
    v = airborne()
    v.set_velocity(np.array([6.0, 0.0, 0.0]))
    fly(v, 5.0)
    n0 = v.p_ned_m[0]
    v.hold()
    fly(v, 8.0)
    stop = 36.0 / (2 * v.limits.max_accel_h_m_s2)
    assert np.linalg.norm(v.v_ned_m_s) < 0.01
    assert abs(v.p_ned_m[0] - n0 - stop) < 1.5


def test_takeoff_and_land_on_the_ground_plane():
    v = Vehicle()
    v.motors_on = True
    v.idle()
    fly(v, 1.0)
    assert v.landed and np.all(v.p_ned_m == 0)
    v.goto(np.array([0.0, 0.0, -4.0]), v.limits.takeoff_speed_m_s, yaw_to_travel=False)
    vel = fly(v, 8.0)
    assert min(x[2] for x in vel) >= -v.limits.takeoff_speed_m_s - 1e-9
    assert abs(v.p_ned_m[2] + 4.0) < 0.02 and not v.on_ground
    v.land()
    vel = fly(v, 10.0)
    assert max(x[2] for x in vel) <= v.limits.land_speed_m_s + 1e-9
    assert v.landed and v.p_ned_m[2] == 0.0


def test_unpowered_vehicle_falls_and_stays_on_the_ground():
    v = airborne(2.0)
    v.motors_on = False
    fly(v, 1.5)
    assert v.on_ground and np.all(v.v_ned_m_s == 0)


def test_velocity_filter_sees_desired_velocity():
    v = airborne()
    seen = []

    def stop_north(vd: np.ndarray, veh: Vehicle) -> np.ndarray:
        seen.append(vd.copy())
        out = vd.copy()
        out[0] = min(out[0], 0.0)
        return out

    v.velocity_filter = stop_north
    v.set_velocity(np.array([3.0, 1.0, 0.0]))
    fly(v, 5.0)
    assert seen and abs(v.v_ned_m_s[0]) < 1e-9 and abs(v.v_ned_m_s[1] - 1.0) < 0.01


@pytest.mark.parametrize("bad", [
    lambda: Vehicle().set_velocity(np.array([math.nan, 0, 0])),
    lambda: Vehicle().goto(np.array([0, 0, 0]), 0.0),
    lambda: VehicleLimits(max_speed_h_m_s=0.0),
])
def test_bad_inputs_raise_clear_errors(bad):
    with pytest.raises(ValueError):
        bad()


def test_stopping_speed_law():
    assert stopping_speed(0.0, 3.0, 1.0) == 0.0
    assert stopping_speed(0.5, 3.0, 1.0) == 0.5  # P law near the target
    assert abs(stopping_speed(50.0, 3.0, 1.0) - math.sqrt(300.0)) < 1e-12
