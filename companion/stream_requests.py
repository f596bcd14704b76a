"""Asking the autopilot for the telemetry the companion needs, at the rates it needs.

Neither autopilot streams what the companion needs on its link by default: ArduPilot's
SERIAL0 (TCP 5760 in SITL) sends at its SRx_* stream rates, which a ground station normally
sets, and PX4 fixes rates per link mode. So on the autopilot's first HEARTBEAT (and again
after a reboot or reconnect) the link asks for every message of `TELEMETRY_STREAMS_HZ` with
MAV_CMD_SET_MESSAGE_INTERVAL, one command at a time (a COMMAND_ACK does not say which
message it answers), and for HOME_POSITION and GPS_GLOBAL_ORIGIN once with
MAV_CMD_REQUEST_MESSAGE.

Assumptions (sources in the docstrings of the tables):
- A refused interval (ArduPilot answers MAV_RESULT_FAILED for a message it cannot send,
  PX4 DENIED / UNSUPPORTED) is asked for as its `STREAM_ALTERNATIVES` entry instead; a
  message still refused or never acknowledged on ArduPilot falls back to the legacy
  REQUEST_DATA_STREAM group that carries it (REQUEST_DATA_STREAM has no acknowledgement).
- Commands not acknowledged within `ack_timeout_ns` are resent with the confirmation
  counter increased, at most `tries` times.
- Someone else may change a rate later (MAVProxy's REQUEST_DATA_STREAM on ArduPilot resets
  every message of a stream group, e.g. LOCAL_POSITION_NED to its 4 Hz `streamrate`), so
  `audit` re-asks for an accepted stream of >= 1 Hz that arrived at under half its rate over
  the last `audit_period_ns`.
- Pure state machine: the caller passes time in and sends what it is told to.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

log = logging.getLogger(__name__)

# message ids (common.xml) of the messages this module may ask for
MESSAGE_IDS: dict[str, int] = {
    "SYS_STATUS": 1, "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33, "MISSION_CURRENT": 42, "GPS_GLOBAL_ORIGIN": 49,
    "HOME_POSITION": 242, "EXTENDED_SYS_STATE": 245, "ODOMETRY": 331,
}
# What the companion reads and how often (Hz). The pose history interpolates attitude and
# position between samples, so ~50 Hz attitude and ~30 Hz position keep the capture-time
# pose error small at manoeuvring rates; the rest are slow state.
TELEMETRY_STREAMS_HZ: dict[str, float] = {
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "EXTENDED_SYS_STATE": 2.0,
    "MISSION_CURRENT": 1.0,
    "HOME_POSITION": 0.2,  # home moves when the vehicle arms; both send it only once set
}
# a refused stream is asked for as this one (ArduPilot before 4.1 has no ATTITUDE_QUATERNION)
STREAM_ALTERNATIVES: dict[str, str] = {"ATTITUDE_QUATERNION": "ATTITUDE"}
# sent once per connection with MAV_CMD_REQUEST_MESSAGE
ONE_SHOT_MESSAGES: tuple[str, ...] = ("HOME_POSITION", "GPS_GLOBAL_ORIGIN")
# ArduPilot's REQUEST_DATA_STREAM group per message (GCS_Common.cpp STREAM_*_msgs:
# EXTRA1 = ATTITUDE, POSITION = GLOBAL_POSITION_INT + LOCAL_POSITION_NED, EXTENDED_STATUS
# includes MISSION_CURRENT). EXTENDED_SYS_STATE and HOME_POSITION are in no group.
MAV_DATA_STREAM_EXTENDED_STATUS = 2
MAV_DATA_STREAM_POSITION = 6
MAV_DATA_STREAM_EXTRA1 = 10
ARDUPILOT_DATA_STREAMS: dict[str, int] = {
    "ATTITUDE": MAV_DATA_STREAM_EXTRA1, "ATTITUDE_QUATERNION": MAV_DATA_STREAM_EXTRA1,
    "LOCAL_POSITION_NED": MAV_DATA_STREAM_POSITION, "MISSION_CURRENT": MAV_DATA_STREAM_EXTENDED_STATUS,
}

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5


@dataclass(frozen=True)
class _Request:
    command: int
    params: tuple[float, ...]
    name: str
    hz: float = 0.0


class StreamRequester:
    """Sequences the telemetry requests of one connection; see the module docstring.

    `send_command(command, params, confirmation)` sends a COMMAND_LONG;
    `send_data_stream(stream_id, rate_hz)` a REQUEST_DATA_STREAM (start_stop = 1).
    """

    def __init__(self, send_command: Callable[[int, Sequence[float], int], None],
                 send_data_stream: Callable[[int, int], None], *,
                 streams_hz: Mapping[str, float] | None = None,
                 alternatives: Mapping[str, str] | None = None,
                 one_shot: Sequence[str] = ONE_SHOT_MESSAGES,
                 ack_timeout_ns: int = 1_000_000_000, tries: int = 3,
                 audit_period_ns: int = 5_000_000_000) -> None:
        self.streams_hz = dict(TELEMETRY_STREAMS_HZ if streams_hz is None else streams_hz)
        for name, hz in self.streams_hz.items():
            if name not in MESSAGE_IDS or not hz >= 0:
                raise ValueError(f"bad telemetry stream {name!r}: {hz!r} Hz "
                                 f"(known: {', '.join(MESSAGE_IDS)})")
        self.alternatives = dict(STREAM_ALTERNATIVES if alternatives is None else alternatives)
        self.one_shot = tuple(n for n in one_shot if n in MESSAGE_IDS)
        self._send_command = send_command
        self._send_data_stream = send_data_stream
        self._ack_timeout_ns = int(ack_timeout_ns)
        self._tries = max(1, int(tries))
        self._queue: deque[_Request] = deque()
        self._current: _Request | None = None
        self._sent_ns = 0
        self._attempt = 0
        self._autopilot = "unknown"
        self.accepted: dict[str, float] = {}  # message -> Hz the autopilot accepted
        self.refused: dict[str, int | None] = {}  # message -> MAV_RESULT (None: no ack)
        self.data_streams: dict[int, int] = {}  # REQUEST_DATA_STREAM sent: stream id -> Hz
        self.rounds = 0  # how many times the whole set was (re)started
        self.reasked: Counter[str] = Counter()  # streams asked for again by `audit`
        self._audit_period_ns = int(audit_period_ns)
        self._audit_t_ns: int | None = None
        self._audit_counts: dict[str, int] = {}

    @property
    def busy(self) -> bool:
        return self._current is not None or bool(self._queue)

    @property
    def awaiting(self) -> int | None:
        """The command whose COMMAND_ACK is awaited, if any."""
        return None if self._current is None else self._current.command

    def start(self, t_ns: int, autopilot: str) -> None:
        """(Re)request everything: a new connection, a reconnect or an autopilot reboot."""
        self._autopilot = autopilot
        self._queue.clear()
        self._current = None
        self.accepted.clear()
        self.refused.clear()
        self.data_streams.clear()
        self._audit_t_ns = None
        self.rounds += 1
        for name, hz in self.streams_hz.items():
            self._queue.append(_interval(name, hz))
        for name in self.one_shot:
            self._queue.append(_Request(MAV_CMD_REQUEST_MESSAGE, (float(MESSAGE_IDS[name]),), name))
        self.tick(t_ns)

    def request_once(self, t_ns: int, name: str) -> None:
        """Queue one MAV_CMD_REQUEST_MESSAGE (e.g. HOME_POSITION after arming moved home)."""
        if name not in MESSAGE_IDS:
            raise ValueError(f"unknown message {name!r}")
        self._queue.append(_Request(MAV_CMD_REQUEST_MESSAGE, (float(MESSAGE_IDS[name]),), name))
        self.tick(t_ns)

    def on_ack(self, command: int, result: int, t_ns: int) -> None:
        """A COMMAND_ACK arrived; it answers the request in flight if the command matches."""
        req = self._current
        if req is None or int(command) != req.command:
            return
        if int(result) == MAV_RESULT_IN_PROGRESS:
            self._sent_ns = t_ns  # still working on it: keep waiting
            return
        self._current = None
        if int(result) == MAV_RESULT_ACCEPTED:
            if req.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                self.accepted[req.name] = req.hz
        else:
            self._refused(req, int(result))
        self.tick(t_ns)

    def tick(self, t_ns: int) -> None:
        """Resend a request that timed out, or send the next one."""
        if self._current is not None:
            if t_ns - self._sent_ns < self._ack_timeout_ns:
                return
            if self._attempt < self._tries:
                self._send(self._current, t_ns, self._attempt)
                return
            req, self._current = self._current, None
            self._refused(req, None)
        if self._queue:
            self._send(self._queue.popleft(), t_ns, 0)

    def audit(self, t_ns: int, received: Mapping[str, int]) -> None:
        """Compare what arrived (`received`: running counts per message name) with what was
        accepted, once per audit period; re-ask for streams arriving at under half rate."""
        if self.busy:
            return
        if self._audit_t_ns is None:
            self._audit_t_ns, self._audit_counts = t_ns, dict(received)
            return
        dt_s = (t_ns - self._audit_t_ns) * 1e-9
        if dt_s * 1e9 < self._audit_period_ns:
            return
        for name, hz in self.accepted.items():
            got = received.get(name, 0) - self._audit_counts.get(name, 0)
            if hz >= 1.0 and got < 0.5 * hz * dt_s:
                self.reasked[name] += 1
                level = logging.INFO if self.reasked[name] == 1 else logging.DEBUG
                log.log(level, "%s arrived at %.1f Hz, wanted %.1f Hz: asking again",
                        name, got / dt_s, hz)
                self._queue.append(_interval(name, hz))
        self._audit_t_ns, self._audit_counts = t_ns, dict(received)
        self.tick(t_ns)

    # ---- internals -------------------------------------------------------------------
    def _send(self, req: _Request, t_ns: int, attempt: int) -> None:
        self._current = req
        self._sent_ns = t_ns
        self._attempt = attempt + 1
        self._send_command(req.command, req.params, attempt)

    def _refused(self, req: _Request, result: int | None) -> None:
        what = "no COMMAND_ACK" if result is None else f"MAV_RESULT {result}"
        if req.command == MAV_CMD_REQUEST_MESSAGE:
            log.info("request for %s: %s", req.name, what)
            return
        self.refused[req.name] = result
        alt = self.alternatives.get(req.name)
        if alt is not None and alt not in self.streams_hz and alt not in self.refused:
            log.info("%s stream refused (%s); asking for %s instead", req.name, what, alt)
            self._queue.appendleft(_interval(alt, req.hz))
            return
        stream = ARDUPILOT_DATA_STREAMS.get(req.name)
        if self._autopilot == "ardupilot" and stream is not None:
            rate = max(1, round(req.hz))
            if self.data_streams.get(stream, 0) < rate:
                log.warning("%s stream refused (%s); legacy REQUEST_DATA_STREAM %d at %d Hz",
                            req.name, what, stream, rate)
                self.data_streams[stream] = rate
                self._send_data_stream(stream, rate)
            return
        log.warning("autopilot refused the %s stream at %.1f Hz (%s)", req.name, req.hz, what)


def _interval(name: str, hz: float) -> _Request:
    # interval in microseconds; -1 stops a stream (hz == 0 in the table)
    interval_us = -1.0 if hz <= 0 else 1e6 / hz
    return _Request(MAV_CMD_SET_MESSAGE_INTERVAL, (float(MESSAGE_IDS[name]), interval_us), name, hz)
