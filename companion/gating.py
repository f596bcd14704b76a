"""Measurement prediction and chi-square gating for a stack of tracks against a set of
position measurements, all vectorised over (track, measurement) pairs.

Assumes a linear position measurement ``z = H x + w`` with ``H = [I3 0]`` and each
measurement carrying its own noise covariance ``R_j`` (stereo noise grows with range, so
no two measurements share one). The innovation covariance is therefore per pair:
``S_ij = H P_i H^T + R_j``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import gammaincinv

MEAS_DIM = 3
_LOG_2PI = float(np.log(2.0 * np.pi))


@lru_cache(maxsize=32)
def gate_threshold(p_gate: float, dim: int = MEAS_DIM) -> float:
    """Squared-Mahalanobis gate: the `p_gate` quantile of chi-square with `dim` degrees of
    freedom (chi2.ppf(p, k) == 2 * gammaincinv(k / 2, p))."""
    if not 0.0 < p_gate < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {p_gate}")
    return float(2.0 * gammaincinv(dim / 2.0, p_gate))


@dataclass(frozen=True)
class Gating:
    """Gate of n tracks against m measurements.

    Dense over all pairs: `d2` (n, m) squared Mahalanobis distance, `log_pdf` (n, m)
    log N(z_j; H x_i, S_ij), `valid` (n, m) inside the gate. `d2` and `log_pdf` are exact for
    every pair that passed the coarse test (see `gate`); pairs it proved to lie outside the
    gate, and pairs with a degenerate S, hold +inf and -inf. Only for the p pairs inside the
    gate (row-major order of `valid`): `track` and `meas` (p,) indices, `innov` (p, 3) =
    z_j - H x_i, `S_inv` (p, 3, 3).
    """

    d2: np.ndarray
    log_pdf: np.ndarray
    valid: np.ndarray
    track: np.ndarray
    meas: np.ndarray
    innov: np.ndarray
    S_inv: np.ndarray


def gate(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray, threshold: float) -> Gating:
    """Innovations, likelihoods and the gate of tracks ``x (n,6), P (n,6,6)`` against
    measurements ``z (m,3), R (m,3,3)``. Pass ``threshold=np.inf`` to keep every pair.

    A coarse test first drops pairs that cannot be inside the gate: the largest eigenvalue
    of S is at most its trace, so ``d2 >= |nu|^2 / tr(S)`` and ``|nu|^2 > threshold tr(S)``
    means outside. The exact test then runs on the few pairs left (most pairs of a scene
    are far apart), which is what keeps a 16-target update cheap.
    """
    n, m = len(x), len(z)
    nu = z[None, :, :] - x[:, None, :MEAS_DIM]  # (n, m, 3)
    if np.isfinite(threshold):
        tr_p = P[:, _DIAG, _DIAG].sum(axis=1)
        tr_r = R[:, _DIAG, _DIAG].sum(axis=1)
        cand = (nu * nu).sum(axis=2) <= threshold * (tr_p[:, None] + tr_r[None, :])
    else:
        cand = np.ones((n, m), dtype=bool)
    ci, cj = np.nonzero(cand)
    # the six distinct entries of each candidate S_ij = P_i + R_j, one column per entry:
    # entry-wise cofactors are far cheaper than batched LAPACK for 3x3 blocks
    S6 = (P[ci[:, None], _ROWS, _COLS] + R[cj[:, None], _ROWS, _COLS]).T  # (6, c)
    cof, det = _cofactors_sym3(*S6)
    u, v, w = nu[ci, cj].T
    A, B, C, D, E, F = cof
    ok = det > 0.0
    safe_det = np.where(ok, det, 1.0)
    # nu^T adj(S) nu / det(S), with adj(S) = [[A B C] [B D E] [C E F]]
    q = A * u * u + D * v * v + F * w * w + 2.0 * (B * u * v + C * u * w + E * v * w)
    d2_c = np.where(ok, q / safe_det, np.inf)
    log_pdf_c = np.where(ok, -0.5 * (d2_c + np.log(safe_det) + MEAS_DIM * _LOG_2PI), -np.inf)
    inside = ok & (d2_c <= threshold)
    d2 = np.full((n, m), np.inf)
    log_pdf = np.full((n, m), -np.inf)
    valid = np.zeros((n, m), dtype=bool)
    d2[ci, cj], log_pdf[ci, cj], valid[ci, cj] = d2_c, log_pdf_c, inside
    # candidates are in row-major order, so the gated pairs are too
    cof_p = np.stack([A, B, C, D, E, F, det])[:, inside]  # (7, p)
    adj = cof_p[_ADJ_FROM_COF].T.reshape(-1, MEAS_DIM, MEAS_DIM)
    innov = np.stack([u, v, w])[:, inside].T
    return Gating(d2, log_pdf, valid, ci[inside], cj[inside], innov, adj / cof_p[6][:, None, None])


_DIAG = np.arange(MEAS_DIM)
_ROWS = np.array([0, 0, 0, 1, 1, 2])  # upper triangle a b c / d e / f
_COLS = np.array([0, 1, 2, 1, 2, 2])
_ADJ_FROM_COF = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])  # [[A B C] [B D E] [C E F]] row-major


def _cofactors_sym3(a, b, c, d, e, f) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Cofactors (A, B, C, D, E, F) of the adjugate ``[[A B C] [B D E] [C E F]]`` and the
    determinant of symmetric 3x3 matrices ``[[a b c] [b d e] [c e f]]`` given entry-wise.

    Much faster than batched LAPACK for hundreds of 3x3 blocks, and only the pairs inside
    the gate ever need the full inverse. Innovation covariances are symmetric positive
    definite by construction (P and R are); a non-positive determinant marks a degenerate
    pair, which `gate` keeps out of the gate.
    """
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return (A, B, C, D, E, F), a * A + b * B + c * C
