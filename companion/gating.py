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
    """Per-pair quantities for n tracks and m measurements.

    `innov` (n, m, 3) z_j - H x_i; `S` and `S_inv` (n, m, 3, 3); `d2` (n, m) squared
    Mahalanobis distance; `log_pdf` (n, m) log N(z_j; H x_i, S_ij); `valid` (n, m) bool,
    inside the gate.
    """

    innov: np.ndarray
    S: np.ndarray
    S_inv: np.ndarray
    d2: np.ndarray
    log_pdf: np.ndarray
    valid: np.ndarray


def gate(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray, threshold: float) -> Gating:
    """Innovations, likelihoods and the gate mask of tracks ``x (n,6), P (n,6,6)`` against
    measurements ``z (m,3), R (m,3,3)``."""
    n, m = len(x), len(z)
    if n == 0 or m == 0:
        e2 = np.zeros((n, m))
        e4 = np.zeros((n, m, MEAS_DIM, MEAS_DIM))
        return Gating(np.zeros((n, m, MEAS_DIM)), e4, e4.copy(), e2, e2.copy(), e2.astype(bool))
    innov = z[None, :, :] - x[:, None, :MEAS_DIM]
    S = P[:, None, :MEAS_DIM, :MEAS_DIM] + R[None, :, :, :]
    S_inv = np.linalg.inv(S)
    d2 = np.einsum("nmi,nmij,nmj->nm", innov, S_inv, innov)
    _, logdet = np.linalg.slogdet(S)
    log_pdf = -0.5 * (d2 + logdet + MEAS_DIM * _LOG_2PI)
    return Gating(innov, S, S_inv, d2, log_pdf, d2 <= threshold)
