"""Velocity choice that keeps every tracked intruder outside its safety bubble.

Assumptions (each stated where it is used):
- intruders keep constant velocity over the horizon and never avoid (the worst cooperative case);
- the host reaches a commanded velocity with constant acceleration `max_accel_m_s2` and holds it;
- the command acts `latency_s` after the decision time (capture -> MAVLink -> autopilot), so
  tracks and host are both predicted to that acting time first; until then the autopilot keeps
  following the setpoints already in flight (`avoidance.setpoints`), so a command
  lies within max_accel * (latency_s + reach_time_s) of the current velocity;
- altitude is -pD in local NED, relative to home (where the vehicle armed).

Method, once per call: predict tracks and their position covariance to the acting time, widen the
safety radius per track by k sigma (largest eigenvalue, capped), and call it a threat when the
velocity the mission wants (`v_desired_ned`) would bring any track inside its bubble within the
horizon. While a threat is on, sample velocities reachable within `reach_time_s` at `max_accel`
(a disc of radii x headings around the acting-time velocity, pulled into that reach ball), keep
those whose miss distance to every track stays above its bubble, and take the one closest to
`v_desired_ned`. Lateral comes first: the disc is searched at the mission's vertical rate, and
other climb / descent rates only when no lateral velocity is safe (then vertical changes still
cost `vertical_weight` times more than lateral ones), with a penalty for leaving to the side other
than the preferred one (right, as aviation's right-of-way rules turn right; once a side is taken
it is kept for the whole episode so noise cannot make the vehicle chatter left and right). When no
sampled velocity is safe, the one that maximises the smallest miss margin is flown and the
command's reason says so. The threat ends once `v_desired_ned` has stayed safe with
`threat_off_margin_m` to spare for `hold_s`; then the command is None (leave the autopilot alone).
When every threatening track is an obstacle (slower than `static_speed_m_s`), candidates also pay
for lost progress (`go_weight`), so the vehicle goes around it instead of stopping in front of it.
Tracks no longer given are remembered: `memory_s` as predicted, then up to `near_memory_max_s`
while predicted within `near_memory_m` (a forward camera cannot see what it is passing); the bubble
of a remembered track grows, per second unseen, by `memory_drift_fraction` of its last speed (at least
`memory_drift_min_m_s`), up to `memory_max_inflation_m`, while it is still closing in.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from avoidance.cpa import ramped_closest_approach
from avoidance.prediction import PredictedTracks, predict_tracks, uncertainty_inflation_m
from avoidance.setpoints import SetpointsInFlight
from companion.types import Track, VehicleState, VelocityCommand

log = logging.getLogger(__name__)

# Horizontal desired speeds below this give no usable heading for "left" and "right".
_MIN_HEADING_SPEED_M_S = 0.5
# Reasons of commands flown when no sampled velocity keeps every bubble clear start with this.
INFEASIBLE_REASON = "no admissible velocity"
# Fallback ties: candidates whose worst margin is within this of the best one are "equally bad".
_FALLBACK_TIE_M = 0.05
# A track whose closest approach under the mission's velocity is later than this is still closing in.
_CLOSING_CPA_S = 0.05


@dataclass(frozen=True)
class AvoidanceConfig:
    """Limits and tuning of the avoider. Distances m, speeds m/s, times s."""

    safety_radius_m: float = 2.0
    k_sigma: float = 2.0                 # bubble grows by k sigma of the track's position
    max_inflation_m: float = 2.0         # ... but never by more than this
    intruder_accel_sigma_m_s2: float = 1.0  # CV-model noise used to grow covariance to the acting time
    max_speed_m_s: float = 4.0           # horizontal speed limit
    max_accel_m_s2: float = 3.0
    max_climb_m_s: float = 1.5
    max_descent_m_s: float = 1.0
    min_alt_m: float = 2.0               # floor: never command a descent that reaches it in the horizon
    horizon_s: float = 8.0
    latency_s: float = 0.25
    reach_time_s: float = 1.0            # a command differs from the current velocity by <= a_max * this
    threat_on_margin_m: float = 0.0      # threat starts: miss < bubble + this
    threat_off_margin_m: float = 0.5     # clear: miss >= bubble + this (> on margin: hysteresis)
    plan_margin_m: float = 0.25          # chosen velocities keep this much beyond the bubble
    hold_s: float = 1.0                  # clear must last this long before the override ends
    confirmed_only: bool = True
    # A confirmed track that disappears is still avoided (predicted at constant velocity, its bubble
    # grown by its covariance) for this long after its last stamp: mid-manoeuvre the intruder most
    # often leaves the camera's field of view, not the sky, and forgetting it handed the vehicle back
    # to a mission that flew straight into it (campaign seed 100009: 0.87 m).
    memory_s: float = 6.0
    # A track slower than this is an obstacle, not traffic: waiting for it to pass never ends the threat,
    # so the vehicle goes around it (see go_weight).
    static_speed_m_s: float = 0.5
    # While every threatening track is an obstacle, each candidate also pays go_weight x the squared
    # shortfall of its progress along the mission's direction below go_speed_m_s, and of its horizontal
    # speed below it: without this, stopping in front of the obstacle is always the velocity closest to
    # a slow mission's, and the episode never ends.
    go_weight: float = 3.0
    go_speed_m_s: float = 1.0
    # An intruder that left the camera's view is still there: it is remembered past memory_s while its
    # predicted position is within near_memory_m of the host (the camera looks ahead, so an intruder
    # being passed is out of view exactly when it is nearest), for at most near_memory_max_s (the
    # camera cannot confirm that an intruder behind it has left; a phantom held longer kept a 0.24 m/s
    # mission from a waypoint 0.6 m from where it was last seen, seed 700241). One slower than
    # slow_memory_m_s is held where it was last seen (a slow one's velocity estimate is the noisiest:
    # 0.5 m/s for a 0.12 m/s crosser, seed 700050) and kept there up to near_memory_max_s however far the
    # host goes, since the mission may come back past it.
    near_memory_m: float = 8.0
    near_memory_max_s: float = 20.0
    slow_memory_m_s: float = 1.0
    # What a remembered track's prediction misses grows with the time it has been unseen, faster than
    # its covariance says: its last velocity was estimated as it left the view, truncated by the frame
    # edge (biased by 0.4-0.5 m/s in campaign seeds 1100095 and 1100143, which then passed 0.1 and 1.1 m
    # from intruders predicted 3-4 m away). So its bubble grows, per second unseen, by memory_drift_fraction
    # of its last speed (at least memory_drift_min_m_s), up to memory_max_inflation_m (on top of the
    # covariance inflation, capped at max_inflation_m). In proportion to speed: a flat 0.5 m/s grew the
    # bubble of a 0.14 m/s crosser beside a slow mission to 6 m and held the vehicle until the run's end
    # (seed 1100074).
    memory_drift_fraction: float = 0.6
    memory_drift_min_m_s: float = 0.1
    memory_max_inflation_m: float = 4.0
    n_headings: int = 24                 # directions sampled in the reach disc
    n_speeds: int = 4                    # radii sampled in the reach disc
    n_vertical: int = 2                  # vertical rates per direction besides level
    vertical_weight: float = 4.0         # cost of 1 m/s vertical change relative to 1 m/s lateral
    side_weight_m_s: float = 1.0         # linear cost per m/s toward the non-preferred side
    side_lock_weight_m_s: float = 4.0    # ... once a side is taken in this episode
    side_lock_m_s: float = 0.3           # lateral deviation that takes a side
    smooth_weight: float = 0.1           # cost of change from the previous command
    prefer_right: bool = True

    def __post_init__(self) -> None:
        positive = ("safety_radius_m", "max_speed_m_s", "max_accel_m_s2", "horizon_s", "reach_time_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"AvoidanceConfig.{name} must be > 0")
        non_negative = ("k_sigma", "max_inflation_m", "intruder_accel_sigma_m_s2", "max_climb_m_s",
                        "max_descent_m_s", "latency_s", "threat_on_margin_m", "plan_margin_m", "hold_s",
                        "memory_s", "static_speed_m_s", "go_weight", "go_speed_m_s", "near_memory_m",
                        "near_memory_max_s", "slow_memory_m_s", "memory_drift_fraction",
                        "memory_drift_min_m_s", "memory_max_inflation_m",
                        "vertical_weight", "side_weight_m_s", "side_lock_weight_m_s", "smooth_weight")
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"AvoidanceConfig.{name} must be >= 0")
        if self.threat_off_margin_m < self.threat_on_margin_m:
            raise ValueError("threat_off_margin_m must be >= threat_on_margin_m (hysteresis)")
        if self.n_headings < 4 or self.n_speeds < 1 or self.n_vertical < 0:
            raise ValueError("need n_headings >= 4, n_speeds >= 1, n_vertical >= 0")


def reach_offsets_h(cfg: AvoidanceConfig) -> np.ndarray:
    """(N, 2) horizontal velocity changes sampling the disc reachable within `reach_time_s`:
    zero, and `n_speeds` radii x `n_headings` directions."""
    reach = cfg.max_accel_m_s2 * cfg.reach_time_s
    radii = np.linspace(0.0, reach, cfg.n_speeds + 1)[1:]
    ang = np.arange(cfg.n_headings) * (2.0 * np.pi / cfg.n_headings)
    ring = radii[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.concatenate([np.zeros((1, 2)), ring.reshape(-1, 2)])


def vertical_rates(cfg: AvoidanceConfig, v_des_down: float) -> np.ndarray:
    """Down velocities tried: the mission's own, level, and fractions of the climb / descent limits."""
    fr = np.arange(1, cfg.n_vertical + 1) / max(cfg.n_vertical, 1)
    return np.unique(np.concatenate([[v_des_down, 0.0], -cfg.max_climb_m_s * fr, cfg.max_descent_m_s * fr]))


@dataclass
class _Episode:
    """Hysteresis state of one threat episode."""

    since_ns: int
    clear_since_ns: int | None = None
    side: int = 0                    # +1 right, -1 left, 0 not taken yet
    right_ned: np.ndarray | None = None  # horizontal unit "right", fixed at the episode's start
    last_cmd: np.ndarray | None = None


class Avoider:
    """Stateful only for hysteresis and the setpoints still in flight (latency compensation):
    `decide` is otherwise a pure function of its arguments."""

    def __init__(self, config: AvoidanceConfig | None = None) -> None:
        self.config = config or AvoidanceConfig()
        self._offsets_h = reach_offsets_h(self.config)
        self._episode: _Episode | None = None
        self._last_t_ns: int | None = None
        self._in_flight = SetpointsInFlight(int(round(self.config.latency_s * 1e9)))
        self._memory: dict[int, Track] = {}  # track id -> its latest state (see memory_s)

    @property
    def threat(self) -> bool:
        return self._episode is not None

    def reset(self) -> None:
        self._episode = None
        self._last_t_ns = None
        self._in_flight.clear()
        self._memory.clear()

    def _remember(self, t_ns: int, tracks: Iterable[Track], p_host_ned: np.ndarray
                  ) -> tuple[list[Track], dict[int, float]]:
        """The tracks given, plus those seen in the last `memory_s` that are no longer given, plus
        older ones predicted near the host (`near_memory_m`, `near_memory_max_s`); and, per recalled
        track id, how much its bubble grows for the time it has been unseen (see memory_drift_fraction)."""
        cfg = self.config
        given = [tr for tr in tracks if tr.confirmed or not cfg.confirmed_only]
        for tr in given:
            self._memory[tr.track_id] = tr
        recalled = {i: self._recalled(t_ns, tr) for i, tr in self._memory.items()}
        self._memory = {i: tr for i, tr in self._memory.items()
                        if self._keep(t_ns, recalled[i], p_host_ned)}
        ids = {tr.track_id for tr in given}
        back = [i for i in self._memory if i not in ids]
        return given + [recalled[i] for i in back], {i: self._drift_m(t_ns, self._memory[i]) for i in back}

    def _drift_m(self, t_ns: int, last: Track) -> float:
        """Bubble growth of a track last given as `last` (its own velocity, before any hold)."""
        cfg = self.config
        speed = float(np.linalg.norm(last.v_ned_m_s))
        rate = max(cfg.memory_drift_min_m_s, cfg.memory_drift_fraction * speed)
        return min(cfg.memory_max_inflation_m, rate * max(0.0, (t_ns - last.t_ns) * 1e-9))

    def _recalled(self, t_ns: int, tr: Track) -> Track:
        """A remembered track as the planner should see it: past memory_s, a slow one is held where it
        was last seen (its velocity is mostly noise, and a wrong one moves it away from where it is)."""
        cfg = self.config
        if (t_ns - tr.t_ns) * 1e-9 <= cfg.memory_s or np.linalg.norm(tr.v_ned_m_s) >= cfg.slow_memory_m_s:
            return tr
        x = tr.x_ned.copy()
        x[3:6] = 0.0
        return replace(tr, x_ned=x)

    def _keep(self, t_ns: int, seen: Track, p_host_ned: np.ndarray) -> bool:
        """Whether a remembered track (as `_recalled` gives it) is still worth avoiding."""
        cfg = self.config
        age_s = (t_ns - seen.t_ns) * 1e-9
        if age_s <= cfg.memory_s:
            return True
        if age_s > cfg.near_memory_max_s:
            return False
        if np.linalg.norm(seen.v_ned_m_s) < cfg.slow_memory_m_s:
            # held where it was last seen (`_recalled`): it stays there however far the host goes, and is
            # still there when the mission comes back (seed 1100074: a 0.14 m/s crosser beside home,
            # forgotten 8 m away and missed by the detector on the way back, was hit at 0.3 m)
            return True
        p_now = seen.p_ned_m + seen.v_ned_m_s * age_s  # constant velocity, as predict_tracks assumes
        return bool(np.linalg.norm(p_now - p_host_ned) <= cfg.near_memory_m)

    def decide(self, t_ns: int, tracks: Iterable[Track], vehicle: VehicleState,
               v_desired_ned: np.ndarray | None = None) -> VelocityCommand:
        """Command for decision time `t_ns` (the injected clock; `latency_s` runs from it to when the
        command acts). Tracks and vehicle may be stamped earlier: each is predicted from its own stamp.

        `v_desired_ned` is what the mission wants; None means "keep the current velocity".
        Returns a VelocityCommand whose v_ned_m_s is None when no override is needed, with the
        smallest predicted miss distance and the time from `t_ns` to that closest approach.
        The latency model assumes the returned setpoints (or, with None, the mission's) are what
        the autopilot is given.
        """
        cfg = self.config
        if self._last_t_ns is not None and t_ns < self._last_t_ns:
            log.info("time went backwards (%d < %d): avoider state reset", t_ns, self._last_t_ns)
            self.reset()
        self._last_t_ns = t_ns
        if not (vehicle.armed and not vehicle.landed):
            self._episode = None
            self._in_flight.clear()
            self._memory.clear()
            return VelocityCommand(t_ns, None, False, "not airborne")
        p_now = np.asarray(vehicle.p_ned_m, dtype=np.float64)
        v_now = np.asarray(vehicle.v_ned_m_s, dtype=np.float64)
        if p_now.shape != (3,) or v_now.shape != (3,) or not np.all(np.isfinite(np.r_[p_now, v_now])):
            log.warning("vehicle state is not finite; no avoidance decision possible")
            self._episode = None
            self._in_flight.clear()
            return VelocityCommand(t_ns, None, False, "bad vehicle state")
        v_des = _desired(v_desired_ned, v_now)
        t_act_ns = t_ns + int(round(cfg.latency_s * 1e9))
        # Until the new command acts, the autopilot keeps following the setpoints already in flight.
        p_act, v_act = self._in_flight.host_at(p_now, v_now, vehicle.t_ns, t_act_ns, cfg.max_accel_m_s2,
                                               v_des)
        known, drift_m = self._remember(t_ns, tracks, p_now)
        pred = predict_tracks(known, t_act_ns, accel_sigma_m_s2=cfg.intruder_accel_sigma_m_s2,
                              confirmed_only=cfg.confirmed_only)
        radius = cfg.safety_radius_m + uncertainty_inflation_m(pred.cov_p_ned_m2, cfg.k_sigma,
                                                               cfg.max_inflation_m)
        p_rel = pred.p_ned_m - p_act
        if len(pred) == 0:
            d_des = t_des = np.zeros(0)
        else:
            d, t, _ = ramped_closest_approach(p_rel, pred.v_ned_m_s, v_act, v_des[None], cfg.max_accel_m_s2,
                                              cfg.horizon_s)
            d_des, t_des = d[0], t[0]
        # Drift only widens the bubble of a remembered track still closing in under the mission's velocity:
        # one already passed (closest approach now) must not hold the vehicle inside a bubble that grew.
        drift = np.array([drift_m.get(i, 0.0) for i in pred.track_ids])
        radius = radius + np.where(t_des > _CLOSING_CPA_S, drift, 0.0)
        if not self._update_threat(t_ns, d_des - radius):
            sep, ttc = _worst(d_des, t_des, radius, cfg.latency_s)
            self._in_flight.record(t_ns, v_des)
            return VelocityCommand(t_ns, None, False, "clear" if len(pred) else "no tracks", sep, ttc)
        cmd = self._plan(t_ns, pred, p_rel, radius, p_act, v_act, v_des)
        self._in_flight.record(t_ns, cmd.v_ned_m_s)
        return cmd

    def _update_threat(self, t_ns: int, margin_des: np.ndarray) -> bool:
        cfg = self.config
        if self._episode is None:
            if np.any(margin_des < cfg.threat_on_margin_m):
                self._episode = _Episode(since_ns=t_ns)
            return self._episode is not None
        ep = self._episode
        if np.all(margin_des >= cfg.threat_off_margin_m):
            ep.clear_since_ns = t_ns if ep.clear_since_ns is None else ep.clear_since_ns
            if (t_ns - ep.clear_since_ns) * 1e-9 >= cfg.hold_s:
                self._episode = None
        else:
            ep.clear_since_ns = None
        return self._episode is not None

    def _plan(self, t_ns: int, pred: PredictedTracks, p_rel: np.ndarray, radius: np.ndarray,
              p_act: np.ndarray, v_act: np.ndarray, v_des: np.ndarray) -> VelocityCommand:
        cfg = self.config
        ep = self._episode
        assert ep is not None
        alt_m = -float(p_act[2])
        # Ask for plan_margin beyond each bubble, but only as much as is still there at the acting time:
        # a track already passing within the margin (yet outside its bubble) must not make every
        # velocity inadmissible, only those that close in further.
        slack_now = np.linalg.norm(p_rel, axis=1) - radius
        required = np.clip(slack_now - 1e-6, 0.0, cfg.plan_margin_m)
        # Lateral first: keep the mission's vertical rate and search the horizontal reach disc (plus
        # the current manoeuvre); other vertical rates are tried only when that finds nothing safe.
        extra = [self._limit(v_des, alt_m), v_act, np.zeros(3)] + ([ep.last_cmd] if ep.last_cmd is not None
                                                                  else [])
        cand = self._candidates(v_act, np.array([v_des[2]]), np.stack(extra), alt_m)
        i_des = len(cand) - len(extra)  # the mission's (limited) velocity among the candidates
        d, t, d_end = ramped_closest_approach(p_rel, pred.v_ned_m_s, v_act, cand, cfg.max_accel_m_s2,
                                              cfg.horizon_s)
        ok = np.all(d - radius >= required, axis=1)
        if not np.any(ok):
            vz = vertical_rates(cfg, float(v_des[2]))
            more = self._candidates(v_act, vz[np.abs(vz - v_des[2]) > 1e-9], np.zeros((0, 3)), alt_m)
            d2, t2, e2 = ramped_closest_approach(p_rel, pred.v_ned_m_s, v_act, more, cfg.max_accel_m_s2,
                                                 cfg.horizon_s)
            cand, d, t, d_end = (np.vstack([cand, more]), np.vstack([d, d2]), np.vstack([t, t2]),
                                 np.vstack([d_end, e2]))
            ok = np.all(d - radius >= required, axis=1)
        margin = d - radius[None, :]
        # Fixed for the episode: when hovering it comes from the bearing to the intruder, which swings
        # round as the intruder passes and would otherwise turn "keep right" into a reversal.
        if ep.right_ned is None:
            ep.right_ned = _right_unit(v_des, p_rel, margin)
        lateral = (cand[:, :2] - v_des[:2]) @ ep.right_ned
        if np.any(ok):
            cost = self._cost(cand, v_des, lateral, ep)
            if self._blocked_by_obstacles(pred, margin[i_des]):
                cost += self._go_cost(cand, v_des)
            i = int(np.argmin(np.where(ok, cost, np.inf)))
            reason = _describe(lateral[i], cand[i, 2] - v_des[2], cand[i], v_des)
        else:
            # Nothing keeps every bubble clear: fly the least bad one, and among near-ties the one that
            # leaves the most room at the end of the horizon.
            worst = margin.min(axis=1, initial=np.inf)
            near = worst >= worst.max() - _FALLBACK_TIE_M
            i = int(np.argmax(np.where(near, d_end.min(axis=1, initial=np.inf), -np.inf)))
            reason = f"{INFEASIBLE_REASON}: maximising miss distance"
        if ep.side == 0 and abs(lateral[i]) >= cfg.side_lock_m_s:
            ep.side = 1 if lateral[i] > 0 else -1
        v_cmd = cand[i].copy()
        ep.last_cmd = v_cmd
        sep, ttc = _worst(d[i], t[i], radius, cfg.latency_s)
        return VelocityCommand(t_ns, v_cmd, True, reason, sep, ttc)

    def _candidates(self, v_act: np.ndarray, v_down: np.ndarray, extra: np.ndarray,
                    alt_m: float) -> np.ndarray:
        """The horizontal reach disc around the acting-time velocity at each of the `v_down` rates, plus
        `extra` velocities; each pulled toward the acting-time velocity until reachable within
        reach_time_s, then limited (speed, climb, descent, altitude floor)."""
        cfg = self.config
        h = v_act[:2] + self._offsets_h
        grid = np.column_stack([np.repeat(h, len(v_down), axis=0), np.tile(v_down, len(h))])
        g = np.vstack([grid, extra])
        reach = cfg.max_accel_m_s2 * cfg.reach_time_s
        dv = g - v_act
        n = np.linalg.norm(dv, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(n > reach, reach / n, 1.0)
        return self._limit_many(v_act + dv * s[:, None], alt_m)

    def _limit(self, v: np.ndarray, alt_m: float) -> np.ndarray:
        return self._limit_many(np.asarray(v, dtype=np.float64)[None], alt_m)[0]

    def _limit_many(self, v: np.ndarray, alt_m: float) -> np.ndarray:
        """Speed, climb and descent limits, and the altitude floor (descent that would reach it within
        the horizon is cut; below the floor no descent at all). The floor wins over reachability."""
        cfg = self.config
        out = v.copy()
        hs = np.linalg.norm(out[:, :2], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(hs > cfg.max_speed_m_s, cfg.max_speed_m_s / hs, 1.0)
        out[:, :2] *= scale[:, None]
        descent_max = float(np.clip((alt_m - cfg.min_alt_m) / cfg.horizon_s, 0.0, cfg.max_descent_m_s))
        out[:, 2] = np.clip(out[:, 2], -cfg.max_climb_m_s, descent_max)
        return out

    def _blocked_by_obstacles(self, pred: PredictedTracks, margin_des: np.ndarray) -> bool:
        """Every track that the mission's velocity would bring inside its bubble is an obstacle."""
        threatening = margin_des < self.config.threat_off_margin_m
        speeds = np.linalg.norm(pred.v_ned_m_s[threatening], axis=1)
        return bool(np.any(threatening) and np.all(speeds < self.config.static_speed_m_s))

    def _go_cost(self, cand: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        """Squared shortfall of progress along the mission's horizontal direction, and of horizontal
        speed, below `go_speed_m_s` (or the mission's speed, when faster), times `go_weight`. Zero for a
        hovering mission: there is no direction to make progress in."""
        cfg = self.config
        speed_des = float(np.linalg.norm(v_des[:2]))
        if speed_des < 0.05:
            return np.zeros(len(cand))
        go = max(cfg.go_speed_m_s, speed_des)
        progress = cand[:, :2] @ (v_des[:2] / speed_des)
        speed = np.linalg.norm(cand[:, :2], axis=1)
        return cfg.go_weight * (np.maximum(0.0, go - progress) ** 2 + np.maximum(0.0, go - speed) ** 2)

    def _cost(self, cand: np.ndarray, v_des: np.ndarray, lateral: np.ndarray, ep: _Episode) -> np.ndarray:
        cfg = self.config
        dh = cand[:, :2] - v_des[:2]
        dz = cand[:, 2] - v_des[2]
        cost = np.einsum("ij,ij->i", dh, dh) + cfg.vertical_weight * dz * dz
        if ep.side != 0:
            cost += cfg.side_lock_weight_m_s * np.maximum(0.0, -ep.side * lateral)
        else:
            preferred = 1 if cfg.prefer_right else -1
            cost += cfg.side_weight_m_s * np.maximum(0.0, -preferred * lateral)
        if ep.last_cmd is not None:
            dc = cand - ep.last_cmd
            cost += cfg.smooth_weight * np.einsum("ij,ij->i", dc, dc)
        return cost


def _desired(v_desired_ned: np.ndarray | None, v_now: np.ndarray) -> np.ndarray:
    if v_desired_ned is None:
        return v_now.copy()
    v = np.asarray(v_desired_ned, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        log.warning("desired velocity %r is not a finite 3-vector; using the current velocity", v_desired_ned)
        return v_now.copy()
    return v


def _right_unit(v_des: np.ndarray, p_rel: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """Horizontal unit vector to the right of the reference heading: the desired direction of travel,
    or (when hovering) the direction toward the most threatening track. NED: right of (n, e) is (-e, n)."""
    h = v_des[:2]
    if np.linalg.norm(h) < _MIN_HEADING_SPEED_M_S and len(p_rel):
        k = int(np.argmin(margin.min(axis=0)))
        h = p_rel[k, :2]
    n = np.linalg.norm(h)
    if n < 1e-9:
        h, n = np.array([1.0, 0.0]), 1.0
    h = h / n
    return np.array([-h[1], h[0]])


def _worst(d: np.ndarray, t: np.ndarray, radius: np.ndarray, latency_s: float) -> tuple[float, float]:
    """Smallest miss distance and the CPA time (from the decision, so + latency) of the track with the
    smallest margin."""
    if len(d) == 0:
        return float("inf"), float("inf")
    k = int(np.argmin(d - radius))
    return float(d.min()), float(t[k]) + latency_s


def _describe(lateral: float, dz: float, v: np.ndarray, v_des: np.ndarray) -> str:
    parts = []
    if lateral >= 0.2:
        parts.append("right")
    elif lateral <= -0.2:
        parts.append("left")
    if dz <= -0.2:
        parts.append("climb")
    elif dz >= 0.2:
        parts.append("descend")
    if np.linalg.norm(v[:2]) < np.linalg.norm(v_des[:2]) - 0.2:
        parts.append("slow")
    return "avoid: " + (" ".join(parts) if parts else "hold course")
