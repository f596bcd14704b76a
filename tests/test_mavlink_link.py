"""MavlinkLink against fake autopilots: in-memory (lockstep) and over real localhost sockets."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mavlink_link import (
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW_RATE,
    BootClockMapper,
    CommandTimeout,
    MavlinkLink,
    mavlink2,
    mavutil,  # re-exported: imported there with MAVLINK20 set
)

PX4, ARDU = mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
ARMED_CUSTOM = 128 | 1


class FakeClock:
    def __init__(self, t_ns: int = 1_000_000_000) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, dt_s: float) -> None:
        self.t_ns += int(dt_s * 1e9)


class Peer:
    """An autopilot (or GCS) that packs messages to bytes and parses what the link sent."""

    def __init__(self, system: int = 1, component: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.raw: list[bytes] = []
        self.got: list = []

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def receive(self, data: bytes) -> None:
        self.raw.append(data)
        self.got.extend(self.rx.parse_buffer(data) or [])

    def of_type(self, name: str) -> list:
        return [m for m in self.got if m.get_type() == name]

    def heartbeat(self, autopilot: int = PX4, base_mode: int = ARMED_CUSTOM,
                  custom_mode: int = 4 << 16 | 4 << 24, mav_type: int = 2) -> bytes:
        return self.pack(self.mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode, 4))


def lockstep(**kw) -> tuple[MavlinkLink, Peer, FakeClock]:
    peer = Peer()
    clock = FakeClock()
    link = MavlinkLink.from_transport(peer.receive, clock_ns=clock, **kw)
    return link, peer, clock


# ---- identity and heartbeat --------------------------------------------------------------
def test_heartbeat_identity_and_mavlink2():
    link, peer, _ = lockstep()
    link.tick()
    (hb,) = peer.of_type("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.system_status) == (18, 8, mavlink2.MAV_STATE_ACTIVE)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 196)
    assert peer.raw[0][0] == 0xFD  # MAVLink 2 start marker


def test_heartbeat_rate_is_1hz_on_the_injected_clock():
    link, peer, clock = lockstep()
    for _ in range(21):  # 2 s in 0.1 s steps
        link.poll()
        clock.advance(0.1)
    assert len(peer.of_type("HEARTBEAT")) == 3  # t = 0, 1, 2 s


def test_autopilot_learnt_from_heartbeat_and_lost_after_5s():
    link, peer, clock = lockstep()
    gcs = Peer(system=255, component=190)
    link.feed(gcs.heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_INVALID, mav_type=6))
    gimbal = Peer(system=1, component=154)  # ArduPilot peripherals may carry autopilot=3
    link.feed(gimbal.heartbeat(autopilot=ARDU, mav_type=mavlink2.MAV_TYPE_GIMBAL))
    assert link.target_system is None and not link.connected
    link.feed(peer.heartbeat(autopilot=ARDU, custom_mode=4))
    assert (link.target_system, link.target_component) == (1, 1)
    assert link.autopilot == "ardupilot" and link.mode == "GUIDED" and link.armed
    clock.advance(4.9)
    assert link.connected
    clock.advance(0.2)
    assert not link.connected
    link.tick()
    assert link.summary()["link_losses"] == 1


def test_messages_from_other_systems_are_ignored():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    other = Peer(system=2, component=1)
    link.feed(other.pack(other.mav.local_position_ned_encode(10, 5.0, 5.0, 5.0, 0, 0, 0)))
    link.feed(peer.pack(peer.mav.attitude_encode(10, 0, 0, 0, 0, 0, 0)))
    assert link.vehicle is None  # no position from *our* autopilot yet
    assert link.ignored == 1


def test_px4_mode_and_disarmed():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat(base_mode=1, custom_mode=6 << 16))
    assert link.mode == "OFFBOARD" and not link.armed and link.landed


# ---- telemetry --------------------------------------------------------------------------
def feed_state(link: MavlinkLink, peer: Peer, *, t_ms: int = 1000, yaw: float = 0.0) -> None:
    link.feed(peer.heartbeat())
    link.feed(peer.pack(peer.mav.attitude_encode(t_ms, 0.0, 0.0, yaw, 0, 0, 0)))
    link.feed(peer.pack(peer.mav.local_position_ned_encode(t_ms, 1.0, 2.0, -3.0, 0.5, -0.25, 0.1)))


def test_local_position_ned_and_attitude_to_vehicle_state():
    link, peer, _ = lockstep()
    feed_state(link, peer, yaw=np.pi / 2)
    v = link.vehicle
    np.testing.assert_allclose(v.p_ned_m, [1.0, 2.0, -3.0], atol=1e-6)  # N, E, D (up = -D)
    np.testing.assert_allclose(v.v_ned_m_s, [0.5, -0.25, 0.1], atol=1e-6)
    # yaw 90 deg: the nose (body x) points east
    np.testing.assert_allclose(v.R_ned_body @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    assert v.yaw_rad == pytest.approx(np.pi / 2, abs=1e-6)
    assert v.autopilot == "px4" and v.mode == "AUTO.MISSION" and v.armed


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.14, 3.14))
def test_attitude_euler_matches_frames_convention(roll, pitch, yaw):
    from companion.frames import R_from_euler

    link, peer, _ = lockstep()
    feed_state(link, peer)
    link.feed(peer.pack(peer.mav.attitude_encode(2000, roll, pitch, yaw, 0, 0, 0)))
    # float32 on the wire
    r, p, y = (float(np.float32(a)) for a in (roll, pitch, yaw))
    np.testing.assert_allclose(link.vehicle.R_ned_body, R_from_euler(r, p, y), atol=1e-9)


def test_attitude_quaternion_and_pose_history():
    link, peer, clock = lockstep()
    link.feed(peer.heartbeat())
    # roll 90 deg about body x: body y (right wing) points down
    q = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]
    link.feed(peer.pack(peer.mav.attitude_quaternion_encode(500, *q, 0, 0, 0)))
    link.feed(peer.pack(peer.mav.local_position_ned_encode(500, 0.0, 0.0, -1.0, 0, 0, 0)))
    np.testing.assert_allclose(link.vehicle.R_ned_body @ [0, 1, 0], [0, 0, 1], atol=1e-6)
    pose = link.pose_history.pose_at(link.vehicle.t_ns)
    np.testing.assert_allclose(pose.p_ned_m, [0, 0, -1], atol=1e-6)


def test_odometry_body_velocity_rotated_to_ned():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    yaw = np.pi / 2
    q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    nan_cov = [float("nan")] * 21
    link.feed(peer.pack(peer.mav.odometry_encode(
        2_000_000, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 3.0, 4.0, -5.0, q,
        2.0, 0.0, 0.0, 0, 0, 0, nan_cov, nan_cov, 0, 0, 100)))
    v = link.vehicle
    np.testing.assert_allclose(v.p_ned_m, [3, 4, -5], atol=1e-6)
    np.testing.assert_allclose(v.v_ned_m_s, [0, 2, 0], atol=1e-6)  # forward = east


def test_landed_state_home_mission_current_statustext():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    link.feed(peer.pack(peer.mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_IN_AIR)))
    assert not link.landed
    link.feed(peer.pack(peer.mav.extended_sys_state_encode(0, mavlink2.MAV_LANDED_STATE_ON_GROUND)))
    assert link.landed
    link.feed(peer.pack(peer.mav.home_position_encode(
        473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)))
    assert link.home.lat_deg == pytest.approx(47.397742) and link.home.alt_m == pytest.approx(488.0)
    link.feed(peer.pack(peer.mav.mission_current_encode(3)))
    assert link.mission_current_seq == 3
    link.feed(peer.pack(peer.mav.statustext_encode(4, b"PreArm: hello", 0, 0)))
    assert link.statustexts[-1][1:] == (4, "PreArm: hello")


@pytest.mark.parametrize("autopilot,status,landed", [
    (ARDU, mavlink2.MAV_STATE_STANDBY, True),  # ArduCopter: armed, land_complete
    (ARDU, mavlink2.MAV_STATE_ACTIVE, False),  # ArduCopter: flying
    (PX4, mavlink2.MAV_STATE_STANDBY, False),  # PX4 says STANDBY only disarmed: no inference
    (PX4, mavlink2.MAV_STATE_ACTIVE, False),
])
def test_landed_without_extended_sys_state_from_heartbeat_status(autopilot, status, landed):
    link, peer, _ = lockstep()
    link.feed(peer.pack(peer.mav.heartbeat_encode(2, autopilot, ARMED_CUSTOM, 0, status)))
    assert link.armed and link.landed is landed
    link.feed(peer.pack(peer.mav.heartbeat_encode(2, autopilot, 1, 0, mavlink2.MAV_STATE_STANDBY)))
    assert link.landed  # disarmed is always on the ground


def test_bad_numbers_in_a_message_are_skipped_not_raised():
    link, peer, _ = lockstep()
    feed_state(link, peer)
    nan = float("nan")
    link.feed(peer.pack(peer.mav.local_position_ned_encode(2000, nan, 0, 0, 0, 0, 0)))
    np.testing.assert_allclose(link.vehicle.p_ned_m, [1.0, 2.0, -3.0], atol=1e-6)


# ---- time mapping ------------------------------------------------------------------------
def test_clock_offset_is_the_least_delayed_sample():
    rng = np.random.default_rng(1)
    m = BootClockMapper()
    true_offset = 7_000_000_000
    for k in range(200):
        ap_ns = k * 20_000_000
        delay = int(rng.exponential(5e6)) + 1_000_000  # >= 1 ms of transport delay
        m.update(ap_ns, ap_ns + true_offset + delay)
    assert 0 <= m.offset_ns - true_offset <= 1_200_000


def test_clock_mapping_resets_on_autopilot_reboot():
    m = BootClockMapper()
    for k in range(100):
        m.update(60_000_000_000 + k * 10_000_000, 100_000_000_000 + k * 10_000_000)
    rx = 100_000_000_000 + 5_000_000_000
    t = m.update(1_000_000, rx)  # rebooted: boot time back to 1 ms
    assert m.reboots == 1 and t == rx


def test_time_boot_ms_mapped_onto_companion_clock():
    link, peer, clock = lockstep()
    link.feed(peer.heartbeat())
    clock.t_ns = 50_000_000_000
    link.feed(peer.pack(peer.mav.attitude_encode(10_000, 0, 0, 0, 0, 0, 0)))  # ap at 10 s
    clock.t_ns = 50_120_000_000  # 100 ms later on the ap, 20 ms more transport delay
    link.feed(peer.pack(peer.mav.local_position_ned_encode(10_100, 0, 0, 0, 0, 0, 0)))
    assert link.vehicle.t_ns == 50_100_000_000
    assert link.pose_history.pose_at(50_100_000_000) is not None
    assert link.pose_history.pose_at(50_000_000_000 - 1) is None  # before any position


def test_autopilot_reboot_keeps_companion_time_monotonic():
    link, peer, clock = lockstep()
    link.feed(peer.heartbeat())
    clock.t_ns = 100_000_000_000
    for k in range(10):  # autopilot up for 60 s
        clock.t_ns += 20_000_000
        link.feed(peer.pack(peer.mav.attitude_encode(60_000 + 20 * k, 0, 0, 0, 0, 0, 0)))
        link.feed(peer.pack(peer.mav.local_position_ned_encode(60_000 + 20 * k, k, 0, 0, 0, 0, 0)))
    t_before = link.vehicle.t_ns
    clock.t_ns += 3_000_000_000  # it reboots; 3 s later it talks again with boot time 0.5 s
    link.feed(peer.pack(peer.mav.attitude_encode(500, 0, 0, 0, 0, 0, 0)))
    link.feed(peer.pack(peer.mav.local_position_ned_encode(500, 0, 0, 0, 0, 0, 0)))
    assert link.clock_map.reboots == 1
    assert link.vehicle.t_ns == clock.t_ns > t_before
    assert link.pose_history.pose_at(clock.t_ns) is not None


def test_vehicle_property_is_safe_under_concurrent_feeding():
    import threading

    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    packets = [peer.pack(peer.mav.attitude_encode(k, 0.0, 0.0, k * 1e-3, 0, 0, 0))
               + peer.pack(peer.mav.local_position_ned_encode(k, k * 0.01, 0, -1, 0, 0, 0))
               for k in range(1, 1500)]
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            for _ in range(1500):
                v = link.vehicle
                if v is not None:
                    assert np.allclose(v.R_ned_body @ v.R_ned_body.T, np.eye(3))
        except BaseException as e:  # noqa: BLE001 - surfaces in the assertion below
            errors.append(e)

    th = threading.Thread(target=reader)
    th.start()
    for p in packets:
        link.feed(p)
    th.join()
    assert not errors and link.received["ATTITUDE"] == len(packets)


# ---- robustness --------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=60), min_size=6, max_size=6),
       st.integers(min_value=1, max_value=200))
def test_garbled_bytes_between_valid_packets_are_survived(garbage, chunk):
    link, peer, _ = lockstep()
    seqs: list[int] = []
    link.add_listener(lambda m: seqs.append(m.seq) if m.get_type() == "MISSION_CURRENT" else None)
    stream = bytearray()
    for k, junk in enumerate(garbage):
        stream += junk
        stream += peer.pack(peer.mav.heartbeat_encode(2, PX4, ARMED_CUSTOM, 4 << 16 | 4 << 24, 4))
        stream += peer.pack(peer.mav.mission_current_encode(k))
    # a stray start marker just before the end makes the parser wait for up to 280 bytes
    # of a would-be frame; in a live stream the next packets supply them
    for _ in range(20):
        stream += peer.pack(peer.mav.mission_current_encode(99))
    for i in range(0, len(stream), chunk):  # arbitrary transport fragmentation
        link.feed(bytes(stream[i:i + chunk]))
    assert seqs[:6] == [0, 1, 2, 3, 4, 5]
    assert link.received["HEARTBEAT"] == 6


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=40))
def test_corrupted_valid_stream_never_raises(flips):
    """Bit rot inside real packets (lengths, flags, ids, CRCs): counted, never raised, and the
    link still reads clean packets afterwards."""
    link, peer, _ = lockstep()
    stream = bytearray()
    for k in range(30):
        stream += peer.pack(peer.mav.attitude_encode(k, 0.1, 0.2, 0.3, 0, 0, 0))
        stream += peer.pack(peer.mav.statustext_encode(4, b"hello there", 0, 0))
    for pos, val in flips:
        stream[pos % len(stream)] = val
    link.feed(bytes(stream))
    link.feed(b"".join(peer.heartbeat() for _ in range(30)))  # flushes any half-frame
    assert link.connected and link.autopilot == "px4"


def test_pure_noise_is_counted_as_bad_data():
    link, _, _ = lockstep()
    link.feed(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    assert link.bad_data > 0 and link.vehicle is None


# ---- sending -----------------------------------------------------------------------------
def test_velocity_setpoint_type_masks_and_frame():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    link.send_velocity_ned([1.0, -2.0, 0.5])
    link.send_velocity_ned(np.array([0.0, 1.0, 0.0]), yaw_rate_rad_s=0.3)
    a, b = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")
    assert a.type_mask == TYPE_MASK_VELOCITY == 0x0DC7 and a.coordinate_frame == 1
    assert (a.vx, a.vy, a.vz) == pytest.approx((1.0, -2.0, 0.5))
    assert (a.target_system, a.target_component) == (1, 1)
    assert b.type_mask == TYPE_MASK_VELOCITY_YAW_RATE == 0x05C7 and b.yaw_rate == pytest.approx(0.3)
    with pytest.raises(ValueError):
        link.send_velocity_ned([float("nan"), 0, 0])


def test_obstacle_distance_fields():
    link, peer, _ = lockstep()
    d = np.full(72, 2001, dtype=np.uint16)
    d[0] = 350
    link.send_obstacle_distance(d, increment_deg=5.0, angle_offset_deg=-177.5, min_distance_cm=20,
                                max_distance_cm=2000, t_us=123)
    (m,) = peer.of_type("OBSTACLE_DISTANCE")
    assert len(m.distances) == 72 and m.distances[0] == 350 and m.distances[1] == 2001
    assert m.frame == mavlink2.MAV_FRAME_BODY_FRD == 12
    assert m.increment_f == 5.0 and m.increment == 5 and m.angle_offset == -177.5
    assert (m.min_distance, m.max_distance, m.time_usec) == (20, 2000, 123)
    with pytest.raises(ValueError):
        link.send_obstacle_distance(d[:10], increment_deg=5, angle_offset_deg=0,
                                    min_distance_cm=20, max_distance_cm=2000)


def test_obstacle_distance_3d_points_share_one_stamp():
    link, peer, _ = lockstep()
    link.send_obstacle_distance_3d(np.array([[5.0, 1.0, -0.5], [7.0, -2.0, 0.0]]), [3, 4],
                                   min_distance_m=0.3, max_distance_m=20.0)
    a, b = peer.of_type("OBSTACLE_DISTANCE_3D")
    assert a.time_boot_ms == b.time_boot_ms and (a.obstacle_id, b.obstacle_id) == (3, 4)
    assert a.frame == 12 and (a.x, a.y, a.z) == pytest.approx((5.0, 1.0, -0.5))


def test_statustext_long_text_is_chunked_and_collision_fields():
    link, peer, _ = lockstep()
    link.send_statustext("x" * 120, severity=mavlink2.MAV_SEVERITY_WARNING)
    chunks = peer.of_type("STATUSTEXT")
    assert len(chunks) == 3 and {c.id for c in chunks} == {chunks[0].id} and chunks[0].id > 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    link.send_collision(7, mavlink2.MAV_COLLISION_ACTION_MOVE_HORIZONTALLY, 2, 3.5, 0.5, 1.5)
    (c,) = peer.of_type("COLLISION")
    assert (c.id, c.action, c.threat_level) == (7, mavlink2.MAV_COLLISION_ACTION_MOVE_HORIZONTALLY, 2)
    assert c.time_to_minimum_delta == pytest.approx(3.5)


def test_sys_status_reports_obstacle_avoidance_health():
    link, peer, _ = lockstep()
    link.send_sys_status(healthy=False)
    link.send_sys_status(healthy=True, load_permille=250)
    bad, good = peer.of_type("SYS_STATUS")
    assert bad.onboard_control_sensors_present == 0x20000000 == bad.onboard_control_sensors_enabled
    assert bad.onboard_control_sensors_health == 0 and good.onboard_control_sensors_health == 0x20000000
    assert good.load == 250 and good.battery_remaining == -1


def test_raw_tap_sees_both_directions():
    link, peer, clock = lockstep()
    seen: list[tuple[str, int, bytes]] = []
    link.add_raw_tap(lambda d, t, b: seen.append((d, t, b)))
    hb = peer.heartbeat()
    link.feed(hb)
    link.tick()
    assert seen[0] == ("rx", clock.t_ns, hb)
    # everything sent (heartbeat, first telemetry request) was tapped, in order
    assert [b for d, _, b in seen[1:]] == peer.raw and all(d == "tx" for d, _, _ in seen[1:])


def test_signed_link_signs_and_rejects_unsigned_or_replayed():
    key = bytes(range(32))
    link, peer, _ = lockstep(signing_key=key, wall_time_s=lambda: 1.7e9)
    peer.rx.signing.secret_key = key  # the autopilot checks our signatures
    peer.mav.signing.secret_key, peer.mav.signing.sign_outgoing = key, True
    peer.mav.signing.timestamp = int((1.7e9 - 1420070400) * 1e5)
    link.tick()
    raw = peer.raw[-1]
    assert raw[2] & 0x01 and len(raw) == 10 + 9 + 2 + 13  # signed heartbeat (9-byte payload)
    assert peer.of_type("HEARTBEAT") and peer.rx.signing.goodsig_count == 1
    signed = peer.heartbeat()
    link.feed(signed)
    assert link.autopilot == "px4"
    link.feed(signed)  # a replay: same timestamp
    unsigned = Peer()
    link.feed(unsigned.pack(unsigned.mav.mission_current_encode(4)))
    assert link.rejected_signature == 2 and link.mission_current_seq is None
    assert link.bad_data == 0
    with pytest.raises(ValueError, match="32 bytes"):
        lockstep(signing_key=b"short")


def test_signing_passphrase_and_allow_unsigned():
    link, _, _ = lockstep(signing_key="correct horse", allow_unsigned=True)
    unsigned = Peer()
    link.feed(unsigned.heartbeat())
    assert link.autopilot == "px4" and link.rejected_signature == 0


# ---- commands ----------------------------------------------------------------------------
class AckingAutopilot:
    """Lockstep responder: answers COMMAND_LONG with COMMAND_ACK, optionally dropping some."""

    def __init__(self, link: MavlinkLink, peer: Peer, clock: FakeClock, *, drop_first: int = 0,
                 result: int = 0) -> None:
        self.link, self.peer, self.clock = link, peer, clock
        self.drop, self.result, self.answered = drop_first, result, 0

    def pump(self, dt_s: float) -> None:
        self.clock.advance(dt_s)
        cmds = self.peer.of_type("COMMAND_LONG")
        while self.answered < len(cmds):
            cmd = cmds[self.answered]
            self.answered += 1
            if self.drop > 0:
                self.drop -= 1
                continue
            self.link.feed(self.peer.pack(self.peer.mav.command_ack_encode(cmd.command, self.result)))


def acking(drop_first: int = 0, result: int = 0):
    peer, clock = Peer(), FakeClock()
    box = {}
    link = MavlinkLink.from_transport(peer.receive, clock_ns=clock, pump=lambda dt: box["ap"].pump(dt))
    box["ap"] = AckingAutopilot(link, peer, clock, drop_first=drop_first, result=result)
    link.feed(peer.heartbeat())
    return link, peer


def test_command_long_retries_until_acked():
    link, peer = acking(drop_first=2)
    assert link.arm(timeout_s=0.2, retries=3) == mavlink2.MAV_RESULT_ACCEPTED
    cmds = peer.of_type("COMMAND_LONG")
    assert [c.confirmation for c in cmds] == [0, 1, 2]
    assert cmds[0].command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and cmds[0].param1 == 1


class ProgressAutopilot(AckingAutopilot):
    """Answers the first COMMAND_LONG with IN_PROGRESS `reports` times (one per pump call),
    then with the final result (or never, `finish=False`)."""

    def __init__(self, *a, reports: int = 3, finish: bool = True, **kw) -> None:
        super().__init__(*a, **kw)
        self.reports, self.finish = reports, finish

    def pump(self, dt_s: float) -> None:
        self.clock.advance(dt_s)
        cmds = self.peer.of_type("COMMAND_LONG")
        if not cmds:
            return
        if self.reports > 0:
            self.reports -= 1
            if self.reports % 50 == 0:  # one progress report every 0.5 s of 10 ms pumps
                self.link.feed(self.peer.pack(self.peer.mav.command_ack_encode(cmds[0].command, 5)))
        elif self.finish and self.answered == 0:
            self.answered = 1
            self.link.feed(self.peer.pack(self.peer.mav.command_ack_encode(cmds[0].command, 0)))


def progress(**kw):
    peer, clock = Peer(), FakeClock()
    box = {}
    link = MavlinkLink.from_transport(peer.receive, clock_ns=clock, pump=lambda dt: box["ap"].pump(dt))
    box["ap"] = ProgressAutopilot(link, peer, clock, **kw)
    link.feed(peer.heartbeat())
    return link, peer


def test_in_progress_is_waited_out_without_resending():
    link, peer = progress(reports=300)  # 3 s of progress, longer than the 1 s ack timeout
    assert link.arm(timeout_s=1.0, retries=3) == mavlink2.MAV_RESULT_ACCEPTED
    assert len(peer.of_type("COMMAND_LONG")) == 1


def test_in_progress_without_a_result_times_out_clearly():
    link, peer = progress(reports=1, finish=False)
    with pytest.raises(CommandTimeout, match="IN_PROGRESS"):
        link.command_long(400, (1.0,), timeout_s=0.2, in_progress_timeout_s=2.0)
    assert len(peer.of_type("COMMAND_LONG")) == 1


def test_command_long_times_out_clearly():
    link, _ = acking(drop_first=10)
    with pytest.raises(CommandTimeout, match="400"):
        link.arm(timeout_s=0.1, retries=2)


def test_acks_addressed_to_someone_else_are_not_ours():
    link, peer, _ = lockstep()
    link.feed(peer.heartbeat())
    link.feed(peer.pack(peer.mav.command_ack_encode(400, 4, 0, 0, 255, 190)))  # to the GCS
    link.feed(peer.pack(peer.mav.command_ack_encode(400, 4, 0, 0, 1, 191)))  # another component
    assert link.last_ack(400) is None
    link.feed(peer.pack(peer.mav.command_ack_encode(400, 0, 0, 0, 1, 196)))
    link.feed(peer.pack(peer.mav.command_ack_encode(176, 0)))  # unaddressed (old firmware)
    assert link.last_ack(400).result == 0 and link.last_ack(176).result == 0


def test_set_mode_uses_the_autopilot_table():
    link, peer = acking()
    assert link.set_mode("AUTO.MISSION") == 0
    (c,) = peer.of_type("COMMAND_LONG")
    assert (c.command, c.param1, c.param2, c.param3) == (176, 1, 4, 4)


def test_request_message_interval_params():
    link, peer = acking()
    link.request_message_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE, 50.0)
    (c,) = peer.of_type("COMMAND_LONG")
    assert (c.command, c.param1, c.param2) == (511, 30, pytest.approx(20000.0))


# ---- connection strings and sockets ------------------------------------------------------
@pytest.mark.parametrize("url", ["udpin:localhost", "udp:1.2.3.4:99999", "serial:/dev/ttyS0",
                                 "/dev/ttyUSB0", "tcp:", "bogus", "udpout:host:port"])
def test_bad_connection_strings_name_themselves(url):
    with pytest.raises(ValueError, match=repr(url).replace("[", r"\[")[1:-1]):
        MavlinkLink.connect(url)


def wait_until(pred, timeout_s: float = 3.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def run_fake_autopilot(ap, link: MavlinkLink) -> None:
    """Heartbeat + telemetry from a pymavlink connection until the link has a vehicle."""
    def ready() -> bool:
        ap.mav.heartbeat_send(2, PX4, ARMED_CUSTOM, 4 << 16 | 4 << 24, 4)
        ap.mav.attitude_send(1000, 0.0, 0.0, 0.5, 0, 0, 0)
        ap.mav.local_position_ned_send(1000, 1.0, 2.0, -3.0, 0, 0, 0)
        return link.vehicle is not None
    assert wait_until(ready)


def test_udp_link_with_pymavlink_autopilot():
    link = MavlinkLink.connect("udpin:127.0.0.1:0").start()
    port = link.transport.local_address[1]
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        run_fake_autopilot(ap, link)
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and (hb.type, hb.autopilot) == (18, 8)
        assert hb.get_srcComponent() == 196 and ap.mavlink20()
        link.send_velocity_ned([0.0, 1.0, 0.0])
        sp = ap.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=3)
        assert sp.type_mask == 0x0DC7 and sp.vy == pytest.approx(1.0)
        np.testing.assert_allclose(link.vehicle.p_ned_m, [1, 2, -3], atol=1e-6)
    finally:
        link.close()
        ap.close()


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_tcpin_link_with_pymavlink_tcp_client():
    link = MavlinkLink.connect("tcpin:127.0.0.1:0").start()
    port = link.transport.local_address[1]
    ap = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        run_fake_autopilot(ap, link)
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and hb.get_srcComponent() == 196
    finally:
        link.close()
        ap.close()


def test_tcp_client_link_to_pymavlink_server():
    port = free_tcp_port()
    ap = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1)
    link = MavlinkLink.connect(f"tcp:127.0.0.1:{port}").start()
    try:
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=3)  # accepts the client
        assert hb is not None and hb.type == 18
        run_fake_autopilot(ap, link)
        assert link.autopilot == "px4" and link.mode == "AUTO.MISSION"
    finally:
        link.close()
        ap.close()


def test_tcp_client_to_nothing_is_a_clear_error():
    with pytest.raises(ConnectionError, match="tcp:127.0.0.1"):
        MavlinkLink.connect(f"tcp:127.0.0.1:{free_tcp_port()}", connect_timeout_s=0.3)


def test_tcp_client_waits_for_a_server_that_starts_late():
    import threading

    port = free_tcp_port()
    box = {}
    threading.Timer(0.5, lambda: box.setdefault("ap", mavutil.mavlink_connection(
        f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1))).start()
    link = MavlinkLink.connect(f"tcp:127.0.0.1:{port}", connect_timeout_s=5.0).start()
    try:
        assert wait_until(lambda: "ap" in box)
        hb = box["ap"].recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and hb.get_srcComponent() == 196
    finally:
        link.close()
        box["ap"].close()


def test_serial_link_over_a_pty():
    import os

    master, slave = os.openpty()
    link = MavlinkLink.connect(f"{os.ttyname(slave)},921600")
    try:
        peer = Peer()
        os.write(master, peer.heartbeat(autopilot=ARDU, custom_mode=3))
        assert wait_until(lambda: link.poll(0.05) > 0 or link.autopilot == "ardupilot")
        assert link.mode == "AUTO"
        link.send_velocity_ned([0.0, 0.0, -1.0])
        got = b""
        while len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 0 and len(got) < 4096:
            chunk = os.read(master, 4096)
            got += chunk
            peer.receive(chunk)
        assert peer.of_type("HEARTBEAT")[0].type == 18
        assert peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[0].vz == pytest.approx(-1.0)
    finally:
        link.close()
        os.close(master)
        os.close(slave)
