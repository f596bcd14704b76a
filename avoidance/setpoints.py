"""Setpoints still in flight: which velocity the autopilot follows between now and the acting time.

A setpoint decided at `t_issue_ns` (the capture time of the data behind it) acts at
`t_issue_ns + latency`. So over [now, now + latency] the vehicle still follows setpoints decided
during the last latency window, and a planner that assumed "constant velocity until my command
acts" would be surprised every step. This keeps those setpoints and replays them through the same
acceleration-limited model the planner uses (`avoidance.prediction.ramp_state`).
"""

from __future__ import annotations

import numpy as np

from avoidance.prediction import ramp_state

# 0.25 s of latency at 30 Hz holds 8; this only bounds work and memory under odd callers.
_MAX_ITEMS = 64


class SetpointsInFlight:
    """Recent (t_issue_ns, v_setpoint_ned) pairs, oldest first. Pure bookkeeping, no clock."""

    def __init__(self, latency_ns: int) -> None:
        if latency_ns < 0:
            raise ValueError("latency_ns must be >= 0")
        self.latency_ns = int(latency_ns)
        self._items: list[tuple[int, np.ndarray]] = []

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        self._items.clear()

    def record(self, t_issue_ns: int, v_setpoint_ned: np.ndarray) -> None:
        """Remember what the autopilot was asked to fly (our override or the mission's velocity)."""
        if self._items and t_issue_ns < self._items[-1][0]:
            self._items.clear()  # time went backwards (replay restart): nothing older is meaningful
        self._items.append((int(t_issue_ns), np.array(v_setpoint_ned, dtype=np.float64)))
        if len(self._items) > _MAX_ITEMS:
            # Faster than any real decision rate: forget the oldest rather than grow without bound.
            del self._items[0]

    def in_force(self, t_ns: int, default_ned: np.ndarray) -> np.ndarray:
        """The setpoint acting at `t_ns`: the newest one issued at or before t_ns - latency."""
        v = np.asarray(default_ned, dtype=np.float64)
        for t_i, v_i in self._items:
            if t_i + self.latency_ns <= t_ns:
                v = v_i
            else:
                break
        return v

    def host_at(self, p_ned_m: np.ndarray, v_ned_m_s: np.ndarray, t_from_ns: int, t_to_ns: int,
                accel_m_s2: float, default_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Host state at `t_to_ns` from its state at `t_from_ns`, following the setpoints in force.

        `default_ned` stands for whatever acted before the oldest remembered setpoint (the mission).
        """
        self._prune(t_from_ns)
        p, v = np.asarray(p_ned_m, dtype=np.float64), np.asarray(v_ned_m_s, dtype=np.float64)
        target = self.in_force(t_from_ns, default_ned)
        t = t_from_ns
        for t_i, v_i in self._items:
            s = t_i + self.latency_ns
            if s <= t_from_ns:
                continue
            if s >= t_to_ns:
                break
            p, v = ramp_state(p, v, target, accel_m_s2, (s - t) * 1e-9)
            t, target = s, v_i
        return ramp_state(p, v, target, accel_m_s2, (t_to_ns - t) * 1e-9)

    def _prune(self, t_ns: int) -> None:
        # Keep the one in force at t_ns and everything newer.
        while len(self._items) >= 2 and self._items[1][0] + self.latency_ns <= t_ns:
            self._items.pop(0)
