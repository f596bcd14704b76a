"""Separation bookkeeping for encounter summaries: host vs intruders over time.

Positions are sampled (host from telemetry, intruders from the scenario at the same scenario
time). Between two samples both are taken to move linearly, and the minimum distance over
each segment is solved exactly, so a fast pass between samples is not missed.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np


def segment_min_distance(d0: np.ndarray, d1: np.ndarray) -> tuple[float, float]:
    """Minimum of |d0 + a (d1 - d0)| over a in [0, 1]; returns (distance, a)."""
    dd = d1 - d0
    den = float(dd @ dd)
    a = 0.0 if den <= 0.0 else float(np.clip(-(d0 @ dd) / den, 0.0, 1.0))
    return float(np.linalg.norm(d0 + a * dd)), a


@dataclass
class SeparationMonitor:
    """Accumulates host and intruder positions (NED) and the minimum centre separation."""

    samples_t_s: list[float] = field(default_factory=list)
    host_ned_m: list[np.ndarray] = field(default_factory=list)
    intruders_ned_m: list[np.ndarray] = field(default_factory=list)
    min_separation_m: float = float("inf")
    min_t_s: float = float("nan")
    min_intruder: int = -1
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, t_s: float, host_ned_m: np.ndarray, intruders_ned_m: np.ndarray) -> None:
        host = np.asarray(host_ned_m, dtype=np.float64)
        intr = np.asarray(intruders_ned_m, dtype=np.float64).reshape(-1, 3)
        with self._lock:
            if self.samples_t_s and t_s <= self.samples_t_s[-1]:
                return
            if self.samples_t_s and intr.shape == self.intruders_ned_m[-1].shape:
                h0, i0, t0 = self.host_ned_m[-1], self.intruders_ned_m[-1], self.samples_t_s[-1]
                for k in range(intr.shape[0]):
                    d, a = segment_min_distance(i0[k] - h0, intr[k] - host)
                    if d < self.min_separation_m:
                        self.min_separation_m, self.min_t_s = d, t0 + a * (t_s - t0)
                        self.min_intruder = k
            elif intr.shape[0]:
                d = np.linalg.norm(intr - host, axis=1)
                k = int(np.argmin(d))
                if d[k] < self.min_separation_m:
                    self.min_separation_m, self.min_t_s, self.min_intruder = float(d[k]), t_s, k
            self.samples_t_s.append(float(t_s))
            self.host_ned_m.append(host)
            self.intruders_ned_m.append(intr)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            if not self.samples_t_s:
                return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 0, 3))
            return (np.asarray(self.samples_t_s), np.stack(self.host_ned_m),
                    np.stack(self.intruders_ned_m))

    def closest_points(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(host, intruder) NED positions at the minimum separation, interpolated."""
        t, host, intr = self.arrays()
        if t.size == 0 or self.min_intruder < 0:
            return None
        h = np.array([np.interp(self.min_t_s, t, host[:, j]) for j in range(3)])
        i = np.array([np.interp(self.min_t_s, t, intr[:, self.min_intruder, j]) for j in range(3)])
        return h, i


def plot_top_down(monitor: SeparationMonitor, path: str, *, title: str = "",
                  safety_radius_m: float = 2.0) -> None:
    """Top-down (East right, North up) PNG of both trajectories, closest approach marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, host, intr = monitor.arrays()
    fig, ax = plt.subplots(figsize=(6, 7), dpi=110)
    if t.size:
        ax.plot(host[:, 1], host[:, 0], "-", color="tab:blue", label="host")
        ax.plot(host[0, 1], host[0, 0], "o", color="tab:blue")
        for k in range(intr.shape[1]):
            ax.plot(intr[:, k, 1], intr[:, k, 0], "-", color="tab:red",
                    label="intruder" if k == 0 else None)
            ax.plot(intr[0, k, 1], intr[0, k, 0], "o", color="tab:red")
    cp = monitor.closest_points()
    if cp is not None:
        h, i = cp
        ax.plot([h[1], i[1]], [h[0], i[0]], "k--", lw=1)
        ax.add_patch(plt.Circle((h[1], h[0]), safety_radius_m, fill=False, color="tab:orange",
                                ls=":", label=f"safety radius {safety_radius_m:g} m"))
        ax.annotate(f"closest {monitor.min_separation_m:.2f} m at t={monitor.min_t_s:.1f} s",
                    xy=(h[1], h[0]), xytext=(10, -20), textcoords="offset points")
    ax.set_xlabel("East [m]")
    ax.set_ylabel("North [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
