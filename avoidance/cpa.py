"""Closest point of approach (CPA) between the host and other objects moving at constant velocity.

Conventions: `p_rel_ned = p_other - p_host` and `v_rel_ned = v_other - v_host`, local NED metres and
metres per second. Both are arrays whose last axis has length 3; the leading axes broadcast, so one
call handles many tracks (K, 3), or many candidate host velocities against many tracks (M, K, 3).

The relative position is r(t) = p_rel + v_rel t. Its squared norm is a quadratic in t with its
minimum at t* = -(p_rel . v_rel) / |v_rel|^2. The CPA time is t* clipped to [0, horizon]: the
past does not count, and beyond the horizon constant velocity is not believed. With no relative
motion (|v_rel| ~ 0) the CPA is now (t = 0) and the miss distance is the current separation.
"""

from __future__ import annotations

import numpy as np

# Only an exactly zero relative velocity (or one whose square underflows) counts as no motion: any
# other speed, however small, still has a well-defined (possibly distant) CPA.
_V2_EPS = 0.0


def closest_approach(p_rel_ned: np.ndarray, v_rel_ned: np.ndarray,
                     horizon_s: float | np.ndarray = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Time (s, in [0, horizon_s]) and distance (m) of closest approach, vectorised.

    `horizon_s` may be a scalar or broadcast against the leading axes. Returns arrays of the
    broadcast leading shape (0-d arrays for single vectors). Non-finite inputs propagate NaN.
    """
    p = np.asarray(p_rel_ned, dtype=np.float64)
    v = np.asarray(v_rel_ned, dtype=np.float64)
    if p.shape[-1:] != (3,) or v.shape[-1:] != (3,):
        raise ValueError(f"closest_approach needs (..., 3) arrays, got {p.shape} and {v.shape}")
    horizon = np.asarray(horizon_s, dtype=np.float64)
    if np.any(horizon < 0):
        raise ValueError("horizon_s must be >= 0")
    pv = _dot(p, v)
    vv = _dot(v, v)
    moving = vv > _V2_EPS
    with np.errstate(divide="ignore", invalid="ignore"):
        t_star = np.where(moving, -pv / np.where(moving, vv, 1.0), 0.0)
    t = np.clip(t_star, 0.0, horizon)
    r = p + v * t[..., None]  # not the expanded quadratic: it cancels badly for near misses
    return t, np.sqrt(_dot(r, r))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis (length 3); faster than einsum for these sizes."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def separation_at(p_rel_ned: np.ndarray, v_rel_ned: np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
    """Distance (m) between the two objects after `t_s` seconds of constant relative velocity."""
    p = np.asarray(p_rel_ned, dtype=np.float64)
    v = np.asarray(v_rel_ned, dtype=np.float64)
    r = p + v * np.asarray(t_s, dtype=np.float64)[..., None]
    return np.sqrt(np.einsum("...i,...i->...", r, r))


def time_to_breach(p_rel_ned: np.ndarray, v_rel_ned: np.ndarray, radius_m: float | np.ndarray
                   ) -> np.ndarray:
    """First time t >= 0 (s) at which the separation drops to `radius_m`; inf if it never does.

    Solves |p + v t| = R, the smaller root of |v|^2 t^2 + 2 (p.v) t + |p|^2 - R^2 = 0. Returns 0 when
    the objects are already inside the radius.
    """
    p = np.asarray(p_rel_ned, dtype=np.float64)
    v = np.asarray(v_rel_ned, dtype=np.float64)
    radius = np.asarray(radius_m, dtype=np.float64)
    a = np.einsum("...i,...i->...", v, v)
    b = np.einsum("...i,...i->...", p, v)
    c = np.einsum("...i,...i->...", p, p) - radius * radius
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hits = (a > _V2_EPS) & (disc >= 0.0) & (root >= 0.0)
    out = np.where(hits, root, np.inf)
    return np.where(c <= 0.0, 0.0, out)


def ramped_closest_approach(p_rel_ned: np.ndarray, v_other_ned: np.ndarray, v_host_now_ned: np.ndarray,
                            v_host_cmd_ned: np.ndarray, accel_m_s2: float, horizon_s: float,
                            n_ramp: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CPA when the host first accelerates from its current velocity to a commanded one.

    Host model: constant acceleration `accel_m_s2` along (v_cmd - v_now) for tau = |v_cmd - v_now| /
    accel, then constant v_cmd. The others keep constant velocity. The parabolic ramp is replaced by
    `n_ramp` chords through exact points of the parabola (position error <= a (tau/n)^2 / 8, 4 cm
    for a = 3 m/s^2, tau = 1 s, n = 3) and each straight segment gets an exact CPA, so fast
    encounters cannot slip between samples.

    Shapes: p_rel_ned and v_other_ned (K, 3) (other minus host positions at time 0; the others'
    absolute velocities), v_host_now_ned (3,), v_host_cmd_ned (M, 3). Returns (M, K) arrays: miss
    distance over [0, horizon_s] (m), its time (s), and the separation at horizon_s (m).
    """
    if accel_m_s2 <= 0:
        raise ValueError("accel_m_s2 must be > 0")
    p = np.asarray(p_rel_ned, dtype=np.float64)[None, :, :]            # (1, K, 3)
    vo = np.asarray(v_other_ned, dtype=np.float64)[None, :, :]         # (1, K, 3)
    v0 = np.asarray(v_host_now_ned, dtype=np.float64)
    vc = np.asarray(v_host_cmd_ned, dtype=np.float64)                  # (M, 3)
    dv = vc - v0
    tau = np.linalg.norm(dv, axis=1) / accel_m_s2                      # (M,)
    # Node times of the ramp chords, then the cruise segment to the horizon; all clipped to it.
    frac = np.arange(n_ramp + 1) / n_ramp
    nodes = np.minimum(tau[:, None] * frac[None, :], horizon_s)        # (M, n+1)
    nodes = np.concatenate([nodes, np.full((len(vc), 1), float(horizon_s))], axis=1)  # (M, n+2)
    # Exact host positions at the nodes: ramp p(t) = v0 t + dv t^2 / (2 tau), cruise after tau.
    t_r = np.minimum(nodes, tau[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        ramp_gain = np.where(tau[:, None] > 0, t_r * t_r / (2.0 * tau[:, None]), 0.0)
    p_host = (v0[None, None, :] * t_r[..., None] + dv[:, None, :] * ramp_gain[..., None]
              + vc[:, None, :] * (nodes - t_r)[..., None])             # (M, n+2, 3)
    dur = np.diff(nodes, axis=1)                                       # (M, n+1)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_seg = np.where(dur[..., None] > 0, np.diff(p_host, axis=1) / dur[..., None], vc[:, None, :])
    # Relative state at each segment start, against each other object: (M, S, K, 3).
    r0 = p[:, None] + vo[:, None] * nodes[:, :-1, None, None] - p_host[:, :-1, None, :]
    vr = vo[:, None] - v_seg[:, :, None, :]
    t_loc, d_seg = closest_approach(r0, vr, dur[:, :, None])
    j = np.argmin(d_seg, axis=1)                                       # (M, K)
    d = np.take_along_axis(d_seg, j[:, None, :], axis=1)[:, 0]
    t = np.take_along_axis(t_loc + nodes[:, :-1, None], j[:, None, :], axis=1)[:, 0]
    r_end = p[:, :] + vo * horizon_s - p_host[:, -1:, :]
    d_end = np.linalg.norm(r_end, axis=-1)
    return d, t, d_end
