"""Obstacle maps for the autopilot: 72-sector OBSTACLE_DISTANCE (330) and OBSTACLE_DISTANCE_3D points.

Angle convention (MAVLink OBSTACLE_DISTANCE, MAV_FRAME_BODY_FRD): sector i points at body yaw
angle `angle_offset_deg + i * increment_deg`, 0 = the nose, clockwise (toward the right wing) is
positive, seen from above. Sector i covers [angle_i - increment/2, angle_i + increment/2).
Distances are uint16 centimetres: `max_distance_cm + 1` = looked and saw nothing there,
65535 (UINT16_MAX) = unknown / not seen (outside the camera's field of view).

Both autopilots ignore `time_usec` and stamp the message on receipt, so moving tracks (and the
host) are predicted to the send time here. Bearings use the CURRENT heading only (yaw, not roll or
pitch): the map is horizontal, and ArduPilot turns its nose toward the direction of travel during
a manoeuvre, so a bearing taken with an older heading would point the wrong way.

ArduPilot discards 0 and values below `min_distance_cm` (AUTOPILOTS.md), so by default a
track touching or inside its object radius is reported as `min_distance_cm`, the nearest value
that is still acted on; `zero_when_touching=True` reports MAVLink's 0 = touching instead.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from avoidance.prediction import predict_tracks
from companion.types import Track, VehicleState

log = logging.getLogger(__name__)

UINT16_MAX = 65535
N_SECTORS = 72


@dataclass(frozen=True)
class SectorMap:
    """One OBSTACLE_DISTANCE payload: 72 uint16 distances (cm) and the fields that explain them."""

    distances_cm: np.ndarray
    increment_deg: float
    angle_offset_deg: float
    min_distance_cm: int
    max_distance_cm: int

    def sector_angles_deg(self) -> np.ndarray:
        """Body yaw angle (deg, clockwise from the nose) each of the 72 entries points at."""
        return self.angle_offset_deg + self.increment_deg * np.arange(N_SECTORS)


def _vehicle_ok(vehicle: VehicleState) -> bool:
    arrays = (vehicle.p_ned_m, vehicle.v_ned_m_s, vehicle.R_ned_body)
    shapes = ((3,), (3,), (3, 3))
    ok = all(np.shape(a) == s and np.all(np.isfinite(a)) for a, s in zip(arrays, shapes, strict=True))
    if not ok:
        log.warning("vehicle state is not finite; obstacle map reports everything unknown")
    return ok


def _yaw_rotation_body_ned(vehicle: VehicleState) -> np.ndarray:
    """2x2 rotation taking horizontal NED (N, E) into the heading frame (forward, right)."""
    c, s = np.cos(vehicle.yaw_rad), np.sin(vehicle.yaw_rad)
    return np.array([[c, s], [-s, c]])


def _host_at(vehicle: VehicleState, t_ns: int) -> np.ndarray:
    p = np.asarray(vehicle.p_ned_m, dtype=np.float64)
    v = np.asarray(vehicle.v_ned_m_s, dtype=np.float64)
    return p + v * (t_ns - vehicle.t_ns) * 1e-9


def _wrap_deg(a: np.ndarray | float) -> np.ndarray:
    """Angle(s) into [-180, 180)."""
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


def obstacle_sectors(tracks: Iterable[Track], vehicle: VehicleState, t_send_ns: int, *,
                     fov_deg_body: tuple[float, float], min_distance_cm: int, max_distance_cm: int,
                     increment_deg: float = 5.0, angle_offset_deg: float = 0.0, object_radius_m: float = 0.5,
                     confirmed_only: bool = True, vertical_band_m: float | None = None,
                     zero_when_touching: bool = False) -> SectorMap:
    """Sector map of the tracks predicted to `t_send_ns`, as the host's current heading sees them.

    `fov_deg_body` = (left, right) edges of the camera's horizontal field of view as body yaw
    angles (deg, clockwise positive), e.g. (-43.6, 43.6) for a forward ZED at VGA (fx 350, 672 px:
    atan(336 / 350.4)). Each track fills every sector its angular extent asin(r / range) (r =
    `object_radius_m`, range horizontal) overlaps, with range - r in cm, clipped to [min, max]
    distance (see the module note on 0); the nearest track wins a shared sector. A track also
    fills sectors outside the field of view: the tracker still knows it is there. Empty sectors
    read max_distance_cm + 1 inside the field of view and 65535 outside it; with an increment
    above 5 deg the entries past 360 deg are 65535 too. Tracks more than `vertical_band_m` above or
    below the host are left out of this horizontal map when a band is given.
    """
    _check_map_args(min_distance_cm, max_distance_cm, increment_deg, object_radius_m, fov_deg_body)
    angles = angle_offset_deg + increment_deg * np.arange(N_SECTORS)
    used = np.arange(N_SECTORS) * increment_deg < 360.0 - 1e-9
    in_fov = used & _in_fov(angles, fov_deg_body)
    out = np.where(in_fov, max_distance_cm + 1, UINT16_MAX).astype(np.int64)
    if not _vehicle_ok(vehicle):
        out[:] = UINT16_MAX
        return SectorMap(out.astype(np.uint16), float(increment_deg), float(angle_offset_deg),
                         int(min_distance_cm), int(max_distance_cm))
    pred = predict_tracks(tracks, t_send_ns, confirmed_only=confirmed_only)
    if len(pred):
        rel = pred.p_ned_m - _host_at(vehicle, t_send_ns)
        keep = np.ones(len(pred), bool) if vertical_band_m is None else np.abs(rel[:, 2]) <= vertical_band_m
        xy = rel[keep, :2] @ _yaw_rotation_body_ned(vehicle).T
        rng = np.hypot(xy[:, 0], xy[:, 1])
        bearing = np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))
        with np.errstate(divide="ignore", invalid="ignore"):
            half = np.degrees(np.arcsin(np.clip(object_radius_m / rng, 0.0, 1.0)))
        half = np.where(rng > object_radius_m, half, 180.0)  # inside the sphere: all around
        dist_cm = np.round((rng - object_radius_m) * 100.0)
        low = 0 if zero_when_touching else min_distance_cm
        dist_cm = np.where(dist_cm <= 0, low, np.clip(dist_cm, min_distance_cm, max_distance_cm))
        # A sector is hit when its span overlaps the track's span: centre gap <= half + increment / 2.
        gap = np.abs(_wrap_deg(angles[None, :] - bearing[:, None]))
        hit = used[None, :] & (gap <= half[:, None] + increment_deg / 2.0)
        near = np.where(hit, dist_cm[:, None], np.inf).min(axis=0) if len(rng) else np.full(N_SECTORS, np.inf)
        out = np.where(np.isfinite(near), near, out).astype(np.int64)
    return SectorMap(out.astype(np.uint16), float(increment_deg), float(angle_offset_deg),
                     int(min_distance_cm), int(max_distance_cm))


def _in_fov(angles_deg: np.ndarray, fov_deg_body: tuple[float, float]) -> np.ndarray:
    lo, hi = fov_deg_body
    width = hi - lo
    if width >= 360.0:
        return np.ones(angles_deg.shape, bool)
    return _wrap_deg(angles_deg - lo) % 360.0 <= width


def _check_map_args(min_cm: int, max_cm: int, increment_deg: float, radius_m: float,
                    fov: tuple[float, float]) -> None:
    if not (0 <= min_cm < max_cm < UINT16_MAX - 1):
        raise ValueError(f"need 0 <= min_distance_cm < max_distance_cm < 65534, got {min_cm}, {max_cm}")
    if not (0.0 < increment_deg <= 360.0):
        raise ValueError(f"increment_deg must be in (0, 360], got {increment_deg}")
    if not radius_m >= 0.0:
        raise ValueError(f"object_radius_m must be >= 0, got {radius_m}")
    if len(fov) != 2 or not fov[1] > fov[0]:
        raise ValueError(f"fov_deg_body must be (left, right) with left < right, got {fov}")


def obstacle_points_3d(tracks: Iterable[Track], vehicle: VehicleState, t_send_ns: int, *,
                       confirmed_only: bool = True, object_radius_m: float = 0.0,
                       max_distance_m: float | None = None) -> list[np.ndarray]:
    """Track positions predicted to `t_send_ns`, relative to the host, in body FRD metres (x forward,
    y right, z down) with the full current attitude, for OBSTACLE_DISTANCE_3D (BODY_FRD only).

    With `object_radius_m` > 0 each point moves that far toward the host (the nearest surface of a
    sphere), never past it. Points beyond `max_distance_m` are left out when it is given.
    """
    if not _vehicle_ok(vehicle):
        return []
    pred = predict_tracks(tracks, t_send_ns, confirmed_only=confirmed_only)
    if len(pred) == 0:
        return []
    rel = pred.p_ned_m - _host_at(vehicle, t_send_ns)
    body = rel @ np.asarray(vehicle.R_ned_body, dtype=np.float64)  # row-vector form of R^T rel
    rng = np.linalg.norm(body, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.where(rng > 0, np.maximum(rng - object_radius_m, 0.0) / rng, 0.0)
    body = body * shrink[:, None]
    keep = np.ones(len(body), bool) if max_distance_m is None else rng <= max_distance_m
    return [b for b, k in zip(body, keep, strict=True) if k]
