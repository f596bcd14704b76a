"""Take-over / give-back of the autopilot around an avoidance manoeuvre: a pure state machine.

`Handover.step(t_ns, vehicle, command)` is called at the output rate (>= 10 Hz; the app runs
it at 20 Hz) and returns the actions to perform: `SendVelocity`, `SetMode`, `StatusText`.
It does no I/O and keeps no clock of its own, so the same object runs live, in SITL and in
replay. Rules (see /work/shared/AUTOPILOTS.md):

- PX4: OFFBOARD is refused unless a setpoint stream is already running, so OFFBOARD is only
  requested once setpoints have streamed for `px4_prestream_s` (1.5 s, what was seen to
  work). To make that wait zero when a threat appears, by default (`px4_stream_while_idle`)
  the vehicle's own current velocity is streamed at `idle_stream_hz` whenever it is armed
  and airborne: PX4 ignores setpoints outside OFFBOARD, so this changes nothing until we
  switch. ArduPilot: request GUIDED and command at once (nothing streamed while idle).
- The mode the vehicle was in at take-over (e.g. AUTO.MISSION / AUTO) is remembered and
  restored when the threat has been clear for `hold_after_clear_s`; setpoints continue until
  the vehicle has left the offboard mode, so neither autopilot's setpoint timeout
  (PX4 COM_OF_LOSS_T 1 s, ArduPilot GUIDED ~3 s) fires in between. With no mode to give
  back (taken over in the offboard mode itself, or an unknown mode) the vehicle is parked in
  AUTO.LOITER (PX4) or BRAKE (ArduCopter; `ardupilot_hold_mode`).
- A mode change we did not ask for while engaged (pilot, GCS or an autopilot failsafe) wins:
  we stop commanding, say so in a STATUSTEXT, and do not take over again until the threat
  has been clear for `hold_after_clear_s`.
- Never command while disarmed or landed.
- Hysteresis: a take-over needs `min_threat_steps` consecutive threat commands, so a single
  spurious frame does nothing.

While avoiding, the command's velocity is sent every step (rate-limited to
`max_setpoint_hz`). During the hold after the threat clears, the command's velocity is used
if avoidance still gives one, else the last commanded velocity is repeated.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.autopilot_modes import ModeSet, custom_mode, modes_for
from companion.types import VehicleState, VelocityCommand

log = logging.getLogger(__name__)

SEVERITY_WARNING = 4  # MAV_SEVERITY_WARNING
SEVERITY_NOTICE = 5  # MAV_SEVERITY_NOTICE


@dataclass(frozen=True)
class SendVelocity:
    v_ned_m_s: np.ndarray
    yaw_rate_rad_s: float | None = None


@dataclass(frozen=True)
class SetMode:
    name: str


@dataclass(frozen=True)
class StatusText:
    text: str
    severity: int = SEVERITY_WARNING


Action = SendVelocity | SetMode | StatusText


class State(Enum):
    IDLE = "idle"  # mission (or pilot) flies; we only watch
    PRESTREAM = "prestream"  # PX4: streaming setpoints before asking for OFFBOARD
    ENGAGING = "engaging"  # offboard mode requested, not yet reported
    ACTIVE = "active"  # in offboard mode, commanding
    RELEASING = "releasing"  # asked for the previous mode back, still streaming
    OVERRIDDEN = "overridden"  # someone else took the vehicle: hands off until clear


@dataclass(frozen=True)
class HandoverConfig:
    min_threat_steps: int = 2
    px4_prestream_s: float = 1.5
    hold_after_clear_s: float = 1.0
    mode_retry_s: float = 1.0
    max_mode_requests: int = 3
    max_setpoint_hz: float = 50.0
    px4_stream_while_idle: bool = True
    idle_stream_hz: float = 10.0
    stream_max_gap_s: float = 0.3  # a longer pause means the stream starts over
    # ArduCopter mode to park in when there is nothing to give back to: LOITER (the table's
    # hold) takes its climb rate from the throttle stick, and ArduPilot SITL's RC throttle
    # sits at 1000 us with no RC attached (SITL_State::init), so LOITER would descend to the
    # ground; BRAKE holds position and altitude without any pilot input
    ardupilot_hold_mode: str = "BRAKE"

    def __post_init__(self) -> None:
        if self.min_threat_steps < 1 or self.px4_prestream_s < 0 or self.hold_after_clear_s < 0:
            raise ValueError(f"bad HandoverConfig {self}")
        if self.mode_retry_s <= 0 or self.max_mode_requests < 1 or self.max_setpoint_hz <= 0 \
                or self.idle_stream_hz <= 0 or self.stream_max_gap_s <= 0 \
                or not _known_mode("ardupilot", self.ardupilot_hold_mode):
            raise ValueError(f"bad HandoverConfig {self}")


class Handover:
    """The take-over state machine. `autopilot` ("px4" | "ardupilot", or a callable giving
    it) is used when the vehicle state does not know its autopilot yet."""

    def __init__(self, config: HandoverConfig | None = None, *,
                 autopilot: str | Callable[[], str] = "px4") -> None:
        self.config = config or HandoverConfig()
        self._autopilot = autopilot
        self.state = State.IDLE
        self.resume_mode: str | None = None
        self._start_mode = ""
        self._threat_steps = 0
        self._clear_since_ns: int | None = None
        self._stream_start_ns = 0
        self._mode_requested_ns = 0
        self._mode_requests = 0
        self._last_sent_ns: int | None = None
        self._last_v = np.zeros(3)
        self._ap = "unknown"
        self._engage_after_ns = 0
        self.takeovers = 0
        self.overrides = 0

    @property
    def in_control(self) -> bool:
        """True while the vehicle follows (or is about to follow) our setpoints."""
        return self.state in (State.ENGAGING, State.ACTIVE, State.RELEASING)

    @property
    def commanding(self) -> bool:
        """True while we send setpoints (includes the PX4 pre-stream)."""
        return self.state in (State.PRESTREAM, State.ENGAGING, State.ACTIVE, State.RELEASING)

    # ---- the step ----------------------------------------------------------------------
    def step(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None) -> list[Action]:
        threat = _is_threat(command)
        self._threat_steps = self._threat_steps + 1 if threat else 0
        if threat:
            self._clear_since_ns = None
        elif self._clear_since_ns is None:
            self._clear_since_ns = t_ns
        if not vehicle.armed or vehicle.landed:
            return self._grounded(vehicle)
        self._ap = vehicle.autopilot if vehicle.autopilot in ("px4", "ardupilot") \
            else self._fallback_autopilot()
        try:
            modes = modes_for(self._ap)
        except ValueError:
            log.warning("handover: unknown autopilot %r, not taking over", self._ap)
            return []
        handler = {State.IDLE: self._idle, State.PRESTREAM: self._prestream,
                   State.ENGAGING: self._engaging, State.ACTIVE: self._active,
                   State.RELEASING: self._releasing, State.OVERRIDDEN: self._overridden}[self.state]
        return handler(t_ns, vehicle, command, modes)

    # ---- states ------------------------------------------------------------------------
    def _idle(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
              modes: ModeSet) -> list[Action]:
        if self._threat_steps < self.config.min_threat_steps:
            if self._ap == "px4" and self.config.px4_stream_while_idle:
                return self._setpoint(t_ns, None, v_ned_m_s=vehicle.v_ned_m_s,
                                      rate_hz=self.config.idle_stream_hz)
            return []
        assert command is not None and command.v_ned_m_s is not None
        self.takeovers += 1
        # already in the offboard mode (someone else's guided flight), or in a mode we could
        # not ask for by name: give back to hold
        self.resume_mode = vehicle.mode if vehicle.mode != modes.offboard \
            and _known_mode(self._ap, vehicle.mode) else self._hold(modes)
        self._start_mode = vehicle.mode
        why = f": {command.reason}" if command.reason else ""
        out: list[Action] = [StatusText(f"avoidance: taking over from {self.resume_mode}{why}")]
        self._engage_after_ns = t_ns
        if self._ap == "px4":
            self.state = State.PRESTREAM
            out += self._setpoint(t_ns, command)
            if t_ns - self._stream_start_ns >= _ns(self.config.px4_prestream_s):
                out += self._request(t_ns, modes.offboard, first=True)
                self.state = State.ENGAGING
            return out
        self.state = State.ENGAGING
        out += self._request(t_ns, modes.offboard, first=True)
        out += self._setpoint(t_ns, command)
        return out

    def _prestream(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
                   modes: ModeSet) -> list[Action]:
        self._follow_mission_end(vehicle, modes)
        if vehicle.mode not in (self._start_mode, modes.offboard):
            return self._override(vehicle)
        if self._clear_for_hold(t_ns):
            self.state = State.IDLE  # never switched: nothing to give back
            return [StatusText("avoidance: threat gone before take-over", SEVERITY_NOTICE)]
        out = self._setpoint(t_ns, command)
        if t_ns - self._stream_start_ns >= _ns(self.config.px4_prestream_s):
            self.state = State.ENGAGING
            out += self._request(t_ns, modes.offboard, first=True)
        return out

    def _engaging(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
                  modes: ModeSet) -> list[Action]:
        if vehicle.mode == modes.offboard and t_ns >= self._engage_after_ns:
            self.state = State.ACTIVE
            return self._active(t_ns, vehicle, command, modes)
        self._follow_mission_end(vehicle, modes)
        if vehicle.mode not in (self._start_mode, self.resume_mode, modes.offboard):
            return self._override(vehicle)
        retry = self._retry(t_ns, modes.offboard, on_give_up=self._refused)
        if self.state is not State.ENGAGING:
            return retry  # gave up: no more setpoints
        return self._setpoint(t_ns, command) + retry

    def _active(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
                modes: ModeSet) -> list[Action]:
        if vehicle.mode != modes.offboard:
            return self._override(vehicle)
        out = self._setpoint(t_ns, command)
        if self._clear_for_hold(t_ns):
            self.state = State.RELEASING
            out.append(StatusText(f"avoidance: clear, handing back to {self.resume_mode}",
                                  SEVERITY_NOTICE))
            out += self._request(t_ns, self.resume_mode or self._hold(modes), first=True)
        return out

    def _releasing(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
                   modes: ModeSet) -> list[Action]:
        if vehicle.mode != modes.offboard:
            self.state = State.IDLE  # handed back (to our mode or whatever the pilot chose)
            self._threat_steps = 0
            return []
        if self._threat_steps >= self.config.min_threat_steps:
            # threat back before the hand-back took effect: ask for offboard again (commands
            # are handled in order, so it wins), and let the vehicle pass through the resume
            # mode for up to one retry period without calling it an override
            self.state = State.ENGAGING
            self._engage_after_ns = t_ns + _ns(self.config.mode_retry_s)
            out = self._setpoint(t_ns, command)
            return out + self._request(t_ns, modes.offboard, first=True)
        out = self._setpoint(t_ns, command)
        return out + self._retry(t_ns, self.resume_mode or self._hold(modes),
                                 on_give_up=lambda: self._give_back_to_hold(t_ns, modes))

    def _overridden(self, t_ns: int, vehicle: VehicleState, command: VelocityCommand | None,
                    modes: ModeSet) -> list[Action]:
        if self._clear_for_hold(t_ns):
            self.state = State.IDLE
            self._threat_steps = 0
            return [StatusText("avoidance: threat over, ready to take over again", SEVERITY_NOTICE)]
        return []

    def _follow_mission_end(self, vehicle: VehicleState, modes: ModeSet) -> None:
        """PX4 leaves AUTO.MISSION for AUTO.LOITER by itself when the mission's last waypoint is
        reached, and that can happen while we are still streaming or asking for OFFBOARD. That is
        not a pilot taking over: take over from the hold mode instead (and give back to it), or the
        vehicle would be left in the intruder's path for the whole threat. (ArduPilot stays in
        AUTO at the end of a mission.)"""
        if (self._ap == "px4" and self._start_mode == modes.mission and vehicle.mode == modes.hold):
            log.info("mission ended during the take-over: taking over from %s instead", modes.hold)
            self._start_mode = modes.hold
            if self.resume_mode == modes.mission:
                self.resume_mode = modes.hold

    # ---- transitions -------------------------------------------------------------------
    def _grounded(self, vehicle: VehicleState) -> list[Action]:
        was = self.state
        self.state = State.IDLE
        if was in (State.IDLE, State.OVERRIDDEN):
            return []
        why = "disarmed" if not vehicle.armed else "landed"
        return [StatusText(f"avoidance: vehicle {why}, stopped commanding")]

    def _override(self, vehicle: VehicleState) -> list[Action]:
        self.state = State.OVERRIDDEN
        self.overrides += 1
        log.warning("mode changed to %s without our request: hands off", vehicle.mode)
        return [StatusText(f"avoidance: mode {vehicle.mode} set by pilot/GCS, hands off until clear")]

    def _refused(self) -> list[Action]:
        self.state = State.OVERRIDDEN
        return [StatusText("avoidance: autopilot did not enter offboard mode, giving up")]

    def _give_back_to_hold(self, t_ns: int, modes: ModeSet) -> list[Action]:
        hold = self._hold(modes)
        self.resume_mode = hold
        out: list[Action] = [StatusText(f"avoidance: hand-back refused, asking for {hold}")]
        return out + self._request(t_ns, hold, first=True)

    # ---- helpers -----------------------------------------------------------------------
    def _request(self, t_ns: int, mode: str, *, first: bool) -> list[Action]:
        if first:
            self._mode_requests = 0
        self._mode_requests += 1
        self._mode_requested_ns = t_ns
        return [SetMode(mode)]

    def _retry(self, t_ns: int, mode: str, on_give_up: Callable[[], list[Action]]) -> list[Action]:
        if t_ns - self._mode_requested_ns < _ns(self.config.mode_retry_s):
            return []
        if self._mode_requests >= self.config.max_mode_requests:
            return on_give_up()
        return self._request(t_ns, mode, first=False)

    def _setpoint(self, t_ns: int, command: VelocityCommand | None, *,
                  v_ned_m_s: np.ndarray | None = None, rate_hz: float | None = None) -> list[Action]:
        """The command's velocity (or `v_ned_m_s`, or the last one sent), at most `rate_hz`."""
        v_new = command.v_ned_m_s if command is not None and command.v_ned_m_s is not None \
            else v_ned_m_s
        if v_new is not None:
            v = np.asarray(v_new, dtype=np.float64).reshape(-1)
            if v.shape == (3,) and np.all(np.isfinite(v)):
                self._last_v = v.copy()
        min_dt = _ns(1.0 / (rate_hz or self.config.max_setpoint_hz))
        if self._last_sent_ns is not None and t_ns - self._last_sent_ns < min_dt:
            return []
        if self._last_sent_ns is None or t_ns - self._last_sent_ns > _ns(self.config.stream_max_gap_s):
            self._stream_start_ns = t_ns  # a fresh stream as far as PX4 can tell
        self._last_sent_ns = t_ns
        return [SendVelocity(self._last_v.copy())]

    def _clear_for_hold(self, t_ns: int) -> bool:
        return (self._clear_since_ns is not None
                and t_ns - self._clear_since_ns >= _ns(self.config.hold_after_clear_s))

    def _hold(self, modes: ModeSet) -> str:
        """Where to leave the vehicle when there is no mode to give back."""
        return self.config.ardupilot_hold_mode if self._ap == "ardupilot" else modes.hold

    def _fallback_autopilot(self) -> str:
        ap = self._autopilot
        return ap() if callable(ap) else ap


def _known_mode(autopilot: str, name: str) -> bool:
    try:
        custom_mode(autopilot, name)
    except (ValueError, KeyError):
        return False
    return True


def _is_threat(command: VelocityCommand | None) -> bool:
    if command is None or not command.threat or command.v_ned_m_s is None:
        return False
    v = np.asarray(command.v_ned_m_s, dtype=np.float64)
    return v.shape == (3,) and bool(np.all(np.isfinite(v)))


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))
