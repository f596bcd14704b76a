"""Velocity planner: threats, admissible commands, limits, hysteresis, several intruders."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidance.cpa import ramped_closest_approach
from avoidance.planner import AvoidanceConfig, Avoider
from companion.types import Track, VehicleState

CFG = AvoidanceConfig()
DT_NS = 50_000_000  # 20 Hz decisions


def vehicle(p=(0.0, 0.0, -10.0), v=(4.0, 0.0, 0.0), t_ns=0, armed=True, landed=False):
    return VehicleState(t_ns, np.array(p, float), np.array(v, float), np.eye(3), armed=armed, landed=landed)


def track(p, v, t_ns=0, tid=1, sigma=0.1, confirmed=True):
    return Track(tid, t_ns, np.r_[np.array(p, float), np.array(v, float)], np.eye(6) * sigma**2, confirmed)


def acting_miss(cmd, tracks, veh, cfg=CFG):
    """Miss distances (per track) of a command under the planner's own host and intruder model."""
    lat = cfg.latency_s
    p_act = veh.p_ned_m + veh.v_ned_m_s * lat
    p_rel = np.stack([t.p_ned_m + t.v_ned_m_s * lat - p_act for t in tracks])
    v_o = np.stack([t.v_ned_m_s for t in tracks])
    d, _, _ = ramped_closest_approach(p_rel, v_o, veh.v_ned_m_s, cmd.v_ned_m_s[None], cfg.max_accel_m_s2,
                                      cfg.horizon_s)
    return d[0]


def fly(avoider, tracks_at, v_desired, steps, p0=(0.0, 0.0, -10.0), v0=(4.0, 0.0, 0.0), cfg=CFG,
        delay_steps=None):
    """Closed loop: perfect tracks, a host that follows each setpoint within the acceleration limit,
    and commands that act `latency_s` after the decision (a delay line), as the planner assumes."""
    p, v = np.array(p0, float), np.array(v0, float)
    delay = round(cfg.latency_s / (DT_NS * 1e-9)) if delay_steps is None else delay_steps
    pending = [v_desired] * delay
    out = []
    for i in range(steps):
        t_ns = i * DT_NS
        veh = vehicle(p, v, t_ns)
        cmd = avoider.decide(t_ns, tracks_at(t_ns), veh, v_desired)
        pending.append(v_desired if cmd.v_ned_m_s is None else cmd.v_ned_m_s)
        target = pending.pop(0)
        dv = target - v
        step = cfg.max_accel_m_s2 * DT_NS * 1e-9
        v = v + dv * min(1.0, step / max(np.linalg.norm(dv), 1e-12))
        p = p + v * DT_NS * 1e-9
        out.append((t_ns, p.copy(), v.copy(), cmd))
    return out


def head_on(t_ns, start=(30.0, 0.0, -10.0), v=(-2.0, 0.0, 0.0), tid=1):
    p = np.array(start) + np.array(v) * t_ns * 1e-9
    return track(p, v, t_ns, tid)


def test_head_on_gives_safe_command_within_limits():
    veh = vehicle()
    trs = [head_on(0)]
    cmd = Avoider().decide(0, trs, veh, np.array([4.0, 0.0, 0.0]))
    assert cmd.threat and cmd.v_ned_m_s is not None
    assert acting_miss(cmd, trs, veh).min() >= CFG.safety_radius_m
    assert np.linalg.norm(cmd.v_ned_m_s[:2]) <= CFG.max_speed_m_s + 1e-9
    assert np.linalg.norm(cmd.v_ned_m_s - veh.v_ned_m_s) <= CFG.max_accel_m_s2 * CFG.reach_time_s + 1e-9
    assert cmd.v_ned_m_s[1] > 0.0, "head-on: turn right (east when flying north)"
    assert "right" in cmd.reason
    assert cmd.min_separation_m >= CFG.safety_radius_m and 0 < cmd.time_to_cpa_s < CFG.horizon_s


def test_closed_loop_head_on_keeps_separation_and_ends():
    v_des = np.array([4.0, 0.0, 0.0])
    log = fly(Avoider(), lambda t: [head_on(t)], v_des, steps=200)
    sep = min(np.linalg.norm(head_on(t).p_ned_m - p) for t, p, _, _ in log)
    assert sep >= CFG.safety_radius_m
    assert any(c.threat for *_, c in log)
    assert log[-1][3].v_ned_m_s is None and not log[-1][3].threat
    assert all(-p[2] >= CFG.min_alt_m for _, p, _, _ in log)


def test_lateral_before_vertical_in_level_head_on():
    v_des = np.array([4.0, 0.0, 0.0])
    log = fly(Avoider(), lambda t: [head_on(t)], v_des, steps=200)
    cmds = [c.v_ned_m_s for *_, c in log if c.v_ned_m_s is not None]
    assert cmds and all(abs(c[2]) < 1e-9 for c in cmds)
    assert max(c[1] for c in cmds) > 0.3


def test_hovering_host_steps_right_of_the_intruder():
    # Hovering, intruder coming from the north: facing it, right is east.
    veh = vehicle(v=(0.0, 0.0, 0.0))
    cmd = Avoider().decide(0, [track((15.0, 0.0, -10.0), (-3.0, 0.0, 0.0))], veh, np.zeros(3))
    assert cmd.threat and cmd.v_ned_m_s[1] > 0.3 and "right" in cmd.reason


def test_hovering_host_keeps_its_side_while_the_intruder_passes():
    v_des = np.zeros(3)
    kw = dict(start=(15.0, 0.0, -10.0), v=(-3.0, 0.0, 0.0))
    log = fly(Avoider(), lambda t: [head_on(t, **kw)], v_des, steps=160, v0=(0.0, 0.0, 0.0))
    east = [c.v_ned_m_s[1] for *_, c in log if c.v_ned_m_s is not None and abs(c.v_ned_m_s[1]) > 0.2]
    assert east and all(e > 0 for e in east)
    sep = min(np.linalg.norm(head_on(t, **kw).p_ned_m - p) for t, p, _, _ in log)
    assert sep >= CFG.safety_radius_m


def test_commands_stay_within_latency_and_reach_of_the_current_velocity():
    v_des = np.array([4.0, 0.0, 0.0])
    kws = [dict(start=(20.0, 0.0, -10.0), v=(-4.0, 0.0, 0.0), tid=1)]
    log = fly(Avoider(), lambda t: [head_on(t, **k) for k in kws], v_des, steps=120)
    bound = CFG.max_accel_m_s2 * (CFG.reach_time_s + CFG.latency_s) + 1e-9
    for i in range(1, len(log)):
        c = log[i][3]
        if c.v_ned_m_s is not None:
            assert np.linalg.norm(c.v_ned_m_s - log[i - 1][2]) <= bound


def test_time_going_backwards_resets_state():
    av = Avoider()
    tr = [track((20.0, 0.0, -10.0), (-2.0, 0, 0))]
    assert av.decide(10 * DT_NS, tr, vehicle(t_ns=10 * DT_NS), np.array([4.0, 0, 0])).threat
    assert av.threat
    cmd = av.decide(0, [], vehicle(), np.array([4.0, 0, 0]))
    assert not cmd.threat and not av.threat


def test_far_or_receding_track_gives_no_override():
    av = Avoider()
    far = av.decide(0, [track((200.0, 0.0, -10.0), (-2.0, 0, 0))], vehicle(), np.array([4.0, 0, 0]))
    assert far.v_ned_m_s is None and not far.threat and far.reason == "clear"
    away = av.decide(1, [track((10.0, 0.0, -10.0), (6.0, 0, 0))], vehicle(), np.array([4.0, 0, 0]))
    assert away.v_ned_m_s is None and not away.threat
    assert away.min_separation_m == pytest.approx(10.0 + 2.0 * CFG.latency_s, abs=1e-6)
    remembered = av.decide(2, [], vehicle(), np.array([4.0, 0, 0]))  # gone, remembered: still receding
    assert remembered.v_ned_m_s is None and remembered.reason == "clear"
    none = Avoider().decide(2, [], vehicle(), np.array([4.0, 0, 0]))
    assert none.v_ned_m_s is None and none.reason == "no tracks"


def test_unconfirmed_ignored_and_grounded_vehicle_left_alone():
    av = Avoider()
    tr = [track((20.0, 0.0, -10.0), (-2.0, 0, 0), confirmed=False)]
    assert av.decide(0, tr, vehicle(), np.array([4.0, 0, 0])).v_ned_m_s is None
    cfg = replace(CFG, confirmed_only=False)
    assert Avoider(cfg).decide(0, tr, vehicle(), np.array([4.0, 0, 0])).v_ned_m_s is not None
    landed = Avoider(cfg).decide(0, tr, vehicle(landed=True), np.array([4.0, 0, 0]))
    assert landed.v_ned_m_s is None and landed.reason == "not airborne"


def test_altitude_floor_never_commanded_below():
    # Low host (2.5 m, floor 2 m), intruder coming head-on from slightly above: descending would be
    # easy but must not go through the floor within the horizon.
    cfg = replace(CFG, vertical_weight=0.0)
    veh = vehicle(p=(0.0, 0.0, -2.5))
    trs = [track((20.0, 0.0, -3.5), (-3.0, 0.0, 0.0))]
    for i in range(20):
        cmd = Avoider(cfg).decide(i, trs, veh, np.array([4.0, 0.0, 0.0]))
        if cmd.v_ned_m_s is not None:
            alt_end = 2.5 - cmd.v_ned_m_s[2] * cfg.horizon_s
            assert alt_end >= cfg.min_alt_m - 1e-9
    low = [track((20.0, 0.0, -1.0), (-3.0, 0.0, 0.0))]
    below = Avoider(cfg).decide(0, low, vehicle(p=(0.0, 0.0, -1.0)), np.array([4.0, 0.0, 0.0]))
    assert below.v_ned_m_s is not None and below.v_ned_m_s[2] <= 0.0


def test_desired_descent_kept_when_safe_side_step_suffices():
    v_des = np.array([2.0, 0.0, 0.5])
    # The intruder descends alongside, so only a horizontal change separates them.
    cmd = Avoider().decide(0, [track((25.0, 0.0, -10.0), (-2.0, 0, 0.5))], vehicle(v=v_des), v_des)
    assert cmd.threat
    assert cmd.v_ned_m_s[2] == pytest.approx(0.5)


def test_noise_does_not_flip_side():
    rng = np.random.default_rng(7)
    v_des = np.array([4.0, 0.0, 0.0])

    def noisy(t_ns):
        tr = head_on(t_ns)
        x = tr.x_ned + np.r_[rng.normal(0, 0.15, 3), rng.normal(0, 0.1, 3)]
        return [replace(tr, x_ned=x)]

    log = fly(Avoider(), noisy, v_des, steps=200)
    onsets = sum(1 for a, b in zip(log, log[1:], strict=False) if b[3].threat and not a[3].threat)
    assert log[0][3].threat and onsets == 0, "one threat episode, no on/off flicker"
    east = [c.v_ned_m_s[1] for *_, c in log if c.v_ned_m_s is not None and abs(c.v_ned_m_s[1]) > 0.2]
    assert len(east) > 10
    assert all(e > 0 for e in east) or all(e < 0 for e in east)


def test_threat_ends_after_hold_time():
    cfg = replace(CFG, hold_s=1.0, memory_s=0.0)
    av = Avoider(cfg)
    v_des = np.array([4.0, 0.0, 0.0])
    threat = [track((20.0, 0.0, -10.0), (-2.0, 0.0, 0.0))]
    assert av.decide(0, threat, vehicle(), v_des).threat
    # The intruder is gone: clear, but the override holds for hold_s before it ends.
    states = [av.decide(k * DT_NS, [], vehicle(t_ns=k * DT_NS), v_des) for k in range(1, 30)]
    held = [c for c in states if c.threat]
    assert len(held) > 0 and all(c.v_ned_m_s is not None for c in held)
    first_off = next(k for k, c in enumerate(states, start=1) if not c.threat)
    assert (first_off - 1) * DT_NS * 1e-9 >= cfg.hold_s - 1e-9
    assert all(c.v_ned_m_s is None for c in states[first_off - 1:])


def test_vanished_threat_is_avoided_for_memory_s_then_forgotten():
    """A confirmed intruder that leaves the camera's view mid-manoeuvre (its track deleted) is still
    on its way: it stays a threat, predicted from its last state, until memory_s has passed."""
    cfg = replace(CFG, hold_s=0.5, memory_s=3.0)
    av = Avoider(cfg)
    v_des = np.array([2.0, 0.0, 0.0])
    threat = [track((25.0, 0.0, -10.0), (-2.0, 0.0, 0.0))]
    assert av.decide(0, threat, vehicle(v=(2.0, 0, 0)), v_des).threat
    states = [(k * DT_NS * 1e-9, av.decide(k * DT_NS, [], vehicle(v=(2.0, 0, 0), t_ns=k * DT_NS), v_des))
              for k in range(1, 100)]
    assert all(c.threat and c.v_ned_m_s is not None for t, c in states if t <= cfg.memory_s)
    assert all(not c.threat and c.reason == "no tracks" for t, c in states
               if t > cfg.memory_s + cfg.hold_s + 0.1)


def test_obstacle_ahead_of_a_slow_mission_is_flown_around():
    """A hovering drone 3 m ahead of a mission at 0.3 m/s: stopping in front of it is the velocity
    closest to the mission's, but it never ends the threat. The vehicle goes around it instead, never
    inside the safety radius, hands back, and the mission goes on past it."""
    v_des = np.array([0.3, 0.0, 0.0])
    obstacle = track((3.0, 0.0, -10.0), (0.0, 0.0, 0.0))
    log = fly(Avoider(), lambda t: [replace(obstacle, t_ns=t)], v_des, steps=800, v0=(0.0, 0.0, 0.0))
    dist = [np.linalg.norm(p - obstacle.p_ned_m) for _, p, _, _ in log]
    assert min(dist) >= CFG.safety_radius_m
    assert any(c.threat for *_, c in log)
    assert log[-1][1][0] > 3.0 + CFG.safety_radius_m, "got past the obstacle"
    assert not log[-1][3].threat and log[-1][3].v_ned_m_s is None, "handed back"


def test_intruder_out_of_view_is_remembered_while_predicted_near():
    """A track no longer seen is kept past memory_s while its predicted position is within
    near_memory_m of the host (being passed, it is beside or behind the camera); a moving one predicted
    far away is forgotten."""
    cfg = replace(CFG, memory_s=1.0, near_memory_m=8.0, near_memory_max_s=20.0)
    av = Avoider(cfg)
    v_des = np.array([1.0, 0.0, 0.0])
    obstacle = [track((4.0, 0.0, -10.0), (0.05, 0.0, 0.0), tid=7)]
    assert av.decide(0, obstacle, vehicle(v=(1.0, 0, 0)), v_des).threat
    near = av.decide(5 * 10**9, [], vehicle(v=(1.0, 0, 0), t_ns=5 * 10**9), v_des)
    assert near.threat, "remembered past memory_s while near"
    # moved 20 m away: a slow one is held where it was seen until near_memory_max_s (the mission may come
    # back), then forgotten
    far = {k: av.decide(k * DT_NS, [], vehicle(p=(-20.0, 0, -10.0), v=(1.0, 0, 0), t_ns=k * DT_NS), v_des)
           for k in range(101, 420)}
    assert far[399].reason == "clear" and far[419].reason == "no tracks"
    # a track predicted to have flown away is forgotten after memory_s, though it was near when seen
    av = Avoider(cfg)
    mover = [track((6.0, 3.0, -10.0), (0.0, 3.0, 0.0), tid=8)]
    av.decide(0, mover, vehicle(v=(1.0, 0, 0)), v_des)
    later = [av.decide(k * DT_NS, [], vehicle(v=(1.0, 0, 0), t_ns=k * DT_NS), v_des) for k in range(1, 80)]
    assert later[-1].reason == "no tracks"


def test_slow_intruder_out_of_view_is_held_where_it_was_last_seen():
    """Past memory_s a slow track's velocity is not trusted (mostly noise): the planner keeps avoiding
    the place it was last seen, instead of a place its noisy velocity would have carried it to."""
    cfg = replace(CFG, memory_s=1.0)
    av = Avoider(cfg)
    v_des = np.array([0.5, 0.0, 0.0])
    drifting = [track((5.0, 0.0, -10.0), (0.0, 0.6, 0.0), tid=3)]
    av.decide(0, drifting, vehicle(v=(0.5, 0, 0)), v_des)
    t_ns = 10 * 10**9  # CV would put it 6 m east, off the path; held, it blocks the path
    cmd = av.decide(t_ns, [], vehicle(v=(0.5, 0, 0), t_ns=t_ns), v_des)
    assert cmd.threat and cmd.v_ned_m_s is not None


def test_two_intruders_head_on_and_from_the_right():
    v_des = np.array([3.0, 0.0, 0.0])
    a = dict(start=(30.0, 0.0, -10.0), v=(-2.0, 0.0, 0.0), tid=1)
    b = dict(start=(15.0, 15.0, -10.0), v=(0.0, -3.0, 0.0), tid=2)
    log = fly(Avoider(), lambda t: [head_on(t, **a), head_on(t, **b)], v_des, steps=220, v0=v_des)
    assert any(c.threat for *_, c in log)
    for t, p, _, _ in log:
        for kw in (a, b):
            assert np.linalg.norm(head_on(t, **kw).p_ned_m - p) >= CFG.safety_radius_m


def test_three_intruders_separation_and_speed():
    v_des = np.array([3.0, 0.0, 0.0])
    kws = [dict(start=(30.0, 0.0, -10.0), v=(-2.0, 0.0, 0.0), tid=1),
           dict(start=(25.0, -12.0, -10.0), v=(-1.0, 1.5, 0.0), tid=2),
           dict(start=(20.0, 14.0, -11.0), v=(0.0, -2.5, 0.0), tid=3)]
    log = fly(Avoider(), lambda t: [head_on(t, **k) for k in kws], v_des, steps=220, v0=v_des)
    assert any(c.threat for *_, c in log)
    for t, p, v, _ in log:
        assert np.linalg.norm(v[:2]) <= CFG.max_speed_m_s + 1e-9
        for kw in kws:
            assert np.linalg.norm(head_on(t, **kw).p_ned_m - p) >= CFG.safety_radius_m


def test_uncertain_track_gets_a_wider_berth():
    veh = vehicle()
    v_des = np.array([4.0, 0.0, 0.0])
    sure = Avoider().decide(0, [track((30.0, 0.0, -10.0), (-2.0, 0, 0), sigma=0.05)], veh, v_des)
    vague = Avoider().decide(0, [track((30.0, 0.0, -10.0), (-2.0, 0, 0), sigma=0.8)], veh, v_des)
    assert vague.min_separation_m > sure.min_separation_m + 0.5


def test_no_admissible_velocity_maximises_miss_and_says_so():
    # Already inside the bubble: nothing keeps 2 m, so fly the least bad (away from the intruder).
    veh = vehicle(v=(0.0, 0.0, 0.0))
    cmd = Avoider().decide(0, [track((1.0, 0.0, -10.0), (0.0, 0.0, 0.0))], veh, np.zeros(3))
    assert cmd.threat and "no admissible" in cmd.reason
    assert cmd.v_ned_m_s[0] < -1.0, "moves away from an intruder 1 m ahead"


def test_bad_inputs_are_skipped_not_fatal():
    av = Avoider()
    bad = Track(9, 0, np.array([np.nan, 0, 0, 0, 0, 0]), np.eye(6), True)
    cmd = av.decide(0, [bad], vehicle(), np.array([4.0, 0, 0]))
    assert cmd.v_ned_m_s is None
    bad_cov = Track(3, 0, np.array([30.0, 0, -10, -2, 0, 0]), np.full((6, 6), np.nan), True)
    assert av.decide(1, [bad_cov], vehicle(), np.array([np.nan, 0, 0])).threat
    nan_vehicle = VehicleState(2, np.array([np.nan, 0, 0]), np.zeros(3), np.eye(3), True, False)
    assert av.decide(2, [], nan_vehicle, np.zeros(3)).reason == "bad vehicle state"


def test_config_validation():
    with pytest.raises(ValueError):
        AvoidanceConfig(safety_radius_m=0.0)
    with pytest.raises(ValueError):
        AvoidanceConfig(threat_on_margin_m=1.0, threat_off_margin_m=0.5)


pos = st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-16, -4))
vel = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-1, 1))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(pos, vel), min_size=1, max_size=3),
       st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1, 1)), st.floats(-12.0, -2.2))
def test_property_commands_respect_limits(intruders, v_host, alt_down):
    veh = vehicle(p=(0.0, 0.0, alt_down), v=v_host)
    trs = [track(p, v, tid=i) for i, (p, v) in enumerate(intruders)]
    cmd = Avoider().decide(0, trs, veh, np.array(v_host))
    if cmd.v_ned_m_s is None:
        assert not cmd.threat
        return
    v = cmd.v_ned_m_s
    assert np.linalg.norm(v[:2]) <= CFG.max_speed_m_s + 1e-9
    assert -CFG.max_climb_m_s - 1e-9 <= v[2] <= CFG.max_descent_m_s + 1e-9
    reach = CFG.max_accel_m_s2 * CFG.reach_time_s + 1e-9
    assert np.linalg.norm(v[:2] - veh.v_ned_m_s[:2]) <= reach
    if v_host[2] <= 0.0:  # a descent toward the floor may be cut harder than the reach allows
        assert np.linalg.norm(v - veh.v_ned_m_s) <= reach
    # the floor holds from where the command acts: latency_s on at the host's velocity (the
    # mission asks for that same velocity, so nothing in flight changes it)
    alt_act = -alt_down - v_host[2] * CFG.latency_s
    assert alt_act - max(v[2], 0.0) * CFG.horizon_s >= CFG.min_alt_m - 1e-9
    if "no admissible" not in cmd.reason:
        assert acting_miss(cmd, trs, veh).min() >= CFG.safety_radius_m - 1e-9


def test_marginal_noisy_track_does_not_flicker_the_override():
    # Passing 2.3 m to the side (bubble about 2.25 m) with noisy position: the miss straddles the
    # threat threshold, yet the override starts once and does not toggle.
    rng = np.random.default_rng(11)
    v_des = np.array([2.0, 0.0, 0.0])
    av = Avoider()
    states = []
    for k in range(200):
        t_ns = k * DT_NS
        p = np.array([40.0 - 2.0 * t_ns * 1e-9, 2.3, -10.0]) + rng.normal(0, 0.1, 3)
        tr = [track(p, (-2.0, 0.0, 0.0), t_ns)]
        host = vehicle(p=(2.0 * t_ns * 1e-9, 0.0, -10.0), v=v_des, t_ns=t_ns)
        states.append(av.decide(t_ns, tr, host, v_des).threat)
    onsets = sum(1 for a, b in zip(states, states[1:], strict=False) if b and not a) + int(states[0])
    assert onsets == 1
    assert states[-1], "still on: the pass is not over"


def test_climbs_when_a_wall_of_intruders_blocks_every_lateral_escape():
    v_des = np.array([3.0, 0.0, 0.0])
    kws = [dict(start=(14.0, 2.0 * k, -10.0), v=(-3.0, 0.0, 0.0), tid=k + 10) for k in range(-4, 5)]
    log = fly(Avoider(), lambda t: [head_on(t, **k) for k in kws], v_des, steps=160, v0=v_des)
    assert any(c.v_ned_m_s is not None and c.v_ned_m_s[2] < -0.3 for *_, c in log)
    for t, p, _, _ in log:
        for kw in kws:
            assert np.linalg.norm(head_on(t, **kw).p_ned_m - p) >= CFG.safety_radius_m


def _min_sep_with_biased_memory(cfg, start, v_true, v_bias, seen_s=2.0, v_des=(1.0, 0.0, 0.0)):
    """Closed loop against a crossing intruder seen for `seen_s` with its velocity off by `v_bias` (as
    estimated while it leaves the camera's view), then never again; min separation from the truth."""
    start, v_true, v_bias = (np.array(a, float) for a in (start, v_true, v_bias))

    def tracks_at(t_ns):
        t = t_ns * 1e-9
        return [] if t > seen_s else [track(start + v_true * t, v_true + v_bias, t_ns=t_ns, tid=5)]

    log = fly(Avoider(cfg), tracks_at, np.array(v_des, float), 300, v0=v_des)
    return min(np.linalg.norm(start + v_true * t * 1e-9 - p) for t, p, _, _ in log)


CROSSERS_WITH_BIASED_VELOCITY = [((8.0, -5.0, -10.0), (0.0, 0.8, 0.0), (0.3, 0.4, 0.0)),
                                 ((10.0, -4.0, -10.0), (-0.4, 0.8, 0.0), (0.3, 0.4, 0.0)),
                                 ((10.0, -4.0, -10.0), (-0.4, 0.8, 0.0), (0.0, -0.5, 0.0))]


@pytest.mark.parametrize("start,v_true,v_bias", CROSSERS_WITH_BIASED_VELOCITY)
def test_unseen_intruder_with_a_biased_velocity_is_still_missed_by_the_safety_radius(start, v_true, v_bias):
    """The bubble of a remembered track grows with the time it is unseen (memory_drift_fraction of its
    speed), so a velocity 0.5 m/s off (campaign seeds 1100095, 1100143) still leaves the safety radius."""
    assert _min_sep_with_biased_memory(CFG, start, v_true, v_bias) >= CFG.safety_radius_m


def test_without_memory_drift_a_biased_velocity_brings_the_intruder_inside_the_radius():
    """The cases above are not passed by luck: with no drift allowance each flies inside 2 m."""
    cfg = replace(CFG, memory_drift_fraction=0.0, memory_drift_min_m_s=0.0)
    seps = [_min_sep_with_biased_memory(cfg, *case) for case in CROSSERS_WITH_BIASED_VELOCITY]
    assert all(s < CFG.safety_radius_m for s in seps), seps


def test_a_passed_remembered_track_does_not_hold_the_vehicle_in_its_grown_bubble():
    """Drift widens the bubble of a remembered track only while it closes in: one the host is drawing
    away from, though inside its grown bubble, leaves the mission alone; one closing in is avoided
    with the grown bubble where the plain one would not have been."""
    v_des = np.array([1.0, 0.0, 0.0])
    # flying beside the host, 4 m to its left, drifting away at 0.3 m/s
    av = Avoider(CFG)
    beside = track((0.0, -4.0, -10.0), (1.0, -0.3, 0.0), tid=4)
    assert av.decide(0, [beside], vehicle(v=(1.0, 0, 0)), v_des).v_ned_m_s is None
    t_ns = 4 * 10**9  # unseen 4 s: 5.2 m away, its bubble 4 m + drift 0.6 x 1.04 m/s x 4 s = 6.5 m
    cmd = av.decide(t_ns, [], vehicle(p=(4.0, 0.0, -10.0), v=(1.0, 0, 0), t_ns=t_ns), v_des)
    assert cmd.v_ned_m_s is None and cmd.reason == "clear", cmd.reason
    # closing in from ahead, to pass 4.6 m abeam: outside the plain 4 m bubble, inside the grown one
    ahead = track((12.0, 4.6, -10.0), (-1.5, 0.0, 0.0), tid=5)
    no_drift = replace(CFG, memory_drift_fraction=0.0, memory_drift_min_m_s=0.0)
    for cfg, threat in ((CFG, True), (no_drift, False)):
        av = Avoider(cfg)
        av.decide(0, [ahead], vehicle(v=(1.0, 0, 0)), v_des)
        cmd = av.decide(2 * 10**9, [], vehicle(p=(2.0, 0.0, -10.0), v=(1.0, 0, 0), t_ns=2 * 10**9), v_des)
        assert cmd.threat is threat, (cfg.memory_drift_fraction, cmd.reason)
