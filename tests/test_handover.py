"""Handover state machine against a small model of each autopilot's mode logic."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.handover import (
    Handover,
    HandoverConfig,
    SendVelocity,
    SetMode,
    State,
    StatusText,
)
from companion.types import VehicleState, VelocityCommand

DT_NS = 50_000_000  # 20 Hz output loop
AWAY = np.array([0.0, 2.0, 0.0])


class FakeAutopilot:
    """Mode logic of the real thing, as far as the hand-over sees it: PX4 takes OFFBOARD only
    after >= 1 s of setpoints at >= 2 Hz; mode requests take effect `latency_s` later;
    `refuse` rejects every request."""

    def __init__(self, autopilot: str, mode: str, *, refuse: bool = False,
                 latency_s: float = 0.05) -> None:
        self.autopilot, self.mode, self.refuse = autopilot, mode, refuse
        self.armed, self.landed = True, False
        self.latency_ns = int(latency_s * 1e9)
        self._pending: list[tuple[int, str]] = []
        self._stream_since: int | None = None
        self._last_sp: int | None = None

    def vehicle(self, t_ns: int) -> VehicleState:
        due = [name for t_apply, name in self._pending if t_apply <= t_ns]
        self._pending = [(t_apply, name) for t_apply, name in self._pending if t_apply > t_ns]
        for name in due:
            if not self.refuse and self._accepts(name, t_ns):
                self.mode = name
        return VehicleState(t_ns=t_ns, p_ned_m=np.array([0.0, 0.0, -10.0]), v_ned_m_s=np.zeros(3),
                            R_ned_body=np.eye(3), armed=self.armed, landed=self.landed,
                            mode=self.mode, autopilot=self.autopilot)

    def _accepts(self, name: str, t_ns: int) -> bool:
        if self.autopilot == "px4" and name == "OFFBOARD":
            return self._stream_since is not None and t_ns - self._stream_since >= 1_000_000_000
        return True

    def apply(self, t_ns: int, actions) -> None:
        for a in actions:
            if isinstance(a, SetMode):
                self._pending.append((t_ns + self.latency_ns, a.name))
            elif isinstance(a, SendVelocity):
                if self._last_sp is None or t_ns - self._last_sp > 500_000_000:
                    self._stream_since = t_ns
                self._last_sp = t_ns


def threat_cmd(t_ns: int) -> VelocityCommand:
    return VelocityCommand(t_ns=t_ns, v_ned_m_s=AWAY.copy(), threat=True, reason="intruder 1")


def clear_cmd(t_ns: int) -> VelocityCommand:
    return VelocityCommand(t_ns=t_ns, v_ned_m_s=None, threat=False)


def run(h: Handover, ap: FakeAutopilot, threat_at, duration_s: float, t0_ns: int = 0,
        on_step=None):
    """Step at 20 Hz; `threat_at(t_s) -> bool`. Returns [(t_s, action, mode_before)]."""
    log = []
    for k in range(int(round(duration_s / 0.05))):
        t_ns = t0_ns + k * DT_NS
        if on_step is not None:
            on_step(t_ns * 1e-9, ap)
        v = ap.vehicle(t_ns)
        cmd = threat_cmd(t_ns) if threat_at(t_ns * 1e-9) else clear_cmd(t_ns)
        actions = h.step(t_ns, v, cmd)
        ap.apply(t_ns, actions)
        log += [(t_ns * 1e-9, a, v.mode) for a in actions]
    return log


def of(log, kind):
    return [(t, a) for t, a, _ in log if isinstance(a, kind)]


def max_gap_s(times) -> float:
    return float(np.max(np.diff(times))) if len(times) > 1 else 0.0


def test_px4_streams_before_offboard_and_hands_back_to_the_mission():
    h = Handover(HandoverConfig(px4_stream_while_idle=False))
    ap = FakeAutopilot("px4", "AUTO.MISSION")
    log = run(h, ap, lambda t: 1.0 <= t < 5.0, 9.0)
    modes = of(log, SetMode)
    sp_times = [t for t, _ in of(log, SendVelocity)]
    assert [a.name for _, a in modes] == ["OFFBOARD", "AUTO.MISSION"]
    t_first_sp = sp_times[0]
    assert t_first_sp == pytest.approx(1.05)  # second threat step: no take-over on one frame
    assert modes[0][0] - t_first_sp >= 1.5 - 1e-9  # >= 1.5 s of setpoints before OFFBOARD
    assert modes[1][0] == pytest.approx(4.95 + 1.0, abs=0.051)  # hold after clear, then back
    assert max_gap_s(sp_times) <= 0.05 + 1e-9  # 20 Hz, far inside COM_OF_LOSS_T
    assert sp_times[-1] < 6.1  # stops once the vehicle is back in AUTO.MISSION
    assert ap.mode == "AUTO.MISSION" and h.state is State.IDLE
    assert all(np.allclose(a.v_ned_m_s, AWAY) for _, a in of(log, SendVelocity))


def test_ardupilot_switches_to_guided_at_once_and_back_to_auto():
    h = Handover()
    ap = FakeAutopilot("ardupilot", "AUTO")
    log = run(h, ap, lambda t: 1.0 <= t < 3.0, 6.0)
    first_t = log[0][0]
    first_step = [a for t, a, _ in log if t == first_t]
    assert any(isinstance(a, SetMode) and a.name == "GUIDED" for a in first_step)
    assert any(isinstance(a, SendVelocity) for a in first_step)
    assert [a.name for _, a in of(log, SetMode)] == ["GUIDED", "AUTO"]
    assert ap.mode == "AUTO" and not h.in_control


def test_px4_idle_stream_makes_the_take_over_immediate():
    h = Handover()  # px4_stream_while_idle by default
    ap = FakeAutopilot("px4", "AUTO.MISSION")
    log = run(h, ap, lambda t: 3.0 <= t < 5.0, 8.0)
    idle = [(t, a) for t, a in of(log, SendVelocity) if t < 3.0]
    assert idle and all(np.allclose(a.v_ned_m_s, 0.0) for _, a in idle)  # its own velocity
    assert max_gap_s([t for t, _ in idle]) <= 0.1 + 1e-9  # 10 Hz while idle
    (t_off, _), (t_back, _) = of(log, SetMode)
    assert t_off == pytest.approx(3.05)  # the second threat step: no 1.5 s wait
    assert ap.mode == "AUTO.MISSION" and t_back == pytest.approx(4.95 + 1.0, abs=0.051)
    assert max_gap_s([t for t, _ in of(log, SendVelocity)]) <= 0.1 + 1e-9


def test_single_frame_blip_does_nothing():
    for autopilot, mode in (("px4", "AUTO.MISSION"), ("ardupilot", "AUTO")):
        h = Handover(HandoverConfig(px4_stream_while_idle=False))
        log = run(h, FakeAutopilot(autopilot, mode), lambda t: abs(t - 1.0) < 0.01, 3.0)
        assert log == []
    h = Handover()  # with the idle stream only the harmless own-velocity setpoints flow
    log = run(h, FakeAutopilot("px4", "AUTO.MISSION"), lambda t: abs(t - 1.0) < 0.01, 3.0)
    assert of(log, SetMode) == [] and of(log, StatusText) == []
    assert all(np.allclose(a.v_ned_m_s, 0.0) for _, a in of(log, SendVelocity))


def test_pilot_override_wins_and_blocks_take_over_until_threat_ends():
    h = Handover()
    ap = FakeAutopilot("px4", "AUTO.MISSION")

    def pilot(t_s: float, a: FakeAutopilot) -> None:
        if abs(t_s - 3.5) < 0.01:
            a.mode = "POSCTL"  # the pilot flips the switch mid-manoeuvre

    log = run(h, ap, lambda t: 1.0 <= t < 6.0, 6.0, on_step=pilot)
    assert ap.mode == "POSCTL" and h.state is State.OVERRIDDEN
    assert all(t < 3.5 for t, _ in of(log, SendVelocity))  # nothing after the override
    texts = [a.text for _, a in of(log, StatusText)]
    assert any("POSCTL" in s and "pilot" in s for s in texts)
    assert [a.name for _, a in of(log, SetMode)] == ["OFFBOARD"]  # we never fought back
    # the threat ends; after the hold time a new threat may be taken over again
    log2 = run(h, ap, lambda t: t >= 8.0, 5.0, t0_ns=6_000_000_000)
    assert of(log2, SendVelocity) and h.state in (State.PRESTREAM, State.ENGAGING, State.ACTIVE)


def test_px4_mission_ending_during_take_over_is_not_an_override():
    """PX4 switches AUTO.MISSION -> AUTO.LOITER by itself at the last waypoint; when that lands
    between our OFFBOARD request and its effect, the take-over goes on and gives back to LOITER."""
    h = Handover()
    ap = FakeAutopilot("px4", "AUTO.MISSION", latency_s=0.2)

    def mission_end(t_s: float, a: FakeAutopilot) -> None:
        if abs(t_s - 1.1) < 0.01:
            a.mode = "AUTO.LOITER"

    log = run(h, ap, lambda t: 1.0 <= t < 4.0, 7.0, on_step=mission_end)
    assert h.overrides == 0
    assert [a.name for _, a in of(log, SetMode)] == ["OFFBOARD", "AUTO.LOITER"]
    assert ap.mode == "AUTO.LOITER" and h.state is State.IDLE
    assert any(t > 3.0 for t, _ in of(log, SendVelocity))  # it really avoided


def test_ardupilot_pilot_override_to_loiter():
    h = Handover()
    ap = FakeAutopilot("ardupilot", "AUTO")

    def pilot(t_s: float, a: FakeAutopilot) -> None:
        if abs(t_s - 2.0) < 0.01:
            a.mode = "LOITER"

    log = run(h, ap, lambda t: t >= 1.0, 4.0, on_step=pilot)
    assert all(t < 2.0 for t, _ in of(log, SendVelocity)) and ap.mode == "LOITER"


def test_never_commands_while_disarmed_or_landed():
    for armed, landed in ((False, True), (True, True), (False, False)):
        h = Handover()
        ap = FakeAutopilot("ardupilot", "AUTO")
        ap.armed, ap.landed = armed, landed
        assert run(h, ap, lambda t: True, 3.0) == []


def test_disarm_mid_manoeuvre_stops_commanding():
    h = Handover()
    ap = FakeAutopilot("ardupilot", "AUTO")

    def disarm(t_s: float, a: FakeAutopilot) -> None:
        if t_s >= 2.0:
            a.armed = False

    log = run(h, ap, lambda t: True, 4.0, on_step=disarm)
    assert all(t < 2.0 for t, _ in of(log, SendVelocity))
    assert any("disarmed" in a.text for _, a in of(log, StatusText)) and h.state is State.IDLE


def test_px4_threat_gone_during_prestream_needs_no_mode_change():
    h = Handover(HandoverConfig(hold_after_clear_s=0.2, px4_stream_while_idle=False))
    ap = FakeAutopilot("px4", "AUTO.MISSION")
    log = run(h, ap, lambda t: t < 0.5, 3.0)
    assert of(log, SetMode) == [] and ap.mode == "AUTO.MISSION" and h.state is State.IDLE
    assert all(t < 0.8 for t, _ in of(log, SendVelocity))


def test_offboard_refused_gives_up_after_retries():
    h = Handover(HandoverConfig(max_mode_requests=3, mode_retry_s=1.0))
    ap = FakeAutopilot("ardupilot", "AUTO", refuse=True)
    log = run(h, ap, lambda t: True, 6.0)
    assert [a.name for _, a in of(log, SetMode)] == ["GUIDED"] * 3
    assert h.state is State.OVERRIDDEN
    t_give_up = max(t for t, _ in of(log, StatusText))
    assert all(t < t_give_up for t, _ in of(log, SendVelocity))


def test_threat_back_during_hand_back_keeps_control_without_calling_it_an_override():
    h = Handover(HandoverConfig(hold_after_clear_s=0.5))
    ap = FakeAutopilot("ardupilot", "AUTO", latency_s=0.2)
    # clear at 2.0 s -> hand-back asked at 2.5 s, in effect at 2.7 s; threat back at 2.55 s:
    # the vehicle passes through AUTO for a moment and must be taken back without a fight
    log = run(h, ap, lambda t: t < 2.0 or t >= 2.55, 6.0)
    names = [a.name for _, a in of(log, SetMode)]
    assert names[:3] == ["GUIDED", "AUTO", "GUIDED"]
    assert any(mode == "AUTO" and t > 2.6 for t, _, mode in log)  # it did pass through AUTO
    assert ap.mode == "GUIDED" and h.state is State.ACTIVE and h.overrides == 0
    sp_times = [t for t, _ in of(log, SendVelocity)]
    assert max_gap_s(sp_times) <= 0.05 + 1e-9


def test_hold_after_clear_is_configurable():
    h = Handover(HandoverConfig(hold_after_clear_s=2.5))
    ap = FakeAutopilot("ardupilot", "AUTO")
    log = run(h, ap, lambda t: t < 2.0, 6.0)
    back = [t for t, a in of(log, SetMode) if a.name == "AUTO"]
    assert back and back[0] == pytest.approx(2.0 + 2.5, abs=0.051)


def test_autopilot_fallback_when_vehicle_does_not_know():
    h = Handover(autopilot=lambda: "ardupilot")
    ap = FakeAutopilot("unknown", "AUTO")
    log = run(h, ap, lambda t: t >= 0.0, 0.2)
    assert [a.name for _, a in of(log, SetMode)] == ["GUIDED"]


def test_unknown_mode_is_handed_back_as_hold():
    h = Handover()
    ap = FakeAutopilot("ardupilot", "MODE99", latency_s=0.3)  # a mode our table does not know
    log = run(h, ap, lambda t: t < 1.0, 3.0)
    # parked in BRAKE: ArduCopter's LOITER would follow SITL's idle throttle stick down
    assert [a.name for _, a in of(log, SetMode)] == ["GUIDED", "BRAKE"] and h.overrides == 0


def test_ardupilot_hold_mode_is_configurable_and_checked():
    h = Handover(HandoverConfig(ardupilot_hold_mode="LOITER"))
    log = run(h, FakeAutopilot("ardupilot", "MODE99", latency_s=0.3), lambda t: t < 1.0, 3.0)
    assert [a.name for _, a in of(log, SetMode)] == ["GUIDED", "LOITER"]
    with pytest.raises(ValueError):
        HandoverConfig(ardupilot_hold_mode="NOT_A_MODE")


def test_bad_config_raises():
    with pytest.raises(ValueError):
        HandoverConfig(min_threat_steps=0)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([("px4", "AUTO.MISSION"), ("ardupilot", "AUTO")]),
       st.lists(st.booleans(), min_size=120, max_size=120),
       st.lists(st.tuples(st.integers(0, 119), st.sampled_from(["pilot", "disarm", "land"])),
                max_size=3),
       st.integers(1, 6))
def test_invariants_under_random_threats_and_interventions(ap_mode, threat_steps, events, latency):
    """Whatever the threat pattern and interventions: nothing is sent while disarmed or
    landed, PX4 OFFBOARD is only asked after >= 1.5 s of setpoints, nothing is sent between
    an override and the end of its threat, and setpoints never pause more than 0.1 s while
    the vehicle is in the offboard mode by our request."""
    autopilot, mission = ap_mode
    h = Handover()
    ap = FakeAutopilot(autopilot, mission, latency_s=0.05 * latency)
    offboard = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    pilot_mode = "POSCTL" if autopilot == "px4" else "LOITER"
    by_step = {k: e for k, e in events}
    sent: list[int] = []
    locked_until_clear = False
    clear_since = None
    for k in range(240):  # 12 s; the threat pattern repeats at half resolution
        t_ns = k * DT_NS
        ev = by_step.get(k // 2) if k % 2 == 0 else None
        if ev == "pilot":
            ap.mode = pilot_mode
        elif ev == "disarm":
            ap.armed = False
        elif ev == "land":
            ap.landed = True
        v = ap.vehicle(t_ns)
        threat = threat_steps[k // 2]
        cmd = threat_cmd(t_ns) if threat else clear_cmd(t_ns)
        state_before = h.state
        actions = h.step(t_ns, v, cmd)
        ap.apply(t_ns, actions)
        clear_since = None if threat else (t_ns if clear_since is None else clear_since)
        if h.state is State.OVERRIDDEN and state_before is not State.OVERRIDDEN:
            locked_until_clear = True
        if locked_until_clear and clear_since is not None and t_ns - clear_since >= 1_000_000_000:
            locked_until_clear = False
        commands = [a for a in actions if isinstance(a, SendVelocity | SetMode)]
        if not v.armed or v.landed:
            assert commands == []
        if locked_until_clear and h.state is State.OVERRIDDEN:
            assert commands == []
        for a in actions:
            if isinstance(a, SendVelocity):
                sent.append(t_ns)
            if isinstance(a, SetMode) and a.name == offboard and autopilot == "px4":
                run_start = sent[-1]
                for earlier in reversed(sent[:-1]):
                    if run_start - earlier > 300_000_000:
                        break
                    run_start = earlier
                assert t_ns - run_start >= 1_500_000_000
        if h.state is State.ACTIVE and v.mode == offboard and sent:
            assert t_ns - sent[-1] <= 100_000_000


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_take_over_and_give_back_in_lockstep_with_sim_autopilot(flavour):
    """Link + mission client + hand-over against the simulated autopilot, on the wire."""
    from companion.mavlink_link import MavlinkLink
    from companion.mission_client import arm_and_takeoff, start_mission, upload_mission
    from sitl.autopilot import SimAutopilot

    clock = {"t": 0}
    ap = SimAutopilot(flavour=flavour)
    box: dict = {}

    def pump(dt_s: float) -> None:
        clock["t"] += int(round(dt_s * 1e9))
        box["link"].feed(b"".join(ap.step(clock["t"])))
        box["link"].tick()

    link = MavlinkLink.from_transport(lambda b: ap.feed(b, clock["t"]), clock_ns=lambda: clock["t"],
                                      pump=pump)
    box["link"] = link
    link.wait_heartbeat(5.0)
    upload_mission(link, [(60.0, 0.0, -8.0), (60.0, 60.0, -8.0)], speed_m_s=3.0)
    arm_and_takeoff(link, 8.0)
    start_mission(link)
    mission, offboard = ("AUTO.MISSION", "OFFBOARD") if flavour == "px4" else ("AUTO", "GUIDED")
    h = Handover()
    t0 = clock["t"]
    modes = [link.mode]
    e_at_start = link.vehicle.p_ned_m[1]
    for _ in range(200):  # 10 s at 20 Hz; a threat from 2 s to 5 s asks for 2 m/s east
        pump(0.05)
        t_s = (clock["t"] - t0) * 1e-9
        threat = 2.0 <= t_s < 5.0
        cmd = VelocityCommand(clock["t"], AWAY.copy() if threat else None, threat)
        for a in h.step(clock["t"], link.vehicle, cmd):
            if isinstance(a, SendVelocity):
                link.send_velocity_ned(a.v_ned_m_s)
            elif isinstance(a, SetMode):
                link.set_mode_async(a.name)
        if link.mode != modes[-1]:
            modes.append(link.mode)
    assert modes == [mission, offboard, mission] and ap.mode == mission
    assert link.vehicle.p_ned_m[1] - e_at_start > 3.0  # it did side-step east
    assert h.overrides == 0 and h.state is State.IDLE
