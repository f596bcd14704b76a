"""A simulated multicopter: point mass in local NED, yaw, and an attitude derived from the
commanded acceleration.

Assumptions (good enough for a companion that reads telemetry and sends setpoints, not for
control design):
- the vehicle reaches any commanded velocity with a first-order response (time constant
  `tau_v_s`), with horizontal and vertical acceleration and speed limits like a tuned PX4 or
  ArduCopter multicopter;
- roll and pitch follow from the acceleration it is producing (thrust along -body z balances
  gravity plus that acceleration), capped at `max_tilt_rad` and lagged by `tau_att_s` so the
  reported body rates stay plausible; there is no wind and no drag;
- yaw is a rate-limited first-order tracker of a target heading;
- the ground is the plane D = 0 (home altitude); on it the vehicle sits still until a
  climb is commanded, and with motors off (disarmed) it falls to it.

Guidance is chosen by one of `velocity`, `goto`, `hold`, `land` or `idle`; `step(dt_s)`
advances the state deterministically. An optional velocity filter (collision prevention)
sees every desired velocity before the limits are applied.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.frames import R_from_euler, quat_from_R

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class VehicleLimits:
    """Speed, acceleration and response limits (defaults near PX4/ArduCopter defaults:
    MPC_XY_VEL_MAX 12, MPC_Z_VEL_MAX_UP 3, MPC_Z_VEL_MAX_DN 1.5, MPC_ACC_HOR 3,
    MPC_TKO_SPEED 1.5, MPC_LAND_SPEED 0.7, MPC_YAWRAUTO_MAX 45 deg/s). `tau_att_s` and
    `max_tilt_rate_rad_s` only smooth the reported roll/pitch; the translational response
    stays first order."""

    max_speed_h_m_s: float = 12.0
    max_climb_m_s: float = 3.0
    max_descent_m_s: float = 1.5
    max_accel_h_m_s2: float = 3.5
    max_accel_v_m_s2: float = 3.0
    tau_v_s: float = 0.35
    max_yaw_rate_rad_s: float = math.radians(45.0)
    yaw_gain_1_s: float = 2.0
    max_tilt_rad: float = math.radians(35.0)
    tau_att_s: float = 0.08
    max_tilt_rate_rad_s: float = math.radians(220.0)  # MC_ROLLRATE_MAX / MC_PITCHRATE_MAX
    pos_gain_1_s: float = 0.95
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.7
    ground_contact_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("max_speed_h_m_s", "max_climb_m_s", "max_descent_m_s", "max_accel_h_m_s2",
                     "max_accel_v_m_s2", "tau_v_s", "max_yaw_rate_rad_s", "pos_gain_1_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VehicleLimits.{name} must be > 0")


VelocityFilter = Callable[[np.ndarray, "Vehicle"], np.ndarray]


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def stopping_speed(dist_m: float, accel_m_s2: float, gain_1_s: float) -> float:
    """Largest speed from which the vehicle can still stop within dist_m: a P law near the
    target and a constant-deceleration law farther out (like a sqrt controller)."""
    if dist_m <= 0.0:
        return 0.0
    return min(gain_1_s * dist_m, math.sqrt(2.0 * accel_m_s2 * dist_m))


class Vehicle:
    """Point-mass multicopter state in local NED, advanced by `step(dt_s)`."""

    def __init__(self, *, limits: VehicleLimits | None = None,
                 p_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        self.limits = limits or VehicleLimits()
        self.p_ned_m = np.array(p_ned_m, dtype=np.float64)
        self.v_ned_m_s = np.zeros(3)
        self.a_ned_m_s2 = np.zeros(3)
        self.yaw_rad = float(yaw_rad)
        self.yaw_rate_rad_s = 0.0
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.roll_rate_rad_s = 0.0
        self.pitch_rate_rad_s = 0.0
        self.motors_on = False
        self.velocity_filter: VelocityFilter | None = None
        self.v_desired_ned_m_s = np.zeros(3)
        self._guidance = "idle"
        self._v_cmd = np.zeros(3)
        self._target: np.ndarray | None = None
        self._speed_m_s = 0.0
        self._yaw_target: float | None = None
        self._yaw_rate_cmd: float | None = None
        self._yaw_to_travel = False

    # ---- guidance selection -------------------------------------------------------------
    @property
    def guidance(self) -> str:
        return self._guidance

    @property
    def target_ned_m(self) -> np.ndarray | None:
        return None if self._target is None else self._target.copy()

    def set_velocity(self, v_ned_m_s: np.ndarray, *, yaw_rad: float | None = None,
                     yaw_rate_rad_s: float | None = None, yaw_to_travel: bool = False) -> None:
        """Fly a NED velocity. Yaw: a heading, a rate, the direction of travel, or hold."""
        v = np.asarray(v_ned_m_s, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(v)):
            raise ValueError("velocity setpoint must be finite")
        self._guidance = "velocity"
        self._v_cmd = v.copy()
        self._target = None
        self._set_yaw(yaw_rad, yaw_rate_rad_s, yaw_to_travel)

    def goto(self, p_ned_m: np.ndarray, speed_m_s: float, *, yaw_rad: float | None = None,
             yaw_to_travel: bool = True) -> None:
        """Fly straight to a NED point at up to speed_m_s, braking to stop on it."""
        p = np.asarray(p_ned_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)) or not speed_m_s > 0:
            raise ValueError("goto needs a finite point and a positive speed")
        self._guidance = "goto"
        self._target = p.copy()
        self._speed_m_s = float(speed_m_s)
        self._set_yaw(yaw_rad, None, yaw_to_travel)

    def hold(self) -> None:
        """Brake and hold the point where a full-deceleration stop would end."""
        v = self.v_ned_m_s
        speed = math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)
        stop = v * speed / (2.0 * self.limits.max_accel_h_m_s2) if speed > 0 else np.zeros(3)
        target = self.p_ned_m + stop
        if self.on_ground:
            target[2] = 0.0
        self._guidance = "goto"
        self._target = target
        self._speed_m_s = max(self.limits.max_speed_h_m_s, 1.0)
        self._set_yaw(None, None, False)

    def land(self) -> None:
        """Descend at the land speed over the current horizontal position."""
        self.hold()
        self._guidance = "land"

    def idle(self) -> None:
        """Motors at idle on the ground (or no guidance): zero velocity command."""
        self._guidance = "idle"
        self._v_cmd = np.zeros(3)
        self._target = None
        self._set_yaw(None, None, False)

    def _set_yaw(self, yaw_rad: float | None, yaw_rate: float | None, to_travel: bool) -> None:
        self._yaw_target = None if yaw_rad is None else wrap_pi(float(yaw_rad))
        self._yaw_rate_cmd = None if yaw_rate is None else float(yaw_rate)
        self._yaw_to_travel = bool(to_travel)
        if self._yaw_target is None and self._yaw_rate_cmd is None and not to_travel:
            self._yaw_target = self.yaw_rad

    # ---- state queries ------------------------------------------------------------------
    @property
    def on_ground(self) -> bool:
        return self.p_ned_m[2] >= -self.limits.ground_contact_m

    @property
    def landed(self) -> bool:
        """On the ground and not moving (what a land detector would say)."""
        v = self.v_ned_m_s
        return self.on_ground and float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2 < 0.09

    def distance_to(self, p_ned_m: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(p_ned_m, dtype=np.float64) - self.p_ned_m))

    @property
    def R_ned_body(self) -> np.ndarray:
        return R_from_euler(self.roll_rad, self.pitch_rad, self.yaw_rad)

    @property
    def q_ned_body(self) -> np.ndarray:
        return quat_from_R(self.R_ned_body)

    # ---- dynamics -----------------------------------------------------------------------
    def _desired_velocity(self) -> np.ndarray:
        lim = self.limits
        if self._guidance == "velocity":
            return self._v_cmd.copy()
        if self._guidance in ("goto", "land") and self._target is not None:
            err = self._target - self.p_ned_m
            if self._guidance == "land":
                err[2] = 0.0
            dist = math.sqrt(float(err[0]) ** 2 + float(err[1]) ** 2 + float(err[2]) ** 2)
            if dist < 1e-9:
                v = np.zeros(3)
            else:
                decel = lim.max_accel_h_m_s2 if abs(err[2]) < dist * 0.7 else lim.max_accel_v_m_s2
                speed = min(self._speed_m_s, stopping_speed(dist, 0.8 * decel, lim.pos_gain_1_s))
                v = err / dist * speed
                v = _scale_into_vertical_limits(v, lim)
            if self._guidance == "land":
                v[2] = lim.land_speed_m_s
            return v
        return np.zeros(3)

    def _limit(self, v_des: np.ndarray) -> np.ndarray:
        lim = self.limits
        vn, ve, vd = float(v_des[0]), float(v_des[1]), float(v_des[2])
        h = math.hypot(vn, ve)
        if h > lim.max_speed_h_m_s:
            k = lim.max_speed_h_m_s / h
            vn, ve = vn * k, ve * k
        vd = min(max(vd, -lim.max_climb_m_s), lim.max_descent_m_s)
        return np.array([vn, ve, vd])

    def _acceleration(self, v_des: np.ndarray) -> np.ndarray:
        lim = self.limits
        an, ae, ad = ((float(v_des[i]) - float(self.v_ned_m_s[i])) / lim.tau_v_s for i in range(3))
        h = math.hypot(an, ae)
        if h > lim.max_accel_h_m_s2:
            k = lim.max_accel_h_m_s2 / h
            an, ae = an * k, ae * k
        ad = min(max(ad, -lim.max_accel_v_m_s2), lim.max_accel_v_m_s2)
        return np.array([an, ae, ad])

    def step(self, dt_s: float) -> None:
        """Advance by dt_s seconds (semi-implicit Euler; keep dt_s <= 0.02 for smooth output)."""
        if not dt_s > 0:
            return
        if not self.motors_on:
            self._step_unpowered(dt_s)
            return
        v_des = self._limit(self._desired_velocity())
        if self.velocity_filter is not None:
            v_des = self._limit(np.asarray(self.velocity_filter(v_des, self), dtype=np.float64))
        if self.on_ground and v_des[2] >= 0.0:
            # sitting on the ground: no sliding, nothing to do until a climb is asked for
            v_des = np.zeros(3)
        self.v_desired_ned_m_s = v_des
        a = self._acceleration(v_des)
        self.v_ned_m_s = self.v_ned_m_s + a * dt_s
        self.p_ned_m = self.p_ned_m + self.v_ned_m_s * dt_s
        self._ground_contact()
        self.a_ned_m_s2 = a
        self._step_yaw(dt_s)
        self._step_attitude(dt_s)

    def _step_unpowered(self, dt_s: float) -> None:
        if self.on_ground:
            self.v_ned_m_s = np.zeros(3)
            self.a_ned_m_s2 = np.zeros(3)
        else:
            self.a_ned_m_s2 = np.array([0.0, 0.0, GRAVITY_M_S2])
            self.v_ned_m_s = self.v_ned_m_s + self.a_ned_m_s2 * dt_s
            self.p_ned_m = self.p_ned_m + self.v_ned_m_s * dt_s
        self._ground_contact()
        self.v_desired_ned_m_s = np.zeros(3)
        self.yaw_rate_rad_s = 0.0
        self._step_attitude(dt_s, level=True)

    def _ground_contact(self) -> None:
        if self.p_ned_m[2] > 0.0:
            self.p_ned_m[2] = 0.0
            # touchdown kills all motion: skids do not slide on the ground
            self.v_ned_m_s = np.zeros(3)

    def _step_yaw(self, dt_s: float) -> None:
        lim = self.limits
        if self._yaw_rate_cmd is not None:
            rate = self._yaw_rate_cmd
        else:
            target = self._yaw_target
            if self._yaw_to_travel:
                v = self.v_desired_ned_m_s
                if math.hypot(float(v[0]), float(v[1])) > 0.5:
                    target = math.atan2(v[1], v[0])
                    self._yaw_target = target
            rate = 0.0 if target is None else lim.yaw_gain_1_s * wrap_pi(target - self.yaw_rad)
        if self.on_ground:
            rate = 0.0
        rate = float(np.clip(rate, -lim.max_yaw_rate_rad_s, lim.max_yaw_rate_rad_s))
        self.yaw_rate_rad_s = rate
        self.yaw_rad = wrap_pi(self.yaw_rad + rate * dt_s)

    def _step_attitude(self, dt_s: float, level: bool = False) -> None:
        """Reported tilt follows the acceleration-derived tilt through a first-order lag
        (`tau_att_s`): without it a step in acceleration would show as a tilt jump and absurd
        body rates in ATTITUDE."""
        roll, pitch = (0.0, 0.0) if level or self.on_ground else self._tilt_from_accel()
        k = min(1.0, dt_s / self.limits.tau_att_s) if self.limits.tau_att_s > 0 else 1.0
        d_roll, d_pitch = k * (roll - self.roll_rad), k * (pitch - self.pitch_rad)
        step = math.hypot(d_roll, d_pitch)
        max_step = self.limits.max_tilt_rate_rad_s * dt_s
        if step > max_step:
            d_roll, d_pitch = d_roll * max_step / step, d_pitch * max_step / step
        new_roll, new_pitch = self.roll_rad + d_roll, self.pitch_rad + d_pitch
        self.roll_rate_rad_s = (new_roll - self.roll_rad) / dt_s
        self.pitch_rate_rad_s = (new_pitch - self.pitch_rad) / dt_s
        self.roll_rad, self.pitch_rad = new_roll, new_pitch

    def _tilt_from_accel(self) -> tuple[float, float]:
        """Roll and pitch (ZYX, yaw kept) that point the thrust (-body z) along a - g: in the
        heading frame body z is (sin p cos r, -sin r, cos p cos r) = (-a_fwd, -a_right, g - a_d)/n."""
        a = self.a_ned_m_s2
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd = cy * float(a[0]) + sy * float(a[1])
        a_right = -sy * float(a[0]) + cy * float(a[1])
        up = GRAVITY_M_S2 - float(a[2])
        n = math.sqrt(a_fwd * a_fwd + a_right * a_right + up * up)
        roll = math.asin(max(-1.0, min(1.0, a_right / n)))
        pitch = math.atan2(-a_fwd, up)
        tilt = math.hypot(roll, pitch)
        if tilt > self.limits.max_tilt_rad:
            roll, pitch = (roll * self.limits.max_tilt_rad / tilt, pitch * self.limits.max_tilt_rad / tilt)
        return roll, pitch


def _scale_into_vertical_limits(v: np.ndarray, lim: VehicleLimits) -> np.ndarray:
    """Shrink a 3D velocity uniformly (keeping its direction, so paths stay straight) until its
    vertical part is within the climb/descent limits."""
    vz = float(v[2])
    cap = lim.max_climb_m_s if vz < 0 else lim.max_descent_m_s
    if abs(vz) > cap:
        return v * (cap / abs(vz))
    return v
