"""Multi-target tracker in local NED: constant-velocity Kalman filters with exact JPDA.

One verb, `Tracker.update(t_ns, targets) -> tracks`, made of small steps in this order:
predict (`companion.motion`), gate (`companion.gating`), associate and update
(`companion.jpda`), then track management here: initiate, confirm, coast, delete.

Assumptions, stated once:
- targets come from one frame: they all belong to the update's `t_ns` (their own `t_ns`
  is not used for prediction); targets whose `p_ned_m` or `cov_ned_m2` is None, non-finite
  or not positive definite are skipped with a log line;
- time never goes backwards; an update older than the last one is skipped and logged;
- initiation: every measurement that falls in no live track's gate starts a tentative
  track at the measured position (its covariance R) with zero velocity and a wide
  velocity prior (``init_speed_sigma_m_s`` per axis); tentative tracks take part in JPDA
  like the others;
- a scan is a *hit* for a track when its probability of having been detected,
  ``1 - beta_0``, is at least ``hit_probability``; the birth scan counts as a hit;
- confirmation is M-of-N: a tentative track is confirmed once it has `confirm_m` hits in
  its first `confirm_n` scans, and deleted as soon as it can no longer reach that;
- association is JPDA with a bound on joint events per cluster (`max_joint_events`; past
  it that cluster uses per-track PDA and an info line is logged, see `companion.jpda`);
- a confirmed track coasts through misses (the JPDA update then leans on the prediction:
  the missed-detection hypothesis dominates) and is deleted after
  `delete_after_misses` consecutive misses or when its position standard deviation
  (sqrt of the largest eigenvalue of the 3x3 position covariance) exceeds
  `max_position_sigma_m`;
- two tracks whose states are the same within their uncertainty (Mahalanobis distance of
  the 6-D state difference under P_i + P_j below `merge_mahalanobis`; in practice both
  were born from two boxes on one drone and then shared every measurement) are one track:
  the one with more hits (then the older) is kept, confirmed if either was;
- track ids are positive, increase monotonically per Tracker and are never reused.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion import jpda
from companion.gating import gate_threshold
from companion.motion import STATE_DIM, predict
from companion.types import Target, Track

log = logging.getLogger(__name__)

# columns of Tracker._book: id, total hits, consecutive misses, scans since birth, confirmed
_ID, _HITS, _MISSES, _AGE, _CONFIRMED = range(5)
_N_BOOK = 5


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters; units in the names. Defaults suit a stereo camera at 10-30 Hz
    seeing small drones moving a few m/s.

    q, P_G and M-of-N were picked from a small sweep on `companion eval-tracker` (q in
    {0.5, 1, 2}, P_G in {0.99, 0.999}, 3-of-5 vs 4-of-6; seeds 100-107): GOSPA moved by a
    few centimetres across q and P_G; 4-of-6 removed the odd confirmed clutter track but
    confirmed real ones about 0.1 s later at 10 Hz, so 3-of-5 stays the default. The
    clutter density should be the sensor's real false-detection rate per m^3 of view.
    """

    q_m2_s3: float = 1.0  # white-noise acceleration spectral density, per axis
    p_detect: float = 0.9
    p_gate: float = 0.99
    clutter_density_per_m3: float = 1e-4
    init_speed_sigma_m_s: float = 3.0
    confirm_m: int = 3
    confirm_n: int = 5
    delete_after_misses: int = 15
    max_position_sigma_m: float = 5.0
    hit_probability: float = 0.5
    max_joint_events: int = 20_000
    merge_mahalanobis: float = 1.0  # ... two tracks closer than this (6-D state) are one; 0: never merge

    def __post_init__(self) -> None:
        if not 1 <= self.confirm_m <= self.confirm_n:
            raise ValueError(f"need 1 <= confirm_m <= confirm_n, got {self.confirm_m} of {self.confirm_n}")
        if self.q_m2_s3 < 0 or self.init_speed_sigma_m_s <= 0 or self.max_position_sigma_m <= 0:
            raise ValueError("q must be >= 0; speed prior and max position sigma must be > 0")
        if self.merge_mahalanobis < 0:
            raise ValueError("merge_mahalanobis must be >= 0")
        if self.delete_after_misses < 1 or self.max_joint_events < 1:
            raise ValueError("delete_after_misses and max_joint_events must be >= 1")
        gate_threshold(self.p_gate)  # validates p_gate
        if not 0.0 < self.p_detect <= 1.0 or self.p_detect * self.p_gate >= 1.0:
            raise ValueError(f"need 0 < p_detect <= 1 and p_detect * p_gate < 1, got {self.p_detect}")
        if not self.clutter_density_per_m3 > 0.0:
            raise ValueError("clutter_density_per_m3 must be > 0")


def measurements_from_targets(targets: Sequence[Target]) -> tuple[np.ndarray, np.ndarray]:
    """Stack usable NED positions ``z (m,3)`` and covariances ``R (m,3,3)``; skip (and log)
    targets without a NED position or with a bad covariance."""
    zs, Rs = [], []
    for k, tgt in enumerate(targets):
        if not isinstance(tgt, Target):
            log.warning("input %d is a %s, not a Target; skipped", k, type(tgt).__name__)
            continue
        p, R = tgt.p_ned_m, tgt.cov_ned_m2
        if p is None or R is None:
            log.debug("target %d has no NED position/covariance (no pose at capture); skipped", k)
            continue
        p_shape, R_shape = _shape(p), _shape(R)
        if p_shape != (3,) or R_shape != (3, 3):
            log.warning("target %d has a malformed NED position %s or covariance %s; skipped",
                        k, p_shape, R_shape)
            continue
        zs.append(p)
        Rs.append(R)
    if not zs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    z, R = np.array(zs, dtype=np.float64), np.array(Rs, dtype=np.float64)
    R = 0.5 * (R + np.swapaxes(R, 1, 2))
    good = np.isfinite(z).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
    good[good] = _positive_definite3(R[good])
    if not good.all():
        log.warning("%d target(s) with a non-finite position or a covariance that is not positive "
                    "definite; skipped", int((~good).sum()))
        z, R = z[good], R[good]
    return z, R


def _shape(a: object) -> tuple[int, ...]:
    return a.shape if isinstance(a, np.ndarray) else np.shape(a)  # the attribute is much cheaper


def _positive_definite3(R: np.ndarray) -> np.ndarray:
    """Sylvester's criterion on a stack of symmetric 3x3 matrices (all leading minors > 0)."""
    a, b, c = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    d, e, f = R[:, 1, 1], R[:, 1, 2], R[:, 2, 2]
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return (a > 0) & (m2 > 0) & (det > 0)


class Tracker:
    """Multi-target JPDA tracker. `update` returns every live track (tentative and
    confirmed, `confirmed` flag set); `confirmed_tracks` only the confirmed ones."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._t_ns: int | None = None
        self._next_id = 1
        self._x = np.zeros((0, STATE_DIM))
        self._P = np.zeros((0, STATE_DIM, STATE_DIM))
        # per-track bookkeeping in one int array (one concatenate/select per update, not five)
        self._book = np.zeros((0, _N_BOOK), dtype=np.int64)
        self.last_association: jpda.Association | None = None

    # --- public -------------------------------------------------------------------------
    def update(self, t_ns: int, targets: Sequence[Target]) -> list[Track]:
        """Advance all tracks to `t_ns` and fold in the targets of the frame taken then."""
        t_ns = int(t_ns)
        if self._t_ns is not None and t_ns < self._t_ns:
            log.warning("update at t=%d ns is older than the last (%d ns); skipped", t_ns, self._t_ns)
            return self.tracks()
        z, R = measurements_from_targets(targets)
        if self._t_ns is not None:
            self._predict((t_ns - self._t_ns) * 1e-9)
        self._t_ns = t_ns
        unclaimed = self._associate_and_update(z, R)
        self._merge_duplicates()
        self._delete()
        self._initiate(z[unclaimed], R[unclaimed])
        return self.tracks()

    def tracks(self) -> list[Track]:
        """All live tracks at the last update time (arrays are read-only views of a copy)."""
        t = self._t_ns if self._t_ns is not None else 0
        x, P = self._x.copy(), self._P.copy()
        x.setflags(write=False)
        P.setflags(write=False)
        return [Track(track_id=i, t_ns=t, x_ned=x[k], P_ned=P[k], confirmed=bool(c), hits=h, misses=ms)
                for k, (i, h, ms, _, c) in enumerate(self._book.tolist())]

    @property
    def confirmed_tracks(self) -> list[Track]:
        return [t for t in self.tracks() if t.confirmed]

    # --- steps --------------------------------------------------------------------------
    def _predict(self, dt_s: float) -> None:
        self._x, self._P = predict(self._x, self._P, dt_s, self.config.q_m2_s3)

    def _associate_and_update(self, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """JPDA update of all live tracks; returns the mask of measurements in no gate."""
        cfg = self.config
        n = len(self._x)
        if n == 0:
            self.last_association = None
            return np.ones(len(z), dtype=bool)
        res = jpda.update(self._x, self._P, z, R, p_detect=cfg.p_detect, p_gate=cfg.p_gate,
                          clutter_density=cfg.clutter_density_per_m3,
                          max_joint_events=cfg.max_joint_events)
        assoc = res.association
        if assoc.n_fallback:
            log.info("%d of %d clusters exceeded %d joint events; used per-track PDA there",
                     assoc.n_fallback, assoc.n_clusters, cfg.max_joint_events)
        self.last_association = assoc
        self._x, self._P = res.x, res.P
        hit = (1.0 - assoc.beta[:, 0]) >= cfg.hit_probability
        b = self._book
        b[:, _HITS] += hit
        b[:, _MISSES] = np.where(hit, 0, b[:, _MISSES] + 1)
        b[:, _AGE] += 1
        return ~res.valid.any(axis=0)

    def _merge_duplicates(self) -> None:
        """Drop the weaker of every pair of tracks whose states coincide (see module docstring)."""
        gate = self.config.merge_mahalanobis
        n = len(self._x)
        if n < 2 or gate <= 0:
            return
        # coarse pre-test on position alone: |dp|^2 <= gate^2 (tr P_i + tr P_j) holds for every pair
        # that passes the exact test (dx' S^-1 dx >= dp' S_pp^-1 dp >= |dp|^2 / tr S_pp)
        p = self._x[:, :3]
        var_p = np.trace(self._P[:, :3, :3], axis1=1, axis2=2)
        sq = np.einsum("ij,ij->i", p, p)
        d2_p = sq[:, None] + sq[None, :] - 2.0 * (p @ p.T)
        i, j = np.nonzero(np.triu(d2_p <= gate ** 2 * (var_p[:, None] + var_p[None, :]), 1))
        if len(i) == 0:
            return
        dx = self._x[i] - self._x[j]
        S = self._P[i] + self._P[j]
        d2 = np.einsum("ij,ij->i", dx, np.linalg.solve(S, dx[..., None])[..., 0])
        same = d2 < gate ** 2
        if not same.any():
            return
        b = self._book
        drop = np.zeros(n, dtype=bool)
        for a, c in zip(i[same].tolist(), j[same].tolist(), strict=True):
            if drop[a] or drop[c]:
                continue
            # keep more hits, then the older (lower id); the survivor is confirmed if either was
            keep, lose = (a, c) if (b[a, _HITS], -b[a, _ID]) >= (b[c, _HITS], -b[c, _ID]) else (c, a)
            b[keep, _CONFIRMED] |= b[lose, _CONFIRMED]
            drop[lose] = True
            log.debug("track %d merged into track %d", b[lose, _ID], b[keep, _ID])
        keep = ~drop
        self._x, self._P, self._book = self._x[keep], self._P[keep], self._book[keep]

    def _delete(self) -> None:
        cfg = self.config
        b = self._book
        hits, age = b[:, _HITS], b[:, _AGE]
        b[:, _CONFIRMED] |= (hits >= cfg.confirm_m) & (age <= cfg.confirm_n)
        confirmed = b[:, _CONFIRMED].astype(bool)
        hopeless = ~confirmed & (hits + (cfg.confirm_n - age) < cfg.confirm_m)
        lost = confirmed & (b[:, _MISSES] >= cfg.delete_after_misses)
        # largest eigenvalue <= trace, so only tracks whose trace is large need eigvalsh
        vague = np.trace(self._P[:, :3, :3], axis1=1, axis2=2) > cfg.max_position_sigma_m ** 2
        if vague.any():
            lam_max = np.linalg.eigvalsh(self._P[vague][:, :3, :3])[:, -1]
            vague[vague] = lam_max > cfg.max_position_sigma_m ** 2
        drop = hopeless | lost | vague
        if drop.any():
            for i in np.flatnonzero(drop) if log.isEnabledFor(logging.DEBUG) else ():
                log.debug("track %d deleted (hopeless=%s lost=%s vague=%s)",
                          b[i, _ID], hopeless[i], lost[i], vague[i])
            keep = ~drop
            self._x, self._P, self._book = self._x[keep], self._P[keep], self._book[keep]

    def _initiate(self, z: np.ndarray, R: np.ndarray) -> None:
        k = len(z)
        if k == 0:
            return
        x = np.zeros((k, STATE_DIM))
        x[:, :3] = z
        P = np.zeros((k, STATE_DIM, STATE_DIM))
        P[:, :3, :3] = R
        P[:, 3:, 3:] = np.eye(3) * self.config.init_speed_sigma_m_s ** 2
        book = np.zeros((k, _N_BOOK), dtype=np.int64)
        book[:, _ID] = np.arange(self._next_id, self._next_id + k)
        book[:, _HITS] = book[:, _AGE] = 1  # the birth scan is a hit
        book[:, _CONFIRMED] = self.config.confirm_m <= 1
        self._next_id += k
        self._x = np.concatenate([self._x, x])
        self._P = np.concatenate([self._P, P])
        self._book = np.concatenate([self._book, book])
