"""What the mission wants the host to do, as a NED velocity, for avoidance to stay close to.

Assumes the mission is a list of local-NED waypoints flown at a cruise speed (the companion
knows it when the harness uploaded it, or downloads it). Without a mission, the intent is the
last velocity seen while the autopilot, not the companion, was in control.
"""

from __future__ import annotations

import numpy as np

from companion.types import VehicleState


class MissionIntent:
    def __init__(self, waypoints_ned_m: list[tuple[float, float, float]] | None = None, *,
                 cruise_speed_m_s: float = 2.0, accept_radius_m: float = 1.0) -> None:
        self._wps = [np.asarray(w, float) for w in (waypoints_ned_m or [])]
        self._index = 0
        self.cruise_speed_m_s = cruise_speed_m_s
        self.accept_radius_m = accept_radius_m
        self._latched = np.zeros(3)

    def observe(self, vehicle: VehicleState, companion_in_control: bool) -> None:
        if not companion_in_control:
            self._latched = np.asarray(vehicle.v_ned_m_s, float).copy()
        while (self._index < len(self._wps)
               and np.linalg.norm(self._wps[self._index] - vehicle.p_ned_m) < self.accept_radius_m):
            self._index += 1

    def desired_velocity(self, vehicle: VehicleState) -> np.ndarray:
        if not self._wps:
            return self._latched.copy()
        if self._index >= len(self._wps):
            return np.zeros(3)
        to_wp = self._wps[self._index] - vehicle.p_ned_m
        dist = float(np.linalg.norm(to_wp))
        if dist < 1e-6:
            return np.zeros(3)
        # slow down towards the last waypoint like an autopilot braking at ~1 m/s^2
        speed = self.cruise_speed_m_s
        if self._index == len(self._wps) - 1:
            speed = min(speed, float(np.sqrt(2.0 * 1.0 * dist)))
        return to_wp / dist * speed
