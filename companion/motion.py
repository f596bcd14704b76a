"""Constant-velocity motion model in local NED (white-noise acceleration).

State order is ``[pN, pE, pD, vN, vE, vD]`` (positions first, as in `companion.types.Track`).
The process noise is the discretised *continuous* white-noise acceleration model with
spectral density ``q`` [m^2/s^3] on each axis independently (filterpy's
``Q_continuous_white_noise``; the same model as Stone Soup's ``ConstantVelocity``):
per axis ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from filterpy.common import Q_continuous_white_noise

STATE_DIM = 6
POS = slice(0, 3)
VEL = slice(3, 6)


def cv_transition(dt_s: float) -> np.ndarray:
    """F(dt) for ``[p, v]``: p' = p + v dt, v' = v."""
    F = np.eye(STATE_DIM)
    F[0, 3] = F[1, 4] = F[2, 5] = dt_s
    return F


@lru_cache(maxsize=64)
def _process_noise_cached(dt_s: float, q: float) -> np.ndarray:
    # order_by_dim=False interleaves as [x y z x' y' z'], which is our state order.
    Q = Q_continuous_white_noise(dim=2, dt=dt_s, spectral_density=q, block_size=3, order_by_dim=False)
    Q = np.asarray(Q, dtype=np.float64)
    Q.setflags(write=False)
    return Q


def cv_process_noise(dt_s: float, q: float) -> np.ndarray:
    """Q(dt) of the continuous white-noise acceleration model, spectral density `q` per axis.

    Cached because a camera runs at a fixed rate, so the same dt comes back every frame.
    """
    return _process_noise_cached(float(dt_s), float(q))


def predict(x: np.ndarray, P: np.ndarray, dt_s: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Predict a stack of states ``x (n, 6)`` and covariances ``P (n, 6, 6)`` by `dt_s` seconds.

    Assumes all tracks share the same dt (they are all predicted to the frame time).
    """
    if dt_s < 0:
        raise ValueError(f"cannot predict backwards in time (dt={dt_s} s)")
    if dt_s == 0 or len(x) == 0:
        return x.copy(), P.copy()
    F = cv_transition(dt_s)
    x_pred = x @ F.T
    P_pred = F @ P @ F.T + cv_process_noise(dt_s, q)
    return x_pred, P_pred
