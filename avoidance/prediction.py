"""Constant-velocity prediction of tracks, and how far a track's uncertainty widens a safety bubble.

Tracks are `companion.types.Track` in local NED with state [pN, pE, pD, vN, vE, vD] and 6x6
covariance. Prediction uses the white-noise-acceleration model (the usual CV model of a KF
tracker): x' = F x, P' = F P F^T + q Q(dt), with

    F = [[I, dt I], [0, I]],  Q(dt) = [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]],  q = sigma_a^2.

The tracker's own process noise is not known here, so `accel_sigma_m_s2` is a parameter of the
caller; a negative dt (a track stamped after the target time) predicts backwards with |dt| noise.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from companion.types import Track

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictedTracks:
    """Tracks predicted to one time `t_ns`: (K, 3) positions and velocities, (K, 3, 3) position
    covariances (NaN where the track's covariance was unusable) and their ids."""

    t_ns: int
    track_ids: tuple[int, ...]
    p_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    cov_p_ned_m2: np.ndarray

    def __len__(self) -> int:
        return len(self.track_ids)


def usable_tracks(tracks: Iterable[Track], *, confirmed_only: bool = True) -> list[Track]:
    """Tracks with a finite 6-state, optionally only the confirmed ones; others are logged and skipped."""
    out = []
    for tr in tracks:
        if confirmed_only and not tr.confirmed:
            continue
        x = np.asarray(tr.x_ned, dtype=np.float64)
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            log.warning("skipping track %s: state is not a finite 6-vector", tr.track_id)
            continue
        out.append(tr)
    return out


def predict_tracks(tracks: Iterable[Track], t_ns: int, *, accel_sigma_m_s2: float = 1.0,
                   confirmed_only: bool = True) -> PredictedTracks:
    """Predict every usable track to `t_ns` (constant velocity, covariance grown by the CV model)."""
    trs = usable_tracks(tracks, confirmed_only=confirmed_only)
    k = len(trs)
    if k == 0:
        z = np.zeros((0, 3))
        return PredictedTracks(t_ns, (), z, z.copy(), np.zeros((0, 3, 3)))
    x = np.stack([np.asarray(t.x_ned, dtype=np.float64) for t in trs])
    dt = np.array([(t_ns - t.t_ns) * 1e-9 for t in trs])
    p = x[:, :3] + x[:, 3:] * dt[:, None]
    cov = np.stack([_predicted_pos_cov(t, float(d), accel_sigma_m_s2) for t, d in zip(trs, dt, strict=True)])
    return PredictedTracks(t_ns, tuple(t.track_id for t in trs), p, x[:, 3:].copy(), cov)


def _predicted_pos_cov(track: Track, dt: float, accel_sigma_m_s2: float) -> np.ndarray:
    P = np.asarray(track.P_ned, dtype=np.float64)
    if P.shape != (6, 6) or not np.all(np.isfinite(P)):
        log.warning("track %s has no usable 6x6 covariance; its bubble gets the maximum inflation",
                    track.track_id)
        return np.full((3, 3), np.nan)
    # Only the position block of F P F^T + Q is needed: Ppp + dt (Ppv + Pvp) + dt^2 Pvv + q dt^3/3 I.
    Ppp, Ppv, Pvv = P[:3, :3], P[:3, 3:], P[3:, 3:]
    q = accel_sigma_m_s2 ** 2
    return Ppp + dt * (Ppv + Ppv.T) + dt * dt * Pvv + q * abs(dt) ** 3 / 3.0 * np.eye(3)


def uncertainty_inflation_m(cov_p_ned_m2: np.ndarray, k_sigma: float, cap_m: float) -> np.ndarray:
    """k * sqrt(largest eigenvalue) of each (K, 3, 3) position covariance, capped at `cap_m`.

    The largest eigenvalue bounds the standard deviation along any direction, so the bubble grows by
    k sigma whichever way the miss happens. An unusable (NaN) covariance gets the cap: when the
    tracker cannot say how sure it is, assume the worst allowed.
    """
    cov = np.asarray(cov_p_ned_m2, dtype=np.float64)
    if cov.shape[0] == 0:
        return np.zeros(0)
    good = np.all(np.isfinite(cov), axis=(1, 2))
    safe = np.where(good[:, None, None], cov, np.eye(3))
    sym = 0.5 * (safe + np.swapaxes(safe, 1, 2))
    lam = np.linalg.eigvalsh(sym)[:, -1]
    infl = k_sigma * np.sqrt(np.maximum(lam, 0.0))
    return np.where(good, np.minimum(infl, cap_m), cap_m)


def ramp_state(p_ned_m: np.ndarray, v_ned_m_s: np.ndarray, v_target_ned_m_s: np.ndarray,
               accel_m_s2: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Host position and velocity after `dt_s` of constant acceleration toward a target velocity.

    The model of an autopilot following a velocity setpoint with an acceleration limit: straight
    toward v_target at `accel_m_s2` until reached, constant after. dt_s <= 0 returns the input.
    """
    p = np.asarray(p_ned_m, dtype=np.float64)
    v = np.asarray(v_ned_m_s, dtype=np.float64)
    if dt_s <= 0.0:
        return p.copy(), v.copy()
    dv = np.asarray(v_target_ned_m_s, dtype=np.float64) - v
    tau = float(np.linalg.norm(dv)) / accel_m_s2
    if tau <= dt_s:
        return p + v * tau + 0.5 * dv * tau + (v + dv) * (dt_s - tau), v + dv
    a_vec = dv / tau
    return p + v * dt_s + 0.5 * a_vec * dt_s * dt_s, v + a_vec * dt_s
