"""Missions of the simulated autopilot: geodesy around home, item decoding and validation,
and an executor that flies the items on a `Vehicle`.

Assumptions:
- a flat-earth (equirectangular) projection around home, exact enough within a few km;
- items are NAV_WAYPOINT, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH and
  DO_CHANGE_SPEED, in frames GLOBAL(_INT) (altitude AMSL) or GLOBAL_RELATIVE_ALT(_INT)
  (altitude above home); DO_ items may use MAV_FRAME_MISSION; anything else is refused
  at upload with the MAV_MISSION_RESULT the real autopilots use;
- takeoff and land items with lat = lon = 0 mean "here";
- ArduPilot treats item 0 as home and never flies it (the real one overwrites it);
- a waypoint counts as reached within its acceptance radius (param2, else the default:
  PX4 NAV_ACC_RAD / ArduPilot WPNAV_RADIUS = 2 m), then param1 seconds of hold follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.vehicle import Vehicle

EARTH_RADIUS_M = 6378137.0

CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_CHANGE_SPEED = 178
NAV_COMMANDS = {CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LAND,
                CMD_NAV_TAKEOFF}
SUPPORTED_COMMANDS = NAV_COMMANDS | {CMD_DO_CHANGE_SPEED}

FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
_AMSL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_INT}
_RELATIVE_FRAMES = {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT}

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_INVALID = 5
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_OPERATION_CANCELLED = 15


@dataclass(frozen=True)
class GeoOrigin:
    """Home: the local NED origin (PX4 SITL's default Zurich home and ground altitude)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def ned_from_global(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        n = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return np.array([n, e, -(alt_amsl_m - self.alt_amsl_m)])

    def global_from_ned(self, p_ned_m: np.ndarray) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a local NED point."""
        lat = self.lat_deg + math.degrees(float(p_ned_m[0]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            float(p_ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m - float(p_ned_m[2])


@dataclass(frozen=True)
class MissionItem:
    """One decoded mission item. `p_ned_m` is None where the item has no position; a
    takeoff/land item "here" has `here=True` and only its down coordinate is meaningful."""

    seq: int
    command: int
    frame: int
    params: tuple[float, float, float, float]
    p_ned_m: tuple[float, float, float] | None
    here: bool = False
    raw: tuple[float, float, float] = (0.0, 0.0, 0.0)


def decode_item(msg, origin: GeoOrigin) -> tuple[MissionItem | None, int]:
    """MISSION_ITEM_INT (or legacy MISSION_ITEM) -> (item, MAV_MISSION_RESULT)."""
    cmd, frame = int(msg.command), int(msg.frame)
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if msg.get_type() == "MISSION_ITEM_INT":
        lat, lon = int(msg.x) / 1e7, int(msg.y) / 1e7
    else:
        lat, lon = float(msg.x), float(msg.y)
    alt = float(msg.z)
    raw = (lat, lon, alt)
    if cmd not in SUPPORTED_COMMANDS:
        return None, MAV_MISSION_UNSUPPORTED
    if cmd not in NAV_COMMANDS or cmd == CMD_NAV_RETURN_TO_LAUNCH:
        if frame not in _AMSL_FRAMES | _RELATIVE_FRAMES | {FRAME_MISSION}:
            return None, MAV_MISSION_UNSUPPORTED_FRAME
        return MissionItem(int(msg.seq), cmd, frame, params, None, raw=raw), MAV_MISSION_ACCEPTED
    if frame not in _AMSL_FRAMES | _RELATIVE_FRAMES:
        return None, MAV_MISSION_UNSUPPORTED_FRAME
    if not all(math.isfinite(v) for v in raw) or abs(lat) > 90 or abs(lon) > 180:
        return None, MAV_MISSION_INVALID
    alt_amsl = alt if frame in _AMSL_FRAMES else alt + origin.alt_amsl_m
    here = cmd in (CMD_NAV_TAKEOFF, CMD_NAV_LAND) and lat == 0.0 and lon == 0.0
    if here:
        p = (0.0, 0.0, -(alt_amsl - origin.alt_amsl_m))
    else:
        p = tuple(float(x) for x in origin.ned_from_global(lat, lon, alt_amsl))
    return MissionItem(int(msg.seq), cmd, frame, params, p, here=here, raw=raw), MAV_MISSION_ACCEPTED


def _finite_or(x: float, default: float) -> float:
    return x if math.isfinite(x) else default


class ReturnToLaunch:
    """Climb to at least `rtl_alt_m`, fly home at `speed_m_s`, land."""

    def __init__(self, vehicle: Vehicle, *, rtl_alt_m: float, speed_m_s: float) -> None:
        self.speed_m_s = speed_m_s
        self.alt_d_m = min(float(vehicle.p_ned_m[2]), -rtl_alt_m)
        self.phase = "climb"
        p = vehicle.p_ned_m.copy()
        p[2] = self.alt_d_m
        vehicle.goto(p, vehicle.limits.max_climb_m_s, yaw_to_travel=False)

    def update(self, vehicle: Vehicle) -> bool:
        """Advance the phases; True once landed."""
        if self.phase == "climb" and vehicle.p_ned_m[2] <= self.alt_d_m + 0.5:
            self.phase = "return"
            vehicle.goto(np.array([0.0, 0.0, self.alt_d_m]), self.speed_m_s)
        elif self.phase == "return" and float(np.hypot(*vehicle.p_ned_m[:2])) < 1.0:
            self.phase = "land"
            vehicle.land()
        elif self.phase == "land" and vehicle.landed:
            self.phase = "done"
        return self.phase == "done"


class MissionExecutor:
    """Flies `items` one after another on the vehicle; `update` returns events:
    ("current", seq), ("reached", seq), ("landed", seq), ("finished", seq)."""

    def __init__(self, items: list[MissionItem], *, first_seq: int, cruise_speed_m_s: float,
                 accept_radius_m: float, takeoff_alt_m: float, implicit_takeoff: bool,
                 rtl_alt_m: float) -> None:
        self.items = items
        self.seq = first_seq
        self.cruise_speed_m_s = cruise_speed_m_s
        self.accept_radius_m = accept_radius_m
        self.takeoff_alt_m = takeoff_alt_m
        self.implicit_takeoff = implicit_takeoff
        self.rtl_alt_m = rtl_alt_m
        self.finished = first_seq >= len(items)
        self._phase = ""
        self._hold_until_ns = 0
        self._rtl: ReturnToLaunch | None = None
        self._target: np.ndarray | None = None

    @property
    def target_ned_m(self) -> np.ndarray | None:
        """The point the current (or, when finished, the last) position item flies to."""
        return None if self._target is None else self._target.copy()

    @property
    def current_item(self) -> MissionItem | None:
        return self.items[self.seq] if 0 <= self.seq < len(self.items) else None

    def activate(self, vehicle: Vehicle, t_ns: int) -> list[tuple[str, int]]:
        """(Re)start the current item from wherever the vehicle is."""
        if self.finished:
            vehicle.hold()
            return []
        return self._start_item(vehicle, t_ns)

    def _start_item(self, vehicle: Vehicle, t_ns: int) -> list[tuple[str, int]]:
        events: list[tuple[str, int]] = []
        while not self.finished:
            item = self.items[self.seq]
            if item.command == CMD_DO_CHANGE_SPEED:
                if item.params[1] > 0:
                    self.cruise_speed_m_s = item.params[1]
                events += self._advance(vehicle, t_ns)
                continue
            self._command(item, vehicle, t_ns)
            break
        return events

    def _command(self, item: MissionItem, vehicle: Vehicle, t_ns: int) -> None:
        p = vehicle.p_ned_m.copy()
        self._rtl = None
        if vehicle.on_ground and item.command not in (CMD_NAV_TAKEOFF, CMD_NAV_LAND):
            if not self.implicit_takeoff:
                self._phase = "ground"
                vehicle.idle()
                return
            alt_d = -self.takeoff_alt_m
            if item.p_ned_m is not None:
                alt_d = min(alt_d, item.p_ned_m[2])
            self._phase = "implicit_takeoff"
            self._target = np.array([p[0], p[1], alt_d])
            vehicle.goto(self._target, vehicle.limits.takeoff_speed_m_s, yaw_to_travel=False)
            return
        if item.command == CMD_NAV_TAKEOFF:
            self._phase = "takeoff"
            self._target = np.array([p[0], p[1], item.p_ned_m[2]])
            vehicle.goto(self._target, vehicle.limits.takeoff_speed_m_s, yaw_to_travel=False)
        elif item.command in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME):
            self._phase = "goto"
            self._target = np.array(item.p_ned_m)
            vehicle.goto(self._target, self.cruise_speed_m_s, yaw_to_travel=True)
        elif item.command == CMD_NAV_LAND:
            if item.here:
                self._phase = "land"
                vehicle.land()
            else:
                self._phase = "land_approach"
                self._target = np.array([item.p_ned_m[0], item.p_ned_m[1], p[2]])
                vehicle.goto(self._target, self.cruise_speed_m_s, yaw_to_travel=True)
        elif item.command == CMD_NAV_RETURN_TO_LAUNCH:
            self._phase = "rtl"
            self._rtl = ReturnToLaunch(vehicle, rtl_alt_m=self.rtl_alt_m, speed_m_s=self.cruise_speed_m_s)

    def _advance(self, vehicle: Vehicle, t_ns: int) -> list[tuple[str, int]]:
        if self.seq + 1 >= len(self.items):
            self.finished = True
            self._phase = "done"
            if not vehicle.landed and self._target is None:
                vehicle.hold()
            elif not vehicle.landed:
                # stay on the last waypoint (ArduPilot holds there in AUTO)
                vehicle.goto(self._target, self.cruise_speed_m_s, yaw_to_travel=False)
            return [("finished", self.seq)]
        self.seq += 1
        return [("current", self.seq)]

    def update(self, vehicle: Vehicle, t_ns: int) -> list[tuple[str, int]]:
        if self.finished:
            return []
        item = self.items[self.seq]
        ph = self._phase
        if ph == "implicit_takeoff" and vehicle.p_ned_m[2] <= self._target[2] + 0.5:
            self._command(item, vehicle, t_ns)
        elif ph == "takeoff" and vehicle.p_ned_m[2] <= self._target[2] + 0.5:
            return self._reached(vehicle, t_ns)
        elif ph == "goto":
            radius = item.params[1] if item.command == CMD_NAV_WAYPOINT and item.params[1] > 0 else \
                self.accept_radius_m
            if vehicle.distance_to(self._target) <= radius:
                hold_s = max(_finite_or(item.params[0], 0.0), 0.0)
                self._phase = "hold"
                self._hold_until_ns = t_ns + int(hold_s * 1e9)
        elif ph == "hold" and t_ns >= self._hold_until_ns:
            return self._reached(vehicle, t_ns)
        elif ph == "land_approach" and float(np.hypot(*(vehicle.p_ned_m[:2] - self._target[:2]))) < 1.0:
            self._phase = "land"
            vehicle.land()
        elif ph == "land" and vehicle.landed:
            return self._reached(vehicle, t_ns, landed=True)
        elif ph == "rtl" and self._rtl is not None and self._rtl.update(vehicle):
            return self._reached(vehicle, t_ns, landed=True)
        return []

    def _reached(self, vehicle: Vehicle, t_ns: int, landed: bool = False) -> list[tuple[str, int]]:
        events = [("reached", self.seq)]
        if landed:
            events.append(("landed", self.seq))
        events += self._advance(vehicle, t_ns)
        if not self.finished and not landed:
            events += self._start_item(vehicle, t_ns)
        elif not self.finished and landed:
            # after a landing the rest of the mission is not flown (both autopilots stop there)
            self.finished = True
            events.append(("finished", self.seq))
        return events
