"""Mission client: geodesy, upload against a scripted responder, and the whole ground-station
sequence (upload, arm, take-off, mission start) in lockstep against the simulated autopilot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mavlink_link import GeoPoint, MavlinkLink, mavlink2
from companion.mission_client import (
    MissionError,
    arm_and_takeoff,
    global_from_ned,
    ned_from_global,
    start_mission,
    upload_mission,
)

HOME = GeoPoint(47.397742, 8.545594, 488.0)


class Clock:
    def __init__(self) -> None:
        self.t_ns = 0

    def __call__(self) -> int:
        return self.t_ns


# ---- geodesy ----------------------------------------------------------------------------
def test_flat_earth_offsets():
    lat, lon, alt = global_from_ned(HOME, (111.32, 0.0, -10.0))
    assert lat - HOME.lat_deg == pytest.approx(111.32 / 6378137.0 * 180 / math.pi)
    assert lon == HOME.lon_deg and alt == 10.0
    _, lon_e, _ = global_from_ned(HOME, (0.0, 100.0, 0.0))
    # east offsets grow in longitude by 1 / cos(lat)
    assert (lon_e - HOME.lon_deg) == pytest.approx(
        math.degrees(100.0 / 6378137.0) / math.cos(math.radians(HOME.lat_deg)))


@settings(max_examples=100, deadline=None)
@given(st.floats(-60, 60), st.floats(-179, 179), st.floats(-3000, 3000), st.floats(-3000, 3000),
       st.floats(-500, 10))
def test_geodesy_round_trip(lat0, lon0, n, e, d):
    home = GeoPoint(lat0, lon0, 100.0)
    lat, lon, alt = global_from_ned(home, (n, e, d))
    np.testing.assert_allclose(ned_from_global(home, lat, lon, alt), [n, e, d], atol=1e-6)
    # what goes on the wire is degE7: the rounding costs at most ~1 cm
    back = ned_from_global(home, round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7, alt)
    assert np.all(np.abs(back - [n, e, d]) < 0.012)


# ---- upload against a scripted responder ------------------------------------------------
class MissionResponder:
    """Lockstep stand-in for an autopilot's mission server."""

    def __init__(self, autopilot: int = mavlink2.MAV_AUTOPILOT_PX4, *, legacy_request: bool = False,
                 ignore_first_count: bool = False, result: int = mavlink2.MAV_MISSION_ACCEPTED,
                 silent: bool = False) -> None:
        self.clock = Clock()
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.inbox: list = []
        self.items: list = []
        self.counts = 0
        self.legacy, self.ignore_first, self.result, self.silent = (
            legacy_request, ignore_first_count, result, silent)
        self.link = MavlinkLink.from_transport(self._receive, clock_ns=self.clock, pump=self.pump)
        self.link.feed(self._pack(self.mav.heartbeat_encode(2, autopilot, 1, 0, 3)))

    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def _receive(self, data: bytes) -> None:
        self.inbox += self.rx.parse_buffer(data) or []

    def _send(self, msg) -> None:
        self.link.feed(self._pack(msg))

    def pump(self, dt_s: float) -> None:
        self.clock.t_ns += int(dt_s * 1e9)
        todo, self.inbox = self.inbox, []
        for m in todo:
            if self.silent:
                continue
            if m.get_type() == "MISSION_COUNT":
                self.counts += 1
                if self.ignore_first and self.counts == 1:
                    continue
                self.expected = m.count
                self._request(0)
            elif m.get_type() == "MISSION_ITEM_INT":
                self.items.append(m)
                if len(self.items) == self.expected:
                    self._send(self.mav.mission_ack_encode(1, 196, self.result, 0))
                else:
                    self._request(len(self.items))

    def _request(self, seq: int) -> None:
        enc = self.mav.mission_request_encode if self.legacy else self.mav.mission_request_int_encode
        self._send(enc(1, 196, seq, 0))


def test_px4_upload_items_frames_and_positions():
    r = MissionResponder()
    wps = [(10.0, 0.0, -5.0), (10.0, 20.0, -8.0)]
    assert upload_mission(r.link, wps, home=HOME, speed_m_s=4.0) == 3
    speed, a, b = r.items
    assert speed.command == mavlink2.MAV_CMD_DO_CHANGE_SPEED and speed.param2 == 4.0
    assert [it.seq for it in r.items] == [0, 1, 2]
    for it, wp in zip((a, b), wps, strict=True):
        assert it.command == mavlink2.MAV_CMD_NAV_WAYPOINT
        assert it.frame == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT == 6
        assert (it.target_system, it.target_component, it.mission_type) == (1, 1, 0)
        np.testing.assert_allclose(ned_from_global(HOME, it.x / 1e7, it.y / 1e7, it.z), wp, atol=0.02)


def test_ardupilot_gets_home_as_item_zero_and_legacy_requests_are_answered():
    r = MissionResponder(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, legacy_request=True)
    assert upload_mission(r.link, [(5.0, 5.0, -10.0)], home=HOME) == 2
    home_item, wp = r.items
    assert home_item.seq == 0 and home_item.frame == mavlink2.MAV_FRAME_GLOBAL_INT
    assert home_item.x == round(HOME.lat_deg * 1e7) and home_item.z == pytest.approx(488.0)
    assert wp.seq == 1 and wp.get_type() == "MISSION_ITEM_INT"


def test_lost_count_is_resent():
    r = MissionResponder(ignore_first_count=True)
    assert upload_mission(r.link, [(1.0, 0.0, -3.0)], home=HOME, timeout_s=0.5) == 1
    assert r.counts == 2


def test_rejection_names_the_result():
    r = MissionResponder(result=mavlink2.MAV_MISSION_NO_SPACE)
    with pytest.raises(MissionError, match="MAV_MISSION_NO_SPACE"):
        upload_mission(r.link, [(1.0, 0.0, -3.0)], home=HOME)


def test_silence_times_out_with_a_clear_error():
    r = MissionResponder(silent=True)
    with pytest.raises(MissionError, match="timed out"):
        upload_mission(r.link, [(1.0, 0.0, -3.0)], home=HOME, timeout_s=0.2, retries=2)


def test_bad_waypoints_raise():
    r = MissionResponder()
    with pytest.raises(ValueError):
        upload_mission(r.link, [], home=HOME)
    with pytest.raises(ValueError):
        upload_mission(r.link, [(1.0, float("nan"), -3.0)], home=HOME)


def test_no_home_is_a_clear_error():
    r = MissionResponder()
    with pytest.raises(MissionError, match="HOME_POSITION"):
        upload_mission(r.link, [(1.0, 0.0, -3.0)])


# ---- the whole sequence against the simulated autopilot ---------------------------------
def sim_link(flavour: str, **kw):
    from sitl.autopilot import SimAutopilot

    clock = Clock()
    ap = SimAutopilot(flavour=flavour, **kw)
    box: dict = {}

    def pump(dt_s: float) -> None:
        clock.t_ns += int(round(dt_s * 1e9))
        box["link"].feed(b"".join(ap.step(clock.t_ns)))
        box["link"].tick()

    link = MavlinkLink.from_transport(lambda b: ap.feed(b, clock.t_ns), clock_ns=clock, pump=pump)
    box["link"] = link
    return link, ap


@pytest.mark.parametrize("flavour,mission_mode", [("px4", "AUTO.MISSION"), ("ardupilot", "AUTO")])
def test_upload_arm_takeoff_start_in_lockstep_with_sim_autopilot(flavour, mission_mode):
    link, ap = sim_link(flavour)
    assert link.wait_heartbeat(5.0) and link.autopilot == flavour
    wps = [(20.0, 0.0, -6.0), (20.0, 20.0, -6.0)]
    upload_mission(link, wps, speed_m_s=3.0)  # home from HOME_POSITION on request
    arm_and_takeoff(link, 6.0)
    assert ap.armed and link.armed and -link.vehicle.p_ned_m[2] >= 6.0 - 0.31
    start_mission(link)
    assert ap.mode == mission_mode == link.mode
    link.wait_for(lambda: False, 4.0)  # fly a little: the first waypoint is north
    v = link.vehicle
    assert v.p_ned_m[0] > 3.0 and not v.landed and abs(v.p_ned_m[1]) < 0.5
    assert link.bad_data == 0


def test_arming_refused_reports_the_autopilot_reason():
    # ArduPilot with a proximity sensor configured refuses to arm until OBSTACLE_DISTANCE flows
    link, ap = sim_link("ardupilot", cp_dist_m=2.0)
    link.wait_heartbeat(5.0)
    with pytest.raises(MissionError, match="arming refused.*PRX1: No Data"):
        arm_and_takeoff(link, 5.0, arm_timeout_s=2.0)
    assert not ap.armed and link.mode == "GUIDED"


# ---- arming: retried while pre-arm checks fail -------------------------------------------
class PreArmAutopilot:
    """ArduCopter-like: refuses to arm (FAILED + a PreArm text) until `ready_after_s`, then
    arms; `chatter` is an unrelated text sent after every refusal."""

    def __init__(self, ready_after_s: float, chatter: str | None = None) -> None:
        self.clock = Clock()
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.ready_ns = int(ready_after_s * 1e9)
        self.chatter = chatter
        self.armed = False
        self.attempts = 0
        self.link = MavlinkLink.from_transport(self._receive, clock_ns=self.clock, pump=self.pump,
                                               request_streams=False)
        self.inbox: list = []
        self._hb()

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.link.feed(buf)

    def _hb(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self._send(self.mav.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 4, 3))

    def _receive(self, data: bytes) -> None:
        self.inbox += self.rx.parse_buffer(data) or []

    def pump(self, dt_s: float) -> None:
        self.clock.t_ns += int(dt_s * 1e9)
        todo, self.inbox = self.inbox, []
        for m in todo:
            if m.get_type() == "COMMAND_LONG" and m.command == 400:
                self.attempts += 1
                if self.clock.t_ns >= self.ready_ns:
                    self.armed = True
                    self._send(self.mav.command_ack_encode(400, 0, 0, 0, 1, 196))
                else:
                    self._send(self.mav.statustext_encode(2, b"PreArm: Need Position Estimate", 0, 0))
                    self._send(self.mav.command_ack_encode(400, 4, 0, 0, 1, 196))
                    if self.chatter:
                        self._send(self.mav.statustext_encode(6, self.chatter.encode(), 0, 0))
        self._hb()


def test_arming_is_retried_while_prearm_fails_then_succeeds():
    from companion.mission_client import _arm

    ap = PreArmAutopilot(ready_after_s=5.0)
    _arm(ap.link, timeout_s=20.0)
    assert ap.armed and ap.link.armed and ap.attempts >= 4
    assert 5.0 <= ap.clock.t_ns / 1e9 < 8.0  # about once a second, not a busy loop


def test_arming_timeout_quotes_the_prearm_reason_not_later_chatter():
    from companion.mission_client import _arm

    ap = PreArmAutopilot(ready_after_s=1e9, chatter="EKF3 IMU0 is using GPS")
    with pytest.raises(MissionError, match="arming refused for 3.0 s: MAV_RESULT_FAILED.*PreArm: Need"):
        _arm(ap.link, timeout_s=3.0)


def test_px4_in_a_manual_mode_is_put_in_hold_before_arming():
    link, ap = sim_link("px4")
    assert link.wait_heartbeat(5.0)
    ap.mode = "POSCTL"  # e.g. a pilot left it there; arming needs an RC there on real PX4
    link.wait_for(lambda: link.mode == "POSCTL", 2.0)
    arm_and_takeoff(link, 3.0)
    events = [text for _, text in ap.truth.events]
    i_hold = next(i for i, t in enumerate(events) if "-> AUTO.LOITER" in t)
    i_arm = next(i for i, t in enumerate(events) if t.startswith("armed"))
    assert i_hold < i_arm and ap.armed


# ---- home: asked for again until the autopilot has one ----------------------------------
class HomeLaterAutopilot(PreArmAutopilot):
    """Answers REQUEST_MESSAGE(HOME_POSITION) with nothing until `home_after_s` (no GPS yet)."""

    def __init__(self, home_after_s: float) -> None:
        self.home_ns = int(home_after_s * 1e9)
        self.home_requests = 0
        super().__init__(ready_after_s=0.0)

    def pump(self, dt_s: float) -> None:
        self.clock.t_ns += int(dt_s * 1e9)
        todo, self.inbox = self.inbox, []
        for m in todo:
            if m.get_type() == "COMMAND_LONG" and m.command == 512 and int(m.param1) == 242:
                self.home_requests += 1
                if self.clock.t_ns >= self.home_ns:
                    self._send(self.mav.home_position_encode(
                        473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        self._hb()


def test_home_is_requested_again_until_the_autopilot_has_one():
    from companion.mission_client import wait_home

    ap = HomeLaterAutopilot(home_after_s=7.0)
    home = wait_home(ap.link, timeout_s=30.0)
    assert home.lat_deg == pytest.approx(47.397742) and 7.0 <= ap.clock.t_ns / 1e9 < 9.5
    assert 4 <= ap.home_requests <= 6  # every 2 s, not a flood


def test_ardupilot_guided_is_retried_until_the_autopilot_takes_it():
    link, ap = sim_link("ardupilot")
    assert link.wait_heartbeat(5.0)
    real_request = ap._request_mode
    calls = []

    def refuse_for_3_s(name, t_ns):
        calls.append(t_ns)
        if t_ns < 3_000_000_000:  # no position yet
            return 4  # MAV_RESULT_FAILED
        return real_request(name, t_ns)

    ap._request_mode = refuse_for_3_s
    arm_and_takeoff(link, 3.0)
    assert link.mode == "GUIDED" and ap.armed and len(calls) >= 3
