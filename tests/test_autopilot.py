"""Lockstep tests of the simulated autopilot: pymavlink-encoded messages in, packed MAVLink 2
packets out, injected time, no sockets (except the one server smoke test at the end)."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.autopilot_modes import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_SAFETY_ARMED,
    autopilot_name,
    custom_mode,
    do_set_mode_params,
    mode_name,
)
from sitl.autopilot import SimAutopilot
from sitl.autopilot_mission import GeoOrigin
from sitl.scenario import get_scenario

NS = 1_000_000_000
VEL_ONLY = 0x0DC7
VEL_YAW_RATE = 0x05C7
_FAST_STREAMS = {30, 31, 32, 33, 331}  # ATTITUDE(_QUATERNION), LOCAL/GLOBAL_POSITION, ODOMETRY


class Lockstep:
    """Drives a SimAutopilot like a companion would, collecting the decoded replies."""

    def __init__(self, **kw) -> None:
        kw.setdefault("physics_rate_hz", 100.0)  # the campaign's step; halves the test time
        self.ap = SimAutopilot(**kw)
        self.gcs = m2.MAVLink(None, srcSystem=kw.pop("gcs_sysid", 255), srcComponent=190)
        self.rx = m2.MAVLink(None)
        self.t_ns = 0
        self.log: list = []
        self.on_tick = None
        self.decode_all = False  # decoding every 50 Hz stream costs more than the simulation

    def send(self, msg) -> None:
        self.ap.handle(msg, self.t_ns)

    def run(self, seconds: float, dt_s: float = 0.02) -> list:
        got = []
        for _ in range(int(round(seconds / dt_s))):
            self.t_ns += int(round(dt_s * NS))
            if self.on_tick is not None:
                self.on_tick(self)
            for pkt in self.ap.step(self.t_ns):
                assert pkt[0] == 0xFD  # MAVLink 2 framing
                if self.decode_all or int.from_bytes(pkt[7:10], "little") not in _FAST_STREAMS:
                    got += self.rx.parse_buffer(pkt) or []
        self.log += got
        return got

    def cmd(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.gcs.command_long_encode(1, 1, command, 0, *p))
        acks = [m for m in self.run(0.02) if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert acks, f"no COMMAND_ACK for {command}"
        return acks[-1].result

    def set_mode(self, name: str) -> int:
        return self.cmd(176, *do_set_mode_params(self.ap.flavour, name))

    def arm(self) -> int:
        return self.cmd(400, 1.0)

    def velocity(self, v_ned, frame: int = 1, mask: int = VEL_ONLY, yaw_rate: float = 0.0) -> None:
        self.send(self.gcs.set_position_target_local_ned_encode(
            0, 1, 1, frame, mask, 0, 0, 0, *v_ned, 0, 0, 0, 0, yaw_rate))

    def upload(self, items: list[tuple[int, float, float, float]], frame: int = 6) -> list:
        """items: (command, lat, lon, alt); returns the messages of the exchange."""
        self.send(self.gcs.mission_count_encode(1, 1, len(items), 0))
        seen = []
        for _ in range(len(items) + 2):
            got = self.run(0.02)
            seen += [m for m in got if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK")]
            reqs = [m for m in got if m.get_type() == "MISSION_REQUEST_INT"]
            if not reqs:
                break
            seq = reqs[-1].seq
            cmd, lat, lon, alt = items[seq]
            self.send(self.gcs.mission_item_int_encode(
                1, 1, seq, frame if cmd != 178 else 2, cmd, 0, 1, 0, 2.0 if cmd == 178 else 0, 0,
                math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0))
        return seen

    def heartbeats(self) -> list:
        return [m for m in self.log if m.get_type() == "HEARTBEAT"]

    def p(self) -> np.ndarray:
        return self.ap.vehicle.p_ned_m.copy()


def geo(n: float, e: float) -> tuple[float, float]:
    lat, lon, _ = GeoOrigin().global_from_ned(np.array([n, e, 0.0]))
    return lat, lon


def takeoff_px4(h: Lockstep, alt: float = 5.0) -> None:
    assert h.arm() == 0
    assert h.cmd(22, 0, 0, 0, math.nan, 0, 0, 488.0 + alt) == 0
    h.run(8.0)


def takeoff_ap(h: Lockstep, alt: float = 5.0) -> None:
    assert h.set_mode("GUIDED") == 0
    assert h.arm() == 0
    assert h.cmd(22, 0, 0, 0, 0, 0, 0, alt) == 0
    h.run(8.0)


# ---------------------------------------------------------------- identity and telemetry
@pytest.mark.parametrize("flavour,autopilot,mode", [("px4", MAV_AUTOPILOT_PX4, "AUTO.LOITER"),
                                                    ("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA, "STABILIZE")])
def test_heartbeat_identifies_autopilot_and_mode(flavour, autopilot, mode):
    h = Lockstep(flavour=flavour)
    h.run(1.1)
    hb = h.heartbeats()[-1]
    assert hb.autopilot == autopilot and autopilot_name(hb.autopilot) == flavour
    assert mode_name(flavour, hb.custom_mode) == mode
    assert not hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED


def test_telemetry_rates_follow_the_table_and_set_message_interval():
    h = Lockstep(flavour="px4")
    h.decode_all = True
    h.run(0.5, dt_s=0.005)
    got = h.run(2.0, dt_s=0.005)
    count = {k: sum(m.get_type() == k for m in got) for k in
             ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT")}
    assert count == {"HEARTBEAT": 2, "ATTITUDE": 100, "LOCAL_POSITION_NED": 60, "ODOMETRY": 60,
                     "GLOBAL_POSITION_INT": 20}
    assert h.cmd(511, 32, 100_000) == 0  # LOCAL_POSITION_NED at 10 Hz
    got = h.run(2.0, dt_s=0.005)
    assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in got) == 20
    assert h.cmd(511, 30, -1) == 0  # ATTITUDE off
    assert not [m for m in h.run(1.0) if m.get_type() == "ATTITUDE"]


def test_time_boot_ms_comes_from_injected_time():
    h = Lockstep(flavour="px4", boot_t_ns=5 * NS)
    h.decode_all = True
    h.t_ns = 5 * NS
    got = h.run(1.0)
    att = [m for m in got if m.get_type() == "ATTITUDE"]
    assert att[-1].time_boot_ms == 1000


def test_home_position_on_request_and_after_arming():
    h = Lockstep(flavour="px4")
    h.run(0.5)
    assert not [m for m in h.log if m.get_type() == "HOME_POSITION"]
    assert h.cmd(512, 242) == 0
    home = [m for m in h.log if m.get_type() == "HOME_POSITION"][-1]
    assert home.latitude == 473977420 and home.longitude == 85455940
    n = len(h.log)
    h.arm()
    assert {"HOME_POSITION", "GPS_GLOBAL_ORIGIN"} <= {m.get_type() for m in h.log[n:]}


def test_unknown_command_is_acked_unsupported():
    h = Lockstep(flavour="px4")
    assert h.cmd(31000) == 3


# ---------------------------------------------------------------- arming and takeoff
def test_px4_arm_and_takeoff_reaches_altitude_then_holds():
    h = Lockstep(flavour="px4")
    takeoff_px4(h, 5.0)
    assert h.ap.armed and h.ap.mode == "AUTO.LOITER"
    assert abs(h.p()[2] + 5.0) < 0.2
    hb = h.heartbeats()[-1]
    assert hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED
    assert mode_name("px4", hb.custom_mode) == "AUTO.LOITER"
    ext = [m for m in h.log if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert ext.landed_state == 2  # in air


def test_heartbeat_is_sent_at_once_on_mode_change():
    h = Lockstep(flavour="px4")
    h.run(1.05)
    n = len(h.heartbeats())
    h.cmd(22, 0, 0, 0, math.nan, 0, 0, 493.0)
    assert len(h.heartbeats()) == n + 1
    assert mode_name("px4", h.heartbeats()[-1].custom_mode) == "AUTO.TAKEOFF"


def test_ardupilot_takeoff_needs_guided_and_armed():
    h = Lockstep(flavour="ardupilot")
    assert h.cmd(22, 0, 0, 0, 0, 0, 0, 5.0) == 4  # FAILED: not armed in GUIDED
    assert h.arm() == 4  # STABILIZE has no RC in the simulator
    takeoff_ap(h, 5.0)
    assert h.ap.mode == "GUIDED" and abs(h.p()[2] + 5.0) < 0.2


def test_ardupilot_refuses_arming_in_auto():
    h = Lockstep(flavour="ardupilot")
    lat, lon = geo(10, 0)
    h.upload([(16, 0, 0, 0), (22, 0, 0, 5), (16, lat, lon, 5)])
    assert h.set_mode("AUTO") == 0
    assert h.arm() == 4


def test_auto_disarm_when_left_on_the_ground():
    h = Lockstep(flavour="px4")
    h.arm()
    h.run(9.5)
    assert h.ap.armed
    h.run(1.0)
    assert not h.ap.armed


def test_disarm_in_flight_is_denied_unless_forced():
    h = Lockstep(flavour="px4")
    takeoff_px4(h)
    assert h.cmd(400, 0.0) == 2
    assert h.ap.armed
    assert h.cmd(400, 0.0, 21196) == 0
    h.run(3.0)
    assert h.ap.vehicle.on_ground


# ---------------------------------------------------------------- missions
def test_px4_mission_upload_protocol_and_flight():
    h = Lockstep(flavour="px4", cruise_speed_m_s=3.0)
    wps = [(22, 0, 0, 5.0), (16, *geo(15, 0), 5.0), (16, *geo(15, 10), 6.0)]
    seen = h.upload(wps)
    assert [m.seq for m in seen if m.get_type() == "MISSION_REQUEST_INT"] == [0, 1, 2]
    assert seen[-1].get_type() == "MISSION_ACK" and seen[-1].type == 0
    assert h.set_mode("AUTO.MISSION") == 0
    assert h.ap.truth.mission_start_t_ns is None  # not armed yet: scenario time has not begun
    t_arm = h.t_ns
    assert h.arm() == 0
    assert h.ap.truth.mission_start_t_ns == t_arm
    h.run(40.0)
    reached = [m.seq for m in h.log if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2]
    assert h.ap.mode == "AUTO.LOITER"  # PX4 flavour holds when the mission ends
    assert np.linalg.norm(h.p() - [15, 10, -6]) < 0.5
    assert h.ap.truth.mission_finished
    cur = [m for m in h.log if m.get_type() == "MISSION_CURRENT"][-1]
    assert cur.mission_state == 5


def test_mission_download_returns_what_was_uploaded():
    h = Lockstep(flavour="px4")
    lat, lon = geo(20, 5)
    h.upload([(22, 0, 0, 5.0), (16, lat, lon, 7.0)])
    h.send(h.gcs.mission_request_list_encode(1, 1, 0))
    cnt = [m for m in h.run(0.02) if m.get_type() == "MISSION_COUNT"]
    assert cnt[-1].count == 2
    h.send(h.gcs.mission_request_int_encode(1, 1, 1, 0))
    item = [m for m in h.run(0.02) if m.get_type() == "MISSION_ITEM_INT"][-1]
    assert item.command == 16 and item.x == int(round(lat * 1e7)) and item.z == 7.0


def test_mission_upload_refuses_unsupported_items():
    h = Lockstep(flavour="px4")
    seen = h.upload([(22, 0, 0, 5.0), (31337, 0, 0, 5.0)])
    assert seen[-1].get_type() == "MISSION_ACK" and seen[-1].type == 3  # MAV_MISSION_UNSUPPORTED
    h2 = Lockstep(flavour="px4")
    seen = h2.upload([(16, *geo(5, 0), 5.0)], frame=1)  # LOCAL_NED is not accepted
    assert seen[-1].type == 2  # MAV_MISSION_UNSUPPORTED_FRAME
    assert h2.set_mode("AUTO.MISSION") == 1  # no valid mission


def test_mission_upload_rerequests_a_lost_item():
    h = Lockstep(flavour="px4")
    h.send(h.gcs.mission_count_encode(1, 1, 2, 0))
    got = h.run(1.2)
    reqs = [m.seq for m in got if m.get_type() == "MISSION_REQUEST_INT"]
    assert reqs[:3] == [0, 0, 0]


def test_ardupilot_mission_skips_home_and_holds_at_last_waypoint_in_auto():
    h = Lockstep(flavour="ardupilot", cruise_speed_m_s=3.0)
    h.upload([(16, 47.0, 8.0, 0.0), (22, 0, 0, 5.0), (16, *geo(12, 0), 5.0)])
    takeoff_ap(h)
    assert h.set_mode("AUTO") == 0
    h.run(15.0)
    assert h.ap.mode == "AUTO"
    assert np.linalg.norm(h.p() - [12, 0, -5]) < 0.5
    assert [m.seq for m in h.log if m.get_type() == "MISSION_ITEM_REACHED"] == [1, 2]
    assert h.ap.truth.mission_finished


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_hand_back_to_mission_resumes_current_item(flavour):
    h = Lockstep(flavour=flavour, cruise_speed_m_s=3.0)
    wps = [(22, 0, 0, 5.0), (16, *geo(30, 0), 5.0), (16, *geo(30, 10), 5.0)]
    h.upload(wps if flavour == "px4" else [(16, 0, 0, 0)] + wps)
    mission, hold = ("AUTO.MISSION", "AUTO.LOITER") if flavour == "px4" else ("AUTO", "GUIDED")
    if flavour == "px4":
        h.set_mode(mission)
        h.arm()
        h.run(8.0)
    else:
        takeoff_ap(h)
        assert h.set_mode(mission) == 0
        h.run(4.0)
    assert h.ap.mode == mission and 3.0 < h.p()[0] < 25.0
    seq = h.ap.mission_current_seq
    assert h.set_mode(hold) == 0
    h.run(3.0)
    n_hold = h.p()[0]
    h.run(2.0)
    assert abs(h.p()[0] - n_hold) < 0.3
    assert h.set_mode(mission) == 0
    assert h.ap.mission_current_seq == seq  # resumed at the item it left, not from the start
    h.run(20.0)
    assert np.linalg.norm(h.p() - [30, 10, -5]) < 0.5


# ---------------------------------------------------------------- offboard / guided
def test_px4_offboard_denied_without_setpoint_stream_then_accepted():
    h = Lockstep(flavour="px4")
    takeoff_px4(h)
    assert h.set_mode("OFFBOARD") == 1  # TEMPORARILY_REJECTED
    assert h.ap.mode == "AUTO.LOITER" and h.ap.truth.offboard_rejections == 1
    h.on_tick = lambda s: s.velocity((1.0, 0.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    assert h.set_mode("OFFBOARD") == 0
    h.run(5.0)
    assert h.ap.mode == "OFFBOARD"
    assert abs(h.ap.vehicle.v_ned_m_s[0] - 1.0) < 0.05


def test_px4_offboard_falls_back_after_one_second_without_setpoints():
    h = Lockstep(flavour="px4")
    takeoff_px4(h)
    h.on_tick = lambda s: s.velocity((2.0, 0.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    assert h.set_mode("OFFBOARD") == 0
    h.run(2.0)
    h.on_tick = None
    h.run(0.9)
    assert h.ap.mode == "OFFBOARD"
    h.run(0.3)
    assert h.ap.mode == "AUTO.LOITER"
    assert mode_name("px4", h.heartbeats()[-1].custom_mode) == "AUTO.LOITER"
    h.run(4.0)
    assert np.linalg.norm(h.ap.vehicle.v_ned_m_s) < 0.1  # holds


def test_px4_offboard_body_frame_and_yaw_hold():
    h = Lockstep(flavour="px4")
    takeoff_px4(h)
    h.on_tick = lambda s: s.velocity((0.0, 0.0, 0.0), mask=VEL_YAW_RATE, yaw_rate=0.5) \
        if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    h.set_mode("OFFBOARD")
    h.run(math.pi / 2 / 0.5)
    h.on_tick = lambda s: s.velocity((1.5, 0.0, 0.0), frame=8) if s.t_ns % (NS // 10) == 0 else None
    h.run(0.2)
    yaw = h.ap.vehicle.yaw_rad
    assert abs(yaw - math.pi / 2) < 0.15
    h.run(4.0)
    v = h.ap.vehicle.v_ned_m_s
    assert abs(v[0]) < 0.15 and abs(v[1] - 1.5) < 0.1  # body forward = east
    assert abs(h.ap.vehicle.yaw_rad - yaw) < 0.02  # yaw ignored: PX4 holds it


def test_ardupilot_guided_velocity_times_out_after_three_seconds_and_yaws_to_travel():
    h = Lockstep(flavour="ardupilot")
    takeoff_ap(h)
    h.velocity((0.0, 1.0, 0.0))
    h.run(2.8)
    assert abs(h.ap.vehicle.v_ned_m_s[1] - 1.0) < 0.05
    assert abs(h.ap.vehicle.yaw_rad - math.pi / 2) < 0.1  # nose to the direction of travel
    h.run(3.0)
    assert np.linalg.norm(h.ap.vehicle.v_ned_m_s) < 0.05 and h.ap.mode == "GUIDED"
    assert h.ap.truth.setpoint_timeouts == 1


def test_ardupilot_ignores_guided_velocity_on_the_ground():
    h = Lockstep(flavour="ardupilot")
    h.set_mode("GUIDED")
    h.arm()
    h.velocity((1.0, 0.0, -1.0))
    h.run(1.0)
    assert h.ap.vehicle.on_ground


def test_velocity_and_acceleration_limits_in_offboard():
    h = Lockstep(flavour="px4")
    takeoff_px4(h)
    h.on_tick = lambda s: s.velocity((30.0, 0.0, -9.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    h.set_mode("OFFBOARD")
    h.decode_all = True
    got = h.run(6.0, dt_s=0.01)
    lp = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
    v = np.array([[m.vx, m.vy, m.vz] for m in lp])
    t = np.array([m.time_boot_ms for m in lp]) / 1e3
    lim = h.ap.vehicle.limits
    assert np.max(np.hypot(v[:, 0], v[:, 1])) <= lim.max_speed_h_m_s + 1e-3
    assert np.min(v[:, 2]) >= -lim.max_climb_m_s - 1e-3
    a = np.diff(v, axis=0) / np.diff(t)[:, None]
    assert np.max(np.hypot(a[:, 0], a[:, 1])) <= lim.max_accel_h_m_s2 * 1.05
    assert np.max(np.hypot(v[:, 0], v[:, 1])) > lim.max_speed_h_m_s - 0.1


# ---------------------------------------------------------------- collision prevention
def wall_scan(h: Lockstep, wall_n: float, max_cm: int = 2000) -> None:
    """OBSTACLE_DISTANCE of a wall across the north axis, as a forward 90 deg sensor sees it."""
    d = []
    gap = wall_n - h.p()[0]
    yaw = h.ap.vehicle.yaw_rad
    for i in range(72):
        ang = math.radians(-45 + i * 1.25) + yaw if i < 72 else 0
        c = math.cos(ang)
        r_cm = int(gap / c * 100) if c > 0.05 else max_cm + 1
        d.append(min(r_cm, max_cm + 1) if r_cm >= 0 else 0)
    h.send(h.gcs.obstacle_distance_encode(0, 0, d, 0, 20, max_cm, 1.25, -45.0, 12))


def fly_at_wall(flavour: str, cp_dist: float, **kw) -> Lockstep:
    h = Lockstep(flavour=flavour, cp_dist_m=cp_dist, **kw)
    wall_n = 12.0

    def tick(s: Lockstep) -> None:
        if s.t_ns % (NS // 10) == 0:
            wall_scan(s, wall_n)
            if s.ap.mode in ("OFFBOARD", "GUIDED") or s.ap.mode == "AUTO.LOITER":
                s.velocity((2.0, 0.0, 0.0))

    h.on_tick = tick
    return h


def test_px4_collision_prevention_stops_cp_dist_short_in_offboard():
    h = fly_at_wall("px4", 3.0)
    takeoff_px4(h)
    assert h.set_mode("OFFBOARD") == 0
    got = h.run(20.0)
    gap = 12.0 - h.p()[0]
    assert 2.7 <= gap <= 3.2, gap
    assert np.linalg.norm(h.ap.vehicle.v_ned_m_s) < 0.1
    echo = [m for m in got if m.get_type() == "OBSTACLE_DISTANCE"]
    assert 180 <= len(echo) <= 220  # ~10 Hz fused-map echo
    assert echo[-1].distances[0] < 500  # the wall, straight north


def test_px4_collision_prevention_in_posctl_only_when_real_modes():
    h = fly_at_wall("px4", 3.0, cp_in_all_modes=False)
    takeoff_px4(h)
    h.set_mode("OFFBOARD")
    h.run(6.0)
    assert h.p()[0] > 9.5  # OFFBOARD is not limited by the real PX4
    h2 = fly_at_wall("px4", 3.0, cp_in_all_modes=False)
    takeoff_px4(h2)
    h2.set_mode("POSCTL")
    base = h2.on_tick

    def sticks(s: Lockstep) -> None:
        base(s)
        if s.t_ns % (NS // 10) == 0:
            s.send(s.gcs.manual_control_encode(1, 300, 0, 500, 0, 0))

    h2.on_tick = sticks
    h2.run(20.0)
    assert 2.7 <= 12.0 - h2.p()[0] <= 3.2


def test_px4_collision_prevention_will_not_fly_into_unknown():
    h = Lockstep(flavour="px4", cp_dist_m=3.0)
    takeoff_px4(h)
    h.on_tick = lambda s: s.velocity((2.0, 0.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    h.set_mode("OFFBOARD")
    h.run(3.0)
    assert abs(h.p()[0]) < 0.1  # no map: no motion towards it (CP_GO_NO_DATA = 0)


def test_ardupilot_avoidance_needs_data_to_arm_and_stops_margin_short():
    h = fly_at_wall("ardupilot", 2.0)
    h.on_tick = None
    h.set_mode("GUIDED")
    assert h.arm() == 4
    assert any(b"PRX1" in bytes(m.text, "ascii") if isinstance(m.text, str) else b"PRX1" in m.text
               for m in h.log if m.get_type() == "STATUSTEXT")
    h2 = fly_at_wall("ardupilot", 2.0)
    h2.run(0.2)
    takeoff_ap(h2)
    h2.run(20.0)
    gap = 12.0 - h2.p()[0]
    assert 1.8 <= gap <= 2.4, gap


def test_ardupilot_obstacle_distance_3d_point():
    h = Lockstep(flavour="ardupilot", cp_dist_m=2.0)

    def tick(s: Lockstep) -> None:
        if s.t_ns % (NS // 10) == 0:
            gap = 10.0 - s.p()[0]
            s.send(s.gcs.obstacle_distance_3d_encode(s.t_ns // 1_000_000, 0, 12, 0, gap, 0.0, 0.0, 0.2, 30.0))
            if s.ap.mode == "GUIDED" and not s.ap.vehicle.on_ground:
                s.velocity((1.5, 0.0, 0.0))

    h.on_tick = tick
    h.run(0.2)
    takeoff_ap(h)
    h.run(20.0)
    assert 1.7 <= 10.0 - h.p()[0] <= 2.4


# ---------------------------------------------------------------- robustness and truth
def test_garbled_bytes_are_survived_and_counted():
    h = Lockstep(flavour="px4")
    rng = np.random.default_rng(3)
    good = h.gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(h.gcs)
    broken = bytearray(good)
    broken[12] ^= 0xFF  # CRC failure
    for chunk in (rng.integers(0, 256, 500, dtype=np.uint8).tobytes(), bytes(broken),
                  b"\xfd\x09\x00", bytes(300)):
        h.ap.feed(chunk, h.t_ns)
    h.ap.feed(bytes(64), h.t_ns)  # flush a half header left over
    assert h.ap.feed(good, h.t_ns) >= 1
    h.run(0.05)
    assert h.ap.armed
    assert h.ap.rx_bad_packets > 0


def test_bad_setpoint_values_are_rejected_not_crashing():
    h = Lockstep(flavour="px4")
    h.velocity((math.nan, 0.0, 0.0))
    h.send(h.gcs.set_position_target_local_ned_encode(0, 1, 1, 3, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    h.run(0.1)
    assert h.ap.rx_rejected == 2


def test_set_mode_message_changes_mode():
    h = Lockstep(flavour="ardupilot")
    h.send(h.gcs.set_mode_encode(1, 1, 4))
    got = h.run(0.05)
    assert h.ap.mode == "GUIDED"
    assert [m.result for m in got if m.get_type() == "COMMAND_ACK" and m.command == 11] == [0]


def test_truth_tracks_separation_from_scenario_intruder():
    sc = get_scenario("head-on", seed=1)
    h = Lockstep(flavour="px4", scenario=sc)
    alt = sc.takeoff_alt_m
    n, e, d = sc.mission_ned_m[0]
    h.upload([(22, 0, 0, alt), (16, *geo(n, e), -d)])
    h.set_mode("AUTO.MISSION")
    h.arm()
    start = h.ap.truth.mission_start_t_ns
    assert start is not None
    h.run(25.0, dt_s=0.05)
    s = h.ap.truth_summary()
    assert s["mission_started"] and s["min_separation_m"] < 3.0
    tr = h.ap.truth
    # recheck the minimum from the 10 Hz trajectories
    host = np.array([p[1:] for p in tr.host])
    intr = np.array([p[1][0] for p in tr.intruders])
    t = np.array([p[0] for p in tr.host])
    sep = np.linalg.norm(host - intr, axis=1)[t >= start]
    assert abs(sep.min() - s["min_separation_m"]) < 0.3
    assert abs(len(tr.host) - 10 * h.t_ns / NS) <= 2  # ~10 Hz trajectory


# ---------------------------------------------------------------- the server process
def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_server_process_sends_heartbeats_and_stops_cleanly(flavour, tmp_path):
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    truth = tmp_path / "truth.json"
    if flavour == "px4":
        port = _free_port(socket.SOCK_DGRAM)
        url, client = f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}"
    else:
        port = _free_port(socket.SOCK_STREAM)
        url, client = f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}"
    conn = mavutil.mavlink_connection(client, source_system=255, source_component=190) \
        if flavour == "px4" else None
    proc = subprocess.Popen([sys.executable, "-m", "sitl.autopilot_server", "--flavour", flavour,
                             "--url", url, "--truth-log", str(truth), "--rate-hz", "100"],
                            stderr=subprocess.PIPE, text=True)
    try:
        up = proc.stderr.readline()  # "... up on URL": the socket is open (EOF if it failed)
        assert "up on" in up, up
        if conn is None:
            conn = mavutil.mavlink_connection(client, source_system=255, source_component=190,
                                              autoreconnect=False)
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and autopilot_name(hb.autopilot) == flavour
        # garbage, then zeros to flush a half header it may leave (parsers keep state across
        # datagrams, on PX4 and ArduPilot too)
        conn.write(b"\x00garbage\xfd\x05" * 20 + bytes(64))
        ack = None
        for _ in range(3):  # clients retry commands; so does this one
            conn.mav.command_long_send(1, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
            if ack is not None:
                break
        assert ack is not None and ack.command == 512 and ack.result == 0
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
        if flavour == "ardupilot":  # a client that goes away and comes back is served again
            conn.close()
            conn = mavutil.mavlink_connection(client, source_system=255, source_component=190,
                                              autoreconnect=False)
            assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        if conn is not None:
            conn.close()
    assert proc.returncode == 0, err
    import json

    data = json.loads(truth.read_text())
    assert data["summary"]["flavour"] == flavour and data["summary"]["rx_bad_packets"] > 0


# ---------------------------------------------------------------- more modes, maps and fuzz
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_rtl_returns_home_lands_and_disarms(flavour):
    h = Lockstep(flavour=flavour, rtl_alt_m=8.0)
    (takeoff_px4 if flavour == "px4" else takeoff_ap)(h, 5.0)
    if flavour == "px4":
        h.on_tick = lambda s: s.velocity((3.0, 3.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
        h.run(1.5)
        assert h.set_mode("OFFBOARD") == 0
    else:
        h.on_tick = lambda s: s.velocity((3.0, 3.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(4.0)
    h.on_tick = None
    assert np.hypot(*h.p()[:2]) > 10.0
    assert h.cmd(20) == 0
    peak = 0.0
    for _ in range(40):
        h.run(1.0)
        peak = max(peak, -h.p()[2])
        if not h.ap.armed:
            break
    assert peak > 7.5  # climbed to RTL altitude first
    assert not h.ap.armed and np.hypot(*h.p()[:2]) < 1.0 and h.ap.vehicle.on_ground


def test_land_command_lands_where_it_is():
    h = Lockstep(flavour="px4")
    takeoff_px4(h, 4.0)
    assert h.cmd(21) == 0 and h.ap.mode == "AUTO.LAND"
    h.run(9.0)
    assert h.ap.vehicle.on_ground
    h.run(2.5)
    assert not h.ap.armed  # COM_DISARM_LAND


@settings(max_examples=40, deadline=None)
@given(body_deg=st.floats(-180, 180), yaw_deg=st.floats(-180, 180), dist_cm=st.integers(50, 1900))
def test_px4_map_stores_a_body_reading_at_its_ned_heading(body_deg, yaw_deg, dist_cm):
    from sitl.autopilot_obstacles import Px4ObstacleMap

    gcs = m2.MAVLink(None)
    d = [2001] * 72
    d[0] = dist_cm
    msg = gcs.obstacle_distance_encode(0, 0, d, 5, 20, 2000, 5.0, body_deg, 12)
    m = Px4ObstacleMap()
    m.add_obstacle_distance(msg, math.radians(yaw_deg), 0)
    cur = m.current(0)
    j = int(np.nanargmin(np.where(np.isinf(cur), np.nan, cur)))
    ned_deg = (body_deg + yaw_deg) % 360.0
    assert min(abs(j * 5 - ned_deg), 360 - abs(j * 5 - ned_deg)) <= 2.5 + 1e-6
    assert cur[j] == dist_cm / 100.0
    assert np.all(np.isnan(m.current(600_000_000)))  # stale after 0.5 s


def test_ardupilot_sectors_keep_the_nearest_and_skip_invalid():
    from sitl.autopilot_obstacles import ArduProximity

    gcs = m2.MAVLink(None)
    d = [65535] * 72
    d[0], d[1], d[2], d[3] = 800, 500, 0, 65535  # forward: nearest valid is 5 m, 0 skipped
    d[18] = 300  # 90 deg: right
    d[30] = 5000  # beyond max: skipped
    prox = ArduProximity()
    prox.add_obstacle_distance(gcs.obstacle_distance_encode(0, 0, d, 5, 20, 2000, 5.0, 0.0, 12), 0)
    cur = prox.current(0)
    assert cur[0] == 5.0 and cur[2] == 3.0 and np.isinf(cur[4])
    assert np.all(np.isinf(prox.current(600_000_000)))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=200), min_size=1, max_size=10))
def test_feeding_random_bytes_never_raises(chunks):
    ap = SimAutopilot(flavour="px4")
    t = 0
    for c in chunks:
        t += 10_000_000
        ap.feed(c, t)
        ap.step(t)
    gcs = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    ap.feed(bytes(300), t)  # flush whatever half packet the noise left
    assert ap.feed(gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs), t) == 1
    assert ap.armed


def test_events_are_logged_for_the_server():
    h = Lockstep(flavour="px4")
    h.set_mode("OFFBOARD")
    takeoff_px4(h)
    ev = h.ap.drain_events()
    assert any("OFFBOARD rejected" in e for e in ev) and any("armed" in e for e in ev)
    assert any("takeoff complete" in e for e in ev) and h.ap.drain_events() == []
    assert any("OFFBOARD rejected" in text for _, text in h.ap.truth.events)


@pytest.mark.parametrize("flavour,modes", [
    ("px4", ["AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.LAND", "AUTO.RTL", "POSCTL"]),
    ("ardupilot", ["GUIDED", "LOITER", "LAND", "RTL", "BRAKE", "STABILIZE"]),
])
def test_every_supported_mode_round_trips_through_heartbeat(flavour, modes):
    h = Lockstep(flavour=flavour)
    for name in modes:
        assert h.set_mode(name) == 0, name
        assert mode_name(flavour, h.heartbeats()[-1].custom_mode) == name
    # SET_MODE (the message) with custom_mode numbers too
    target = modes[1]
    h.send(h.gcs.set_mode_encode(1, 1, custom_mode(flavour, target)))
    h.run(0.05)
    assert h.ap.mode == target == mode_name(flavour, h.heartbeats()[-1].custom_mode)


def test_px4_manual_modes_are_refused_without_rc():
    h = Lockstep(flavour="px4")
    assert h.set_mode("MANUAL") == 1 and h.ap.mode == "AUTO.LOITER"


def _param_values(got) -> dict:
    return {m.param_id: m for m in got if m.get_type() == "PARAM_VALUE"}


def test_px4_parameters_list_and_set_including_bytewise_integers():
    import struct

    h = Lockstep(flavour="px4")
    h.send(h.gcs.param_request_list_encode(1, 1))
    vals = _param_values(h.run(0.02))
    assert {"CP_DIST", "COM_OF_LOSS_T", "CP_GO_NO_DATA"} <= set(vals)
    assert all(m.param_count == len(vals) for m in vals.values())
    h.send(h.gcs.param_set_encode(1, 1, b"CP_DIST", 2.5, 9))
    assert _param_values(h.run(0.02))["CP_DIST"].param_value == 2.5 and h.ap.cp_dist_m == 2.5
    one = struct.unpack("<f", struct.pack("<i", 1))[0]  # PX4 sends integers byte-wise
    h.send(h.gcs.param_set_encode(1, 1, b"CP_GO_NO_DATA", one, 6))
    echo = _param_values(h.run(0.02))["CP_GO_NO_DATA"]
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 1
    assert h.ap.px4_cp.go_no_data
    h.send(h.gcs.param_set_encode(1, 1, b"COM_OF_LOSS_T", 3.0, 9))
    h.run(0.02)
    assert h.ap.offboard_loss_s == 3.0


def test_ardupilot_parameters_use_its_units():
    h = Lockstep(flavour="ardupilot")
    h.send(h.gcs.param_request_read_encode(1, 1, b"WPNAV_SPEED", -1))
    assert _param_values(h.run(0.02))["WPNAV_SPEED"].param_value == 1000.0  # cm/s
    h.send(h.gcs.param_set_encode(1, 1, b"WPNAV_SPEED", 300.0, 9))
    h.send(h.gcs.param_set_encode(1, 1, b"PRX1_TYPE", 2.0, 2))
    h.run(0.02)
    assert h.ap.cruise_speed_m_s == 3.0 and h.ap.cp_dist_m == 2.0  # AVOID_MARGIN default 2 m
    h.set_mode("GUIDED")
    assert h.arm() == 4  # PRX1: No Data, now that a proximity sensor is configured


def test_signed_link_accepts_signed_and_rejects_unsigned_commands():
    key = bytes(range(32))
    wall0 = 1_770_000_000.0
    h = Lockstep(flavour="px4", signing_key=key, signing_wall_t0_s=wall0)
    h.rx.signing.secret_key = key  # the companion's side checks our signatures
    h.rx.signing.timestamp = int((wall0 - 1420070400) * 100_000)
    got = h.run(1.05)
    assert any(m.get_type() == "HEARTBEAT" for m in got)  # signed and verified
    unsigned = h.gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(h.gcs)
    assert h.ap.feed(unsigned, h.t_ns) == 0 and not h.ap.armed and h.ap.rx_bad_packets == 1
    signer = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    signer.signing.secret_key, signer.signing.sign_outgoing = key, True
    signer.signing.timestamp = int((wall0 + 1.0 - 1420070400) * 100_000)
    assert h.ap.feed(signer.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(signer), h.t_ns) == 1
    assert h.ap.armed
    with pytest.raises(ValueError):
        SimAutopilot(signing_key=key)  # no wall time for the signing clock


def test_velocity_tracking_option_reproduces_px4_sih_shortfall():
    h = Lockstep(flavour="px4", velocity_tracking=0.875)
    takeoff_px4(h)
    h.on_tick = lambda s: s.velocity((2.0, 0.0, 0.0)) if s.t_ns % (NS // 10) == 0 else None
    h.run(1.5)
    h.set_mode("OFFBOARD")
    h.run(4.0)
    assert abs(h.ap.vehicle.v_ned_m_s[0] - 1.75) < 0.02  # as seen on PX4 SIH


@settings(max_examples=50, deadline=None)
@given(n=st.floats(-3000, 3000), e=st.floats(-3000, 3000), d=st.floats(-500, 10))
def test_geo_origin_round_trip(n, e, d):
    o = GeoOrigin()
    lat, lon, alt = o.global_from_ned(np.array([n, e, d]))
    assert np.allclose(o.ned_from_global(lat, lon, alt), [n, e, d], atol=1e-6)


def test_global_position_and_landed_state_agree_with_local_position():
    h = Lockstep(flavour="px4")
    h.decode_all = True
    h.run(1.1)
    assert [m for m in h.log if m.get_type() == "EXTENDED_SYS_STATE"][-1].landed_state == 1  # on ground
    takeoff_px4(h, 6.0)
    got = h.run(0.2)
    gp = [m for m in got if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    lp = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"][-1]
    p = GeoOrigin().ned_from_global(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000.0)
    assert np.allclose(p, [lp.x, lp.y, lp.z], atol=0.05)
    assert abs(gp.relative_alt / 1000.0 + lp.z) < 0.01
    sys_status = [m for m in h.log if m.get_type() == "SYS_STATUS"][-1]
    assert 0 < sys_status.battery_remaining <= 100


def test_mission_item_in_amsl_frame_uses_home_altitude():
    h = Lockstep(flavour="px4", cruise_speed_m_s=4.0)
    lat, lon = geo(10, 0)
    h.upload([(22, 0, 0, 488.0 + 4.0), (16, lat, lon, 488.0 + 7.0)], frame=5)  # GLOBAL_INT: AMSL
    h.set_mode("AUTO.MISSION")
    h.arm()
    h.run(15.0)
    assert np.linalg.norm(h.p() - [10, 0, -7]) < 0.3


def segment_scan(h: Lockstep, segs: list, max_cm: int = 2000, fov_deg: float = 45.0,
                 inc_deg: float = 1.25) -> None:
    """OBSTACLE_DISTANCE of vertical wall segments ((N, E), (N, E)): 72 bins of inc_deg from
    -fov_deg (default: a forward camera, +-45 deg)."""
    p = h.p()[:2]
    yaw = h.ap.vehicle.yaw_rad
    d = []
    for i in range(72):
        ang = yaw + math.radians(-fov_deg + i * inc_deg)
        r = np.array([math.cos(ang), math.sin(ang)])
        best = max_cm + 1
        for a, b in segs:
            a, b = np.array(a), np.array(b)
            try:
                t, u = np.linalg.solve(np.column_stack([r, a - b]), a - p)  # p + t r = a + u (b - a)
            except np.linalg.LinAlgError:
                continue
            if t > 0 and 0 <= u <= 1 and t * 100 <= max_cm:
                best = min(best, int(t * 100))
        d.append(best)
    h.send(h.gcs.obstacle_distance_encode(0, 0, d, 0, 20, max_cm, inc_deg, -fov_deg, 12))


@pytest.mark.parametrize("guide_deg,passes", [(30.0, True), (0.0, False)])
def test_px4_collision_prevention_guides_through_a_gap(guide_deg, passes):
    h = Lockstep(flavour="px4", cp_dist_m=0.5)
    h.send(h.gcs.param_set_encode(1, 1, b"CP_GUIDE_ANG", guide_deg, 9))
    # the track grazes the end of a wall; a 5 m gap opens just right of it
    walls = [((10.0, -20.0), (10.0, -0.3)), ((10.0, 4.7), (10.0, 20.0))]

    def tick(s: Lockstep) -> None:
        if s.t_ns % (NS // 10) == 0:
            segment_scan(s, walls)
            s.velocity((1.5, 0.0, 0.0))

    takeoff_px4(h)
    h.on_tick = tick
    h.run(1.5)
    assert h.set_mode("OFFBOARD") == 0
    h.run(15.0)
    assert h.ap.px4_cp.guide_ang_deg == guide_deg
    if passes:
        assert h.p()[0] > 15.0 and h.p()[1] > 0.1  # turned into the gap (CP_GUIDE_ANG), through it
    else:
        assert 9.3 <= h.p()[0] <= 9.8  # stopped CP_DIST short of the wall's end


def test_ardupilot_avoidance_slides_along_a_wall_when_commanded_diagonally():
    h = Lockstep(flavour="ardupilot", cp_dist_m=2.0)

    def tick(s: Lockstep) -> None:
        if s.t_ns % (NS // 10) == 0:
            segment_scan(s, [((12.0, -50.0), (12.0, 50.0))], fov_deg=180.0, inc_deg=5.0)  # a lidar
            if not s.ap.vehicle.on_ground and s.ap.mode == "GUIDED":
                s.velocity((1.5, 1.5, 0.0))

    h.on_tick = tick
    h.run(0.2)
    takeoff_ap(h)
    h.run(12.0)
    e0 = h.p()[1]
    h.run(3.0)
    assert 9.6 <= h.p()[0] <= 10.4  # held AVOID_MARGIN off the wall
    assert (h.p()[1] - e0) / 3.0 > 1.0  # and kept sliding east along it (AVOID_BEHAVE 0)
