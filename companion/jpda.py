"""Joint probabilistic data association (JPDA) for position measurements.

One job per function, in the order the tracker calls them:

1. `hypothesis_log_weights`: single-target likelihood ratios, Stone Soup's PDAHypothesiser
   convention: missed detection ``1 - P_D P_G``; measurement j inside the gate
   ``P_D N(z_j; H x, S) / lambda`` (lambda = clutter spatial density, 1/m^3); outside the
   gate impossible.
2. `clusters`: tracks that share a gated measurement, transitively (connected components
   of the track-measurement gate graph). Joint events factor over clusters, so marginals
   computed per cluster are exact for the whole scene.
3. `marginals`: association probabilities ``beta (n, m + 1)``, column 0 = missed detection.
   Single-track clusters use the closed PDA form (exact there), all at once. Multi-track
   clusters enumerate every feasible joint event (each measurement used by at most one
   track) and sum their normalised weights: depth-first in plain Python for small clusters
   (at most 4096 candidate events), breadth-first in numpy log space for larger ones.

   Approximation past the bound: when a cluster would have more than ``max_joint_events``
   feasible joint events (or more than 62 gated measurements, the width of the bitmask that
   marks used measurements), it falls back to per-track independent PDA probabilities (the
   tracks in that cluster then ignore the one-measurement-one-track constraint). The number
   of clusters that fell back is returned so callers can log it.
4. `mixture_update`: the JPDA posterior, each track's Gaussian mixture over its
   hypotheses (missed detection = the prediction; measurement j = the Kalman update with
   that measurement's own R) reduced to one Gaussian by moment matching.

All inputs are stacks of numpy arrays; no track objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.gating import MEAS_DIM, Gating, gate, gate_threshold

_MAX_BITMASK_MEAS = 62
STATE = 6  # [pN pE pD vN vE vD]


def hypothesis_log_weights(gating: Gating, p_detect: float, p_gate: float,
                           clutter_density: float) -> tuple[float, np.ndarray]:
    """Log weights of the single-target hypotheses.

    Returns ``(log_miss, log_det)``: `log_miss` is ``log(1 - P_D P_G)`` (the same for every
    track) and `log_det (n, m)` is ``log(P_D N(z_j; H x_i, S_ij) / lambda)`` inside the gate
    and ``-inf`` outside. Assumes ``0 < P_D P_G < 1`` and ``lambda > 0``.
    """
    if not (0.0 < p_detect <= 1.0 and 0.0 < p_gate < 1.0):
        raise ValueError(f"need 0 < P_D <= 1 and 0 < P_G < 1, got {p_detect}, {p_gate}")
    if not clutter_density > 0.0:
        raise ValueError(f"clutter density must be > 0, got {clutter_density}")
    log_miss = float(np.log1p(-p_detect * p_gate))
    log_det = np.where(gating.valid, gating.log_pdf + np.log(p_detect / clutter_density), -np.inf)
    return log_miss, log_det


def clusters(valid: np.ndarray) -> list[np.ndarray]:
    """Track index arrays of the connected components of the gate graph (n, m) that hold
    two or more tracks.

    Every other track is a singleton cluster (no gated measurement, or none that another
    track gates): the usual case for well-separated drones, found vectorised. The rest are
    joined by union-find over the shared measurements.
    """
    shared = np.flatnonzero(valid.sum(axis=0) > 1)
    if len(shared) == 0:
        return []
    parent: dict[int, int] = {}

    def root(i: int) -> int:
        parent.setdefault(i, i)
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    # one nonzero call for all shared columns: (column, track) pairs, column-major
    cols, tracks = np.nonzero(valid[:, shared].T)
    r0 = -1
    prev_col = -1
    for c, i in zip(cols.tolist(), tracks.tolist(), strict=True):
        if c != prev_col:  # first track of this measurement's column
            prev_col, r0 = c, root(i)
        else:
            parent[root(i)] = r0
    groups: dict[int, list[int]] = {}
    for i in sorted(parent):
        groups.setdefault(root(i), []).append(i)
    return [np.array(g) for g in groups.values()]


def pda_marginals(log_miss: float, log_det: np.ndarray) -> np.ndarray:
    """Per-track independent association probabilities ``(n, m + 1)`` (PDA)."""
    n = log_det.shape[0]
    logw = np.concatenate([np.full((n, 1), log_miss), log_det], axis=1)
    logw -= logw.max(axis=1, keepdims=True)
    w = np.exp(logw)
    return w / w.sum(axis=1, keepdims=True)


_SMALL_PRODUCT = 4096  # below this many candidate events a plain depth-first walk is fastest

Options = list[tuple[int, float]]  # (measurement column, log weight) of one track's detections


def _exact_small(log_miss: float, log_det: np.ndarray) -> np.ndarray:
    """Exact marginals ``(k, m_c + 1)`` of one small cluster given as a dense array."""
    k, m_c = log_det.shape
    opts = [[(j, lw) for j, lw in enumerate(row) if lw != -math.inf] for row in log_det.tolist()]
    beta = np.zeros((k, m_c + 1))
    for t, probs in enumerate(_walk_events(log_miss, opts)):
        for col, pr in probs.items():
            beta[t, col] = pr
    return beta


def _walk_events(log_miss: float, opts: list[Options]) -> list[dict[int, float]]:
    """Depth-first enumeration of the feasible joint events of a small cluster.

    `opts[t]` lists track t's gated measurements (any integer ids below 63) with their log
    weights. Returns, per track, ``{0: P(missed), j + 1: P(track takes j)}``. Each track's
    weights are scaled by its own largest one (a common factor of every joint event, so the
    marginals are unchanged) to keep the products in range without logs.
    """
    k = len(opts)
    lin: list[list[tuple[int, float]]] = []
    for row in opts:
        top = max([log_miss] + [lw for _, lw in row])
        lin.append([(-1, math.exp(log_miss - top))] + [(j, math.exp(lw - top)) for j, lw in row])
    acc: list[dict[int, float]] = [{} for _ in range(k)]
    chosen = [0] * k

    def walk(t: int, used: int, w: float) -> float:
        if t == k:
            for tt in range(k):
                col = chosen[tt] + 1
                acc[tt][col] = acc[tt].get(col, 0.0) + w
            return w
        total = 0.0
        for j, wj in lin[t]:
            if j >= 0 and used >> j & 1:
                continue
            chosen[t] = j
            total += walk(t + 1, used | (1 << j) if j >= 0 else used, w * wj)
        return total

    total = walk(0, 0, 1.0)
    return [{col: v / total for col, v in a.items()} for a in acc]


def _exact_vectorised(log_miss: float, log_det: np.ndarray, max_events: int) -> np.ndarray | None:
    """Breadth-first enumeration in log space for larger clusters; None past `max_events`.

    Builds the feasible events track by track; a bitmask per event marks the measurements
    already taken so an extension that reuses one is dropped at once.
    """
    k, m_c = log_det.shape
    choice = np.zeros((1, 0), dtype=np.int64)  # -1 = missed, else local measurement index
    used = np.zeros(1, dtype=np.int64)
    logw = np.zeros(1)
    for t in range(k):
        opts = np.flatnonzero(np.isfinite(log_det[t]))
        parts_c = [np.column_stack([choice, np.full(len(choice), -1)])]
        parts_u, parts_w = [used], [logw + log_miss]
        for j in opts:
            bit = np.int64(1) << np.int64(j)
            free = (used & bit) == 0
            if not free.any():
                continue
            parts_c.append(np.column_stack([choice[free], np.full(int(free.sum()), j)]))
            parts_u.append(used[free] | bit)
            parts_w.append(logw[free] + log_det[t, j])
        choice = np.concatenate(parts_c)
        used = np.concatenate(parts_u)
        logw = np.concatenate(parts_w)
        if len(choice) > max_events:
            return None
    w = np.exp(logw - logw.max())
    w /= w.sum()
    beta = np.zeros((k, m_c + 1))
    for t in range(k):
        beta[t] = np.bincount(choice[:, t] + 1, weights=w, minlength=m_c + 1)
    return beta


@dataclass(frozen=True)
class Association:
    """Marginal association probabilities ``beta (n, m + 1)`` (column 0 = missed
    detection), the number of clusters (singletons included) and how many multi-track
    clusters fell back to per-track PDA."""

    beta: np.ndarray
    n_clusters: int
    n_fallback: int


def marginals(log_miss: float, log_det: np.ndarray, valid: np.ndarray,
              max_joint_events: int = 20_000) -> Association:
    """JPDA marginal association probabilities, exact per cluster up to `max_joint_events`
    feasible joint events (see the module docstring for the fallback past it)."""
    n, m = log_det.shape
    beta = pda_marginals(log_miss, log_det) if n else np.zeros((0, m + 1))
    groups = clusters(valid) if n else []
    n_fallback = 0
    if groups:
        # plain Python lists: clusters are small, and numpy calls per cluster would dominate
        ti, mj = np.nonzero(valid)
        opts: list[Options] = [[] for _ in range(n)]
        for i, j, lw in zip(ti.tolist(), mj.tolist(), log_det[ti, mj].tolist(), strict=True):
            opts[i].append((j, lw))
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        for members in groups:
            mem = members.tolist()
            cluster = _cluster_marginals(log_miss, [opts[i] for i in mem], max_joint_events)
            if cluster is None:
                n_fallback += 1
                continue
            for i, probs in zip(mem, cluster, strict=True):
                rows += [i] * len(probs)
                cols += list(probs)
                vals += list(probs.values())
        touched = sorted(set(rows))
        beta[touched] = 0.0
        beta[rows, cols] = vals
    n_singletons = n - sum(len(g) for g in groups)
    return Association(beta, n_singletons + len(groups), n_fallback)


def _cluster_marginals(log_miss: float, opts: list[Options],
                       max_events: int) -> list[dict[int, float]] | None:
    """Exact marginals of one cluster (``{0: missed, j + 1: measurement j}`` per track), or
    None past `max_events` feasible joint events or 62 distinct measurements."""
    meas = sorted({j for row in opts for j, _ in row})
    if len(meas) > _MAX_BITMASK_MEAS:
        return None
    local = {j: c for c, j in enumerate(meas)}  # bitmask positions
    local_opts = [[(local[j], lw) for j, lw in row] for row in opts]
    if math.prod(len(row) + 1 for row in opts) <= min(_SMALL_PRODUCT, max_events):
        probs = _walk_events(log_miss, local_opts)
    else:
        dense = np.full((len(opts), len(meas)), -np.inf)
        for t, row in enumerate(local_opts):
            for c, lw in row:
                dense[t, c] = lw
        exact = _exact_vectorised(log_miss, dense, max_events)
        if exact is None:
            return None
        probs = [{c: float(pr) for c, pr in enumerate(row) if pr > 0.0} for row in exact]
    # local column c + 1 back to global measurement column meas[c] + 1
    return [{(0 if c == 0 else meas[c - 1] + 1): pr for c, pr in p.items()} for p in probs]


def mixture_update(x: np.ndarray, P: np.ndarray, gating: Gating,
                   beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched posterior of each track's hypothesis mixture.

    ``x (n,6), P (n,6,6)`` are the predictions, `beta (n, m+1)` the association
    probabilities (rows sum to 1; zero outside the gate). Component j of track i is the
    Kalman update ``x_ij = x_i + K_ij nu_ij``, ``P_ij = P_i - K_ij S_ij K_ij^T`` with
    ``K_ij = P_i H^T S_ij^-1``; the missed-detection component is the prediction. Returns
    ``sum_h b_h x_h`` and ``sum_h b_h (P_h + (x_h - xbar)(x_h - xbar)^T)``. Only the pairs
    inside the gate are computed.
    """
    n = len(x)
    ti, mj = gating.track, gating.meas
    if n == 0 or len(ti) == 0:
        return x.copy(), P.copy()
    p = len(ti)
    PHt = P[:, :, :MEAS_DIM]  # P H^T for H = [I 0]
    K = PHt[ti] @ gating.S_inv  # (p, 6, 3)
    dx = (K @ gating.innov[:, :, None])[:, :, 0]  # x_ij - x_i
    W = np.zeros((n, p))
    W[ti, np.arange(p)] = beta[ti, mj + 1]  # each track's weights over its gated pairs
    mean_shift = W @ dx
    # sum_j b_j K_j S_j K_j^T == (sum_j b_j K_j) H P, because K_j S_j = P H^T
    # (weighted sums over pairs as one matrix product each: cheaper than einsum at these sizes)
    gain_term = (W @ K.reshape(p, -1)).reshape(n, STATE, MEAS_DIM) @ np.swapaxes(PHt, 1, 2)
    # spread of the components about the mean; the missed component has dx = 0 and
    # sum_h b_h = 1, so sum_h b_h dx_h dx_h^T - mean_shift mean_shift^T
    outer = (dx[:, :, None] * dx[:, None, :]).reshape(p, -1)
    spread = (W @ outer).reshape(n, STATE, STATE) - mean_shift[:, :, None] * mean_shift[:, None, :]
    P_post = P - gain_term + spread
    return x + mean_shift, 0.5 * (P_post + np.swapaxes(P_post, 1, 2))


@dataclass(frozen=True)
class JpdaUpdate:
    """Posterior of a JPDA step: ``x (n,6), P (n,6,6)``, the association and the gate mask
    ``valid (n, m)``."""

    x: np.ndarray
    P: np.ndarray
    association: Association
    valid: np.ndarray


def update(x_pred: np.ndarray, P_pred: np.ndarray, z: np.ndarray, R: np.ndarray, *, p_detect: float,
           p_gate: float, clutter_density: float, max_joint_events: int = 20_000) -> JpdaUpdate:
    """One JPDA measurement update of predicted tracks against measurements ``z (m,3)``
    with covariances ``R (m,3,3)``: gate, weigh, associate, moment-match."""
    g = gate(x_pred, P_pred, z, R, gate_threshold(p_gate))
    log_miss, log_det = hypothesis_log_weights(g, p_detect, p_gate, clutter_density)
    assoc = marginals(log_miss, log_det, g.valid, max_joint_events)
    x, P = mixture_update(x_pred, P_pred, g, assoc.beta)
    return JpdaUpdate(x, P, assoc, g.valid)
