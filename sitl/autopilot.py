"""A simulated PX4 / ArduCopter autopilot that speaks MAVLink 2, with no sockets and no clock.

`SimAutopilot` is driven in lockstep: `handle(msg, t_ns)` (or `feed(bytes, t_ns)`) for what
arrives from the companion or a GCS, `step(t_ns)` to advance the physics and collect the
packed MAVLink 2 packets that are due. Time is whatever the caller injects; time_boot_ms is
`(t_ns - boot_t_ns) / 1e6`. The same object runs faster than real time inside campaigns and
in real time inside `sitl.autopilot_server`.

Where it matters to a companion it copies the real autopilots (see /work/shared/AUTOPILOTS.md):
mode numbering and HEARTBEAT, arming rules, PX4's OFFBOARD entry rule (a >= 2 Hz setpoint
stream for about a second) and its COM_OF_LOSS_T = 1 s fallback to AUTO.LOITER, ArduPilot's
3 s GUIDED velocity timeout and nose-to-travel yaw, the mission protocol (ArduPilot: item 0
is home), collision prevention from OBSTACLE_DISTANCE(_3D). Simulator-only choices are named:
`cp_in_all_modes` applies collision prevention in missions and offboard/guided too (the real
PX4 does it only in POSCTL, ArduPilot only in GUIDED/LOITER); the default cruise speed is
the scenario's when a scenario is given (as if MPC_XY_CRUISE / WPNAV_SPEED were set to it);
`velocity_tracking` < 1 reproduces SIH's steady-state speed shortfall. Also spoken: the
parameter protocol for the few settings a companion may touch (PX4 integers byte-wise),
MAVLink 2 signing (give `signing_wall_t0_s`), TIMESYNC, MESSAGE_INTERVAL, MANUAL_CONTROL
sticks in POSCTL/LOITER (ArduPilot: only from MAV_GCS_SYSID).

Not modelled: wind, drag, sensors and their failures, batteries beyond a linear gauge, geofence,
RC and its failsafes, PX4 collision prevention's hold after 5 s without data,
ArduPilot's PRX1_YAW_CORR and AP_Avoidance (ADSB). The truth (`self.truth`) is never sent.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.autopilot_modes import (
    ARDUCOPTER,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    PX4_MAIN,
    custom_mode,
    mode_from_set_mode_params,
    mode_name,
    modes_for,
)
from sitl.autopilot_mission import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_OPERATION_CANCELLED,
    NAV_COMMANDS,
    GeoOrigin,
    MissionExecutor,
    MissionItem,
    ReturnToLaunch,
    decode_item,
)
from sitl.autopilot_obstacles import ArduAvoidParams, ArduProximity, Px4CpParams, Px4ObstacleMap
from sitl.scenario import Scenario
from sitl.vehicle import Vehicle, VehicleLimits

NS = 1_000_000_000
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
MAV_TYPE_QUADROTOR = 2
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
MAV_FRAME_BODY_FRD = 12
FORCE_MAGIC = 21196

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
_POS_IGNORE = 0x007
_VEL_IGNORE = 0x038
_YAW_IGNORE = 0x400
_YAW_RATE_IGNORE = 0x800

# default telemetry: message name -> (id, Hz); 0 Hz = only on request / on events
STREAMS: dict[str, tuple[int, float]] = {
    "HEARTBEAT": (0, 1.0),
    "SYS_STATUS": (1, 1.0),
    "ATTITUDE": (30, 50.0),
    "ATTITUDE_QUATERNION": (31, 50.0),
    "LOCAL_POSITION_NED": (32, 30.0),
    "GLOBAL_POSITION_INT": (33, 10.0),
    "MISSION_CURRENT": (42, 1.0),
    "GPS_GLOBAL_ORIGIN": (49, 0.0),
    "HOME_POSITION": (242, 0.0),
    "EXTENDED_SYS_STATE": (245, 1.0),
    "OBSTACLE_DISTANCE": (330, 10.0),
    "ODOMETRY": (331, 30.0),
}
_PX4_ONLY_STREAMS = {"ODOMETRY", "OBSTACLE_DISTANCE"}

_PX4_STREAM_MIN_NS = int(1.0 * NS)      # how long a setpoint stream must have run
_PX4_STREAM_MAX_GAP_NS = int(0.55 * NS)  # >= 2 Hz, with a little jitter
_AP_GUIDED_TIMEOUT_NS = int(3.0 * NS)
_MANUAL_TIMEOUT_NS = int(0.5 * NS)
_MISSION_RETRY_NS = int(0.5 * NS)
_MISSION_RETRIES = 5
_MAX_TRUTH_EVENTS = 10_000
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC


@dataclass
class Truth:
    """What really happened, for scoring: kept by the simulator, never sent over MAVLink."""

    mission_start_t_ns: int | None = None
    mission_finished: bool = False
    mission_finished_t_ns: int | None = None
    min_separation_m: float = math.inf
    min_separation_t_ns: int | None = None
    min_separation_intruder: int | None = None
    host: list[tuple[int, float, float, float]] = field(default_factory=list)
    intruders: list[tuple[int, list[list[float]]]] = field(default_factory=list)
    offboard_rejections: int = 0
    setpoint_timeouts: int = 0
    max_speed_h_m_s: float = 0.0
    events: list[tuple[int, str]] = field(default_factory=list)


@dataclass(frozen=True)
class _Setpoint:
    t_ns: int
    p_ned_m: np.ndarray | None
    v_ned_m_s: np.ndarray | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    yaw_to_travel: bool


class SimAutopilot:
    """PX4- or ArduCopter-flavoured autopilot logic around a `Vehicle` (see module doc).

    Keywords: `flavour` px4 | ardupilot; `scenario` gives intruders for the truth, the takeoff
    altitude and the default cruise speed; `cp_dist_m` > 0 turns on collision prevention
    (PX4 CP_DIST; ArduPilot PRX1_TYPE=2 with AVOID_MARGIN = cp_dist_m), `cp_in_all_modes`
    and `cp_go_no_data` (CP_GO_NO_DATA) shape it; `physics_rate_hz` is the integration rate
    within each `step`; `boot_t_ns` is the injected time of boot; `signing_*` /
    `allow_unsigned` set MAVLink 2 signing; `velocity_tracking` see the module doc.
    """

    def __init__(self, *, flavour: str = "px4", scenario: Scenario | None = None, sysid: int = 1,
                 compid: int = 1, cp_dist_m: float = 0.0, cp_in_all_modes: bool = True,
                 cp_go_no_data: bool = False, physics_rate_hz: float = 200.0,
                 limits: VehicleLimits | None = None, origin: GeoOrigin | None = None,
                 boot_t_ns: int = 0, cruise_speed_m_s: float | None = None, rtl_alt_m: float = 15.0,
                 trajectory_rate_hz: float = 10.0, signing_key: bytes | str | None = None,
                 signing_link_id: int = 0, signing_wall_t0_s: float | None = None,
                 allow_unsigned: bool = False, velocity_tracking: float = 1.0) -> None:
        if flavour not in ("px4", "ardupilot"):
            raise ValueError(f"flavour must be 'px4' or 'ardupilot', not {flavour!r}")
        if not physics_rate_hz > 0 or not trajectory_rate_hz > 0 or cp_dist_m < 0:
            raise ValueError("physics_rate_hz and trajectory_rate_hz must be > 0, cp_dist_m >= 0")
        if not 0.1 <= velocity_tracking <= 1.5:
            raise ValueError("velocity_tracking must be within 0.1..1.5")
        # steady-state speed / commanded speed for offboard/guided velocity setpoints: 1.0 is
        # ideal; PX4's SIH SITL was seen settling 2.0 m/s commands at ~1.75 (0.875)
        self.velocity_tracking = float(velocity_tracking)
        self.flavour = flavour
        self.px4 = flavour == "px4"
        self.modes = modes_for(flavour)
        self.scenario = scenario
        self.sysid, self.compid = int(sysid), int(compid)
        self.origin = origin or GeoOrigin()
        self.cp_dist_m = float(cp_dist_m)
        self.cp_in_all_modes = bool(cp_in_all_modes)
        self.px4_cp = Px4CpParams(cp_dist_m=self.cp_dist_m, go_no_data=cp_go_no_data)
        self.ap_avoid = ArduAvoidParams(margin_m=self.cp_dist_m if self.cp_dist_m > 0 else 2.0)
        self.offboard_loss_s = 1.0  # COM_OF_LOSS_T
        self.accept_radius_m = 2.0  # NAV_ACC_RAD / WPNAV_RADIUS
        self.gcs_sysid = 255  # MAV_GCS_SYSID
        self.obstacle_map = Px4ObstacleMap()
        self.proximity = ArduProximity()
        self.vehicle = Vehicle(limits=limits)
        self.vehicle.velocity_filter = self._collision_prevention
        self.boot_t_ns = int(boot_t_ns)
        self.t_ns = int(boot_t_ns)
        self._dt_ns = max(1, int(round(NS / physics_rate_hz)))
        default_cruise = 5.0 if self.px4 else 10.0  # MPC_XY_CRUISE / WPNAV_SPEED
        if cruise_speed_m_s is None and scenario is not None:
            cruise_speed_m_s = scenario.cruise_speed_m_s
        self.cruise_speed_m_s = float(cruise_speed_m_s or default_cruise)
        self.rtl_alt_m = float(rtl_alt_m)
        self.takeoff_alt_m = 2.5 if self.px4 else 1.0  # MIS_TAKEOFF_ALT / fallback
        if scenario is not None:
            self.takeoff_alt_m = scenario.takeoff_alt_m
        self.armed = False
        self.mode = "AUTO.LOITER" if self.px4 else "STABILIZE"
        self.truth = Truth()
        self.events: deque[str] = deque(maxlen=1000)  # undrained (lockstep use) stays bounded
        self.rx_messages = 0
        self.rx_bad_packets = 0
        self.rx_rejected = 0
        self._traj_dt_ns = int(round(NS / trajectory_rate_hz))
        self._next_traj_ns = self.t_ns
        self._mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._sign_base: int | None = None
        if signing_key is not None:
            self._setup_signing(signing_key, signing_link_id, signing_wall_t0_s, allow_unsigned)
        self._out: list[bytes] = []
        self._intervals_ns: dict[int, int] = {}
        self._next_due: dict[int, int] = {}
        for name, (msg_id, hz) in STREAMS.items():
            if name in _PX4_ONLY_STREAMS and not self.px4:
                continue
            self._intervals_ns[msg_id] = int(round(NS / hz)) if hz > 0 else 0
            if hz > 0:
                self._next_due[msg_id] = self.t_ns
        self._mission: list[MissionItem] = []
        self._executor: MissionExecutor | None = None
        self._upload: dict | None = None
        self._sp: _Setpoint | None = None
        self._sp_times: deque[int] = deque(maxlen=64)
        self._guided_kind = "hold"
        self._rtl: ReturnToLaunch | None = None
        self._takeoff_target_d: float | None = None
        self._manual: tuple[int, np.ndarray, float] | None = None
        self._manual_active = False
        self._landed_since: int | None = None
        self._airborne = False
        self._armed_t_ns: int | None = None
        self._t_sub = self.t_ns
        self._knots: list[tuple[np.ndarray, np.ndarray]] | None = None

    # ================================================================ public interface
    @property
    def custom_mode(self) -> int:
        return custom_mode(self.flavour, self.mode)

    @property
    def mission_current_seq(self) -> int | None:
        """The mission item being flown (or next to fly); None before any mission mode."""
        return None if self._executor is None else self._executor.seq

    @property
    def time_boot_ms(self) -> int:
        return max(0, (self.t_ns - self.boot_t_ns) // 1_000_000)

    def feed(self, data: bytes, t_ns: int) -> int:
        """Parse raw bytes from the link; garbage is counted in rx_bad_packets and skipped.
        Returns the number of good messages handled."""
        try:
            self._signing_now()  # a new stream may lag us by at most a minute
            msgs = self._parser.parse_buffer(bytes(data)) or []
        except mavlink2.MAVError:
            self.rx_bad_packets += 1
            return 0
        good = 0
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.rx_bad_packets += 1
                continue
            self.handle(msg, t_ns)
            good += 1
        return good

    def handle(self, msg, t_ns: int) -> None:
        """One decoded message from the companion or a GCS, received at t_ns."""
        self.rx_messages += 1
        handler = self._HANDLERS.get(msg.get_type())
        if handler is None:
            return
        try:
            handler(self, msg, int(t_ns))
        except (ValueError, TypeError, AttributeError, OverflowError) as err:
            self.rx_rejected += 1
            self._event(f"rejected {msg.get_type()}: {err}")

    def step(self, t_ns: int) -> list[bytes]:
        """Advance physics to t_ns and return the packets that are due (oldest first)."""
        t_ns = int(t_ns)
        if t_ns > self.t_ns:
            n = -(-(t_ns - self.t_ns) // self._dt_ns)
            t0 = self.t_ns
            for k in range(1, n + 1):
                t_sub = t0 + (t_ns - t0) * k // n
                dt_s = (t_sub - self._t_sub) / NS
                self._t_sub = t_sub
                self._tick(t_sub)
                self.vehicle.step(dt_s)
                self.t_ns = t_sub
                self._record_truth(t_sub)
        self._telemetry(self.t_ns)
        out, self._out = self._out, []
        return out

    def drain_events(self) -> list[str]:
        """Event lines since the last call (armed, mode changes, mission start/end, ...)."""
        ev = list(self.events)
        self.events.clear()
        return ev

    def scenario_time_s(self, t_ns: int | None = None) -> float | None:
        """Scenario time (0 at mission start) or None before the mission has started."""
        if self.truth.mission_start_t_ns is None:
            return None
        return ((self.t_ns if t_ns is None else t_ns) - self.truth.mission_start_t_ns) / NS

    def intruder_positions(self, t_ns: int | None = None) -> np.ndarray:
        """(K, 3) NED intruder positions now (they wait at their first knot until the start)."""
        if self.scenario is None:
            return np.zeros((0, 3))
        ts = self.scenario_time_s(t_ns)
        return self._intruders_at(0.0 if ts is None else ts)

    def _intruders_at(self, t_s: float) -> np.ndarray:
        """Scenario.intruder_positions with the knots kept as arrays: the truth needs it at
        the physics rate, and rebuilding the arrays each call cost more than the physics."""
        if self._knots is None:
            self._knots = [(np.asarray(i.t_s, dtype=np.float64), np.asarray(i.p_ned_m, dtype=np.float64))
                           for i in self.scenario.intruders]
        out = np.empty((len(self._knots), 3))
        for k, (t, p) in enumerate(self._knots):
            j = int(np.searchsorted(t, t_s, side="right"))
            if j <= 0:
                out[k] = p[0]
            elif j >= len(t):
                out[k] = p[-1]
            else:
                a = (t_s - t[j - 1]) / (t[j] - t[j - 1])
                out[k] = p[j - 1] + a * (p[j] - p[j - 1])
        return out

    def truth_summary(self) -> dict:
        tr = self.truth
        start = tr.mission_start_t_ns

        def rel(t: int | None) -> float | None:
            return None if t is None or start is None else (t - start) / NS

        return {
            "flavour": self.flavour,
            "scenario": None if self.scenario is None else self.scenario.name,
            "mission_started": start is not None,
            "mission_start_t_s": None if start is None else (start - self.boot_t_ns) / NS,
            "mission_finished": tr.mission_finished,
            "mission_finished_scenario_t_s": rel(tr.mission_finished_t_ns),
            "min_separation_m": None if math.isinf(tr.min_separation_m) else tr.min_separation_m,
            "min_separation_scenario_t_s": rel(tr.min_separation_t_ns),
            "min_separation_intruder": tr.min_separation_intruder,
            "safety_radius_m": None if self.scenario is None else self.scenario.safety_radius_m,
            "offboard_rejections": tr.offboard_rejections,
            "setpoint_timeouts": tr.setpoint_timeouts,
            "max_speed_h_m_s": tr.max_speed_h_m_s,
            "final_p_ned_m": [float(x) for x in self.vehicle.p_ned_m],
            "armed": self.armed,
            "mode": self.mode,
            "rx_messages": self.rx_messages,
            "rx_bad_packets": self.rx_bad_packets,
            "rx_rejected": self.rx_rejected,
            "t_s": (self.t_ns - self.boot_t_ns) / NS,
        }

    def load_mission(self, items: list[MissionItem]) -> None:
        """Replace the mission (what a completed upload does)."""
        self._mission = list(items)
        self._executor = None
        if self.mode == self.modes.mission and self.armed:
            self._start_mission(self.t_ns)

    # ================================================================ output helpers
    def _setup_signing(self, key: bytes | str, link_id: int, wall_t0_s: float | None,
                       allow_unsigned: bool) -> None:
        """MAVLink 2 signing both ways. The signing timestamp counts 10 us since 2015-01-01 by
        definition, so the wall time at boot must be injected (the server passes its start
        time); after that it advances with the injected clock."""
        if isinstance(key, str):
            key = hashlib.sha256(key.encode()).digest()  # a passphrase, as MAVProxy/QGC do
        if len(key) != 32:
            raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        if wall_t0_s is None:
            raise ValueError("signing needs signing_wall_t0_s (wall time at boot, s since 1970)")
        self._sign_base = max(0, int(round((wall_t0_s - _SIGNING_EPOCH_S) * 100_000)))
        for mav in (self._mav, self._parser):
            mav.signing.secret_key = bytes(key)
            mav.signing.link_id = int(link_id) & 0xFF
            mav.signing.timestamp = self._sign_base
        self._mav.signing.sign_outgoing = True
        if allow_unsigned:
            self._parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    def _signing_now(self) -> None:
        if self._sign_base is not None:
            now = self._sign_base + (max(self.t_ns, self._t_sub) - self.boot_t_ns) // 10_000
            for mav in (self._mav, self._parser):
                mav.signing.timestamp = max(mav.signing.timestamp, now)

    def _emit(self, msg) -> None:
        self._signing_now()
        self._out.append(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256

    def _event(self, text: str) -> None:
        t_ns = max(self.t_ns, self._t_sub)
        self.events.append(f"[{(t_ns - self.boot_t_ns) / NS:9.3f}s] {text}")
        if len(self.truth.events) < _MAX_TRUTH_EVENTS:
            self.truth.events.append((t_ns, text))

    def _statustext(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        self._emit(self._mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _ack(self, command: int, result: int, src) -> None:
        self._emit(self._mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))

    def _heartbeat_now(self) -> None:
        self._next_due[0] = min(self._next_due.get(0, self.t_ns), self.t_ns)

    # ================================================================ telemetry
    def _telemetry(self, t_ns: int) -> None:
        for msg_id, interval in self._intervals_ns.items():
            due = self._next_due.get(msg_id)
            if due is None or t_ns < due:
                continue
            self._send_message(msg_id)
            if interval > 0:
                nxt = due + interval
                self._next_due[msg_id] = nxt if nxt > t_ns else t_ns + interval
            else:
                self._next_due.pop(msg_id, None)

    def _send_message(self, msg_id: int) -> bool:
        build = self._BUILDERS.get(msg_id)
        if build is None:
            return False
        msg = build(self)
        if msg is not None:
            self._emit(msg)
        return True

    def _base_mode(self) -> int:
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 16  # STABILIZE_ENABLED: always, multicopter
        if self.armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode.startswith("AUTO") or self.mode in ("OFFBOARD", "GUIDED", "RTL", "LAND"):
            flags |= 4 | 8  # AUTO_ENABLED | GUIDED_ENABLED
        return flags

    def _msg_heartbeat(self):
        autopilot = MAV_AUTOPILOT_PX4 if self.px4 else MAV_AUTOPILOT_ARDUPILOTMEGA
        state = 4 if self.armed else 3  # MAV_STATE_ACTIVE / STANDBY
        return self._mav.heartbeat_encode(MAV_TYPE_QUADROTOR, autopilot, self._base_mode(),
                                          self.custom_mode, state, 3)

    def _msg_sys_status(self):
        sensors = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x8000 | 0x200000  # gyro..ahrs
        if self.cp_dist_m > 0:
            sensors |= 0x1000000  # MAV_SYS_STATUS_SENSOR_PROXIMITY
        armed_s = 0.0 if self._armed_t_ns is None else (self.t_ns - self._armed_t_ns) / NS
        remaining = int(max(5.0, 100.0 - armed_s / 12.0))  # about 20 min of flight
        voltage_mv = int(14000 + 2800 * remaining / 100)
        return self._mav.sys_status_encode(sensors, sensors, sensors, 200, voltage_mv,
                                           1500 if self.armed else 50, remaining, 0, 0, 0, 0, 0, 0)

    def _msg_attitude(self):
        v = self.vehicle
        return self._mav.attitude_encode(self.time_boot_ms, v.roll_rad, v.pitch_rad, v.yaw_rad,
                                         v.roll_rate_rad_s, v.pitch_rate_rad_s, v.yaw_rate_rad_s)

    def _msg_attitude_quaternion(self):
        v = self.vehicle
        q = v.q_ned_body
        return self._mav.attitude_quaternion_encode(self.time_boot_ms, *(float(x) for x in q),
                                                    v.roll_rate_rad_s, v.pitch_rate_rad_s,
                                                    v.yaw_rate_rad_s)

    def _msg_local_position_ned(self):
        p, v = self.vehicle.p_ned_m, self.vehicle.v_ned_m_s
        return self._mav.local_position_ned_encode(self.time_boot_ms, *map(float, p), *map(float, v))

    def _msg_odometry(self):
        veh = self.vehicle
        R = veh.R_ned_body
        v_body = R.T @ veh.v_ned_m_s  # PX4 sends velocity in the child frame (body FRD)
        nan_cov = [math.nan] + [0.0] * 20
        return self._mav.odometry_encode(
            (self.t_ns - self.boot_t_ns) // 1000, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD,
            *map(float, veh.p_ned_m), [float(x) for x in veh.q_ned_body], *map(float, v_body),
            veh.roll_rate_rad_s, veh.pitch_rate_rad_s, veh.yaw_rate_rad_s, nan_cov, nan_cov, 0, 2, 100)

    def _msg_global_position_int(self):
        veh = self.vehicle
        lat, lon, alt = self.origin.global_from_ned(veh.p_ned_m)
        v = veh.v_ned_m_s
        hdg = int(round(math.degrees(veh.yaw_rad) % 360.0 * 100)) % 36000
        return self._mav.global_position_int_encode(
            self.time_boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(-veh.p_ned_m[2] * 1000)), *(int(round(float(x) * 100)) for x in v), hdg)

    def _msg_home_position(self):
        o = self.origin
        return self._mav.home_position_encode(
            int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_amsl_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, (self.t_ns - self.boot_t_ns) // 1000)

    def _msg_gps_global_origin(self):
        o = self.origin
        return self._mav.gps_global_origin_encode(
            int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_amsl_m * 1000)),
            (self.t_ns - self.boot_t_ns) // 1000)

    def _msg_extended_sys_state(self):
        v = self.vehicle
        if v.landed or not self.armed:
            state = 1 if v.on_ground else 2
        elif self.mode in (self.modes.land,) or v.guidance == "land":
            state = 4
        elif v.p_ned_m[2] > -0.5 and v.v_ned_m_s[2] < -0.1:
            state = 3
        else:
            state = 2
        return self._mav.extended_sys_state_encode(0, state)

    def _mission_state(self) -> int:
        if not self._mission:
            return 1
        ex = self._executor
        if ex is not None and ex.finished:
            return 5
        if self.truth.mission_start_t_ns is None or ex is None:
            return 2
        return 3 if self.mode == self.modes.mission else 4

    def _msg_mission_current(self):
        seq = self._executor.seq if self._executor is not None else self._first_seq()
        if self._executor is not None and self._executor.finished:
            seq = max(0, len(self._mission) - 1)
        return self._mav.mission_current_encode(seq, len(self._mission), self._mission_state(), 0)

    def _msg_obstacle_distance(self):
        if self.cp_dist_m <= 0 or not self.obstacle_map.has_data(self.t_ns):
            return None
        f = self.obstacle_map.fused_fields(self.t_ns)
        return self._mav.obstacle_distance_encode(
            (self.t_ns - self.boot_t_ns) // 1000, 0, f["distances"], f["increment"], f["min_distance"],
            f["max_distance"], f["increment_f"], f["angle_offset"], f["frame"])

    _BUILDERS = {
        0: _msg_heartbeat, 1: _msg_sys_status, 30: _msg_attitude, 31: _msg_attitude_quaternion,
        32: _msg_local_position_ned, 33: _msg_global_position_int, 42: _msg_mission_current,
        49: _msg_gps_global_origin, 242: _msg_home_position, 245: _msg_extended_sys_state,
        330: _msg_obstacle_distance, 331: _msg_odometry,
    }

    # ================================================================ input: commands
    @staticmethod
    def _src(msg) -> tuple[int, int]:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())

    def _for_me(self, msg) -> bool:
        ts = int(getattr(msg, "target_system", 0))
        tc = int(getattr(msg, "target_component", 0))
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def _on_command_long(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        p = [float(getattr(msg, f"param{i}")) for i in range(1, 8)]
        self._dispatch_command(int(msg.command), p, self._src(msg), t_ns)

    def _on_command_int(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
             float(msg.x), float(msg.y), float(msg.z)]
        self._dispatch_command(int(msg.command), p, self._src(msg), t_ns)

    def _dispatch_command(self, command: int, p: list[float], src, t_ns: int) -> None:
        handler = self._COMMANDS.get(command)
        result = MAV_RESULT_UNSUPPORTED if handler is None else handler(self, p, t_ns)
        self._ack(command, result, src)

    def _cmd_arm(self, p: list[float], t_ns: int) -> int:
        force = int(round(p[1])) == FORCE_MAGIC
        if p[0] >= 0.5:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            reason = None if force else self._arm_denial(t_ns)
            if reason is not None:
                self._statustext(reason, MAV_SEVERITY_CRITICAL)
                self._event(f"arming denied: {reason}")
                return MAV_RESULT_DENIED if self.px4 else MAV_RESULT_FAILED
            self._set_armed(True, t_ns, "command")
            return MAV_RESULT_ACCEPTED
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.vehicle.landed and not force:
            self._statustext("Disarming denied: not landed", MAV_SEVERITY_CRITICAL)
            return MAV_RESULT_DENIED if self.px4 else MAV_RESULT_FAILED
        self._set_armed(False, t_ns, "command")
        return MAV_RESULT_ACCEPTED

    def _arm_denial(self, t_ns: int) -> str | None:
        if self.px4:
            if self.mode not in ("AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.MISSION", "POSCTL", "OFFBOARD"):
                return "Arming denied: not in an armable mode"
            if self.mode == "OFFBOARD" and not self._offboard_stream_ok(t_ns):
                return "Arming denied: offboard signal lost"
            if self.mode == "AUTO.MISSION" and not self._mission:
                return "Arming denied: no valid mission"
            return None
        if self.cp_dist_m > 0 and not self.proximity.has_data():
            return "PreArm: PRX1: No Data"
        if self.mode == "STABILIZE":
            return "Arm: STABILIZE needs RC (none in sim)"
        if self.mode not in ("GUIDED", "LOITER"):
            return "Arm: Mode not armable"
        return None

    def _set_armed(self, armed: bool, t_ns: int, why: str) -> None:
        self.armed = armed
        self.vehicle.motors_on = armed
        self._heartbeat_now()
        self._landed_since = None
        if armed:
            self._armed_t_ns = t_ns
            self._airborne = not self.vehicle.landed
            self._statustext("Armed by external command" if self.px4 else "Arming motors")
            self._event(f"armed ({why})")
            # home is (re)set at arming: announce it like the real ones
            self._next_due[242] = t_ns
            self._next_due[49] = t_ns
            self._apply_mode(t_ns)
            self._check_mission_start(t_ns)
        else:
            self._statustext("Disarmed by external command" if self.px4 and why == "command" else
                             "Disarming motors")
            self._event(f"disarmed ({why})")
            self.vehicle.idle()

    def _cmd_set_mode(self, p: list[float], t_ns: int) -> int:
        if not int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_UNSUPPORTED
        try:
            name = mode_from_set_mode_params(self.flavour, p[1], p[2])
        except (ValueError, KeyError):
            return MAV_RESULT_DENIED
        return self._request_mode(name, t_ns)

    def _on_set_mode(self, msg, t_ns: int) -> None:
        if int(msg.target_system) not in (0, self.sysid):
            return
        name = mode_name(self.flavour, int(msg.custom_mode))
        result = self._request_mode(name, t_ns)
        # ArduPilot acks the SET_MODE message with its own id (11); PX4 with DO_SET_MODE
        self._ack(176 if self.px4 else 11, result, self._src(msg))

    def _request_mode(self, name: str, t_ns: int) -> int:
        reject = MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else MAV_RESULT_FAILED
        if self.px4:
            supported = {"AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.MISSION", "AUTO.LAND", "AUTO.RTL",
                         "POSCTL", "OFFBOARD"}
            if name.split(".")[0] in PX4_MAIN and name not in supported:
                self._statustext(f"Switching to {name} is currently not possible", MAV_SEVERITY_CRITICAL)
                return reject
        else:
            supported = {"GUIDED", "AUTO", "LOITER", "LAND", "RTL", "BRAKE", "STABILIZE"}
            if name in ARDUCOPTER and name not in supported:
                self._statustext(f"Flight mode change failed {name}", MAV_SEVERITY_WARNING)
                return reject
        if name not in supported:
            return MAV_RESULT_DENIED
        if name == self.mode:
            return MAV_RESULT_ACCEPTED
        if name == "OFFBOARD" and not self._offboard_stream_ok(t_ns):
            self.truth.offboard_rejections += 1
            self._statustext("Switching to Offboard is currently not available", MAV_SEVERITY_CRITICAL)
            self._event("OFFBOARD rejected: no setpoint stream")
            return reject
        if name == self.modes.mission and not self._has_nav_items():
            self._statustext("No valid mission available" if self.px4 else "AUTO: Missing mission",
                             MAV_SEVERITY_CRITICAL)
            self._event(f"{name} rejected: no mission")
            return reject
        self._set_mode(name, t_ns, "command")
        return MAV_RESULT_ACCEPTED

    def _set_mode(self, name: str, t_ns: int, why: str) -> None:
        if name == self.mode:
            return
        old = self.mode
        self.mode = name
        self._heartbeat_now()
        self._event(f"mode {old} -> {name} ({why})")
        self._apply_mode(t_ns)
        self._check_mission_start(t_ns)

    def _cmd_takeoff(self, p: list[float], t_ns: int) -> int:
        if self.px4:
            # param7 is AMSL on PX4; NaN means MIS_TAKEOFF_ALT
            alt = self.takeoff_alt_m if not math.isfinite(p[6]) else p[6] - self.origin.alt_amsl_m
            if alt <= 0.5:
                return MAV_RESULT_DENIED
            self._takeoff_target_d = -alt
            if self.mode == "AUTO.TAKEOFF":
                self._apply_mode(t_ns)
            else:
                self._set_mode("AUTO.TAKEOFF", t_ns, "takeoff command")
            return MAV_RESULT_ACCEPTED
        if self.mode != "GUIDED" or not self.armed or not self.vehicle.landed:
            self._statustext("Takeoff: not armed in GUIDED on the ground", MAV_SEVERITY_WARNING)
            return MAV_RESULT_FAILED
        alt = p[6] if math.isfinite(p[6]) else self.takeoff_alt_m
        if alt <= 0.0:
            return MAV_RESULT_FAILED
        self._takeoff_target_d = -alt
        self._guided_kind = "takeoff"
        self.vehicle.goto(np.array([*self.vehicle.p_ned_m[:2], -alt]),
                          self.vehicle.limits.takeoff_speed_m_s, yaw_to_travel=False)
        self._event(f"takeoff to {alt:.1f} m")
        return MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, p: list[float], t_ns: int) -> int:
        if not self._has_nav_items():
            return MAV_RESULT_DENIED if self.px4 else MAV_RESULT_FAILED
        first = int(p[0]) if math.isfinite(p[0]) and p[0] > 0 else None
        if self.px4:
            if first is not None and first < len(self._mission):
                self._set_current(first, t_ns)
            return self._request_mode("AUTO.MISSION", t_ns)
        if self.mode != "AUTO" or not self.armed:
            return MAV_RESULT_FAILED
        self._set_current(first if first is not None else self._first_seq(), t_ns)
        return MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p: list[float], t_ns: int) -> int:
        return self._request_mode("AUTO.RTL" if self.px4 else "RTL", t_ns)

    def _cmd_land(self, p: list[float], t_ns: int) -> int:
        return self._request_mode(self.modes.land, t_ns)

    def _cmd_change_speed(self, p: list[float], t_ns: int) -> int:
        if not (math.isfinite(p[1]) and p[1] > 0):
            return MAV_RESULT_DENIED
        self.cruise_speed_m_s = min(p[1], self.vehicle.limits.max_speed_h_m_s)
        if self._executor is not None:
            self._executor.cruise_speed_m_s = self.cruise_speed_m_s
            if self.mode == self.modes.mission and self.armed:
                self._handle_mission_events(self._executor.activate(self.vehicle, t_ns), t_ns)
        return MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p: list[float], t_ns: int) -> int:
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in self._BUILDERS or (msg_id in (330, 331) and not self.px4):
            return MAV_RESULT_DENIED
        if interval_us == 0:
            name = next(k for k, v in STREAMS.items() if v[0] == msg_id)
            hz = STREAMS[name][1]
            self._intervals_ns[msg_id] = int(round(NS / hz)) if hz > 0 else 0
        elif interval_us < 0:
            self._intervals_ns.pop(msg_id, None)
            self._next_due.pop(msg_id, None)
            return MAV_RESULT_ACCEPTED
        else:
            self._intervals_ns[msg_id] = max(int(interval_us * 1000), 1_000_000)
        self._next_due[msg_id] = t_ns
        return MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p: list[float], t_ns: int) -> int:
        msg_id = int(p[0])
        interval = self._intervals_ns.get(msg_id)
        us = -1 if interval is None or interval == 0 else interval // 1000
        self._emit(self._mav.message_interval_encode(msg_id, us))
        return MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float], t_ns: int) -> int:
        msg_id = int(p[0])
        if msg_id == 148:
            self._emit(self._autopilot_version())
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_ACCEPTED if self._send_message(msg_id) else MAV_RESULT_DENIED

    def _cmd_capabilities(self, p: list[float], t_ns: int) -> int:
        self._emit(self._autopilot_version())
        return MAV_RESULT_ACCEPTED

    def _cmd_get_home(self, p: list[float], t_ns: int) -> int:
        self._send_message(242)
        return MAV_RESULT_ACCEPTED

    def _autopilot_version(self):
        # MISSION_INT | COMMAND_INT | SET_POSITION_TARGET_LOCAL_NED | MAVLINK2 | MISSION_FENCE-less
        caps = 0x4 | 0x8 | 0x80 | 0x2000 | 0x100
        sw = (1 << 24 | 15 << 16) if self.px4 else (4 << 24 | 5 << 16)
        return self._mav.autopilot_version_encode(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                  self.sysid)

    _COMMANDS = {
        400: _cmd_arm, 176: _cmd_set_mode, 22: _cmd_takeoff, 300: _cmd_mission_start,
        20: _cmd_rtl, 21: _cmd_land, 178: _cmd_change_speed, 511: _cmd_set_message_interval,
        510: _cmd_get_message_interval, 512: _cmd_request_message, 520: _cmd_capabilities,
        410: _cmd_get_home,
    }

    # ================================================================ input: setpoints
    def _on_position_target(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        # PX4 takes LOCAL_NED and BODY_NED; ArduPilot also the two OFFSET frames
        frames = (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED) if self.px4 else (
            MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
        if frame not in frames:
            raise ValueError(f"unsupported coordinate_frame {frame}")
        body = frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
        use_pos = (mask & _POS_IGNORE) != _POS_IGNORE
        use_vel = (mask & _VEL_IGNORE) != _VEL_IGNORE
        if not use_pos and not use_vel:
            raise ValueError(f"type_mask {mask:#06x} has neither position nor velocity")
        yaw_c = self.vehicle.yaw_rad
        rot = np.array([[math.cos(yaw_c), -math.sin(yaw_c), 0.0],
                        [math.sin(yaw_c), math.cos(yaw_c), 0.0], [0.0, 0.0, 1.0]])
        p = v = None
        if use_pos:
            p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            if body:
                p = self.vehicle.p_ned_m + rot @ p
            elif frame == MAV_FRAME_LOCAL_OFFSET_NED:
                p = self.vehicle.p_ned_m + p
        if use_vel:
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
            if body:
                v = rot @ v  # BODY_NED: velocity in the heading-rotated frame
        for arr in (p, v):
            if arr is not None and not np.all(np.isfinite(arr)):
                raise ValueError("non-finite setpoint in a field the type_mask uses")
        yaw = None if mask & _YAW_IGNORE or not math.isfinite(msg.yaw) else float(msg.yaw)
        yaw_rate = None if mask & _YAW_RATE_IGNORE or not math.isfinite(msg.yaw_rate) else \
            float(msg.yaw_rate)
        to_travel = (not self.px4) and yaw is None and yaw_rate is None
        self._sp = _Setpoint(t_ns, p, v, yaw, yaw_rate, to_travel)
        self._sp_times.append(t_ns)
        if self._setpoints_active():
            self._apply_setpoint()

    def _setpoints_active(self) -> bool:
        if not self.armed:
            return False
        if self.px4:
            return self.mode == "OFFBOARD"
        # ArduCopter ignores guided setpoints on the ground: it needs a takeoff first
        return self.mode == "GUIDED" and not self.vehicle.landed and self._guided_kind != "takeoff"

    def _apply_setpoint(self) -> None:
        sp = self._sp
        if sp is None:
            self.vehicle.hold()
            return
        if sp.p_ned_m is not None:
            self.vehicle.goto(sp.p_ned_m, self.cruise_speed_m_s, yaw_rad=sp.yaw_rad,
                              yaw_to_travel=sp.yaw_rad is None and not self.px4)
            self._guided_kind = "position"
        else:
            self.vehicle.set_velocity(sp.v_ned_m_s * self.velocity_tracking, yaw_rad=sp.yaw_rad,
                                      yaw_rate_rad_s=sp.yaw_rate_rad_s, yaw_to_travel=sp.yaw_to_travel)
            self._guided_kind = "velocity"

    def _offboard_stream_ok(self, t_ns: int) -> bool:
        """A setpoint stream at >= 2 Hz has run for the last ~1 s (PX4's OFFBOARD entry rule)."""
        times = [x for x in self._sp_times if x <= t_ns]
        if not times or t_ns - times[-1] > _PX4_STREAM_MAX_GAP_NS:
            return False
        start = times[-1]
        for a, b in zip(reversed(times[:-1]), reversed(times[1:]), strict=True):
            if b - a > _PX4_STREAM_MAX_GAP_NS:
                break
            start = a
        return t_ns - start >= _PX4_STREAM_MIN_NS

    def _on_manual_control(self, msg, t_ns: int) -> None:
        if int(msg.target) not in (0, self.sysid):
            return
        if not self.px4 and self._src(msg)[0] != self.gcs_sysid:
            return  # ArduPilot takes pilot input only from MAV_GCS_SYSID
        sticks = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        self._manual = (t_ns, sticks, float(msg.r))

    # ================================================================ input: missions
    def _on_mission_count(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        src = self._src(msg)
        mtype = int(getattr(msg, "mission_type", 0))
        if mtype != 0:
            self._emit(self._mav.mission_ack_encode(src[0], src[1], 3, mtype))  # UNSUPPORTED
            return
        count = int(msg.count)
        if count == 0:
            self.load_mission([])
            self._emit(self._mav.mission_ack_encode(src[0], src[1], MAV_MISSION_ACCEPTED, 0))
            return
        self._upload = {"count": count, "items": [], "src": src, "t_ns": t_ns, "tries": 0}
        self._request_item(0)

    def _request_item(self, seq: int) -> None:
        up = self._upload
        self._emit(self._mav.mission_request_int_encode(up["src"][0], up["src"][1], seq, 0))

    def _on_mission_item(self, msg, t_ns: int) -> None:
        up = self._upload
        if up is None or not self._for_me(msg) or int(getattr(msg, "mission_type", 0)) != 0:
            return
        seq = int(msg.seq)
        expected = len(up["items"])
        if seq != expected:
            if seq < expected:
                return  # a duplicate of something we have: the next request is on its way
            self._finish_upload(MAV_MISSION_INVALID_SEQUENCE)
            return
        item, result = decode_item(msg, self.origin)
        if not self.px4 and seq == 0 and item is None:
            # ArduPilot overwrites item 0 with home whatever it is
            item, result = MissionItem(0, 16, 0, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 0
        if item is None:
            self._finish_upload(result)
            return
        up["items"].append(item)
        up["t_ns"], up["tries"] = t_ns, 0
        if len(up["items"]) == up["count"]:
            self._finish_upload(MAV_MISSION_ACCEPTED)
        else:
            self._request_item(len(up["items"]))

    def _finish_upload(self, result: int) -> None:
        up = self._upload
        self._upload = None
        self._emit(self._mav.mission_ack_encode(up["src"][0], up["src"][1], result, 0))
        if result == MAV_MISSION_ACCEPTED:
            self.load_mission(up["items"])
            self._event(f"mission uploaded: {len(up['items'])} items")
            self._next_due[42] = self.t_ns
        else:
            self._event(f"mission upload failed: result {result}")

    def _mission_upload_timeouts(self, t_ns: int) -> None:
        up = self._upload
        if up is None or t_ns - up["t_ns"] < _MISSION_RETRY_NS:
            return
        if up["tries"] >= _MISSION_RETRIES:
            self._finish_upload(MAV_MISSION_OPERATION_CANCELLED)
            return
        up["tries"] += 1
        up["t_ns"] = t_ns
        self._request_item(len(up["items"]))

    def _on_mission_request_list(self, msg, t_ns: int) -> None:
        if not self._for_me(msg) or int(getattr(msg, "mission_type", 0)) != 0:
            return
        src = self._src(msg)
        self._emit(self._mav.mission_count_encode(src[0], src[1], len(self._mission), 0))

    def _on_mission_request(self, msg, t_ns: int) -> None:
        if not self._for_me(msg) or int(getattr(msg, "mission_type", 0)) != 0:
            return
        src, seq = self._src(msg), int(msg.seq)
        if not 0 <= seq < len(self._mission):
            self._emit(self._mav.mission_ack_encode(src[0], src[1], MAV_MISSION_ERROR, 0))
            return
        it = self._mission[seq]
        lat, lon, alt = it.raw
        current = 1 if self._executor is not None and self._executor.seq == seq else 0
        self._emit(self._mav.mission_item_int_encode(
            src[0], src[1], seq, it.frame, it.command, current, 1, *it.params,
            int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0))

    def _on_mission_clear_all(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        self.load_mission([])
        src = self._src(msg)
        self._emit(self._mav.mission_ack_encode(src[0], src[1], MAV_MISSION_ACCEPTED,
                                                int(getattr(msg, "mission_type", 0))))

    def _on_mission_set_current(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        seq = int(msg.seq)
        if 0 <= seq < len(self._mission):
            self._set_current(seq, t_ns)

    def _set_current(self, seq: int, t_ns: int) -> None:
        if not self.px4 and seq == 0:
            seq = 1
        ex = self._ensure_executor()
        ex.seq = min(seq, len(self._mission))
        ex.finished = ex.seq >= len(self._mission)
        self._next_due[42] = t_ns
        if self.armed and self.mode == self.modes.mission:
            self._handle_mission_events(ex.activate(self.vehicle, t_ns), t_ns)

    def _on_timesync(self, msg, t_ns: int) -> None:
        if int(msg.tc1) == 0:
            self._emit(self._mav.timesync_encode(t_ns - self.boot_t_ns, int(msg.ts1)))

    def _on_obstacle_distance(self, msg, t_ns: int) -> None:
        if self.px4:
            self.obstacle_map.add_obstacle_distance(msg, self.vehicle.yaw_rad, t_ns)
        else:
            self.proximity.add_obstacle_distance(msg, t_ns)

    def _on_obstacle_distance_3d(self, msg, t_ns: int) -> None:
        if not self.px4:  # PX4 does not consume OBSTACLE_DISTANCE_3D
            self.proximity.add_obstacle_distance_3d(msg, t_ns)

    # ---------------------------------------------------------------- parameters
    def _params(self) -> list[Param]:
        return PX4_PARAMS if self.px4 else ARDUPILOT_PARAMS

    def _param_value_msg(self, index: int):
        par = self._params()[index]
        value = float(par.get(self))
        if par.ptype != MAV_PARAM_TYPE_REAL32 and self.px4:
            # PX4 sends integers byte-wise: the int32's bytes read as a float
            value = struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
        return self._mav.param_value_encode(par.name.encode("ascii"), value, par.ptype,
                                            len(self._params()), index)

    def _on_param_request_list(self, msg, t_ns: int) -> None:
        if self._for_me(msg):
            for i in range(len(self._params())):
                self._emit(self._param_value_msg(i))

    def _param_index(self, name) -> int | None:
        name = name.decode("ascii", "replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\x00")
        return next((i for i, p in enumerate(self._params()) if p.name == name), None)

    def _on_param_request_read(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        idx = int(msg.param_index)
        if idx < 0:
            idx = self._param_index(msg.param_id)
        if idx is not None and 0 <= idx < len(self._params()):
            self._emit(self._param_value_msg(idx))

    def _on_param_set(self, msg, t_ns: int) -> None:
        if not self._for_me(msg):
            return
        idx = self._param_index(msg.param_id)
        if idx is None:
            self._event(f"PARAM_SET of unknown parameter {msg.param_id!r} ignored")
            return
        par = self._params()[idx]
        value = float(msg.param_value)
        if par.ptype != MAV_PARAM_TYPE_REAL32 and self.px4:
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        if par.set is not None and math.isfinite(value):
            par.set(self, value)
            self._event(f"param {par.name} = {par.get(self):g}")
            ex = self._executor
            if ex is not None:
                ex.accept_radius_m, ex.takeoff_alt_m, ex.rtl_alt_m = (
                    self.accept_radius_m, self.takeoff_alt_m, self.rtl_alt_m)
        self._emit(self._param_value_msg(idx))  # the (new) value, as both autopilots reply

    def _set_cp_dist(self, dist_m: float) -> None:
        self.cp_dist_m = max(0.0, dist_m)
        self.px4_cp = replace(self.px4_cp, cp_dist_m=self.cp_dist_m)
        if self.cp_dist_m > 0:
            self.ap_avoid = replace(self.ap_avoid, margin_m=self.cp_dist_m)

    def _set_cruise(self, speed_m_s: float) -> None:
        if speed_m_s > 0:
            self.cruise_speed_m_s = min(speed_m_s, self.vehicle.limits.max_speed_h_m_s)
            if self._executor is not None:
                self._executor.cruise_speed_m_s = self.cruise_speed_m_s

    _HANDLERS = {
        "COMMAND_LONG": _on_command_long, "COMMAND_INT": _on_command_int, "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_position_target, "MANUAL_CONTROL": _on_manual_control,
        "MISSION_COUNT": _on_mission_count, "MISSION_ITEM_INT": _on_mission_item,
        "MISSION_ITEM": _on_mission_item, "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request, "MISSION_REQUEST": _on_mission_request,
        "MISSION_CLEAR_ALL": _on_mission_clear_all, "MISSION_SET_CURRENT": _on_mission_set_current,
        "TIMESYNC": _on_timesync, "OBSTACLE_DISTANCE": _on_obstacle_distance,
        "OBSTACLE_DISTANCE_3D": _on_obstacle_distance_3d,
        "PARAM_REQUEST_LIST": _on_param_request_list, "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
    }

    # ================================================================ modes and guidance
    def _first_seq(self) -> int:
        return 0 if self.px4 else 1

    def _has_nav_items(self) -> bool:
        return any(it.command in NAV_COMMANDS for it in self._mission[self._first_seq():])

    def _ensure_executor(self) -> MissionExecutor:
        if self._executor is None:
            self._executor = MissionExecutor(
                self._mission, first_seq=self._first_seq(), cruise_speed_m_s=self.cruise_speed_m_s,
                accept_radius_m=self.accept_radius_m, takeoff_alt_m=self.takeoff_alt_m,
                implicit_takeoff=self.px4, rtl_alt_m=self.rtl_alt_m)
        return self._executor

    def _start_mission(self, t_ns: int) -> None:
        ex = self._ensure_executor()
        self._handle_mission_events(ex.activate(self.vehicle, t_ns), t_ns)

    def _apply_mode(self, t_ns: int) -> None:
        """Point the vehicle's guidance at what the current mode does."""
        veh = self.vehicle
        self._rtl = None
        self._manual_active = False
        if not self.armed:
            veh.idle()
            return
        m = self.mode
        if m in ("AUTO.MISSION", "AUTO"):
            self._start_mission(t_ns)
        elif m == "AUTO.TAKEOFF":
            alt_d = self._takeoff_target_d if self._takeoff_target_d is not None else -self.takeoff_alt_m
            self._takeoff_target_d = min(alt_d, float(veh.p_ned_m[2]))
            veh.goto(np.array([*veh.p_ned_m[:2], self._takeoff_target_d]),
                     veh.limits.takeoff_speed_m_s, yaw_to_travel=False)
        elif m in ("AUTO.LAND", "LAND"):
            veh.land()
        elif m in ("AUTO.RTL", "RTL"):
            self._rtl = ReturnToLaunch(veh, rtl_alt_m=self.rtl_alt_m, speed_m_s=self.cruise_speed_m_s)
        elif m == "OFFBOARD":
            self._apply_setpoint()
        elif m == "GUIDED":
            self._guided_kind = "hold"
            self._hold_or_idle()
        else:  # AUTO.LOITER, POSCTL, LOITER, BRAKE, STABILIZE: hold where it stops
            self._hold_or_idle()

    def _hold_or_idle(self) -> None:
        if self.vehicle.landed:
            self.vehicle.idle()
        else:
            self.vehicle.hold()

    def _check_mission_start(self, t_ns: int) -> None:
        if self.truth.mission_start_t_ns is None and self.armed and self.mode == self.modes.mission:
            self.truth.mission_start_t_ns = t_ns
            self._event("mission start (scenario t = 0)")

    def _handle_mission_events(self, events: list[tuple[str, int]], t_ns: int) -> None:
        for kind, seq in events:
            if kind == "current":
                self._next_due[42] = t_ns
            elif kind == "reached":
                self._emit(self._mav.mission_item_reached_encode(seq))
                if not self.px4:
                    self._statustext(f"Reached command #{seq}")
            elif kind == "finished":
                self._next_due[42] = t_ns
                if not self.truth.mission_finished:
                    self.truth.mission_finished = True
                    self.truth.mission_finished_t_ns = t_ns
                self._event("mission finished")
                if self.px4 and not self.vehicle.landed:
                    self._statustext("Mission finished, loitering")
                    self._set_mode("AUTO.LOITER", t_ns, "mission finished")
                    last = self._executor.target_ned_m if self._executor is not None else None
                    if last is not None:  # loiter on the last waypoint, not where it braked
                        self.vehicle.goto(last, self.cruise_speed_m_s, yaw_to_travel=False)

    # ================================================================ per-tick logic
    def _tick(self, t_ns: int) -> None:
        self._mission_upload_timeouts(t_ns)
        if self.armed:
            self._setpoint_timeouts(t_ns)
            self._manual_sticks(t_ns)
            self._mode_progress(t_ns)
        self._auto_disarm(t_ns)

    def _setpoint_timeouts(self, t_ns: int) -> None:
        sp = self._sp
        age = math.inf if sp is None else t_ns - sp.t_ns
        if self.px4 and self.mode == "OFFBOARD" and age > self.offboard_loss_s * NS:
            self.truth.setpoint_timeouts += 1
            self._statustext("Failsafe activated: offboard signal lost", MAV_SEVERITY_CRITICAL)
            self._event("offboard setpoint timeout -> AUTO.LOITER")
            self._set_mode("AUTO.LOITER", t_ns, "offboard lost")
        elif (not self.px4 and self.mode == "GUIDED" and self._guided_kind == "velocity"
              and age > _AP_GUIDED_TIMEOUT_NS):
            self.truth.setpoint_timeouts += 1
            self._guided_kind = "hold"
            self.vehicle.hold()
            self._event("guided velocity setpoint timeout: stopping")

    def _manual_sticks(self, t_ns: int) -> None:
        if self.mode not in ("POSCTL", "LOITER"):
            return
        m = self._manual
        fresh = m is not None and t_ns - m[0] <= _MANUAL_TIMEOUT_NS
        sticks = m[1] / 1000.0 if fresh else np.array([0.0, 0.0, 0.5])
        r = m[2] / 1000.0 if fresh else 0.0
        vmax = 10.0 if self.px4 else 12.5  # MPC_VEL_MANUAL / LOIT_SPEED
        v_body = np.array([sticks[0] * vmax, sticks[1] * vmax, -(sticks[2] - 0.5) * 2.0 *
                           self.vehicle.limits.max_climb_m_s])
        v_body[np.abs(v_body) < 0.05 * vmax] = 0.0
        if not np.any(v_body) and abs(r) < 0.05:
            if self._manual_active:
                self._manual_active = False
                self.vehicle.hold()
            return
        if self.vehicle.landed and v_body[2] >= 0:
            return
        y = self.vehicle.yaw_rad
        rot = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0, 0, 1.0]])
        self._manual_active = True
        self.vehicle.set_velocity(rot @ v_body, yaw_rate_rad_s=r * self.vehicle.limits.max_yaw_rate_rad_s)

    def _mode_progress(self, t_ns: int) -> None:
        veh = self.vehicle
        m = self.mode
        if m in ("AUTO.MISSION", "AUTO") and self._executor is not None:
            self._handle_mission_events(self._executor.update(veh, t_ns), t_ns)
        elif m == "AUTO.TAKEOFF" and self._takeoff_target_d is not None:
            if veh.p_ned_m[2] <= self._takeoff_target_d + 0.5:
                target = np.array([*veh.p_ned_m[:2], self._takeoff_target_d])
                self._takeoff_target_d = None
                self._event("takeoff complete")
                self._set_mode("AUTO.LOITER", t_ns, "takeoff complete")
                veh.goto(target, veh.limits.takeoff_speed_m_s, yaw_to_travel=False)
        elif m == "GUIDED" and self._guided_kind == "takeoff" and self._takeoff_target_d is not None:
            if veh.p_ned_m[2] <= self._takeoff_target_d + 0.5:
                self._takeoff_target_d = None
                self._guided_kind = "hold"  # keeps flying to the takeoff point and holds there
                self._event("takeoff complete")
        elif m in ("AUTO.RTL", "RTL") and self._rtl is not None:
            self._rtl.update(veh)

    def _auto_disarm(self, t_ns: int) -> None:
        if not self.armed:
            return
        veh = self.vehicle
        if not veh.landed:
            self._airborne = True
            self._landed_since = None
            return
        if veh.guidance in ("goto", "velocity") and veh.v_desired_ned_m_s[2] < 0:
            self._landed_since = None  # about to climb
            return
        if self._landed_since is None:
            self._landed_since = t_ns
        if self._airborne:
            delay_s = 2.0 if self.px4 else (1.0 if self.mode in ("LAND", "RTL", "AUTO") else 10.0)
        else:
            delay_s = 10.0  # COM_DISARM_PRFLT / DISARM_DELAY
        if t_ns - self._landed_since >= delay_s * NS:
            self._set_armed(False, t_ns, "auto-disarm: landed")
            self._airborne = False

    def _collision_prevention(self, v_des: np.ndarray, vehicle: Vehicle) -> np.ndarray:
        if self.cp_dist_m <= 0 or not self.armed:
            return v_des
        if self.px4:
            modes = {"POSCTL"} | ({"AUTO.MISSION", "OFFBOARD", "AUTO.LOITER", "AUTO.RTL"}
                                  if self.cp_in_all_modes else set())
            if self.mode not in modes:
                return v_des
            return self.obstacle_map.limit_velocity(v_des, vehicle.v_ned_m_s, self._t_sub, self.px4_cp)
        modes = {"GUIDED", "LOITER"} | ({"AUTO", "RTL"} if self.cp_in_all_modes else set())
        if self.mode not in modes:
            return v_des
        return self.proximity.limit_velocity(v_des, vehicle.yaw_rad, self._t_sub, self.ap_avoid)

    def _record_truth(self, t_ns: int) -> None:
        tr = self.truth
        veh = self.vehicle
        tr.max_speed_h_m_s = max(tr.max_speed_h_m_s, math.hypot(float(veh.v_ned_m_s[0]),
                                                                 float(veh.v_ned_m_s[1])))
        intr = None
        if self.scenario is not None and tr.mission_start_t_ns is not None:
            intr = self.intruder_positions(t_ns)
            if len(intr):
                diff = intr - veh.p_ned_m
                d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
                k = int(np.argmin(d))
                if d[k] < tr.min_separation_m:
                    tr.min_separation_m = float(d[k])
                    tr.min_separation_t_ns = t_ns
                    tr.min_separation_intruder = k
        if t_ns >= self._next_traj_ns:
            self._next_traj_ns += self._traj_dt_ns
            if self._next_traj_ns <= t_ns:
                self._next_traj_ns = t_ns + self._traj_dt_ns
            tr.host.append((t_ns, *(float(x) for x in veh.p_ned_m)))
            if self.scenario is not None:
                intr = self.intruder_positions(t_ns) if intr is None else intr
                tr.intruders.append((t_ns, [[float(x) for x in row] for row in intr]))



MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_REAL, _INT32, _INT8 = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_INT8


@dataclass(frozen=True)
class Param:
    """One parameter the simulator honours, under the real autopilot's name and unit;
    `set` None = read-only."""

    name: str
    ptype: int
    get: Callable[[SimAutopilot], float]
    set: Callable[[SimAutopilot, float], None] | None = None


def _attr(name: str, lo: float = 0.0, scale: float = 1.0):
    """Getter and setter of a plain attribute, shown in the parameter's unit (value * scale)."""
    return (lambda a: getattr(a, name) * scale,
            lambda a, v: setattr(a, name, max(lo, v / scale)))


def _px4_cp(field_name: str, convert: Callable[[float], object]):
    return (lambda a: float(getattr(a.px4_cp, field_name)),
            lambda a, v: setattr(a, "px4_cp", replace(a.px4_cp, **{field_name: convert(v)})))


def _ap_avoid(field_name: str, convert: Callable[[float], object]):
    return (lambda a: float(getattr(a.ap_avoid, field_name)),
            lambda a, v: setattr(a, "ap_avoid", replace(a.ap_avoid, **{field_name: convert(v)})))


def _set_avoid_margin(a: SimAutopilot, v: float) -> None:
    a.ap_avoid = replace(a.ap_avoid, margin_m=max(0.0, v))
    if a.cp_dist_m > 0:
        a._set_cp_dist(a.ap_avoid.margin_m)


PX4_PARAMS = [
    Param("CP_DIST", _REAL, lambda a: a.cp_dist_m, lambda a, v: a._set_cp_dist(v)),
    Param("CP_DELAY", _REAL, *_px4_cp("cp_delay_s", lambda v: max(0.0, v))),
    Param("CP_GO_NO_DATA", _INT32, *_px4_cp("go_no_data", lambda v: v >= 0.5)),
    Param("CP_GUIDE_ANG", _REAL, *_px4_cp("guide_ang_deg", lambda v: min(max(0.0, v), 90.0))),
    Param("COM_OF_LOSS_T", _REAL, *_attr("offboard_loss_s", 0.1)),
    Param("MPC_XY_CRUISE", _REAL, lambda a: a.cruise_speed_m_s, lambda a, v: a._set_cruise(v)),
    Param("NAV_ACC_RAD", _REAL, *_attr("accept_radius_m", 0.05)),
    Param("MIS_TAKEOFF_ALT", _REAL, *_attr("takeoff_alt_m", 0.5)),
    Param("RTL_RETURN_ALT", _REAL, *_attr("rtl_alt_m")),
    Param("MAV_SYS_ID", _INT32, lambda a: float(a.sysid)),
]

ARDUPILOT_PARAMS = [
    Param("AVOID_MARGIN", _REAL, lambda a: a.ap_avoid.margin_m, _set_avoid_margin),
    Param("AVOID_BEHAVE", _INT8, lambda a: 0.0 if a.ap_avoid.slide else 1.0,
          lambda a, v: setattr(a, "ap_avoid", replace(a.ap_avoid, slide=v < 0.5))),
    Param("AVOID_BACKUP_SPD", _REAL, *_ap_avoid("backup_speed_m_s", lambda v: max(0.0, v))),
    Param("PRX1_TYPE", _INT8, lambda a: 2.0 if a.cp_dist_m > 0 else 0.0,
          lambda a, v: a._set_cp_dist(a.ap_avoid.margin_m if v >= 0.5 else 0.0)),
    Param("WPNAV_SPEED", _REAL, lambda a: a.cruise_speed_m_s * 100.0, lambda a, v: a._set_cruise(v / 100.0)),
    Param("WPNAV_RADIUS", _REAL, *_attr("accept_radius_m", 0.05, 100.0)),
    Param("RTL_ALT", _INT32, *_attr("rtl_alt_m", 0.0, 100.0)),
    Param("MAV_GCS_SYSID", _INT32, lambda a: float(a.gcs_sysid),
          lambda a, v: setattr(a, "gcs_sysid", int(v) & 0xFF)),
    Param("SYSID_THISMAV", _INT32, lambda a: float(a.sysid)),
]
