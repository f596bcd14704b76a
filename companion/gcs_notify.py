"""What the ground station is told about a threat: pure, no I/O.

STATUSTEXT when a threat starts and when it ends, and COLLISION (247) at 1 Hz while it
lasts, with the threat level (1 low: predicted miss above the safety radius but inside the
warning margin, 2 high: inside the safety radius), the time to and size of the predicted
minimum separation. The action field says what the companion does about it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.types import VelocityCommand

MAV_COLLISION_ACTION_REPORT = 1
MAV_COLLISION_ACTION_MOVE_HORIZONTALLY = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5


@dataclass(frozen=True)
class Collision:
    id: int
    action: int
    threat_level: int
    time_to_min_s: float
    alt_min_m: float
    horiz_min_m: float


@dataclass(frozen=True)
class Notice:
    text: str
    severity: int


class ThreatNotifier:
    """Turns the stream of avoidance decisions into ground-station messages."""

    def __init__(self, *, safety_radius_m: float = 2.0, collision_period_s: float = 1.0,
                 acting: bool = True) -> None:
        self.safety_radius_m = safety_radius_m
        self._period_ns = int(collision_period_s * 1e9)
        self._action = MAV_COLLISION_ACTION_MOVE_HORIZONTALLY if acting else MAV_COLLISION_ACTION_REPORT
        self._active = False
        self._episode = 0
        self._last_collision_ns: int | None = None

    def step(self, t_ns: int, command: VelocityCommand | None) -> list[Collision | Notice]:
        threat = command is not None and command.threat
        out: list[Collision | Notice] = []
        if threat and not self._active:
            self._active, self._episode = True, self._episode + 1
            out.append(Notice(f"threat {self._episode}: intruder, min sep {_m(command.min_separation_m)} "
                              f"in {_s(command.time_to_cpa_s)}", MAV_SEVERITY_WARNING))
            self._last_collision_ns = None
        elif not threat and self._active:
            self._active = False
            out.append(Notice(f"threat {self._episode} over", MAV_SEVERITY_NOTICE))
        if self._active and (self._last_collision_ns is None
                             or t_ns - self._last_collision_ns >= self._period_ns):
            self._last_collision_ns = t_ns
            sep = command.min_separation_m
            level = 2 if sep < self.safety_radius_m else 1
            ttc = command.time_to_cpa_s if math.isfinite(command.time_to_cpa_s) else 0.0
            out.append(Collision(self._episode, self._action, level, float(ttc), 0.0,
                                 float(sep) if math.isfinite(sep) else 0.0))
        return out


def _m(x: float) -> str:
    return f"{x:.1f} m" if math.isfinite(x) else "?"


def _s(x: float) -> str:
    return f"{x:.1f} s" if math.isfinite(x) else "?"
