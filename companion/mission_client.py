"""What a ground station does before the companion has anything to avoid: upload a mission,
arm, take off and start the mission, over a `MavlinkLink`, on PX4 or ArduPilot.

Assumptions:
- Waypoints are local NED offsets in metres from home (D negative = up) and are converted to
  latitude/longitude with a flat-earth (equirectangular) model around home, good to
  centimetres within a few km; altitudes go out relative to home in
  MAV_FRAME_GLOBAL_RELATIVE_ALT_INT.
- Home comes from HOME_POSITION (requested when not yet seen), else GPS_GLOBAL_ORIGIN.
- ArduPilot reserves mission item 0 for home (it overwrites it), so a home item is sent
  first there; PX4 flies item 0.
- Every wait is on the link's injected clock and moves data by whatever drives the link
  (reader thread or lockstep pump), so the same calls work live and in lockstep tests.
- Failures raise `MissionError` saying which step failed and what the autopilot said last.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from companion.mavlink_link import CommandTimeout, GeoPoint, MavlinkLink, mavlink2

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, as PX4's and ArduPilot's flat-earth maps
MAV_MISSION_TYPE_MISSION = 0
_REPLY_TYPES = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")


class MissionError(RuntimeError):
    """A mission, arming, take-off or mode step failed; the message says which and why."""


# ---- geodesy ----------------------------------------------------------------------------
def global_from_ned(home: GeoPoint, p_ned_m: Sequence[float]) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_above_home_m) of a local NED offset from home (flat earth)."""
    n, e, d = (float(x) for x in p_ned_m)
    lat = home.lat_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return lat, lon, -d


def ned_from_global(home: GeoPoint, lat_deg: float, lon_deg: float, alt_above_home_m: float) -> np.ndarray:
    """Inverse of `global_from_ned`."""
    n = math.radians(lat_deg - home.lat_deg) * EARTH_RADIUS_M
    e = math.radians(lon_deg - home.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))
    return np.array([n, e, -alt_above_home_m])


# ---- home -------------------------------------------------------------------------------
def wait_home(link: MavlinkLink, timeout_s: float = 30.0, *, retry_s: float = 2.0) -> GeoPoint:
    """Home from HOME_POSITION, else (after `timeout_s`) the EKF origin.

    Both autopilots set home only once they have a position (GPS lock and EKF origin, tens of
    seconds after a SITL starts) and answer MAV_CMD_REQUEST_MESSAGE with nothing before
    that, so the request is repeated every `retry_s` until home arrives.
    """
    t_end = link.clock_ns() + int(timeout_s * 1e9)
    while link.home is None:
        remaining_s = (t_end - link.clock_ns()) * 1e-9
        if remaining_s <= 0:
            break
        for msg_id in (mavlink2.MAVLINK_MSG_ID_HOME_POSITION, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            link.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, (msg_id,), wait=False)
        link.wait_for(lambda: link.home is not None, min(retry_s, remaining_s))
    if link.home is not None:
        return link.home
    if link.gps_origin is not None:
        log.warning("no HOME_POSITION; using GPS_GLOBAL_ORIGIN as home")
        return link.gps_origin
    raise MissionError(f"no HOME_POSITION or GPS_GLOBAL_ORIGIN within {timeout_s} s{_last_text(link)}")


# ---- mission upload ---------------------------------------------------------------------
def mission_items(link: MavlinkLink, waypoints_ned_m: Sequence[Sequence[float]], home: GeoPoint,
                  speed_m_s: float | None = None, accept_radius_m: float = 0.0) -> list[Any]:
    """The MISSION_ITEM_INT messages (seq 0..n-1) for a list of NED waypoints."""
    ts, tc = _targets(link)
    mav = link.mav
    ardupilot = link.autopilot == "ardupilot"
    items: list[Any] = []

    def add(frame: int, command: int, params: tuple[float, float, float, float],
            lat: float = 0.0, lon: float = 0.0, z: float = 0.0) -> None:
        items.append(mav.mission_item_int_encode(
            ts, tc, len(items), frame, command, 0, 1, *params,
            int(round(lat * 1e7)), int(round(lon * 1e7)), float(z), MAV_MISSION_TYPE_MISSION))

    if ardupilot:  # item 0 is home on ArduPilot, never flown
        add(mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0),
            home.lat_deg, home.lon_deg, home.alt_m)
    if speed_m_s is not None:
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            raise ValueError(f"speed_m_s must be > 0, got {speed_m_s!r}")
        # param1 = 1: ground speed; param3 = -1: throttle unchanged
        add(mavlink2.MAV_FRAME_MISSION, mavlink2.MAV_CMD_DO_CHANGE_SPEED, (1.0, float(speed_m_s), -1.0, 0.0))
    yaw = 0.0 if ardupilot else float("nan")  # PX4: NaN keeps its yaw behaviour
    for wp in waypoints_ned_m:
        p = np.asarray(wp, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"waypoint must be 3 finite NED metres, got {wp!r}")
        lat, lon, alt = global_from_ned(home, p)
        add(mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink2.MAV_CMD_NAV_WAYPOINT,
            (0.0, float(accept_radius_m), 0.0, yaw), lat, lon, alt)
    return items


def upload_mission(link: MavlinkLink, waypoints_ned_m: Sequence[Sequence[float]],
                   home: GeoPoint | None = None, speed_m_s: float | None = None, *,
                   timeout_s: float = 1.5, retries: int = 5) -> int:
    """Upload waypoints with the MAVLink mission protocol; returns the number of items.

    MISSION_COUNT, then each MISSION_REQUEST_INT / MISSION_REQUEST is answered with its
    MISSION_ITEM_INT, until MISSION_ACK. Silence for `timeout_s` resends what was last
    sent, at most `retries` times.
    """
    if not waypoints_ned_m:
        raise ValueError("upload_mission needs at least one waypoint")
    _require_autopilot(link)
    home = home or wait_home(link)
    items = mission_items(link, waypoints_ned_m, home, speed_m_s)
    ts, tc = _targets(link)
    replies: deque[Any] = deque()

    def listen(msg: Any) -> None:
        if msg.get_type() in _REPLY_TYPES and _for_us(link, msg) \
                and int(getattr(msg, "mission_type", 0)) == MAV_MISSION_TYPE_MISSION:
            replies.append(msg)

    link.add_listener(listen)
    try:
        last = link.mav.mission_count_encode(ts, tc, len(items), MAV_MISSION_TYPE_MISSION)
        link.send_message(last)
        silent = 0
        while True:
            if not link.wait_for(lambda: bool(replies), timeout_s):
                silent += 1
                if silent > retries:
                    raise MissionError(f"mission upload timed out after {retries} resends{_last_text(link)}")
                link.send_message(last)
                continue
            silent = 0
            msg = replies.popleft()
            if msg.get_type() == "MISSION_ACK":
                if msg.type == mavlink2.MAV_MISSION_ACCEPTED:
                    log.info("mission of %d items accepted", len(items))
                    return len(items)
                raise MissionError(f"mission rejected: {_enum_name('MAV_MISSION_RESULT', msg.type)}"
                                   f"{_last_text(link)}")
            seq = int(msg.seq)
            if not 0 <= seq < len(items):
                raise MissionError(f"autopilot asked for item {seq} of {len(items)}")
            last = items[seq]
            link.send_message(last)
    finally:
        link.remove_listener(listen)


# ---- arming, take-off, mission start ----------------------------------------------------
def arm_and_takeoff(link: MavlinkLink, alt_m: float, *, arm_timeout_s: float = 60.0,
                    climb_timeout_s: float = 60.0, tolerance_m: float | None = None) -> None:
    """Arm and climb to `alt_m` above home.

    PX4: arm in AUTO.LOITER (Hold; asked for first when the vehicle sits in a manual mode,
    which needs RC to arm), then MAV_CMD_NAV_TAKEOFF, which switches it to AUTO.TAKEOFF.
    ArduPilot: GUIDED, arm, NAV_TAKEOFF. Arming is retried while pre-arm checks fail (a
    freshly started SITL needs tens of seconds for GPS lock and the EKF) for up to
    `arm_timeout_s`; the error then quotes the autopilot's last PreArm / Arm text. Both:
    wait until the altitude is within `tolerance_m` (default max(0.3 m, 5 %)) of the target.
    """
    if not (math.isfinite(alt_m) and alt_m > 0):
        raise ValueError(f"take-off altitude must be > 0 m, got {alt_m!r}")
    ap = _require_autopilot(link)
    if ap == "ardupilot":
        _mode_with_retries(link, "GUIDED", arm_timeout_s)  # refused until it has a position
    elif not link.mode.startswith("AUTO.") and not link.armed:
        try:
            set_mode_and_wait(link, "AUTO.LOITER")
        except MissionError as e:  # e.g. no position yet: arming below retries and says why
            log.warning("could not switch to AUTO.LOITER before arming: %s", e)
    _arm(link, arm_timeout_s)
    if ap == "px4":
        wait_home(link)  # NAV_TAKEOFF takes an AMSL altitude on PX4
    result = _command(link, "take-off", lambda: link.takeoff(alt_m))
    if result != mavlink2.MAV_RESULT_ACCEPTED:
        raise MissionError(f"take-off refused: {_enum_name('MAV_RESULT', result)}{_last_text(link)}")
    tol = max(0.3, 0.05 * alt_m) if tolerance_m is None else tolerance_m

    def high_enough() -> bool:
        v = link.vehicle
        return v is not None and -float(v.p_ned_m[2]) >= alt_m - tol

    if not link.wait_for(high_enough, climb_timeout_s):
        v = link.vehicle
        alt = -float(v.p_ned_m[2]) if v is not None else float("nan")
        raise MissionError(f"take-off: at {alt:.1f} m after {climb_timeout_s} s, wanted {alt_m} m"
                           f"{_last_text(link)}")


def start_mission(link: MavlinkLink, *, timeout_s: float = 5.0) -> None:
    """PX4: MAV_CMD_MISSION_START (else DO_SET_MODE AUTO.MISSION). ArduPilot: AUTO, where the
    mission starts at its first item after home."""
    ap = _require_autopilot(link)
    if ap == "px4":
        result = _command(link, "mission start",
                          lambda: link.command_long(mavlink2.MAV_CMD_MISSION_START, (0.0, 0.0)))
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            log.info("MISSION_START gave %s; setting AUTO.MISSION", _enum_name("MAV_RESULT", result))
            set_mode_and_wait(link, "AUTO.MISSION", timeout_s=timeout_s)
            return
        if not link.wait_for(lambda: link.mode == "AUTO.MISSION", timeout_s):
            raise MissionError(f"mission start accepted but mode is {link.mode}{_last_text(link)}")
        return
    set_mode_and_wait(link, "AUTO", timeout_s=timeout_s)


def set_mode_and_wait(link: MavlinkLink, name: str, *, timeout_s: float = 5.0) -> None:
    """DO_SET_MODE and wait until HEARTBEAT reports the mode."""
    if link.mode == name:
        return
    result = _command(link, f"mode {name}", lambda: link.set_mode(name))
    if result != mavlink2.MAV_RESULT_ACCEPTED:
        raise MissionError(f"mode {name} refused: {_enum_name('MAV_RESULT', result)}{_last_text(link)}")
    if not link.wait_for(lambda: link.mode == name, timeout_s):
        raise MissionError(f"mode {name} accepted but HEARTBEAT still says {link.mode}")


def _mode_with_retries(link: MavlinkLink, name: str, timeout_s: float) -> None:
    """`set_mode_and_wait`, retried once a second while refused (ArduCopter refuses GUIDED
    until its EKF has a position: "Flight mode change failed") for up to `timeout_s`."""
    t_end = link.clock_ns() + int(timeout_s * 1e9)
    while True:
        try:
            set_mode_and_wait(link, name)
            return
        except MissionError:
            if link.clock_ns() >= t_end:
                raise
        link.wait_for(lambda: False, 1.0)


_ARMING_TEXT = ("PreArm", "Arm", "Arming", "Preflight", "Disarm")


def _arm(link: MavlinkLink, timeout_s: float) -> None:
    """Arm, retrying once a second while the autopilot refuses (pre-arm checks may still be
    settling: ArduPilot answers MAV_RESULT_FAILED with a "PreArm: ..." text, PX4 DENIED
    with "Arming denied: ..." / "Preflight Fail: ...")."""
    t_start = link.clock_ns()
    t_end = t_start + int(timeout_s * 1e9)
    result = None
    while not link.armed:
        try:
            result = int(link.arm())
        except CommandTimeout:
            result = None  # busy or lossy link: keep trying until the deadline
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            if link.wait_for(lambda: link.armed, 2.0):
                return
        if link.clock_ns() >= t_end:
            got = "no COMMAND_ACK" if result is None else _enum_name("MAV_RESULT", result)
            raise MissionError(f"arming refused for {timeout_s} s: {got}"
                               f"{_last_text(link, since_ns=t_start, prefixes=_ARMING_TEXT)}")
        link.wait_for(lambda: False, 1.0)  # let the autopilot's checks move on


def _command(link: MavlinkLink, what: str, send) -> int:
    try:
        return int(send())
    except CommandTimeout as e:
        raise MissionError(f"{what}: {e}{_last_text(link)}") from e


# ---- helpers ----------------------------------------------------------------------------
def _require_autopilot(link: MavlinkLink, timeout_s: float = 10.0) -> str:
    if link.autopilot == "unknown" and not link.wait_heartbeat(timeout_s):
        raise MissionError(f"no autopilot HEARTBEAT within {timeout_s} s on {link.url or 'link'}")
    ap = link.autopilot
    if ap not in ("px4", "ardupilot"):
        raise MissionError(f"autopilot kind {ap!r} not supported (px4 | ardupilot)")
    return ap


def _targets(link: MavlinkLink) -> tuple[int, int]:
    return (link.target_system or 1, link.target_component or 1)


def _for_us(link: MavlinkLink, msg: Any) -> bool:
    ts = int(getattr(msg, "target_system", 0))
    tc = int(getattr(msg, "target_component", 0))
    return ts in (0, link.system_id) and tc in (0, link.component_id)


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink2.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else str(value)


def _last_text(link: MavlinkLink, *, since_ns: int | None = None,
               prefixes: tuple[str, ...] = ()) -> str:
    """The autopilot's last STATUSTEXT, preferring one that starts with one of `prefixes`
    (received after `since_ns`): a PreArm reason says more than a later unrelated text."""
    texts = list(link.statustexts)
    if prefixes:
        fresh = [x for x in texts if since_ns is None or x[0] >= since_ns]
        match = [x for x in fresh if x[2].lstrip().startswith(prefixes)]
        if match:
            return f" (autopilot said: {match[-1][2]!r})"
    return f" (autopilot said: {texts[-1][2]!r})" if texts else ""
