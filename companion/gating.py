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
    log N(z_j; H x_i, S_ij) (-inf for a degenerate S), `valid` (n, m) inside the gate.
    Only for the p pairs inside the gate (row-major order of `valid`): `track` and `meas`
    (p,) indices, `innov` (p, 3) = z_j - H x_i, `S_inv` (p, 3, 3).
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
    measurements ``z (m,3), R (m,3,3)``. Pass ``threshold=np.inf`` to keep every pair."""
    innov = z[None, :, :] - x[:, None, :MEAS_DIM]
    S = P[:, None, :MEAS_DIM, :MEAS_DIM] + R[None, :, :, :]
    cof, det = _cofactors_sym3(S)
    ok = det > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        # nu^T adj(S) nu / det(S), with adj(S) = [[A B C] [B D E] [C E F]]
        u, v, w = innov[..., 0], innov[..., 1], innov[..., 2]
        A, B, C, D, E, F = cof
        q = A * u * u + D * v * v + F * w * w + 2.0 * (B * u * v + C * u * w + E * v * w)
        d2 = np.where(ok, q / np.where(ok, det, 1.0), np.inf)
        log_pdf = np.where(ok, -0.5 * (d2 + np.log(np.where(ok, det, 1.0)) + MEAS_DIM * _LOG_2PI), -np.inf)
    valid = ok & (d2 <= threshold)
    track, meas = np.nonzero(valid)
    adj = np.stack([c[track, meas] for c in (A, B, C, B, D, E, C, E, F)], axis=-1).reshape(-1, 3, 3)
    S_inv = adj / det[track, meas][:, None, None]
    return Gating(d2, log_pdf, valid, track, meas, innov[track, meas], S_inv)


def _cofactors_sym3(S: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Cofactors (A, B, C, D, E, F) of the adjugate ``[[A B C] [B D E] [C E F]]`` and the
    determinant of a stack of symmetric 3x3 matrices.

    Much faster than batched LAPACK for hundreds of 3x3 blocks, and only the pairs inside
    the gate ever need the full inverse. Innovation covariances are symmetric positive
    definite by construction (P and R are); a non-positive determinant marks a degenerate
    pair, which `gate` keeps out of the gate.
    """
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return (A, B, C, D, E, F), a * A + b * B + c * C
