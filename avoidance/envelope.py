"""The physical envelope: which encounters a host can avoid at all, given how late it sees them.

Model (conservative, lateral escape only, intruder does not avoid):

- The intruder is detected at range R_det and closes at v_c (m/s). The host must be R_safe off
  the intruder's line of relative motion before the along-line distance drops to R_safe, and it
  can only start moving after the perception latency L (capture -> command acting). Time
  available:                          t = (R_det - R_safe) / v_c - L.
  For a general geometry this is the time until the unavoided separation first falls to R_safe
  (`avoidance.cpa.time_to_breach`), minus L; head-on both are the same.
- Lateral displacement needed: d_needed = max(0, R_safe - d_miss), where d_miss is the miss
  distance the encounter would have without avoidance (0 head-on).
- Lateral displacement achievable in time t from rest laterally, with acceleration a_max and a
  lateral speed cap v_max (piecewise: accelerate, then cruise):
      s(t) = 0                                  t <= 0
           = a t^2 / 2                          0 < t <= v_max / a
           = v_max^2 / (2 a) + v_max (t - v_max / a)   t > v_max / a
- Margin = s(t) - d_needed (m); avoidable iff margin >= 0.
- The largest closing speed that is still avoidable inverts s: t* = s^-1(d_needed), then
  v_c,max = (R_det - R_safe) / (t* + L).

Vertical escape, the intruder's own manoeuvres and the time the host spends turning its nose
are left out: they can only help (vertical) or are unknown (the others).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from avoidance.cpa import closest_approach, time_to_breach
from companion.types import CameraModel


def detection_range_m(camera: CameraModel, object_size_m: float, min_pixels: float) -> float:
    """Range (m) at which an object of `object_size_m` spans `min_pixels` horizontally, f s / n, capped
    at the camera's usable depth. `min_pixels` is what the detector needs (measure it; no default)."""
    _check_positive(object_size_m=object_size_m, min_pixels=min_pixels)
    return float(min(camera.fx * object_size_m / min_pixels, camera.max_depth_m))


def lateral_displacement_m(t_s: float, max_accel_m_s2: float, max_speed_m_s: float) -> float:
    """s(t): how far sideways the host gets in t seconds from zero lateral speed (see module doc)."""
    _check_positive(max_accel_m_s2=max_accel_m_s2, max_speed_m_s=max_speed_m_s)
    if t_s <= 0.0:
        return 0.0
    t_sat = max_speed_m_s / max_accel_m_s2
    if t_s <= t_sat:
        return 0.5 * max_accel_m_s2 * t_s * t_s
    return 0.5 * max_speed_m_s * t_sat + max_speed_m_s * (t_s - t_sat)


def time_for_lateral_m(d_m: float, max_accel_m_s2: float, max_speed_m_s: float) -> float:
    """s^-1(d): the time needed to get d metres sideways."""
    _check_positive(max_accel_m_s2=max_accel_m_s2, max_speed_m_s=max_speed_m_s)
    if d_m <= 0.0:
        return 0.0
    d_sat = max_speed_m_s ** 2 / (2.0 * max_accel_m_s2)
    if d_m <= d_sat:
        return float(np.sqrt(2.0 * d_m / max_accel_m_s2))
    return max_speed_m_s / max_accel_m_s2 + (d_m - d_sat) / max_speed_m_s


def time_available_s(detection_range_m: float, closing_speed_m_s: float, safety_radius_m: float,
                     latency_s: float) -> float:
    """t = (R_det - R_safe) / v_c - L; inf for a non-closing encounter."""
    if closing_speed_m_s <= 0.0:
        return float("inf")
    return (detection_range_m - safety_radius_m) / closing_speed_m_s - latency_s


def avoidance_margin_m(detection_range_m: float, closing_speed_m_s: float, *, safety_radius_m: float,
                       latency_s: float, max_accel_m_s2: float, max_speed_m_s: float,
                       miss_distance_m: float = 0.0) -> float:
    """s(t) - d_needed (m): positive = room to spare, negative = that much short of R_safe."""
    needed = max(0.0, safety_radius_m - miss_distance_m)
    if needed == 0.0:
        return float("inf")  # the encounter misses by R_safe or more on its own
    t = time_available_s(detection_range_m, closing_speed_m_s, safety_radius_m, latency_s)
    if np.isinf(t):
        return float("inf")
    return lateral_displacement_m(t, max_accel_m_s2, max_speed_m_s) - needed


def encounter_avoidable(detection_range_m: float, closing_speed_m_s: float, *, safety_radius_m: float,
                        latency_s: float, max_accel_m_s2: float, max_speed_m_s: float,
                        miss_distance_m: float = 0.0) -> tuple[bool, float]:
    """(avoidable, margin_m) for an encounter first seen at `detection_range_m`."""
    m = avoidance_margin_m(detection_range_m, closing_speed_m_s, safety_radius_m=safety_radius_m,
                           latency_s=latency_s, max_accel_m_s2=max_accel_m_s2, max_speed_m_s=max_speed_m_s,
                           miss_distance_m=miss_distance_m)
    return bool(m >= 0.0), m


def max_closing_speed(detection_range_m: float, *, safety_radius_m: float, latency_s: float,
                      max_accel_m_s2: float, max_speed_m_s: float, miss_distance_m: float = 0.0) -> float:
    """Largest closing speed (m/s) still avoidable: (R_det - R_safe) / (s^-1(d_needed) + L).

    inf when nothing needs avoiding (miss >= R_safe); 0 when R_det <= R_safe (seen too late at
    any speed).
    """
    needed = max(0.0, safety_radius_m - miss_distance_m)
    if needed == 0.0:
        return float("inf")
    if detection_range_m <= safety_radius_m:
        return 0.0
    t_need = time_for_lateral_m(needed, max_accel_m_s2, max_speed_m_s) + latency_s
    return (detection_range_m - safety_radius_m) / t_need


def closing_speed_table(detection_ranges_m: Iterable[float], latencies_s: Iterable[float], *,
                        safety_radius_m: float, max_accel_m_s2: float, max_speed_m_s: float
                        ) -> list[dict[str, float]]:
    """Rows of `max_closing_speed` for a head-on encounter, one per (range, latency) pair."""
    lats = list(latencies_s)
    return [{"detection_range_m": float(r), "latency_s": float(lat),
             "max_closing_speed_m_s": max_closing_speed(r, safety_radius_m=safety_radius_m, latency_s=lat,
                                                        max_accel_m_s2=max_accel_m_s2,
                                                        max_speed_m_s=max_speed_m_s)}
            for r in detection_ranges_m for lat in lats]


@dataclass(frozen=True)
class DetectionCheck:
    """Outcome of `detectable_in_time`. Times are seconds from the start of the encounter."""

    conflict: bool                 # unavoided, the intruder would come inside R_safe
    detected: bool                 # it enters the field of view within range before the CPA
    t_detect_s: float
    range_at_detect_m: float
    closing_speed_m_s: float       # at detection, -d|r|/dt
    miss_distance_m: float         # unavoided
    time_available_s: float        # from detection to breach of R_safe, minus latency
    lateral_needed_m: float
    lateral_achievable_m: float
    avoidable: bool

    @property
    def margin_m(self) -> float:
        return self.lateral_achievable_m - self.lateral_needed_m


def detectable_in_time(p_host_ned_m: np.ndarray, v_host_ned_m_s: np.ndarray, p_intruder_ned_m: np.ndarray,
                       v_intruder_ned_m_s: np.ndarray, *, fov_deg_body: tuple[float, float],
                       detection_range_m: float, safety_radius_m: float, latency_s: float,
                       max_accel_m_s2: float, max_speed_m_s: float, yaw_rad: float | None = None,
                       vfov_deg: float | None = None, min_range_m: float = 0.0, dt_s: float = 0.02,
                       horizon_s: float = 120.0) -> DetectionCheck:
    """Does a constant-velocity encounter get seen early enough to be avoided?

    The camera looks along the host heading `yaw_rad` (default: the host's direction of travel,
    north when hovering) with horizontal field of view `fov_deg_body` (body yaw angles, clockwise
    positive) and, when given, a vertical field of view `vfov_deg` centred on the horizon. The
    intruder is seen at the first sample time (step `dt_s`, up to the unavoided CPA, or to the
    moment the unavoided separation reaches R_safe when there is a conflict) at which it
    lies inside both and within [min_range_m, detection_range_m]. From there the module-level
    formulas decide: time until the unavoided separation reaches R_safe minus latency, and the
    lateral displacement that time buys against R_safe - miss.
    """
    ph, vh = np.asarray(p_host_ned_m, float), np.asarray(v_host_ned_m_s, float)
    pi, vi = np.asarray(p_intruder_ned_m, float), np.asarray(v_intruder_ned_m_s, float)
    if dt_s <= 0 or detection_range_m <= 0:
        raise ValueError("dt_s and detection_range_m must be > 0")
    if not fov_deg_body[1] > fov_deg_body[0]:
        raise ValueError(f"fov_deg_body must be (left, right) with left < right, got {fov_deg_body}")
    p_rel, v_rel = pi - ph, vi - vh
    t_cpa, d_cpa = (float(x) for x in closest_approach(p_rel, v_rel, horizon_s))
    needed = max(0.0, safety_radius_m - d_cpa)
    if yaw_rad is None:
        yaw_rad = float(np.arctan2(vh[1], vh[0])) if np.hypot(vh[0], vh[1]) > 1e-6 else 0.0
    # Seeing it once it is already inside R_safe is too late to count: scan up to the breach.
    t_end = min(t_cpa, float(time_to_breach(p_rel, v_rel, safety_radius_m))) if needed > 0 else t_cpa
    ts = np.arange(0.0, t_end + dt_s / 2, dt_s) if t_end > 0 else np.zeros(1)
    rel = p_rel[None, :] + v_rel[None, :] * ts[:, None]
    seen = _in_view(rel, yaw_rad, fov_deg_body, vfov_deg, min_range_m, detection_range_m)
    if not np.any(seen):
        return DetectionCheck(needed > 0, False, float("inf"), float("nan"), float("nan"), d_cpa,
                              float("-inf"), needed, 0.0, needed == 0.0)
    i = int(np.argmax(seen))
    r_d = rel[i]
    rng = float(np.linalg.norm(r_d))
    closing = float(-(r_d @ v_rel) / rng) if rng > 0 else 0.0
    t_avail = float(time_to_breach(r_d, v_rel, safety_radius_m)) - latency_s
    achievable = (float("inf") if np.isinf(t_avail)
                  else lateral_displacement_m(t_avail, max_accel_m_s2, max_speed_m_s))
    return DetectionCheck(needed > 0, True, float(ts[i]), rng, closing, d_cpa, t_avail, needed,
                          achievable, achievable >= needed)


def _in_view(rel_ned: np.ndarray, yaw_rad: float, fov_deg: tuple[float, float], vfov_deg: float | None,
             min_range_m: float, max_range_m: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    fwd = rel_ned[:, 0] * c + rel_ned[:, 1] * s
    right = -rel_ned[:, 0] * s + rel_ned[:, 1] * c
    bearing = np.degrees(np.arctan2(right, fwd))
    rng = np.linalg.norm(rel_ned, axis=1)
    ok = (bearing >= fov_deg[0]) & (bearing <= fov_deg[1]) & (rng >= min_range_m) & (rng <= max_range_m)
    if vfov_deg is not None:
        elev = np.degrees(np.arctan2(-rel_ned[:, 2], np.hypot(fwd, right)))
        ok &= np.abs(elev) <= vfov_deg / 2.0
    return ok


def _check_positive(**kw: float) -> None:
    for k, v in kw.items():
        if not v > 0:
            raise ValueError(f"{k} must be > 0, got {v}")
