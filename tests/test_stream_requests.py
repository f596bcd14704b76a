"""Telemetry stream requests: the StreamRequester state machine, the link wiring against a
scripted autopilot, and the lockstep SimAutopilot honouring MAV_CMD_SET_MESSAGE_INTERVAL."""

from __future__ import annotations

import pytest

from companion.mavlink_link import MavlinkLink, mavlink2
from companion.stream_requests import (
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_DATA_STREAM_EXTRA1,
    MAV_DATA_STREAM_POSITION,
    MESSAGE_IDS,
    TELEMETRY_STREAMS_HZ,
    StreamRequester,
)

MS = 1_000_000
ACCEPTED, FAILED, UNSUPPORTED, IN_PROGRESS = 0, 4, 3, 5


class Recorder:
    def __init__(self) -> None:
        self.commands: list[tuple[int, tuple[float, ...], int]] = []
        self.data_streams: list[tuple[int, int]] = []

    def command(self, command, params, confirmation) -> None:
        self.commands.append((int(command), tuple(params), int(confirmation)))

    def data_stream(self, stream_id, rate) -> None:
        self.data_streams.append((stream_id, rate))


def requester(**kw) -> tuple[StreamRequester, Recorder]:
    rec = Recorder()
    return StreamRequester(rec.command, rec.data_stream, **kw), rec


def answer_all(req: StreamRequester, rec: Recorder, result_for, t_ns: int = 0) -> int:
    """Ack every request as it is sent; `result_for(command, params)` gives the MAV_RESULT."""
    done = 0
    while done < len(rec.commands):
        cmd, params, _ = rec.commands[done]
        done += 1
        t_ns += 20 * MS
        req.on_ack(cmd, result_for(cmd, params), t_ns)
    return t_ns


# ---- the state machine ------------------------------------------------------------------
def test_every_wanted_stream_is_asked_for_one_at_a_time_then_home_and_origin():
    req, rec = requester()
    req.start(0, "px4")
    assert len(rec.commands) == 1  # the next waits for this one's ack
    answer_all(req, rec, lambda c, p: ACCEPTED)
    intervals = {int(p[0]): p[1] for c, p, _ in rec.commands if c == MAV_CMD_SET_MESSAGE_INTERVAL}
    assert intervals == {MESSAGE_IDS[n]: pytest.approx(1e6 / hz) for n, hz in TELEMETRY_STREAMS_HZ.items()}
    assert intervals[31] == pytest.approx(20_000) and intervals[32] == pytest.approx(1e6 / 30)
    once = [int(p[0]) for c, p, _ in rec.commands if c == MAV_CMD_REQUEST_MESSAGE]
    assert once == [242, 49]
    assert req.accepted == TELEMETRY_STREAMS_HZ and not req.refused and not req.busy


def test_unanswered_request_is_resent_with_confirmation_then_given_up():
    req, rec = requester(streams_hz={"LOCAL_POSITION_NED": 30.0}, one_shot=())
    req.start(0, "px4")
    for k in range(1, 6):
        req.tick(k * 500 * MS)
    assert [conf for _, _, conf in rec.commands] == [0, 1, 2]  # 3 tries, 1 s apart
    req.tick(10_000 * MS)
    assert req.refused == {"LOCAL_POSITION_NED": None} and not req.busy
    assert rec.data_streams == []  # PX4 has no REQUEST_DATA_STREAM


def test_in_progress_extends_the_wait_and_unrelated_acks_are_ignored():
    req, rec = requester(streams_hz={"MISSION_CURRENT": 1.0}, one_shot=())
    req.start(0, "px4")
    req.on_ack(400, ACCEPTED, 100 * MS)  # an arming ack is not ours
    req.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, IN_PROGRESS, 900 * MS)
    req.tick(1500 * MS)
    assert len(rec.commands) == 1 and req.busy
    req.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED, 1600 * MS)
    assert req.accepted == {"MISSION_CURRENT": 1.0} and not req.busy


def test_refused_quaternion_falls_back_to_euler_attitude():
    req, rec = requester(streams_hz={"ATTITUDE_QUATERNION": 50.0}, one_shot=())
    req.start(0, "px4")
    answer_all(req, rec, lambda c, p: FAILED if int(p[0]) == 31 else ACCEPTED)
    assert [int(p[0]) for _, p, _ in rec.commands] == [31, 30]
    assert req.accepted == {"ATTITUDE": 50.0} and req.refused == {"ATTITUDE_QUATERNION": FAILED}


def test_ardupilot_without_set_message_interval_gets_request_data_stream():
    req, rec = requester()
    req.start(0, "ardupilot")
    answer_all(req, rec, lambda c, p: UNSUPPORTED if c == MAV_CMD_SET_MESSAGE_INTERVAL else ACCEPTED)
    streams = dict(rec.data_streams)
    assert streams[MAV_DATA_STREAM_EXTRA1] == 50 and streams[MAV_DATA_STREAM_POSITION] == 30
    assert streams[2] == 1  # EXTENDED_STATUS carries MISSION_CURRENT
    assert len(rec.data_streams) == len(streams)  # each group once
    assert not req.accepted


def test_restart_forgets_the_old_round():
    req, rec = requester(streams_hz={"MISSION_CURRENT": 1.0}, one_shot=())
    req.start(0, "px4")
    req.on_ack(MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED, 10 * MS)
    req.start(5000 * MS, "px4")
    assert req.rounds == 2 and req.busy and not req.accepted and len(rec.commands) == 2


def test_audit_re_asks_for_a_stream_that_slowed_down_but_not_for_slow_ones():
    req, rec = requester(streams_hz={"LOCAL_POSITION_NED": 30.0, "HOME_POSITION": 0.2}, one_shot=())
    req.start(0, "px4")
    t = answer_all(req, rec, lambda c, p: ACCEPTED)
    n = len(rec.commands)
    req.audit(t, {"LOCAL_POSITION_NED": 0})
    req.audit(t + 5000 * MS, {"LOCAL_POSITION_NED": 150})  # 30 Hz: fine
    assert len(rec.commands) == n
    req.audit(t + 10_000 * MS, {"LOCAL_POSITION_NED": 170})  # 4 Hz: someone lowered it
    assert len(rec.commands) == n + 1 and int(rec.commands[-1][1][0]) == 32
    assert req.reasked == {"LOCAL_POSITION_NED": 1}  # HOME_POSITION at 0.2 Hz is not audited


def test_bad_table_is_a_clear_error():
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        requester(streams_hz={"NOT_A_MESSAGE": 1.0})
    with pytest.raises(ValueError, match="ATTITUDE"):
        requester(streams_hz={"ATTITUDE": float("nan")})


# ---- wired into the link, against a scripted autopilot ----------------------------------
class Clock:
    def __init__(self) -> None:
        self.t_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.t_ns


class ScriptedAutopilot:
    """Acks COMMAND_LONGs with `result_for(msg)`; records what the companion sent."""

    def __init__(self, autopilot: int, result_for=lambda m: ACCEPTED, *, ack: bool = True) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.autopilot = autopilot
        self.result_for = result_for
        self.ack = ack
        self.got: list = []
        self.clock = Clock()
        self.out: list[bytes] = []
        self.link = MavlinkLink.from_transport(self.receive, clock_ns=self.clock)
        self.time_boot_ms = 5000

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def receive(self, data: bytes) -> None:
        for m in self.rx.parse_buffer(data) or []:
            self.got.append(m)
            if m.get_type() == "COMMAND_LONG" and self.ack:
                self.out.append(self.pack(self.mav.command_ack_encode(
                    m.command, self.result_for(m), 0, 0, 1, 196)))

    def heartbeat(self, base_mode: int = 128 | 1, system_status: int = 4) -> None:
        self.out.append(self.pack(self.mav.heartbeat_encode(2, self.autopilot, base_mode, 0, system_status)))

    def run(self, seconds: float, *, heartbeats: bool = True, dt_s: float = 0.02) -> None:
        steps = int(round(seconds / dt_s))
        for k in range(steps):
            self.clock.t_ns += int(dt_s * 1e9)
            self.time_boot_ms += int(dt_s * 1000)
            if heartbeats and k % int(1 / dt_s) == 0:
                self.heartbeat()
            while self.out:
                self.link.feed(self.out.pop(0))
            self.link.tick()

    def commands(self, command: int) -> list:
        return [m for m in self.got if m.get_type() == "COMMAND_LONG" and m.command == command]


def test_link_requests_streams_on_the_first_heartbeat_with_the_autopilots_ids():
    ap = ScriptedAutopilot(mavlink2.MAV_AUTOPILOT_PX4)
    ap.run(0.5, heartbeats=False)
    assert not ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)  # nobody to ask yet
    ap.run(1.0)
    sets = ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)
    assert {int(m.param1) for m in sets} == {MESSAGE_IDS[n] for n in TELEMETRY_STREAMS_HZ}
    assert all((m.target_system, m.target_component) == (1, 1) for m in sets)
    assert {int(m.param1) for m in ap.commands(MAV_CMD_REQUEST_MESSAGE)} == {242, 49}
    s = ap.link.summary()
    assert s["streams_accepted"] == TELEMETRY_STREAMS_HZ and s["streams_refused"] == {}
    ap.run(3.0)  # steady heartbeats: nothing asked again
    assert len(ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)) == len(sets)


def test_link_falls_back_to_request_data_stream_on_old_ardupilot():
    ap = ScriptedAutopilot(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                           lambda m: UNSUPPORTED if m.command == MAV_CMD_SET_MESSAGE_INTERVAL else ACCEPTED)
    ap.run(1.5)
    rds = [m for m in ap.got if m.get_type() == "REQUEST_DATA_STREAM"]
    assert {(m.req_stream_id, m.req_message_rate, m.start_stop) for m in rds} == {
        (MAV_DATA_STREAM_EXTRA1, 50, 1), (MAV_DATA_STREAM_POSITION, 30, 1), (2, 1, 1)}


def test_link_re_requests_after_a_reconnect_and_after_a_reboot():
    ap = ScriptedAutopilot(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    ap.run(1.5)
    n = len(ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL))
    ap.run(3.0, heartbeats=False)  # a dropped TCP link / restart: 3 s of silence
    ap.run(1.5)
    assert len(ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)) == 2 * n
    # a reboot seen only in the time stamps (boot time back to ~0)
    for t_ms in (60_000, 60_020, 100):
        ap.out.append(ap.pack(ap.mav.attitude_encode(t_ms, 0, 0, 0, 0, 0, 0)))
        ap.run(0.02, heartbeats=False)
    ap.run(1.5)
    assert ap.link.clock_map.reboots == 1
    assert len(ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)) == 3 * n


def test_link_asks_for_home_again_when_the_vehicle_arms():
    ap = ScriptedAutopilot(mavlink2.MAV_AUTOPILOT_PX4)
    ap.heartbeat(base_mode=1)  # disarmed
    ap.run(1.5, heartbeats=False)
    before = len(ap.commands(MAV_CMD_REQUEST_MESSAGE))
    ap.heartbeat(base_mode=128 | 1)
    ap.run(0.5, heartbeats=False)
    homes = [m for m in ap.commands(MAV_CMD_REQUEST_MESSAGE)[before:] if int(m.param1) == 242]
    assert len(homes) == 1


def test_link_with_an_empty_table_or_requests_off_sends_no_stream_commands():
    for kw in ({"streams_hz": {}}, {"request_streams": False}):
        ap = ScriptedAutopilot(mavlink2.MAV_AUTOPILOT_PX4)
        ap.link = MavlinkLink.from_transport(ap.receive, clock_ns=ap.clock, **kw)
        ap.run(1.5)
        assert not ap.commands(MAV_CMD_SET_MESSAGE_INTERVAL)


# ---- lockstep: the simulated autopilot honours the requested rates ----------------------
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_sim_autopilot_streams_at_the_requested_rates(flavour):
    from sitl.autopilot import SimAutopilot

    clock = Clock()
    ap = SimAutopilot(flavour=flavour, boot_t_ns=clock.t_ns)
    wanted = {"ATTITUDE_QUATERNION": 25.0, "LOCAL_POSITION_NED": 10.0, "EXTENDED_SYS_STATE": 2.0}
    link = MavlinkLink.from_transport(lambda b: ap.feed(b, clock.t_ns), clock_ns=clock,
                                      streams_hz=wanted)
    counts: dict[str, int] = {}
    link.add_listener(lambda m: counts.__setitem__(m.get_type(), counts.get(m.get_type(), 0) + 1))

    def run(seconds: float) -> None:
        for _ in range(int(round(seconds / 0.005))):
            clock.t_ns += 5 * MS
            link.feed(b"".join(ap.step(clock.t_ns)))
            link.tick()

    run(2.0)  # connect, request, settle
    assert link.streams.accepted == wanted and not link.streams.refused
    assert link.home is not None and link.gps_origin is not None  # the one-shot requests
    counts.clear()
    run(4.0)
    assert counts["ATTITUDE_QUATERNION"] == pytest.approx(4 * 25, abs=2)
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(4 * 10, abs=2)
    assert counts["EXTENDED_SYS_STATE"] == pytest.approx(4 * 2, abs=1)


def test_sim_autopilot_rate_lowered_by_someone_else_is_restored():
    """A ground station turns LOCAL_POSITION_NED down to 2 Hz (as MAVProxy's streamrate does
    on ArduPilot): the link's audit notices and asks for 30 Hz again."""
    from sitl.autopilot import SimAutopilot

    clock = Clock()
    ap = SimAutopilot(flavour="ardupilot", boot_t_ns=clock.t_ns)
    link = MavlinkLink.from_transport(lambda b: ap.feed(b, clock.t_ns), clock_ns=clock)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    counts: dict[str, int] = {}
    link.add_listener(lambda m: counts.__setitem__(m.get_type(), counts.get(m.get_type(), 0) + 1))

    def run(seconds: float) -> None:
        for _ in range(int(round(seconds / 0.01))):
            clock.t_ns += 10 * MS
            link.feed(b"".join(ap.step(clock.t_ns)))
            link.tick()

    run(2.0)
    ap.feed(gcs.command_long_encode(1, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 500_000, 0, 0, 0, 0, 0)
            .pack(gcs), clock.t_ns)
    run(12.0)  # at most two audit periods to notice
    counts.clear()
    run(2.0)
    assert link.streams.reasked["LOCAL_POSITION_NED"] >= 1
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(2 * 30, abs=2)
