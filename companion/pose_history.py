"""Recent host poses in local NED, for stamping depth frames with the pose at capture.

Position (LOCAL_POSITION_NED) and attitude (ATTITUDE / ATTITUDE_QUATERNION) arrive as two
separate streams at different rates, so they are kept as two time-sorted rings and combined
on demand: `pose_at(t)` interpolates each stream at `t` (linear in position, slerp in
attitude, as `companion.frames.interpolate_pose` does) and joins the two.

Assumptions, stated once:
- Stamps are companion-clock nanoseconds (autopilot time already mapped, see
  `companion.mavlink_link.BootClockMapper`). Small reordering is tolerated (samples are
  inserted in order); a sample more than `reset_after_backstep_ns` older than the newest
  one means the clock mapping was reset (autopilot reboot), and that stream starts afresh.
- Interpolation across a gap longer than `max_gap_ns` (link drop-out) is refused: None.
- Extrapolation past the newest sample of a stream is allowed for at most
  `max_extrapolation_ns` (default 100 ms, about one camera-to-telemetry lag): position
  with the last measured velocity (or the last two samples' slope), attitude by continuing
  the rotation between the last two attitude samples. Before the oldest kept sample: None.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Sequence

import numpy as np

from companion.frames import R_from_quat, quat_from_R, slerp
from companion.types import Pose

DEFAULT_WINDOW_NS = 10_000_000_000
DEFAULT_MAX_EXTRAPOLATION_NS = 100_000_000
DEFAULT_MAX_GAP_NS = 500_000_000


class _Stream:
    """One time-sorted ring of vector samples (not thread-safe; PoseHistory locks)."""

    def __init__(self, window_ns: int, max_len: int, reset_after_backstep_ns: int) -> None:
        self.t: list[int] = []
        self.x: list[np.ndarray] = []
        self.v: list[np.ndarray | None] = []
        self._window_ns = window_ns
        self._max_len = max_len
        self._backstep_ns = reset_after_backstep_ns

    def add(self, t_ns: int, x: np.ndarray, v: np.ndarray | None = None) -> None:
        if self.t and t_ns < self.t[-1] - self._backstep_ns:
            self.clear()
        i = bisect.bisect_right(self.t, t_ns)
        if i > 0 and self.t[i - 1] == t_ns:
            self.x[i - 1], self.v[i - 1] = x, v  # same stamp: the newer value wins
            return
        self.t.insert(i, t_ns)
        self.x.insert(i, x)
        self.v.insert(i, v)
        self._trim()

    def clear(self) -> None:
        self.t.clear()
        self.x.clear()
        self.v.clear()

    def _trim(self) -> None:
        cut = bisect.bisect_left(self.t, self.t[-1] - self._window_ns)
        cut = max(cut, len(self.t) - self._max_len)
        if cut > 0:
            del self.t[:cut], self.x[:cut], self.v[:cut]

    def bracket(self, t_ns: int) -> tuple[int, int] | None:
        """Indices (i0, i1) with t[i0] <= t_ns <= t[i1]; i0 == i1 on an exact hit."""
        i = bisect.bisect_left(self.t, t_ns)
        if i < len(self.t) and self.t[i] == t_ns:
            return i, i
        if i == 0 or i == len(self.t):
            return None
        return i - 1, i


class PoseHistory:
    """Thread-safe bounded history of host position and attitude in local NED.

    Keyword-only configuration: `window_ns` (how far back poses are kept, default 10 s),
    `max_len` (samples per stream), `max_extrapolation_ns` (default 100 ms) and `max_gap_ns`
    (largest gap between two samples that is still interpolated, default 0.5 s).
    """

    def __init__(self, *, window_ns: int = DEFAULT_WINDOW_NS, max_len: int = 4096,
                 max_extrapolation_ns: int = DEFAULT_MAX_EXTRAPOLATION_NS,
                 max_gap_ns: int = DEFAULT_MAX_GAP_NS,
                 reset_after_backstep_ns: int = 1_000_000_000) -> None:
        if window_ns <= 0 or max_len < 2:
            raise ValueError("PoseHistory needs window_ns > 0 and max_len >= 2")
        self._lock = threading.Lock()
        self._pos = _Stream(window_ns, max_len, reset_after_backstep_ns)
        self._att = _Stream(window_ns, max_len, reset_after_backstep_ns)
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self.max_gap_ns = int(max_gap_ns)

    # ---- input -------------------------------------------------------------------------
    def add_position(self, t_ns: int, p_ned_m: Sequence[float] | np.ndarray,
                     v_ned_m_s: Sequence[float] | np.ndarray | None = None) -> None:
        """One LOCAL_POSITION_NED sample (velocity optional, used only to extrapolate)."""
        p = _finite_vec(p_ned_m, 3, "p_ned_m")
        v = None if v_ned_m_s is None else _finite_vec(v_ned_m_s, 3, "v_ned_m_s")
        with self._lock:
            self._pos.add(int(t_ns), p, v)

    def add_attitude(self, t_ns: int, R_ned_body: np.ndarray) -> None:
        """One attitude sample as a body->NED rotation matrix."""
        R = np.asarray(R_ned_body, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"R_ned_body must be a finite 3x3 matrix, got shape {R.shape}")
        q = quat_from_R(R)
        with self._lock:
            self._att.add(int(t_ns), q)

    def add_attitude_quat(self, t_ns: int, q_wxyz: Sequence[float] | np.ndarray) -> None:
        """One attitude sample as a body->NED unit quaternion [w, x, y, z]."""
        q = _finite_vec(q_wxyz, 4, "q_wxyz")
        n = float(np.linalg.norm(q))
        if n < 1e-6:
            raise ValueError(f"q_wxyz must be non-zero, got {q_wxyz!r}")
        with self._lock:
            self._att.add(int(t_ns), q / n)

    def add_pose(self, pose: Pose, v_ned_m_s: np.ndarray | None = None) -> None:
        """Position and attitude measured together (e.g. ODOMETRY)."""
        self.add_position(pose.t_ns, pose.p_ned_m, v_ned_m_s)
        self.add_attitude(pose.t_ns, pose.R_ned_body)

    def clear(self) -> None:
        with self._lock:
            self._pos.clear()
            self._att.clear()

    # ---- queries -----------------------------------------------------------------------
    def span_ns(self) -> tuple[int, int] | None:
        """(oldest, newest) stamps at which both streams have data, or None."""
        with self._lock:
            if not self._pos.t or not self._att.t:
                return None
            t0 = max(self._pos.t[0], self._att.t[0])
            t1 = min(self._pos.t[-1], self._att.t[-1])
            return (t0, t1) if t0 <= t1 else None

    def latest(self) -> Pose | None:
        """The pose at the newest stamp at which both streams can answer."""
        with self._lock:
            if not self._pos.t or not self._att.t:
                return None
            t = max(self._pos.t[-1], self._att.t[-1])
        return self.pose_at(t)

    def pose_at(self, t_ns: int) -> Pose | None:
        """Host pose at `t_ns`, or None when `t_ns` is outside what the history can answer."""
        t_ns = int(t_ns)
        with self._lock:
            p = self._position_at(t_ns)
            if p is None:
                return None
            q = self._attitude_at(t_ns)
            if q is None:
                return None
        return Pose(t_ns, p, R_from_quat(q))

    def __len__(self) -> int:
        with self._lock:
            return min(len(self._pos.t), len(self._att.t))

    # ---- internals (caller holds the lock) --------------------------------------------
    def _position_at(self, t_ns: int) -> np.ndarray | None:
        s = self._pos
        if not s.t:
            return None
        if t_ns > s.t[-1]:
            dt_ns = t_ns - s.t[-1]
            if dt_ns > self.max_extrapolation_ns:
                return None
            v = s.v[-1]
            if v is None:
                if len(s.t) < 2 or s.t[-1] - s.t[-2] > self.max_gap_ns:
                    return s.x[-1].copy()
                v = (s.x[-1] - s.x[-2]) / ((s.t[-1] - s.t[-2]) * 1e-9)
            return s.x[-1] + v * (dt_ns * 1e-9)
        f = self._fraction(s, t_ns)
        if f is None:
            return None
        i0, i1, a = f
        return s.x[i0].copy() if i0 == i1 else (1.0 - a) * s.x[i0] + a * s.x[i1]

    def _attitude_at(self, t_ns: int) -> np.ndarray | None:
        s = self._att
        if not s.t:
            return None
        if t_ns > s.t[-1]:
            dt_ns = t_ns - s.t[-1]
            if dt_ns > self.max_extrapolation_ns:
                return None
            if len(s.t) < 2 or s.t[-1] - s.t[-2] > self.max_gap_ns:
                return s.x[-1].copy()
            # slerp with a > 1 continues the last measured rotation rate
            a = 1.0 + dt_ns / (s.t[-1] - s.t[-2])
            q = slerp(s.x[-2], s.x[-1], a)
            return q / np.linalg.norm(q)
        f = self._fraction(s, t_ns)
        if f is None:
            return None
        i0, i1, a = f
        return s.x[i0].copy() if i0 == i1 else slerp(s.x[i0], s.x[i1], a)

    def _fraction(self, s: _Stream, t_ns: int) -> tuple[int, int, float] | None:
        """The samples around t_ns and how far between them it lies; None outside the data
        or across a gap longer than max_gap_ns (no interpolation over a telemetry drop-out)."""
        b = s.bracket(t_ns)
        if b is None:
            return None
        i0, i1 = b
        if i0 == i1:
            return i0, i1, 0.0
        span = s.t[i1] - s.t[i0]
        if span > self.max_gap_ns:
            return None
        return i0, i1, (t_ns - s.t[i0]) / span


def _finite_vec(x: Sequence[float] | np.ndarray, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got {x!r}")
    return a.copy()
