"""The companion's MAVLink 2 link to its autopilot (PX4 or ArduPilot, real or SITL).

pymavlink does the framing (the v2.0 `ardupilotmega` dialect, a superset of `common` that
has OBSTACLE_DISTANCE_3D); this module owns the transports, identity, heartbeat, telemetry
parsing into `companion.types.VehicleState` and a `PoseHistory`, the autopilot-to-companion
clock mapping, and the messages the companion sends.

Two ways to drive it, one class:
- live: `MavlinkLink.connect("udpin:0.0.0.0:14540")` then `start()` runs a reader thread
  that also sends the 1 Hz heartbeat;
- lockstep: `MavlinkLink.from_transport(send_bytes, clock_ns=sim_clock)`; the caller hands
  received bytes to `feed(data)` and calls `poll()` once per step (heartbeat, link loss).

Telemetry is asked for, not assumed: on the autopilot's first HEARTBEAT, after a reboot (its
boot time going back) or a reconnect (a HEARTBEAT gap of 2.5 s or more) the link requests the
rates of `companion.stream_requests.TELEMETRY_STREAMS_HZ` (or the `streams_hz` given), and
home again when the vehicle arms; see that module for the fallbacks.

Assumptions: one autopilot per link (the first HEARTBEAT from a component whose `autopilot`
field is not MAV_AUTOPILOT_INVALID and whose type is neither GCS nor onboard controller);
messages from other systems or components are counted but not used.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
import select
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

os.environ["MAVLINK20"] = "1"  # before pymavlink.mavutil is imported anywhere through us
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion import autopilot_modes  # noqa: E402
from companion.frames import R_from_quat  # noqa: E402
from companion.pose_history import PoseHistory  # noqa: E402
from companion.stream_requests import StreamRequester  # noqa: E402
from companion.types import Pose, VehicleState  # noqa: E402

if mavlink2.WIRE_PROTOCOL_VERSION != "2.0":  # pragma: no cover - guards a broken install
    raise ImportError("pymavlink v20 dialect does not speak MAVLink 2")
if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # mavutil was imported before us without MAVLINK20: the project speaks MAVLink 2 only
    mavutil.set_dialect(mavutil.current_dialect)

log = logging.getLogger(__name__)

MAV_COMP_ID_OBSTACLE_AVOIDANCE = mavlink2.MAV_COMP_ID_OBSTACLE_AVOIDANCE  # 196
MAV_TYPE_ONBOARD_CONTROLLER = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER  # 18
MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID  # 8
MAV_SYS_STATUS_OBSTACLE_AVOIDANCE = 0x20000000
TYPE_MASK_VELOCITY = 0x0DC7  # use vx, vy, vz; ignore position, acceleration, yaw, yaw rate
TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7  # as above, but yaw rate used
OBSTACLE_DISTANCE_BINS = 72
STATUSTEXT_CHUNK = 50
# HEARTBEAT types of peripherals and peers that can share the link but never fly it
_NOT_A_VEHICLE = frozenset({6, 18, 26, 27, 30, 31, 32, 33, 34, 36, 37, 38, 39, 40, 41, 42, 44, 48})
_UNIX_TIME_US = 10**15  # time_usec above this (~31 years of uptime) is Unix time, not boot time
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC
# MAV_SEVERITY (0 EMERGENCY .. 7 DEBUG) -> logging level; PreArm failures come as CRITICAL
# (ArduPilot) or CRITICAL / WARNING (PX4), so they show at the default level
_STATUSTEXT_LOG_LEVEL = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.ERROR, 3: logging.ERROR,
                         4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}
# a HEARTBEAT gap this long (2.5 missed at 1 Hz) may be an autopilot restart or a dropped
# TCP link: ask for the telemetry streams again (idempotent, a few commands)
_REREQUEST_GAP_NS = 2_500_000_000


# ---------------------------------------------------------------------------------------
# transports
# ---------------------------------------------------------------------------------------
class Transport(Protocol):
    """A byte pipe to the autopilot. `read` returns b"" when nothing arrived in time."""

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes: ...

    def close(self) -> None: ...


class CallbackTransport:
    """Lockstep transport: writes go to a callable; reads come in through `MavlinkLink.feed`."""

    def __init__(self, send_bytes: Callable[[bytes], None]) -> None:
        self._send = send_bytes

    def write(self, data: bytes) -> None:
        self._send(bytes(data))

    def read(self, timeout_s: float) -> bytes:
        return b""

    def close(self) -> None:
        pass


class UdpTransport:
    """UDP: `listen=True` binds and answers whoever sent last (udpin); else sends to a fixed
    address from an ephemeral port (udpout)."""

    def __init__(self, host: str, port: int, *, listen: bool) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._listen = listen
        self._peer: tuple[str, int] | None = None
        if listen:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
        else:
            self._peer = (socket.gethostbyname(host), port)
            self._sock.bind(("0.0.0.0", 0))
        self._sock.setblocking(False)

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def write(self, data: bytes) -> None:
        if self._peer is None:
            return  # udpin before the autopilot has spoken: nobody to talk to yet
        try:
            self._sock.sendto(data, self._peer)
        except OSError as e:  # e.g. ECONNREFUSED from a previous ICMP; the link survives
            log.debug("udp send failed: %s", e)

    def read(self, timeout_s: float) -> bytes:
        if not _readable(self._sock, timeout_s):
            return b""
        try:
            data, addr = self._sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError, OSError):
            return b""
        if self._listen:
            self._peer = addr
        return data

    def close(self) -> None:
        self._sock.close()


class TcpClientTransport:
    """TCP client (ArduPilot SITL's SERIAL0 on 5760). The first connection is retried for up
    to `connect_timeout_s` (a SITL started just before us may not listen yet), then raises
    ConnectionError; a dropped connection is retried at most once a second."""

    def __init__(self, host: str, port: int, *, connect_timeout_s: float = 10.0) -> None:
        self._addr = (host, port)
        self._sock: socket.socket | None = None
        self._next_try = 0.0
        t_end = time.monotonic() + connect_timeout_s
        while True:
            err = self._connect()
            if err is None:
                return
            if time.monotonic() >= t_end:
                raise ConnectionError(f"tcp:{host}:{port}: {err}") from err
            time.sleep(0.2)

    def _connect(self) -> OSError | None:
        self._next_try = time.monotonic() + 1.0
        try:
            s = socket.create_connection(self._addr, timeout=2.0)
        except OSError as e:
            return e
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        self._sock = s
        return None

    def _ensure(self) -> socket.socket | None:
        if self._sock is None and time.monotonic() >= self._next_try:
            self._connect()
        return self._sock

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None

    def write(self, data: bytes) -> None:
        s = self._ensure()
        if s is None:
            return
        try:
            s.sendall(data)
        except OSError as e:
            log.warning("tcp link lost on send: %s", e)
            self._drop()

    def read(self, timeout_s: float) -> bytes:
        s = self._ensure()
        if s is None:
            time.sleep(min(timeout_s, 0.05))
            return b""
        if not _readable(s, timeout_s):
            return b""
        try:
            data = s.recv(65536)
        except BlockingIOError:
            return b""
        except OSError as e:
            log.warning("tcp link lost: %s", e)
            self._drop()
            return b""
        if not data:
            self._drop()  # peer closed
        return data

    def close(self) -> None:
        self._drop()


class TcpServerTransport:
    """TCP server: waits for one client (the newest connection replaces an older one)."""

    def __init__(self, host: str, port: int) -> None:
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(1)
        self._srv.setblocking(False)
        self._client: socket.socket | None = None

    @property
    def local_address(self) -> tuple[str, int]:
        return self._srv.getsockname()

    def _accept(self) -> None:
        try:
            c, _ = self._srv.accept()
        except (BlockingIOError, OSError):
            return
        if self._client is not None:
            self._client.close()
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.setblocking(False)
        self._client = c

    def write(self, data: bytes) -> None:
        if self._client is None:
            self._accept()
        if self._client is None:
            return
        try:
            self._client.sendall(data)
        except OSError:
            self._client.close()
            self._client = None

    def read(self, timeout_s: float) -> bytes:
        socks = [self._srv] + ([self._client] if self._client is not None else [])
        try:
            ready, _, _ = select.select(socks, [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            return b""
        if self._srv in ready:
            self._accept()
        if self._client is None or self._client not in ready:
            return b""
        try:
            data = self._client.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:
            self._client.close()
            self._client = None
        return data

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        self._srv.close()


class SerialTransport:
    """Serial port (e.g. /dev/ttyTHS1 at 921600 baud); needs pyserial."""

    def __init__(self, device: str, baud: int) -> None:
        try:
            import serial  # lazy: only serial links need pyserial
        except ImportError as e:
            raise ValueError(f"{device},{baud}: serial links need pyserial (pip install pyserial)") from e
        self._port = serial.Serial(device, baudrate=baud, timeout=0, write_timeout=1.0)

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def read(self, timeout_s: float) -> bytes:
        self._port.timeout = max(timeout_s, 0.0)
        first = self._port.read(1)
        if not first:
            return b""
        return first + self._port.read(self._port.in_waiting)

    def close(self) -> None:
        self._port.close()


def _readable(sock: socket.socket, timeout_s: float) -> bool:
    try:
        ready, _, _ = select.select([sock], [], [], max(timeout_s, 0.0))
    except (OSError, ValueError):
        return False
    return bool(ready)


_HOST_PORT = re.compile(r"^(?P<host>[^:\s]*):(?P<port>\d{1,5})$")
_SERIAL = re.compile(r"^(?P<dev>(?:/dev/|COM)[^,\s]+),(?P<baud>\d+)$")


def open_transport(url: str, *, connect_timeout_s: float = 10.0) -> Transport:
    """Open `udpin:H:P`, `udp:H:P` (= udpin), `udpout:H:P`, `tcp:H:P`, `tcpin:H:P` or
    `/dev/ttyX,BAUD`. A string of none of these shapes raises ValueError naming it;
    `connect_timeout_s` bounds the first TCP client connection."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in ("udpin", "udp", "udpout", "tcp", "tcpin"):
        m = _HOST_PORT.match(rest)
        if not m or int(m["port"]) > 65535:
            raise ValueError(f"bad connection string {url!r}: expected {scheme}:HOST:PORT")
        host, port = m["host"] or "0.0.0.0", int(m["port"])
        if scheme in ("udpin", "udp"):
            return UdpTransport(host, port, listen=True)
        if scheme == "udpout":
            return UdpTransport(host, port, listen=False)
        if scheme == "tcp":
            return TcpClientTransport(host, port, connect_timeout_s=connect_timeout_s)
        return TcpServerTransport(host, port)
    m = _SERIAL.match(url)
    if m:
        return SerialTransport(m["dev"], int(m["baud"]))
    raise ValueError(f"bad connection string {url!r}: use udpin:HOST:PORT, udpout:HOST:PORT, "
                     "udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/ttyX,BAUD")


# ---------------------------------------------------------------------------------------
# clock mapping
# ---------------------------------------------------------------------------------------
class BootClockMapper:
    """Maps autopilot boot time onto the companion clock.

    offset = min over a window of (receive_ns - autopilot_ns): transport delay only ever adds
    to the difference, so the minimum is the least-delayed sample and the estimate is not
    biased by queueing. The window (default 20 s) bounds the effect of clock drift. Time
    going back by more than `reboot_backstep_ns` means the autopilot rebooted: start over.
    """

    def __init__(self, *, window_ns: int = 20_000_000_000, reboot_backstep_ns: int = 1_000_000_000,
                 max_samples: int = 2048) -> None:
        self._window_ns = window_ns
        self._backstep_ns = reboot_backstep_ns
        self._samples: deque[tuple[int, int]] = deque(maxlen=max_samples)  # (rx_ns, offset_ns)
        self._last_ap_ns: int | None = None
        self.reboots = 0

    def update(self, autopilot_ns: int, rx_ns: int) -> int:
        """Record one stamped message received at `rx_ns`; return its companion-clock time."""
        if self._last_ap_ns is not None and autopilot_ns < self._last_ap_ns - self._backstep_ns:
            self._samples.clear()
            self.reboots += 1
            log.warning("autopilot time went back %.1f s: reboot, clock mapping reset",
                        (self._last_ap_ns - autopilot_ns) * 1e-9)
        self._last_ap_ns = autopilot_ns if self._last_ap_ns is None else (
            autopilot_ns if not self._samples else max(self._last_ap_ns, autopilot_ns))
        off = rx_ns - autopilot_ns
        # monotonic deque: an older sample with a larger offset can never be the minimum again
        while self._samples and self._samples[-1][1] >= off:
            self._samples.pop()
        self._samples.append((rx_ns, off))
        while self._samples[0][0] < rx_ns - self._window_ns:
            self._samples.popleft()
        return autopilot_ns + self._samples[0][1]

    @property
    def offset_ns(self) -> int | None:
        return self._samples[0][1] if self._samples else None

    def to_companion(self, autopilot_ns: int) -> int | None:
        off = self.offset_ns
        return None if off is None else autopilot_ns + off


# ---------------------------------------------------------------------------------------
# the link
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GeoPoint:
    """WGS-84 latitude/longitude in degrees, altitude AMSL in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int
    t_ns: int
    serial: int  # increases with every ack received, to tell a fresh ack from an old one


class CommandTimeout(TimeoutError):
    """No COMMAND_ACK arrived for a command after all retries."""


@dataclass
class _Telemetry:
    """Mutable latest values; only touched under MavlinkLink._lock."""

    t_ns: int = 0
    p_ned_m: np.ndarray | None = None
    v_ned_m_s: np.ndarray | None = None
    q_ned_body: np.ndarray | None = None  # [w, x, y, z], body -> NED
    armed: bool = False
    landed_state: int | None = None
    custom_mode: int | None = None
    mode: str = "UNKNOWN"
    system_status: int | None = None


class MavlinkLink:
    """MAVLink 2 link to one autopilot; see the module docstring for the two ways to drive it.

    All public methods are thread-safe. Time comes from the injected `clock_ns`.
    """

    def __init__(self, transport: Transport | str, *, system_id: int = 1,
                 component_id: int = MAV_COMP_ID_OBSTACLE_AVOIDANCE,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 pose_history: PoseHistory | None = None,
                 heartbeat_period_s: float = 1.0, link_lost_s: float = 5.0,
                 pump: Callable[[float], None] | None = None, url: str = "",
                 connect_timeout_s: float = 10.0, signing_key: bytes | str | None = None,
                 signing_link_id: int = 0, allow_unsigned: bool = False,
                 wall_time_s: Callable[[], float] = time.time,
                 streams_hz: Mapping[str, float] | None = None,
                 request_streams: bool = True) -> None:
        if isinstance(transport, str):
            url, transport = transport, open_transport(transport, connect_timeout_s=connect_timeout_s)
        self.transport = transport
        self.url = url
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.clock_ns = clock_ns
        self.pose_history = pose_history if pose_history is not None else PoseHistory()
        self.clock_map = BootClockMapper()
        self._pump = pump
        self._hb_period_ns = int(heartbeat_period_s * 1e9)
        self._lost_ns = int(link_lost_s * 1e9)
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._mav = mavlink2.MAVLink(_Writer(self), srcSystem=self.system_id,
                                     srcComponent=self.component_id)
        self._mav.robust_parsing = True
        self.rejected_signature = 0
        if signing_key is not None:
            self._setup_signing(signing_key, signing_link_id, allow_unsigned, wall_time_s)
        self._t0_ns = clock_ns()
        self._last_hb_sent_ns: int | None = None
        self._last_ap_hb_ns: int | None = None
        self.target_system: int | None = None
        self.target_component: int | None = None
        self._autopilot = "unknown"
        self._tel = _Telemetry()
        self.home: GeoPoint | None = None
        self.gps_origin: GeoPoint | None = None
        self.mission_current_seq: int | None = None
        self.statustexts: deque[tuple[int, int, str]] = deque(maxlen=100)
        self._acks: dict[int, CommandAck] = {}
        self._ack_serial = 0
        self._listeners: list[Callable[[Any], None]] = []
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.bad_data = 0
        self.unknown = 0
        self.ignored = 0
        self.bytes_sent = 0
        self.bytes_received = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._raw_taps: list[Callable[[str, int, bytes], None]] = []
        self._statustext_id = 0
        self._was_connected = False
        self.link_losses = 0
        # telemetry rates asked for on the first autopilot HEARTBEAT, after a reboot or a
        # reconnect (`companion.stream_requests`); `streams_hz` replaces the default table
        self.streams = StreamRequester(self.send_command_long, self._send_data_stream,
                                       streams_hz=streams_hz)
        self._request_streams = bool(request_streams)
        self._streams_due = False
        self._home_due = False
        self._streams_reboots = 0

    def _setup_signing(self, key: bytes | str, link_id: int, allow_unsigned: bool,
                       wall_time_s: Callable[[], float]) -> None:
        """MAVLink 2 signing: a 32-byte key (or a passphrase, hashed with SHA-256 as
        MAVProxy and QGroundControl do). The signing timestamp counts 10 us since
        2015-01-01 UTC by definition, hence wall time here (and only here)."""
        if isinstance(key, str):
            key = hashlib.sha256(key.encode()).digest()
        if len(key) != 32:
            raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        sig = self._mav.signing
        sig.secret_key = bytes(key)
        sig.sign_outgoing = True
        sig.link_id = int(link_id) & 0xFF
        sig.timestamp = max(0, int((wall_time_s() - _SIGNING_EPOCH_S) * 100_000))
        if allow_unsigned:
            sig.allow_unsigned_callback = lambda _mav, _msg_id: True

    # ---- construction ------------------------------------------------------------------
    @classmethod
    def connect(cls, url: str, **kw: Any) -> MavlinkLink:
        """Open a connection string (see `open_transport`); same keywords as the constructor."""
        return cls(url, **kw)

    @classmethod
    def from_transport(cls, send_bytes: Callable[[bytes], None], **kw: Any) -> MavlinkLink:
        """In-memory link: bytes out go to `send_bytes`, bytes in come through `feed`.
        Pass `pump=` (a callable advancing the peer by dt seconds and feeding its replies) to
        make the blocking helpers (`command_long`, mission upload) work in lockstep."""
        return cls(CallbackTransport(send_bytes), url="loopback", **kw)

    def start(self) -> MavlinkLink:
        """Start the reader/heartbeat thread (live use)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.transport.close()

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.transport.read(0.02)
                n = 0
                while data:  # drain queued datagrams, but keep the heartbeat on time
                    self.feed(data)
                    n += 1
                    if n >= 200:
                        break
                    data = self.transport.read(0.0)
                self.tick()
            except Exception:  # the link thread must outlive any one bad packet or handler
                log.exception("mavlink reader error (continuing)")

    # ---- receive -----------------------------------------------------------------------
    def add_listener(self, callback: Callable[[Any], None]) -> None:
        """Call `callback(msg)` for every valid message from the autopilot (reader thread)."""
        with self._lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[Any], None]) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def add_raw_tap(self, tap: Callable[[str, int, bytes], None]) -> None:
        """Call `tap(direction, t_ns, data)` with every byte chunk received ("rx") and every
        packed frame sent ("tx"), e.g. to write a .tlog beside the flight log."""
        with self._lock:
            self._raw_taps.append(tap)

    def _tap(self, direction: str, t_ns: int, data: bytes) -> None:
        for tap in list(self._raw_taps):
            try:
                tap(direction, t_ns, data)
            except Exception:
                log.exception("raw tap failed")

    def feed(self, data: bytes) -> int:
        """Parse received bytes; returns the number of valid messages handled."""
        if not data:
            return 0
        rx_ns = self.clock_ns()
        if self._raw_taps:
            self._tap("rx", rx_ns, bytes(data))
        n = 0
        with self._lock:
            self.bytes_received += len(data)
            msgs = self._parse(data)
            for msg in msgs:
                n += self._handle(msg, rx_ns)
            self._cond.notify_all()
        return n

    def _parse(self, data: bytes) -> list[Any]:
        out: list[Any] = []
        m = self._parse_one(data)
        while m is not None:
            if isinstance(m, mavlink2.MAVLink_bad_data) and "signature" in str(m.reason):
                self.rejected_signature += 1  # a whole, CRC-valid frame: no resync needed
            elif isinstance(m, mavlink2.MAVLink_bad_data):
                self.bad_data += 1
                self._resync(m)
            elif isinstance(m, mavlink2.MAVLink_unknown):
                # pymavlink skips the CRC check for ids it does not know, so this is as
                # likely noise that happened to start with a marker as a real message
                self.unknown += 1
                self._resync(m)
            else:
                out.append(m)
            m = self._parse_one(b"")
        return out

    def _parse_one(self, data: bytes) -> Any:
        while True:
            try:
                return self._mav.parse_char(data)
            except Exception as e:  # robust parsing should not raise; if it does, drop a byte
                self.bad_data += 1
                log.debug("parser error %s; skipping a byte", e)
                mav = self._mav
                mav.buf = mav.buf[mav.buf_index + 1:]
                mav.buf_index = 0
                mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                data = b""
                if not mav.buf:
                    return None

    def _resync(self, bad: Any) -> None:
        """After a frame failed (bad CRC, unknown id), rescan from one byte after its marker.

        pymavlink drops the whole would-be frame, so a stray 0xFD in noise would swallow
        the valid packets that follow it; rescanning recovers them.
        """
        if getattr(bad, "reason", "") == "Bad prefix" or len(bad.data) < 2:
            return
        mav = self._mav
        mav.buf = bytearray(bad.data[1:]) + mav.buf[mav.buf_index:]
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _handle(self, msg: Any, rx_ns: int) -> int:
        name = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.system_id, self.component_id):
            return 0  # our own echo (e.g. a UDP broadcast loop)
        if name == "HEARTBEAT":
            self._maybe_learn_autopilot(msg, src, rx_ns)
        if src != (self.target_system, self.target_component):
            self.ignored += 1
            return 0
        self.received[name] += 1
        handler = _HANDLERS.get(name)
        if handler is not None:
            try:
                handler(self, msg, rx_ns)
            except (ValueError, ArithmeticError) as e:  # bad numbers in one message: skip it
                log.warning("skipped bad %s: %s", name, e)
        for cb in list(self._listeners):
            try:
                cb(msg)
            except Exception:
                log.exception("mavlink listener failed on %s", name)
        return 1

    def _maybe_learn_autopilot(self, msg: Any, src: tuple[int, int], rx_ns: int) -> None:
        """Adopt the first autopilot heard (or a new one after the link was lost)."""
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in _NOT_A_VEHICLE:
            return
        if self.target_system is None or not self._connected_at(rx_ns):
            if src != (self.target_system, self.target_component):
                log.info("autopilot found: system %d component %d (%s)", src[0], src[1],
                         autopilot_modes.autopilot_name(msg.autopilot))
            self.target_system, self.target_component = src
            self._autopilot = autopilot_modes.autopilot_name(msg.autopilot)
            self._streams_due = True  # a new (or regained) autopilot: ask for telemetry

    # ---- message handlers (caller holds the lock) --------------------------------------
    def _stamp_ms(self, time_boot_ms: int, rx_ns: int) -> int:
        return self.clock_map.update(int(time_boot_ms) * 1_000_000, rx_ns)

    def _stamp_us(self, time_usec: int, rx_ns: int) -> int:
        if time_usec <= 0 or time_usec > _UNIX_TIME_US:
            return rx_ns  # no boot stamp (or Unix time): receive time is the best we have
        return self.clock_map.update(int(time_usec) * 1000, rx_ns)

    def _on_heartbeat(self, msg: Any, rx_ns: int) -> None:
        if self._last_ap_hb_ns is not None and rx_ns - self._last_ap_hb_ns >= _REREQUEST_GAP_NS:
            self._streams_due = True
        self._last_ap_hb_ns = rx_ns
        self._was_connected = True
        t = self._tel
        armed = bool(msg.base_mode & autopilot_modes.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed and not t.armed:
            self._home_due = True  # both autopilots set home on arming
        t.armed = armed
        t.system_status = int(msg.system_status)
        if msg.base_mode & autopilot_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            t.custom_mode = int(msg.custom_mode)
            new_mode = autopilot_modes.mode_name(self._autopilot, msg.custom_mode)
            if new_mode != t.mode:
                log.info("autopilot mode %s -> %s", t.mode, new_mode)
            t.mode = new_mode

    def _on_attitude(self, msg: Any, rx_ns: int) -> None:
        t_ns = self._stamp_ms(msg.time_boot_ms, rx_ns)
        self._set_attitude(t_ns, _quat_from_euler(msg.roll, msg.pitch, msg.yaw))

    def _on_attitude_quaternion(self, msg: Any, rx_ns: int) -> None:
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        self._set_attitude(self._stamp_ms(msg.time_boot_ms, rx_ns), q)

    def _set_attitude(self, t_ns: int, q: Sequence[float]) -> None:
        """Attitude as a body->NED quaternion [w, x, y, z] (scalars checked without numpy:
        this runs ~100 times a second)."""
        if not all(math.isfinite(c) for c in q):
            raise ValueError(f"non-finite quaternion {q}")
        n = math.sqrt(sum(c * c for c in q))
        if n < 1e-6:
            raise ValueError(f"zero quaternion {q}")
        qn = np.array(q, dtype=np.float64) / n
        self._tel.q_ned_body = qn
        self._tel.t_ns = max(self._tel.t_ns, t_ns)
        self.pose_history.add_attitude_quat(t_ns, qn)

    def _on_local_position_ned(self, msg: Any, rx_ns: int) -> None:
        t_ns = self._stamp_ms(msg.time_boot_ms, rx_ns)
        self._set_position(t_ns, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))

    def _set_position(self, t_ns: int, p: Sequence[float], v: Sequence[float] | None) -> None:
        if not all(math.isfinite(c) for c in p):
            raise ValueError("non-finite position")
        if v is not None and not all(math.isfinite(c) for c in v):
            v = None
        p_arr = np.array(p, dtype=np.float64)
        v_arr = None if v is None else np.array(v, dtype=np.float64)
        self._tel.p_ned_m = p_arr
        if v_arr is not None:
            self._tel.v_ned_m_s = v_arr
        self._tel.t_ns = max(self._tel.t_ns, t_ns)
        self.pose_history.add_position(t_ns, p_arr, v_arr)

    def _on_odometry(self, msg: Any, rx_ns: int) -> None:
        if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
            return  # e.g. LOCAL_FRD is not north-aligned: not our local NED
        t_ns = self._stamp_us(msg.time_usec, rx_ns)
        v: Sequence[float] | None = (msg.vx, msg.vy, msg.vz)
        q_ok = all(math.isfinite(c) for c in msg.q) and any(abs(c) > 1e-6 for c in msg.q)
        if q_ok:
            self._set_attitude(t_ns, msg.q)
        if msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD:
            # velocity is in the body frame
            v = R_from_quat(np.asarray(msg.q, float)) @ np.asarray(v, float) if q_ok else None
        elif msg.child_frame_id not in (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_NED):
            v = None
        self._set_position(t_ns, (msg.x, msg.y, msg.z), v)

    def _on_extended_sys_state(self, msg: Any, rx_ns: int) -> None:
        self._tel.landed_state = int(msg.landed_state)

    def _on_home_position(self, msg: Any, rx_ns: int) -> None:
        self.home = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_gps_global_origin(self, msg: Any, rx_ns: int) -> None:
        self.gps_origin = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_mission_current(self, msg: Any, rx_ns: int) -> None:
        self.mission_current_seq = int(msg.seq)

    def _on_command_ack(self, msg: Any, rx_ns: int) -> None:
        # PX4 publishes command acks to every MAVLink instance: one addressed to a ground
        # station (or another component) answers its command, not ours (0 = unaddressed)
        ts, tc = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
        if ts not in (0, self.system_id) or tc not in (0, self.component_id):
            return
        self._ack_serial += 1
        self._acks[int(msg.command)] = CommandAck(int(msg.command), int(msg.result), rx_ns,
                                                  self._ack_serial)
        if self._request_streams:
            self.streams.on_ack(int(msg.command), int(msg.result), rx_ns)

    def _on_statustext(self, msg: Any, rx_ns: int) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        text = text.rstrip("\x00")
        self.statustexts.append((rx_ns, int(msg.severity), text))
        log.log(_STATUSTEXT_LOG_LEVEL.get(int(msg.severity), logging.INFO),
                "autopilot says [%d]: %s", msg.severity, text)

    # ---- state -------------------------------------------------------------------------
    @property
    def autopilot(self) -> str:
        with self._lock:
            return self._autopilot

    @property
    def connected(self) -> bool:
        """An autopilot heartbeat arrived within the last `link_lost_s` seconds."""
        with self._lock:
            return self._connected_at(self.clock_ns())

    def _connected_at(self, now_ns: int) -> bool:
        return self._last_ap_hb_ns is not None and now_ns - self._last_ap_hb_ns <= self._lost_ns

    @property
    def mode(self) -> str:
        with self._lock:
            return self._tel.mode

    @property
    def armed(self) -> bool:
        with self._lock:
            return self._tel.armed

    @property
    def landed(self) -> bool:
        """From EXTENDED_SYS_STATE when the autopilot sends it, else 'not armed'."""
        with self._lock:
            return self._landed()

    def _landed(self) -> bool:
        ls = self._tel.landed_state
        if ls is None or ls == mavlink2.MAV_LANDED_STATE_UNDEFINED:
            if not self._tel.armed:
                return True
            # no EXTENDED_SYS_STATE: ArduCopter's HEARTBEAT says MAV_STATE_STANDBY while
            # land_complete (armed on the ground too), ACTIVE when flying; PX4 says
            # STANDBY only disarmed, so this only ever adds information
            return self._autopilot == "ardupilot" and self._tel.system_status == mavlink2.MAV_STATE_STANDBY
        return ls == mavlink2.MAV_LANDED_STATE_ON_GROUND

    @property
    def vehicle(self) -> VehicleState | None:
        """Latest vehicle state, or None until both a position and an attitude arrived."""
        with self._lock:
            t = self._tel
            if t.p_ned_m is None or t.q_ned_body is None:
                return None
            v = t.v_ned_m_s if t.v_ned_m_s is not None else np.zeros(3)
            return VehicleState(t_ns=t.t_ns, p_ned_m=t.p_ned_m.copy(), v_ned_m_s=v.copy(),
                                R_ned_body=R_from_quat(t.q_ned_body), armed=t.armed,
                                landed=self._landed(), mode=t.mode, autopilot=self._autopilot)

    def pose_at(self, t_ns: int) -> Pose | None:
        """Host pose at `t_ns` from the pose history (None outside its window)."""
        return self.pose_history.pose_at(t_ns)

    def wait_heartbeat(self, timeout_s: float = 10.0) -> bool:
        """Wait until an autopilot HEARTBEAT has been heard (True) or `timeout_s` passed."""
        return self.wait_for(lambda: self._connected_at(self.clock_ns()), timeout_s)

    def wait_vehicle(self, timeout_s: float = 10.0) -> VehicleState | None:
        """Wait for the first full vehicle state (position and attitude)."""
        self.wait_for(lambda: self._tel.p_ned_m is not None and self._tel.q_ned_body is not None,
                      timeout_s)
        return self.vehicle

    def last_ack(self, command: int) -> CommandAck | None:
        with self._lock:
            return self._acks.get(int(command))

    def summary(self) -> dict[str, Any]:
        """Counters for the run summary / flight log."""
        with self._lock:
            return {"url": self.url, "autopilot": self._autopilot,
                    "target": [self.target_system, self.target_component],
                    "sent": dict(self.sent), "received": dict(self.received),
                    "bad_data": self.bad_data, "unknown": self.unknown,
                    "rejected_signature": self.rejected_signature, "link_losses": self.link_losses,
                    "ignored": self.ignored,
                    "bytes_sent": self.bytes_sent, "bytes_received": self.bytes_received,
                    "clock_offset_ns": self.clock_map.offset_ns,
                    "autopilot_reboots": self.clock_map.reboots,
                    "streams_accepted": dict(self.streams.accepted),
                    "streams_refused": dict(self.streams.refused),
                    "data_streams": dict(self.streams.data_streams)}

    stats = summary

    # ---- periodic ----------------------------------------------------------------------
    def tick(self) -> None:
        """Send the heartbeat when due; the reader thread calls this, lockstep callers too."""
        now = self.clock_ns()
        with self._lock:
            up = self._connected_at(now)
            if self._was_connected and not up:
                self.link_losses += 1
                log.warning("autopilot heartbeat lost (%.1f s without one)", self._lost_ns * 1e-9)
            self._was_connected = up
            if self._request_streams and self.target_system is not None:
                self._tick_streams(now)
        if self._last_hb_sent_ns is None or now - self._last_hb_sent_ns >= self._hb_period_ns:
            self._last_hb_sent_ns = now
            self.send_heartbeat()

    def _tick_streams(self, now: int) -> None:
        """Start, continue or restart the telemetry requests (caller holds the lock)."""
        if self.clock_map.reboots != self._streams_reboots:
            self._streams_reboots = self.clock_map.reboots
            self._streams_due = True  # a rebooted autopilot forgot our rates
        if self._streams_due:
            self._streams_due = self._home_due = False
            self.streams.start(now, self._autopilot)
        elif self._home_due:
            self._home_due = False
            self.streams.request_once(now, "HOME_POSITION")
        else:
            self.streams.tick(now)
            self.streams.audit(now, self.received)

    def _send_data_stream(self, stream_id: int, rate_hz: int) -> None:
        """Legacy REQUEST_DATA_STREAM (ArduPilot's SRx_* rates; no acknowledgement)."""
        ts, tc = self._targets()
        self._send(self._mav.request_data_stream_encode(ts, tc, int(stream_id), int(rate_hz), 1))

    def poll(self, timeout_s: float = 0.0) -> int:
        """Read whatever the transport has (waiting up to `timeout_s` for the first bytes),
        handle it, and send the heartbeat when due. Returns valid messages handled.
        For use without the reader thread (after `start()` the thread does this)."""
        n = 0
        data = self.transport.read(timeout_s)
        while data:
            n += self.feed(data)
            data = self.transport.read(0.0)
        self.tick()
        return n

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until `predicate()` holds or `timeout_s` of companion-clock time passed.

        Moves data by whatever drives this link: the reader thread, the lockstep `pump`,
        or (neither) by polling the transport itself.
        """
        t_end = self.clock_ns() + int(timeout_s * 1e9)
        while True:
            with self._lock:
                if predicate():
                    return True
            if self.clock_ns() >= t_end:
                return False
            if self._pump is not None:
                self._pump(0.01)
            elif self._thread is not None:
                with self._cond:
                    self._cond.wait(0.01)
            else:
                self.poll(0.01)

    # ---- send --------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        with self._send_lock:
            self._mav.send(msg)
        with self._lock:
            self.sent[msg.get_type()] += 1

    def _wrote(self, n: int) -> None:
        self.bytes_sent += n

    def _targets(self) -> tuple[int, int]:
        return (self.target_system if self.target_system is not None else self.system_id,
                self.target_component if self.target_component is not None else 1)

    def time_boot_ms(self) -> int:
        """Companion uptime (since this link was made) in ms, for the stamps we send."""
        return ((self.clock_ns() - self._t0_ns) // 1_000_000) & 0xFFFFFFFF

    def send_heartbeat(self) -> None:
        self._send(self._mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                              0, 0, mavlink2.MAV_STATE_ACTIVE))

    def send_sys_status(self, *, healthy: bool, enabled: bool = True, load_permille: int = 0) -> None:
        """SYS_STATUS with the MAV_SYS_STATUS_OBSTACLE_AVOIDANCE bit present / enabled /
        healthy, so a ground station can show whether avoidance is working; battery fields
        are "unknown" (-1 / UINT16_MAX), as for a component without a battery."""
        bit = MAV_SYS_STATUS_OBSTACLE_AVOIDANCE
        self._send(self._mav.sys_status_encode(
            bit, bit if enabled else 0, bit if healthy else 0, int(np.clip(load_permille, 0, 1000)),
            0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0))

    def send_velocity_ned(self, v_ned_m_s: Sequence[float] | np.ndarray,
                          yaw_rate_rad_s: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with velocity only (and yaw rate if given)."""
        v = np.asarray(v_ned_m_s, dtype=np.float64).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"v_ned_m_s must be 3 finite numbers, got {v_ned_m_s!r}")
        if yaw_rate_rad_s is not None and not np.isfinite(yaw_rate_rad_s):
            raise ValueError(f"yaw_rate_rad_s must be finite, got {yaw_rate_rad_s!r}")
        mask = TYPE_MASK_VELOCITY if yaw_rate_rad_s is None else TYPE_MASK_VELOCITY_YAW_RATE
        ts, tc = self._targets()
        self._send(self._mav.set_position_target_local_ned_encode(
            self.time_boot_ms(), ts, tc, mavlink2.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, 0.0,
            float(v[0]), float(v[1]), float(v[2]), 0.0, 0.0, 0.0, 0.0,
            float(yaw_rate_rad_s or 0.0)))

    def send_obstacle_distance(self, distances_cm: np.ndarray, *, increment_deg: float,
                               angle_offset_deg: float, min_distance_cm: int,
                               max_distance_cm: int, t_us: int | None = None,
                               sensor_type: int = mavlink2.MAV_DISTANCE_SENSOR_UNKNOWN) -> None:
        """OBSTACLE_DISTANCE in MAV_FRAME_BODY_FRD: 72 uint16 cm values, 0 = touching,
        max+1 = nothing there, 65535 = not seen; bin i covers angle_offset + i * increment
        (degrees, 0 = forward, clockwise positive)."""
        d = np.asarray(distances_cm).reshape(-1)
        if d.shape != (OBSTACLE_DISTANCE_BINS,):
            raise ValueError(f"OBSTACLE_DISTANCE needs {OBSTACLE_DISTANCE_BINS} distances, got {d.shape}")
        if not np.all(np.isfinite(d)) or d.min() < 0 or d.max() > 65535:
            raise ValueError("OBSTACLE_DISTANCE distances must be uint16 centimetres")
        if not 0 < increment_deg <= 255 or not 0 <= min_distance_cm <= max_distance_cm <= 65535:
            raise ValueError(f"bad OBSTACLE_DISTANCE limits: increment {increment_deg} deg, "
                             f"range {min_distance_cm}..{max_distance_cm} cm")
        t_us = int(self.clock_ns() // 1000) if t_us is None else int(t_us)
        self._send(self._mav.obstacle_distance_encode(
            t_us, int(sensor_type), [int(x) for x in d], max(1, int(round(increment_deg))),
            int(min_distance_cm), int(max_distance_cm), float(increment_deg),
            float(angle_offset_deg), mavlink2.MAV_FRAME_BODY_FRD))

    def send_obstacle_distance_3d(self, points_body_m: np.ndarray, obstacle_ids: Sequence[int], *,
                                  min_distance_m: float, max_distance_m: float,
                                  time_boot_ms: int | None = None,
                                  sensor_type: int = mavlink2.MAV_DISTANCE_SENSOR_UNKNOWN) -> None:
        """One OBSTACLE_DISTANCE_3D per point (metres, body FRD), all with one time_boot_ms
        so the autopilot groups them as one scan."""
        pts = np.asarray(points_body_m, dtype=np.float64).reshape(-1, 3)
        if len(obstacle_ids) != len(pts) or not np.all(np.isfinite(pts)):
            raise ValueError("need one obstacle id per finite (x, y, z) point")
        ms = self.time_boot_ms() if time_boot_ms is None else int(time_boot_ms)
        for p, oid in zip(pts, obstacle_ids, strict=True):
            self._send(self._mav.obstacle_distance_3d_encode(
                ms, int(sensor_type), mavlink2.MAV_FRAME_BODY_FRD, int(oid) & 0xFFFF,
                float(p[0]), float(p[1]), float(p[2]), float(min_distance_m), float(max_distance_m)))

    def send_statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT; texts over 50 bytes go as MAVLink 2 chunks sharing one id."""
        raw = text.encode("utf-8", "replace")
        chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, max(len(raw), 1), STATUSTEXT_CHUNK)]
        msg_id = 0
        if len(chunks) > 1:
            with self._lock:
                self._statustext_id = self._statustext_id % 65535 + 1
                msg_id = self._statustext_id
        for i, c in enumerate(chunks):
            self._send(self._mav.statustext_encode(int(severity), c, msg_id, i))

    def send_collision(self, id: int, action: int, threat_level: int, time_to_min_s: float,
                       alt_min_m: float, horiz_min_m: float, *,
                       src: int = mavlink2.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT) -> None:
        """COLLISION (247). MAVLink has no 'onboard sensor' source; `src` is settable."""
        self._send(self._mav.collision_encode(int(src), int(id), int(action), int(threat_level),
                                              float(time_to_min_s), float(alt_min_m),
                                              float(horiz_min_m)))

    def send_command_long(self, command: int, params: Sequence[float] = (), confirmation: int = 0) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        ts, tc = self._targets()
        self._send(self._mav.command_long_encode(ts, tc, int(command), int(confirmation) & 0xFF, *p))

    def command_long(self, command: int, params: Sequence[float] = (), *, timeout_s: float = 1.0,
                     retries: int = 3, wait: bool = True,
                     in_progress_timeout_s: float = 10.0) -> int | None:
        """COMMAND_LONG, resent (confirmation+1) until a COMMAND_ACK for it arrives.

        Returns the MAV_RESULT (None when `wait` is False); raises CommandTimeout when no
        ack came after `retries` sends. After MAV_RESULT_IN_PROGRESS the command is not resent
        (the command protocol says the autopilot is working on it): the final ack is awaited
        for up to `in_progress_timeout_s` after the last progress report.
        """
        if not wait:
            self.send_command_long(command, params)
            return None
        before = self.last_ack(command)
        seen = before.serial if before is not None else 0
        for attempt in range(max(1, retries)):
            self.send_command_long(command, params, confirmation=attempt)
            wait_s = timeout_s
            while self.wait_for(self._ack_newer_than(command, seen), wait_s):
                ack = self._acks[int(command)]
                seen = ack.serial
                if ack.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                    return ack.result
                wait_s = max(timeout_s, in_progress_timeout_s)
            if wait_s > timeout_s:
                raise CommandTimeout(f"command {command} stayed IN_PROGRESS with no result for "
                                     f"{wait_s} s on {self.url or 'link'}")
        raise CommandTimeout(f"no COMMAND_ACK for command {command} after {retries} tries "
                             f"on {self.url or 'link'}")

    def _ack_newer_than(self, command: int, serial: int) -> Callable[[], bool]:
        def fresh() -> bool:
            ack = self._acks.get(int(command))
            return ack is not None and ack.serial > serial
        return fresh

    def set_mode(self, name: str, *, wait: bool = True, timeout_s: float = 1.0,
                 retries: int = 3) -> int | None:
        """MAV_CMD_DO_SET_MODE for a mode name of the connected autopilot's table."""
        ap = self.autopilot
        if ap == "unknown":
            raise RuntimeError("set_mode: autopilot kind not known yet (no HEARTBEAT seen)")
        params = autopilot_modes.do_set_mode_params(ap, name)
        return self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, params, timeout_s=timeout_s,
                                 retries=retries, wait=wait)

    def set_mode_async(self, name: str) -> None:
        """Request a mode without waiting for the ack (for the 20 Hz output loop); the result
        shows in HEARTBEAT and in `last_ack(MAV_CMD_DO_SET_MODE)`. Unknown autopilot or mode
        is logged and skipped."""
        try:
            self.set_mode(name, wait=False)
        except (RuntimeError, ValueError, KeyError) as e:
            log.warning("set_mode %s skipped: %s", name, e)

    def arm(self, *, wait: bool = True, timeout_s: float = 1.0, retries: int = 3) -> int | None:
        return self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,),
                                 timeout_s=timeout_s, retries=retries, wait=wait)

    def disarm(self, *, force: bool = False, wait: bool = True, timeout_s: float = 1.0,
               retries: int = 3) -> int | None:
        # 21196 is the documented magic number that forces a disarm in flight
        params = (0.0, 21196.0 if force else 0.0)
        return self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params,
                                 timeout_s=timeout_s, retries=retries, wait=wait)

    def takeoff(self, alt_m: float, *, wait: bool = True, timeout_s: float = 1.0,
                retries: int = 3) -> int | None:
        """MAV_CMD_NAV_TAKEOFF to `alt_m` above home.

        ArduPilot takes param7 relative to home; PX4 takes it AMSL (NaN = its default
        MIS_TAKEOFF_ALT), so for PX4 home altitude is added when HOME_POSITION is known.
        """
        nan = float("nan")
        if self.autopilot == "px4":
            alt = self.home.alt_m + alt_m if self.home is not None else nan
            params = (nan, 0.0, 0.0, nan, nan, nan, alt)
        else:
            params = (0.0, 0.0, 0.0, nan, 0.0, 0.0, float(alt_m))
        return self.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, params, timeout_s=timeout_s,
                                 retries=retries, wait=wait)

    def request_message_interval(self, msg_id: int, hz: float, *, wait: bool = False,
                                 timeout_s: float = 1.0) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL; hz <= 0 stops the message."""
        interval_us = -1.0 if hz <= 0 else 1e6 / hz
        return self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us),
                                 timeout_s=timeout_s, wait=wait)

    def send_message(self, msg: Any) -> None:
        """Send any encoded pymavlink message (e.g. from `link.mav.<name>_encode(...)`)."""
        self._send(msg)

    @property
    def mav(self) -> Any:
        """The pymavlink MAVLink object, for `*_encode` helpers; send through `send_message`."""
        return self._mav


class _Writer:
    """File-like sink pymavlink writes packed frames into."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        data = bytes(buf)
        link = self._link
        link.transport.write(data)
        link._wrote(len(data))
        if link._raw_taps:
            link._tap("tx", link.clock_ns(), data)


_HANDLERS: dict[str, Callable[[MavlinkLink, Any, int], None]] = {
    "HEARTBEAT": MavlinkLink._on_heartbeat,
    "ATTITUDE": MavlinkLink._on_attitude,
    "ATTITUDE_QUATERNION": MavlinkLink._on_attitude_quaternion,
    "LOCAL_POSITION_NED": MavlinkLink._on_local_position_ned,
    "ODOMETRY": MavlinkLink._on_odometry,
    "EXTENDED_SYS_STATE": MavlinkLink._on_extended_sys_state,
    "HOME_POSITION": MavlinkLink._on_home_position,
    "GPS_GLOBAL_ORIGIN": MavlinkLink._on_gps_global_origin,
    "MISSION_CURRENT": MavlinkLink._on_mission_current,
    "COMMAND_ACK": MavlinkLink._on_command_ack,
    "STATUSTEXT": MavlinkLink._on_statustext,
}


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """[w, x, y, z] of the ZYX (yaw, pitch, roll) rotation, as `frames.R_from_euler`."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
