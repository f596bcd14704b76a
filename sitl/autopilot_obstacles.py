"""Obstacle maps and velocity limiters of the simulated autopilot's collision prevention.

Two flavours, each copying what its real autopilot does with OBSTACLE_DISTANCE (see
/work/shared/AUTOPILOTS.md):
- `Px4ObstacleMap`: PX4's CollisionPrevention. A fused 72-bin (5 deg) map fixed to local
  NED headings; each incoming message is rotated by the vehicle heading at receipt and
  written into the bins it covers; a bin goes stale 0.5 s after it was written. The speed
  along the setpoint direction is capped so that the vehicle can still stop CP_DIST short
  of every obstacle in front of it (P law with MPC_XY_P and a jerk-limited braking law,
  plus CP_DELAY of reaction), and it will not move into a bin without data unless
  CP_GO_NO_DATA; first the setpoint direction may turn by up to CP_GUIDE_ANG towards more
  room (PX4's velocity-constraint algorithm with _adaptSetpointDirection).
- `ArduProximity`: ArduPilot's AP_Proximity + AC_Avoid. Eight 45 deg sectors in the body
  frame keep the nearest valid value (0, 65535 and out-of-range values are skipped, the
  `frame` field is ignored); OBSTACLE_DISTANCE_3D points (body FRD metres) are grouped by
  time_boot_ms. The velocity component towards each sector is limited so the vehicle stops
  AVOID_MARGIN short (AVOID_BEHAVE slide), and inside the margin it backs away at up to
  AVOID_BACKUP_SPD.

Both ignore time_usec and stamp data on receipt, as the real ones do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UINT16_MAX = 65535
STALE_NS = 500_000_000
N_BINS = 72
BIN_DEG = 5.0
_NEVER = -(1 << 62)
_BIN_DEG_ARRAY = np.arange(N_BINS) * BIN_DEG
_BIN_ANGLES_RAD = np.radians(_BIN_DEG_ARRAY)


def message_increment_deg(msg) -> float:
    """OBSTACLE_DISTANCE bin width: increment_f when set, else the integer increment."""
    inc_f = float(getattr(msg, "increment_f", 0.0) or 0.0)
    inc = inc_f if inc_f > 0.0 else float(msg.increment)
    if not inc > 0.0 or not math.isfinite(inc):
        raise ValueError("OBSTACLE_DISTANCE has neither increment_f nor increment")
    return inc


def max_speed_from_distance(jerk_m_s3: float, accel_m_s2: float, dist_m):
    """PX4 math::trajectory::computeMaxSpeedFromDistance with final speed 0 (numpy-aware)."""
    b = 4.0 * accel_m_s2 * accel_m_s2 / jerk_m_s3
    c = -2.0 * accel_m_s2 * np.maximum(dist_m, 0.0)
    return 0.5 * (-b + np.sqrt(b * b - 4.0 * c))


@dataclass(frozen=True)
class Px4CpParams:
    """PX4 parameters that shape collision prevention (defaults as in PX4 main)."""

    cp_dist_m: float
    cp_delay_s: float = 0.4
    go_no_data: bool = False
    xy_p: float = 0.95
    jerk_m_s3: float = 8.0
    accel_m_s2: float = 3.0
    guide_ang_deg: float = 30.0  # CP_GUIDE_ANG


class Px4ObstacleMap:
    """PX4's fused obstacle map: bin j covers NED heading j*5 deg +- 2.5 deg."""

    def __init__(self) -> None:
        self.dist_m = np.full(N_BINS, np.nan)  # nan = unknown, inf = seen free
        self.t_ns = np.full(N_BINS, _NEVER, dtype=np.int64)
        self.max_range_m = 0.0
        self.min_range_m = 0.0
        self.messages = 0

    def add_obstacle_distance(self, msg, yaw_rad: float, t_ns: int) -> None:
        """Write one OBSTACLE_DISTANCE (body-relative angles) into the NED-fixed map."""
        inc = message_increment_deg(msg)
        dists = list(msg.distances)
        min_cm, max_cm = int(msg.min_distance), int(msg.max_distance)
        if max_cm <= 0:
            raise ValueError("OBSTACLE_DISTANCE max_distance must be > 0")
        self.max_range_m = max_cm / 100.0
        self.min_range_m = min_cm / 100.0
        body_deg = (_BIN_DEG_ARRAY - math.degrees(yaw_rad) - float(msg.angle_offset) + inc / 2.0) % 360.0
        idx = (body_deg // inc).astype(np.int64)
        raw = np.asarray(dists, dtype=np.int64)
        ok = (idx < len(raw)) & (idx * inc < 360.0)
        j = np.flatnonzero(ok)
        vals = raw[idx[ok]]
        seen = vals != UINT16_MAX
        j, vals = j[seen], vals[seen]
        self.dist_m[j] = np.where(vals > max_cm, np.inf, vals / 100.0)
        self.t_ns[j] = t_ns
        self.messages += 1

    def current(self, t_ns: int) -> np.ndarray:
        """Distances now: nan where unknown or stale."""
        d = self.dist_m.copy()
        d[(t_ns - self.t_ns) > STALE_NS] = np.nan
        return d

    def has_data(self, t_ns: int) -> bool:
        return bool(np.any(~np.isnan(self.current(t_ns))))

    def limit_velocity(self, v_sp_ned: np.ndarray, v_now_ned: np.ndarray, t_ns: int,
                       params: Px4CpParams) -> np.ndarray:
        """Cap the horizontal setpoint speed (keeping its direction) as PX4 does."""
        v = np.array(v_sp_ned, dtype=np.float64)
        speed = float(np.hypot(v[0], v[1]))
        if speed < 1e-6:
            return v
        d = self.current(t_ns)
        direction = self._adapt_direction(v[:2] / speed, d, params)
        vel_max = speed
        known = np.isfinite(d)
        if np.any(known):
            ang = _BIN_ANGLES_RAD[known]
            u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
            proj = u @ direction
            ahead = proj > 0.01
            if np.any(ahead):
                u, proj, dist = u[ahead], proj[ahead], d[known][ahead]
                v_par = np.maximum(0.0, u @ np.asarray(v_now_ned[:2], dtype=np.float64))
                stop = np.maximum(0.0, dist - params.cp_dist_m - v_par * params.cp_delay_s)
                v_smooth = max_speed_from_distance(params.jerk_m_s3, params.accel_m_s2, stop)
                v_bin = np.minimum(params.xy_p * stop, v_smooth) / proj
                vel_max = min(vel_max, float(np.min(v_bin)))
        sp_bin = int(round(math.degrees(math.atan2(direction[1], direction[0])) / BIN_DEG)) % N_BINS
        if np.isnan(d[sp_bin]) and not params.go_no_data:
            vel_max = 0.0
        v[:2] = direction * max(vel_max, 0.0)
        return v

    def _adapt_direction(self, direction: np.ndarray, d: np.ndarray, params: Px4CpParams) -> np.ndarray:
        """PX4's _adaptSetpointDirection: turn the setpoint by up to CP_GUIDE_ANG towards the
        bin with the most room (3-bin moving average, unknown counted as CP_DIST, each bin of
        deviation costing CP_DIST * 50 cm), which lets it slide past narrow obstacles."""
        n_guide = int(params.guide_ang_deg // BIN_DEG)
        if n_guide <= 0:
            return direction
        sp_bin = int(round(math.degrees(math.atan2(direction[1], direction[0])) / BIN_DEG)) % N_BINS
        if np.isinf(d[sp_bin]) and np.isinf(d[sp_bin - 1]) and np.isinf(d[(sp_bin + 1) % N_BINS]):
            return direction  # free ahead: no bin can cost less than the setpoint's own
        free_cm = self.max_range_m * 100.0 + 1.0
        cm = np.where(np.isnan(d), np.nan, np.where(np.isinf(d), free_cm, d * 100.0))
        filled = np.where(np.isnan(cm), params.cp_dist_m * 100.0, cm)
        offs = np.arange(-n_guide, n_guide + 1)
        bins = (sp_bin + offs) % N_BINS
        mean = (filled[(bins - 1) % N_BINS] + filled[bins] + filled[(bins + 1) % N_BINS]) / 3.0
        cost = params.cp_dist_m * 50.0 * np.abs(offs) - mean - cm[bins]
        cost[np.isnan(cm[bins])] = np.inf  # never steer into a bin without data
        k = int(np.argmin(cost))  # first minimum: ties go to the most negative offset, as PX4's loop
        best = int(bins[k]) if np.isfinite(cost[k]) else sp_bin
        if best == sp_bin:
            return direction
        ang = _BIN_ANGLES_RAD[best]
        return np.array([math.cos(ang), math.sin(ang)])

    def fused_fields(self, t_ns: int) -> dict:
        """Fields of the OBSTACLE_DISTANCE echo: NED-fixed bins (frame MAV_FRAME_LOCAL_NED,
        angle 0 = north), unknown as UINT16_MAX, free as max_distance + 1."""
        d = self.current(t_ns)
        max_cm = max(int(round(self.max_range_m * 100)), 1)
        cm = np.minimum(np.round(np.nan_to_num(d, nan=0.0, posinf=0.0) * 100), max_cm)
        cm = np.where(np.isinf(d), min(max_cm + 1, UINT16_MAX - 1), cm)
        out = [int(x) for x in np.where(np.isnan(d), UINT16_MAX, cm)]
        return {"distances": out, "increment": int(BIN_DEG), "increment_f": BIN_DEG,
                "angle_offset": 0.0, "min_distance": int(round(self.min_range_m * 100)),
                "max_distance": max_cm, "frame": 1}


@dataclass(frozen=True)
class ArduAvoidParams:
    """ArduCopter AVOID_* / PSC parameters (defaults as in ArduCopter 4.x)."""

    margin_m: float = 2.0
    accel_m_s2: float = 3.0
    kp: float = 1.0
    backup_speed_m_s: float = 0.75
    slide: bool = True


N_SECTORS = 8
SECTOR_DEG = 45.0


def sector_of(body_deg: float) -> int:
    """Sector 0 is centred on the nose, clockwise."""
    return int(((body_deg + SECTOR_DEG / 2.0) % 360.0) // SECTOR_DEG)


class ArduProximity:
    """AP_Proximity-like store of the nearest obstacle per 45 deg body sector, kept with the
    body angle it was seen at (AC_Avoid pushes back along that angle, not the sector's)."""

    def __init__(self) -> None:
        self.d2_m = np.full(N_SECTORS, np.inf)
        self.a2_deg = np.arange(N_SECTORS) * SECTOR_DEG
        self.t2_ns = np.full(N_SECTORS, _NEVER, dtype=np.int64)
        self.d3_m = np.full(N_SECTORS, np.inf)
        self.a3_deg = np.arange(N_SECTORS) * SECTOR_DEG
        self.t3_ns = np.full(N_SECTORS, _NEVER, dtype=np.int64)
        self._group_boot_ms: int | None = None
        self.last_data_ns: int = _NEVER
        self.messages = 0

    def add_obstacle_distance(self, msg, t_ns: int) -> None:
        inc = message_increment_deg(msg)
        min_cm, max_cm = int(msg.min_distance), int(msg.max_distance)
        covered: set[int] = set()
        nearest = np.full(N_SECTORS, np.inf)
        angle = self.a2_deg.copy()
        for i, raw in enumerate(msg.distances):
            if i * inc >= 360.0:
                break
            body_deg = float(msg.angle_offset) + i * inc
            s = sector_of(body_deg)
            covered.add(s)
            raw = int(raw)
            if raw in (0, UINT16_MAX) or raw < min_cm or raw > max_cm:
                continue
            if raw / 100.0 < nearest[s]:
                nearest[s], angle[s] = raw / 100.0, body_deg
        for s in covered:
            # a new reading of a sector replaces the old one, obstacle or not
            self.d2_m[s], self.a2_deg[s], self.t2_ns[s] = nearest[s], angle[s], t_ns
        self.last_data_ns = t_ns
        self.messages += 1

    def add_obstacle_distance_3d(self, msg, t_ns: int) -> None:
        """One point (body FRD metres); points sharing time_boot_ms form one scan."""
        if int(msg.frame) != 12:
            return  # ArduPilot accepts BODY_FRD only for this message
        x, y, z = float(msg.x), float(msg.y), float(msg.z)
        if not all(math.isfinite(c) for c in (x, y, z)):
            return
        if self._group_boot_ms != int(msg.time_boot_ms):
            self._group_boot_ms = int(msg.time_boot_ms)
            self.d3_m[:] = np.inf
        self.t3_ns[:] = t_ns
        self.last_data_ns = t_ns
        self.messages += 1
        rng = math.sqrt(x * x + y * y + z * z)
        if rng < float(msg.min_distance) or rng > float(msg.max_distance):
            return
        horiz = math.hypot(x, y)
        if horiz < 1e-6 or abs(z) > horiz:
            return  # more than 45 deg above or below: not in the horizontal boundary
        body_deg = math.degrees(math.atan2(y, x))
        s = sector_of(body_deg)
        if horiz < self.d3_m[s]:
            self.d3_m[s], self.a3_deg[s] = horiz, body_deg

    def has_data(self) -> bool:
        return self.messages > 0

    def current(self, t_ns: int) -> np.ndarray:
        """Nearest distance per body sector now (inf = nothing known)."""
        return self.current_with_angles(t_ns)[0]

    def current_with_angles(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(nearest distance, its body angle in degrees) per sector now."""
        d2 = np.where((t_ns - self.t2_ns) <= STALE_NS, self.d2_m, np.inf)
        d3 = np.where((t_ns - self.t3_ns) <= STALE_NS, self.d3_m, np.inf)
        use3 = d3 < d2
        return np.where(use3, d3, d2), np.where(use3, self.a3_deg, self.a2_deg)

    def limit_velocity(self, v_sp_ned: np.ndarray, yaw_rad: float, t_ns: int,
                       params: ArduAvoidParams) -> np.ndarray:
        v = np.array(v_sp_ned, dtype=np.float64)
        d, ang_deg = self.current_with_angles(t_ns)
        v_xy = v[:2].copy()
        backup = np.zeros(2)
        for s in np.flatnonzero(np.isfinite(d)):
            ang = yaw_rad + math.radians(float(ang_deg[s]))
            u = np.array([math.cos(ang), math.sin(ang)])
            room = float(d[s]) - params.margin_m
            toward = float(v_xy @ u)
            allowed = 0.0
            if room > 0:
                allowed = min(params.kp * room, math.sqrt(2.0 * params.accel_m_s2 * room))
            if toward > allowed:
                if params.slide:
                    v_xy -= (toward - allowed) * u
                else:
                    v_xy *= allowed / toward
            if room < 0:
                backup -= u * min(params.backup_speed_m_s, params.kp * -room)
        v[:2] = v_xy + backup
        return v
