"""Flight logs: what the companion saw, thought and did, in MCAP files plus a raw MAVLink .tlog.

Layout of a log directory:

    flight-0000.mcap, flight-0001.mcap, ...   one file about every `rotate_s` of log time
    mavlink.tlog                              every MAVLink packet in and out

Why MCAP (the `mcap` package) rather than a format of our own: it is what Foxglove and Rerun
open, it has chunk CRCs (a damaged chunk is detected, not misread), and its records can be
read by a plain linear scan when the summary at the end is missing, which is exactly the
state a crash leaves a file in. Messages are JSON (`message_encoding="json"`), so the files
need no code generation and any tool can read them. Channels (the one table, `TOPICS`):

- `/camera/depth`: `foxglove.CompressedImage`, depth as a 16-bit PNG of millimetres
  (0 = no depth, values beyond 65.535 m are "no depth" too), plus a `companion` field with
  what the image panel does not need: capture `t_ns`, `seq`, the camera model and the pose
  at capture. Depth is stored to the nearest millimetre (error <= 0.5 mm).
- `/tf`: `foxglove.FrameTransform` `ned` -> `base_link` for each vehicle state (viz only).
- `/tracks/scene`: `foxglove.SceneUpdate`, one cube per track (viz only).
- `/detections`, `/targets`, `/tracks`, `/decision`, `/act`, `/vehicle`: our own small JSON
  schemas, lossless (floats are written with Python's exact repr; non-finite floats as
  the strings "inf", "-inf", "nan" because JSON has no such numbers).

Times: a message's log time is the `t_ns` of the data (capture time for perception data,
the tick time for decisions and output steps), on the companion's one clock. The tlog's
timestamps are that clock plus `epoch_offset_ns` in microseconds, the layout MAVProxy and
QGroundControl write (8-byte big-endian microseconds + one raw packet); give the offset to
the Unix epoch when the clock is `time.monotonic_ns`.

Crash safety: small chunks (`chunk_bytes`), and at every chunk boundary (and at least every
`flush_s` of log time) the MCAP file and the tlog are flushed and fsynced, so a crash loses
at most the open chunk. The reader scans files linearly, and stops at the first damaged or
truncated record of a file with a logged note of what it skipped.

Thread-safety: one lock around every write; the companion's stage threads and the MAVLink
reader call in concurrently. A failing write (disk full, a value that cannot be encoded) is
logged and counted, never raised into the caller: logging must not bring down avoidance.
"""

from __future__ import annotations

import base64
import heapq
import json
import logging
import math
import os
import queue
import struct
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.frames import quat_from_R
from companion.handover import SendVelocity, SetMode, StatusText
from companion.types import (
    CameraModel,
    DepthFrame,
    Detection,
    Pose,
    Target,
    Track,
    VehicleState,
    VelocityCommand,
)

log = logging.getLogger(__name__)

DEPTH_UNIT_M = 0.001
MCAP_PATTERN = "flight-*.mcap"
TLOG_NAME = "mavlink.tlog"

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}


def _own(title: str, **props: Any) -> dict:
    return {"title": title, "type": "object", "properties": {"t_ns": {"type": "integer"}, **props}}


_ARRAY = {"type": "array"}

# topic -> (schema name, JSON schema). Foxglove's own schema names where the panel exists.
TOPICS: dict[str, tuple[str, dict]] = {
    "/camera/depth": ("foxglove.CompressedImage", {
        "title": "foxglove.CompressedImage", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"},
                       "format": {"type": "string"}, "companion": {"type": "object"}}}),
    "/tf": ("foxglove.FrameTransform", {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT}}),
    "/tracks/scene": ("foxglove.SceneUpdate", {
        "title": "foxglove.SceneUpdate", "type": "object",
        "properties": {"deletions": _ARRAY, "entities": _ARRAY}}),
    "/detections": ("companion.Detections", _own("companion.Detections", frame_seq={"type": "integer"},
                                                 detections=_ARRAY, cues=_ARRAY)),
    "/targets": ("companion.Targets", _own("companion.Targets", frame_seq={"type": "integer"},
                                           targets=_ARRAY)),
    "/tracks": ("companion.Tracks", _own("companion.Tracks", tracks=_ARRAY)),
    "/decision": ("companion.Decision", _own("companion.Decision", command={"type": "object"},
                                             t_capture_ns={"type": ["integer", "null"]},
                                             vehicle_id={"type": ["integer", "null"]})),
    "/act": ("companion.Act", _own("companion.Act", vehicle_id={"type": "integer"}, actions=_ARRAY,
                                   command_t_ns={"type": ["integer", "null"]})),
    "/vehicle": ("companion.VehicleState", _own("companion.VehicleState", vehicle_id={"type": "integer"})),
}


# --- values <-> JSON ---------------------------------------------------------------------
def _num(x: float) -> float | str:
    x = float(x)
    return x if math.isfinite(x) else str(x)


def _f(v: float | str) -> float:
    return float(v)


def _arr(a: np.ndarray | None) -> list | None:
    return None if a is None else np.asarray(a, dtype=np.float64).tolist()


def _np(v: list | None) -> np.ndarray | None:
    return None if v is None else np.asarray(v, dtype=np.float64)


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _pose_json(p: Pose | None) -> dict | None:
    if p is None:
        return None
    return {"t_ns": int(p.t_ns), "p_ned_m": _arr(p.p_ned_m), "R_ned_body": _arr(p.R_ned_body)}


def _pose(d: dict | None) -> Pose | None:
    return None if d is None else Pose(int(d["t_ns"]), _np(d["p_ned_m"]), _np(d["R_ned_body"]))


def _camera_json(cam: CameraModel) -> dict:
    return {**cam.to_json_dict(DEPTH_UNIT_M), "R_body_cam": _arr(cam.R_body_cam),
            "t_body_cam_m": _arr(cam.t_body_cam_m)}


def _camera(d: dict) -> CameraModel:
    return CameraModel.from_json_dict(d).with_mount(_np(d["R_body_cam"]), _np(d["t_body_cam_m"]))


def _detection_json(d: Detection) -> dict:
    return {"bbox": [int(v) for v in d.bbox], "confidence": float(d.confidence), "label": d.label}


def _cues(raw) -> tuple[tuple[int, int, int, int], ...] | None:
    """A /detections record's "cues" (lists of four pixel coordinates), or None when absent."""
    if raw is None:
        return None
    return tuple((int(b[0]), int(b[1]), int(b[2]), int(b[3])) for b in raw)


def _detection(d: dict) -> Detection:
    return Detection(tuple(int(v) for v in d["bbox"]), float(d["confidence"]), str(d["label"]))


def _target_json(t: Target) -> dict:
    return {"t_ns": int(t.t_ns), "p_cam_m": _arr(t.p_cam_m), "cov_cam_m2": _arr(t.cov_cam_m2),
            "detection": _detection_json(t.detection), "p_ned_m": _arr(t.p_ned_m),
            "cov_ned_m2": _arr(t.cov_ned_m2)}


def _target(d: dict) -> Target:
    return Target(int(d["t_ns"]), _np(d["p_cam_m"]), _np(d["cov_cam_m2"]), _detection(d["detection"]),
                  _np(d["p_ned_m"]), _np(d["cov_ned_m2"]))


def _track_json(t: Track) -> dict:
    return {"track_id": int(t.track_id), "t_ns": int(t.t_ns), "x_ned": _arr(t.x_ned),
            "P_ned": _arr(t.P_ned), "confirmed": bool(t.confirmed), "hits": int(t.hits),
            "misses": int(t.misses)}


def _track(d: dict) -> Track:
    return Track(int(d["track_id"]), int(d["t_ns"]), _np(d["x_ned"]), _np(d["P_ned"]),
                 bool(d["confirmed"]), int(d["hits"]), int(d["misses"]))


def command_json(c: VelocityCommand) -> dict:
    return {"t_ns": int(c.t_ns), "v_ned_m_s": _arr(c.v_ned_m_s), "threat": bool(c.threat),
            "reason": c.reason, "min_separation_m": _num(c.min_separation_m),
            "time_to_cpa_s": _num(c.time_to_cpa_s)}


def _command(d: dict) -> VelocityCommand:
    return VelocityCommand(int(d["t_ns"]), _np(d["v_ned_m_s"]), bool(d["threat"]), str(d["reason"]),
                           _f(d["min_separation_m"]), _f(d["time_to_cpa_s"]))


def _vehicle_json(v: VehicleState) -> dict:
    return {"t_ns": int(v.t_ns), "p_ned_m": _arr(v.p_ned_m), "v_ned_m_s": _arr(v.v_ned_m_s),
            "R_ned_body": _arr(v.R_ned_body), "armed": bool(v.armed), "landed": bool(v.landed),
            "mode": v.mode, "autopilot": v.autopilot}


def _vehicle(d: dict) -> VehicleState:
    return VehicleState(int(d["t_ns"]), _np(d["p_ned_m"]), _np(d["v_ned_m_s"]), _np(d["R_ned_body"]),
                        bool(d["armed"]), bool(d["landed"]), str(d["mode"]), str(d["autopilot"]))


def action_json(a: object) -> dict:
    """A hand-over action (what the output step sent) as JSON."""
    if isinstance(a, SendVelocity):
        yaw = None if a.yaw_rate_rad_s is None else float(a.yaw_rate_rad_s)
        return {"type": "velocity", "v_ned_m_s": _arr(a.v_ned_m_s), "yaw_rate_rad_s": yaw}
    if isinstance(a, SetMode):
        return {"type": "set_mode", "name": a.name}
    if isinstance(a, StatusText):
        return {"type": "statustext", "text": a.text, "severity": int(a.severity)}
    raise ValueError(f"not a hand-over action: {a!r}")


def _action(d: dict) -> object:
    kind = d["type"]
    if kind == "velocity":
        return SendVelocity(_np(d["v_ned_m_s"]), d["yaw_rate_rad_s"])
    if kind == "set_mode":
        return SetMode(str(d["name"]))
    if kind == "statustext":
        return StatusText(str(d["text"]), int(d["severity"]))
    raise ValueError(f"unknown action type {kind!r}")


# Level 1 without PNG's row filters: on rendered stereo depth (zed-vga, bench/flightlog.py)
# that took 4.9 ms CPU and 59 kB a frame against 13 ms and 109 kB for OpenCV's default
# adaptive filtering at level 1 (the filters turn stereo noise and the large zero areas of
# sky into more entropy, not less). OpenCV before 4.11 has no filter switch: default there.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def encode_depth_png(depth_m: np.ndarray) -> bytes:
    """Depth (metres, HxW) as a 16-bit PNG of millimetres; invalid or beyond 65.535 m -> 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty HxW array, got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        mm = np.rint(np.where(np.isfinite(d) & (d > 0), d, 0.0) / DEPTH_UNIT_M)
    mm[(mm < 0) | (mm > 65535)] = 0
    ok, buf = cv2.imencode(".png", mm.astype(np.uint16), _PNG_PARAMS)
    if not ok:
        raise ValueError("PNG encoding of the depth map failed")
    return buf.tobytes()


def decode_depth_png(data: bytes) -> np.ndarray:
    """The inverse of `encode_depth_png`: float32 metres, 0 = no depth."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError("depth image is not a 16-bit single-channel PNG")
    return img.astype(np.float32) * np.float32(DEPTH_UNIT_M)


# --- records the reader yields -------------------------------------------------------------
@dataclass(frozen=True)
class DetectionsRecord:
    t_ns: int
    frame_seq: int
    detections: tuple[Detection, ...]
    cues: tuple[tuple[int, int, int, int], ...] | None = None  # None: not recorded (older logs)


@dataclass(frozen=True)
class TargetsRecord:
    t_ns: int
    frame_seq: int
    targets: tuple[Target, ...]


@dataclass(frozen=True)
class TracksRecord:
    t_ns: int  # capture time of the frame the tracker update was for
    tracks: tuple[Track, ...]


@dataclass(frozen=True)
class DecisionRecord:
    t_ns: int  # when avoidance decided
    command: VelocityCommand
    t_capture_ns: int | None  # capture time of the track set it decided on (None: no tracks yet)
    vehicle_id: int | None


@dataclass(frozen=True)
class ActRecord:
    t_ns: int  # one output step
    vehicle_id: int
    actions: tuple[object, ...]
    command_t_ns: int | None = None  # the decision it acted on (None: none yet)


@dataclass(frozen=True)
class VehicleRecord:
    vehicle_id: int
    vehicle: VehicleState


@dataclass(frozen=True)
class LogMessage:
    topic: str
    t_ns: int
    value: Any  # DepthFrame | DetectionsRecord | ... ; dict for the viz topics


# --- .tlog --------------------------------------------------------------------------------
class MavlinkFramer:
    """Splits a byte stream into whole MAVLink 1/2 packets (checked by CRC where the message
    is known to the dialect), so each gets its own tlog timestamp. Bytes that do not frame
    are dropped and counted."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out: list[bytes] = []
        buf = self._buf
        while buf:
            starts = [i for i in (buf.find(0xFD), buf.find(0xFE)) if i >= 0]
            if not starts:
                self.dropped_bytes += len(buf)
                buf.clear()
                break
            start = min(starts)
            if start:
                self.dropped_bytes += start
                del buf[:start]
            n = self._packet_length(buf)
            if n is None or len(buf) < n:
                break  # wait for the rest
            if self._crc_ok(buf, n):
                out.append(bytes(buf[:n]))
                del buf[:n]
            else:
                self.dropped_bytes += 1
                del buf[:1]
        return out

    @staticmethod
    def _packet_length(buf: bytearray) -> int | None:
        if buf[0] == 0xFD:
            if len(buf) < 3:
                return None
            return 10 + buf[1] + 2 + (13 if buf[2] & 0x01 else 0)
        return 6 + buf[1] + 2 if len(buf) >= 2 else None

    @staticmethod
    def _crc_ok(buf: bytearray, n: int) -> bool:
        v2 = buf[0] == 0xFD
        header = 10 if v2 else 6
        msgid = (buf[7] | buf[8] << 8 | buf[9] << 16) if v2 else buf[5]
        cls = mavlink2.mavlink_map.get(msgid)
        if cls is None:
            return True  # not in our dialect: cannot check, keep it
        end = header + buf[1]
        crc = mavlink2.x25crc(bytes(buf[1:end]))
        crc.accumulate(bytes([cls.crc_extra]))
        return crc.crc == (buf[end] | buf[end + 1] << 8)


class TlogWriter:
    """Appends `timestamp_us (uint64 big-endian) + packet` records; not thread-safe alone."""

    def __init__(self, path: Path, *, epoch_offset_ns: int = 0) -> None:
        self._f = open(path, "ab")
        self.epoch_offset_ns = int(epoch_offset_ns)
        self._framers = {"rx": MavlinkFramer(), "tx": MavlinkFramer()}
        self.packets = 0

    def write(self, direction: str, t_ns: int, data: bytes) -> None:
        framer = self._framers.get(direction)
        if framer is None:
            raise ValueError(f"direction must be rx or tx, not {direction!r}")
        stamp = struct.pack(">Q", max(0, (int(t_ns) + self.epoch_offset_ns) // 1000))
        for packet in framer.feed(data):
            self._f.write(stamp + packet)
            self.packets += 1

    @property
    def dropped_bytes(self) -> int:
        return sum(f.dropped_bytes for f in self._framers.values())

    def sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self.sync()
            self._f.close()


# --- writer -------------------------------------------------------------------------------
class _CountingFile:
    """The MCAP writer's output: counts bytes so we know when a chunk reached the file."""

    def __init__(self, path: Path) -> None:
        self.f = open(path, "wb")
        self.written = 0

    def write(self, data: bytes) -> int:
        self.written += len(data)
        return self.f.write(data)

    def tell(self) -> int:
        return self.f.tell()

    def flush(self) -> None:
        self.f.flush()

    def sync(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


class FlightLogWriter:
    """Writes a flight log directory (see the module docstring).

    The write_* methods only queue the (immutable) values; one background thread encodes
    them (the 16-bit PNG is the costly part, some 10-40 ms a VGA frame) and writes, so
    recording adds no latency to the stages that call in. At most `max_pending_frames`
    depth frames wait in the queue: beyond that a frame is dropped (counted in `stats()`)
    rather than stalling the caller, or with `drop_frames=False` (offline, e.g. a replay
    writing a log) the caller waits; the small messages are always queued.

    Keyword-only tuning: `rotate_s` (new MCAP file after this much log time), `chunk_bytes`
    (MCAP chunk size, the most a crash can lose), `flush_s` (close a chunk at least this
    often in log time, so quiet periods reach the disk too), `epoch_offset_ns` (tlog clock
    offset), `session` (how the companion was built: stored as metadata in every file so
    replay can rebuild it; values must be JSON-serialisable).
    """

    def __init__(self, path_dir: str | Path, *, rotate_s: float = 60.0, chunk_bytes: int = 64 * 1024,
                 flush_s: float = 1.0, epoch_offset_ns: int = 0, session: dict | None = None,
                 compression: str = "zstd", max_pending_frames: int = 16,
                 drop_frames: bool = True) -> None:
        if rotate_s <= 0 or chunk_bytes <= 0 or flush_s <= 0 or max_pending_frames < 1:
            raise ValueError("rotate_s, chunk_bytes, flush_s and max_pending_frames must be > 0")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd | lz4 | none, not {compression!r}")
        self.session = dict(session or {})
        json.dumps(self.session)  # fail here, not in the writer thread
        self.dir = Path(path_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        if any(self.dir.glob(MCAP_PATTERN)):
            raise ValueError(f"{self.dir} already holds a flight log; give a new directory")
        self.rotate_ns = int(rotate_s * 1e9)
        self.flush_ns = int(flush_s * 1e9)
        self.chunk_bytes = int(chunk_bytes)
        self.max_pending_frames = int(max_pending_frames)
        self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                             "none": CompressionType.NONE}[compression]
        self._lock = threading.Lock()  # caller side: ids, pending count, closed flag
        self._frame_done = threading.Condition(self._lock)
        self.drop_frames = bool(drop_frames)
        self._queue: queue.Queue = queue.Queue()
        self._tlog = TlogWriter(self.dir / TLOG_NAME, epoch_offset_ns=epoch_offset_ns)
        self._file: _CountingFile | None = None
        self._mcap: Writer | None = None
        self._channels: dict[str, int] = {}
        self._file_t0_ns = 0
        self._last_flush_ns = 0
        self._synced_bytes = 0
        self._last_vehicle: VehicleState | None = None
        self._vehicle_id = -1
        self._pending_frames = 0
        self.frames_dropped = 0
        self.files: list[Path] = []
        self.messages = 0
        self.errors = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
        self._thread.start()

    # --- public writes: cheap, thread-safe, never raise -------------------------------------
    def write_frame(self, frame: DepthFrame) -> None:
        """The depth map (16-bit PNG millimetres), camera model and pose at capture."""
        with self._lock:
            if self._closed:
                return
            while not self.drop_frames and self._pending_frames >= self.max_pending_frames \
                    and self._thread.is_alive():
                self._frame_done.wait(1.0)
            if self._pending_frames >= self.max_pending_frames:
                self.frames_dropped += 1
                if self.frames_dropped in (1, 10, 100, 1000):
                    log.warning("flight log: writer behind, %d frames dropped", self.frames_dropped)
                return
            self._pending_frames += 1
        self._queue.put(("frame", frame))

    def write_detections(self, t_ns: int, frame_seq: int, detections: Iterable[Detection],
                         cues: Iterable[tuple[int, int, int, int]] | None = None) -> None:
        """A frame's detections, and the cues the detector was given (`companion.cues`; None:
        a companion that does not cue), so that a replay cues its detector the same way."""
        detections = tuple(detections)
        cues = None if cues is None else [[int(c) for c in box] for box in cues]
        self._put("/detections", t_ns, lambda: {
            "t_ns": int(t_ns), "frame_seq": int(frame_seq),
            "detections": [_detection_json(d) for d in detections],
            **({} if cues is None else {"cues": cues})})

    def write_targets(self, t_ns: int, frame_seq: int, targets: Iterable[Target]) -> None:
        targets = tuple(targets)
        self._put("/targets", t_ns, lambda: {
            "t_ns": int(t_ns), "frame_seq": int(frame_seq), "targets": [_target_json(t) for t in targets]})

    def write_tracks(self, t_ns: int, tracks: Iterable[Track]) -> None:
        """The tracker's output for the frame captured at `t_ns` (plus a Foxglove scene)."""
        tracks = tuple(tracks)
        self._put("/tracks", t_ns, lambda: {"t_ns": int(t_ns), "tracks": [_track_json(t) for t in tracks]})
        self._put("/tracks/scene", t_ns, lambda: _scene(t_ns, tracks))

    def write_vehicle(self, vehicle: VehicleState, *, t_ns: int | None = None) -> int | None:
        """Records a vehicle state once (the same object again is not rewritten); returns
        its id, which decisions and output steps refer to. None when closed. `t_ns`: the
        time of the step that refers to it; the message is logged at the earlier of that
        and the state's own time, so a reader meets it before the step."""
        with self._lock:
            if self._closed:
                return None
            if vehicle is self._last_vehicle:
                return self._vehicle_id
            self._vehicle_id += 1
            self._last_vehicle = vehicle
            vid = self._vehicle_id
        t_log = vehicle.t_ns if t_ns is None else min(int(t_ns), int(vehicle.t_ns))
        self._put("/vehicle", t_log, lambda: {"vehicle_id": vid, **_vehicle_json(vehicle)})
        self._put("/tf", t_log, lambda: _transform(vehicle))
        return vid

    def write_decision(self, t_ns: int, command: VelocityCommand, *, t_capture_ns: int | None = None,
                       vehicle: VehicleState | None = None) -> None:
        """What avoidance decided at `t_ns`, on the track set captured at `t_capture_ns`, for
        `vehicle` (recorded too)."""
        vid = self.write_vehicle(vehicle, t_ns=t_ns) if vehicle is not None else None
        self._put("/decision", t_ns, lambda: {
            "t_ns": int(t_ns), "command": command_json(command),
            "t_capture_ns": None if t_capture_ns is None else int(t_capture_ns), "vehicle_id": vid})

    def write_act(self, t_ns: int, vehicle: VehicleState, actions: Iterable[object], *,
                  command: VelocityCommand | None = None) -> None:
        """One output step: the vehicle state it saw, the command it acted on (referred to by
        the command's `t_ns`, the time it was decided) and the hand-over actions it took."""
        actions = tuple(actions)
        vid = self.write_vehicle(vehicle, t_ns=t_ns)
        cmd_t = None if command is None else int(command.t_ns)
        if vid is not None:
            self._put("/act", t_ns, lambda: {"t_ns": int(t_ns), "vehicle_id": vid, "command_t_ns": cmd_t,
                                             "actions": [action_json(a) for a in actions]})

    def raw_tap(self, direction: str, t_ns: int, data: bytes) -> None:
        """For `MavlinkLink.add_raw_tap`: the packets go to the .tlog."""
        if not self._closed:
            self._queue.put(("tlog", (direction, int(t_ns), bytes(data))))

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until everything queued so far is written and synced to disk."""
        done = threading.Event()
        if self._closed:
            return True
        self._queue.put(("sync", done))
        return done.wait(timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the open MCAP file (its summary makes it seekable)
        and the tlog."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._queue.put(("stop", None))
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("flight log: writer thread did not finish within %.0f s", timeout_s)

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict:
        return {"dir": str(self.dir), "files": len(self.files), "messages": self.messages,
                "errors": self.errors, "frames_dropped": self.frames_dropped,
                "tlog_packets": self._tlog.packets, "tlog_dropped_bytes": self._tlog.dropped_bytes}

    # --- the writer thread --------------------------------------------------------------------
    def _put(self, topic: str, t_ns: int, make: Any) -> None:
        if not self._closed:
            self._queue.put(("msg", (topic, int(t_ns), make)))

    def _run(self) -> None:
        while True:
            kind, item = self._queue.get()
            try:
                if kind == "stop":
                    self._finish_file()
                    self._tlog.close()
                    return
                self._handle(kind, item)
            except Exception as e:  # the thread must outlive any one bad value or disk error
                self._failed(kind, e)
            finally:
                if kind == "frame":
                    with self._lock:
                        self._pending_frames -= 1
                        self._frame_done.notify_all()

    def _handle(self, kind: str, item: Any) -> None:
        if kind == "msg":
            topic, t_ns, make = item
            self._write(topic, t_ns, make())
        elif kind == "frame":
            self._write("/camera/depth", int(item.t_ns), _frame_json(item))
        elif kind == "tlog":
            self._tlog.write(*item)
        elif kind == "sync":
            if self._mcap is not None:
                self._mcap.flush()
                self._file.sync()
                self._synced_bytes = self._file.written
            self._tlog.sync()
            item.set()

    def _write(self, topic: str, t_ns: int, msg: dict) -> None:
        data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        self._ensure_file(t_ns)
        self._mcap.add_message(self._channel(topic), log_time=max(0, t_ns), data=data,
                               publish_time=max(0, t_ns))
        self.messages += 1
        self._maybe_sync(t_ns)

    def _ensure_file(self, t_ns: int) -> None:
        if self._mcap is not None and t_ns - self._file_t0_ns >= self.rotate_ns:
            self._finish_file()
        if self._mcap is not None:
            return
        path = self.dir / f"flight-{len(self.files):04d}.mcap"
        self._file = _CountingFile(path)
        self._mcap = Writer(self._file, chunk_size=self.chunk_bytes, compression=self._compression)
        self._mcap.start(profile="", library="companion.flightlog")
        self._mcap.add_metadata("session", {k: json.dumps(v) for k, v in self.session.items()})
        self._channels = {}
        self._file_t0_ns = self._last_flush_ns = t_ns
        self.files.append(path)
        self._file.sync()  # the header and metadata are on disk before any data
        self._synced_bytes = self._file.written

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            name, schema = TOPICS[topic]
            sid = self._mcap.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._mcap.register_channel(topic, "json", sid)
        return self._channels[topic]

    def _maybe_sync(self, t_ns: int) -> None:
        if t_ns - self._last_flush_ns >= self.flush_ns:
            self._mcap.flush()  # closes the open chunk
            self._last_flush_ns = t_ns
        if self._file.written != self._synced_bytes:  # a chunk reached the file
            self._file.sync()
            self._tlog.sync()
            self._synced_bytes = self._file.written

    def _finish_file(self) -> None:
        if self._mcap is None:
            return
        try:
            self._mcap.finish()
            self._file.sync()
            self._tlog.sync()
        finally:
            self._file.close()
            self._mcap = self._file = None

    def _failed(self, what: str, e: Exception) -> None:
        self.errors += 1
        if self.errors in (1, 10, 100, 1000) or self.errors % 10000 == 0:
            log.warning("flight log: could not write %s (%d errors so far): %s: %s", what, self.errors,
                        type(e).__name__, e)


def _frame_json(frame: DepthFrame) -> dict:
    png = encode_depth_png(frame.depth_m)
    return {"timestamp": _stamp(frame.t_ns), "frame_id": "camera", "format": "png",
            "data": base64.b64encode(png).decode("ascii"),
            "companion": {"t_ns": int(frame.t_ns), "seq": int(frame.seq), "depth_unit_m": DEPTH_UNIT_M,
                          "camera": _camera_json(frame.camera), "pose": _pose_json(frame.pose)}}


def _transform(v: VehicleState) -> dict:
    q = quat_from_R(v.R_ned_body)
    p = np.asarray(v.p_ned_m, float)
    return {"timestamp": _stamp(v.t_ns), "parent_frame_id": "ned", "child_frame_id": "base_link",
            "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "rotation": {"w": float(q[0]), "x": float(q[1]), "y": float(q[2]), "z": float(q[3])}}


def _scene(t_ns: int, tracks: list[Track]) -> dict:
    entities = []
    for t in tracks:
        p = np.asarray(t.p_ned_m, float)
        colour = {"r": 1.0, "g": 0.2, "b": 0.2, "a": 0.8} if t.confirmed else \
            {"r": 1.0, "g": 0.8, "b": 0.2, "a": 0.4}
        entities.append({
            "timestamp": _stamp(t_ns), "frame_id": "ned", "id": f"track-{t.track_id}",
            "lifetime": {"sec": 0, "nsec": 500_000_000}, "frame_locked": False, "metadata": [],
            "cubes": [{"pose": {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                       "size": {"x": 0.5, "y": 0.5, "z": 0.3}, "color": colour}],
            "arrows": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": [],
            "models": []})
    return {"deletions": [], "entities": entities}


# --- reader -------------------------------------------------------------------------------
_DECODERS: dict[str, Any] = {
    "/detections": lambda d: DetectionsRecord(int(d["t_ns"]), int(d["frame_seq"]),
                                              tuple(_detection(x) for x in d["detections"]),
                                              _cues(d.get("cues"))),
    "/targets": lambda d: TargetsRecord(int(d["t_ns"]), int(d["frame_seq"]),
                                        tuple(_target(x) for x in d["targets"])),
    "/tracks": lambda d: TracksRecord(int(d["t_ns"]), tuple(_track(x) for x in d["tracks"])),
    "/decision": lambda d: DecisionRecord(int(d["t_ns"]), _command(d["command"]), d["t_capture_ns"],
                                          d["vehicle_id"]),
    "/act": lambda d: ActRecord(int(d["t_ns"]), int(d["vehicle_id"]),
                                tuple(_action(x) for x in d["actions"]), d.get("command_t_ns")),
    "/vehicle": lambda d: VehicleRecord(int(d["vehicle_id"]), _vehicle(d)),
}


def _decode_frame(d: dict) -> DepthFrame:
    c = d["companion"]
    if abs(float(c.get("depth_unit_m", DEPTH_UNIT_M)) - DEPTH_UNIT_M) > 1e-12:
        raise ValueError(f"unsupported depth unit {c['depth_unit_m']}")
    depth = decode_depth_png(base64.b64decode(d["data"]))
    return DepthFrame(int(c["t_ns"]), depth, _camera(c["camera"]), _pose(c["pose"]), int(c["seq"]))


def decode_message(topic: str, data: bytes) -> Any:
    """One MCAP message's JSON payload as the value it was written from."""
    d = json.loads(data)
    if topic == "/camera/depth":
        return _decode_frame(d)
    dec = _DECODERS.get(topic)
    return d if dec is None else dec(d)


class FlightLogReader:
    """Reads a flight log directory in time order across its rotated files.

    Each file is scanned linearly (no need for the summary a crash leaves unwritten); at the
    first truncated or damaged record the rest of that file is skipped, logged and listed in
    `skipped`. Messages are re-ordered by log time within `reorder_window_s` (stages write a
    frame's data after the later decisions they overlap with); ties keep the write order.
    Undecodable messages are skipped and listed too.
    """

    def __init__(self, path_dir: str | Path, *, reorder_window_s: float = 5.0) -> None:
        self.dir = Path(path_dir)
        if not self.dir.is_dir():
            raise FileNotFoundError(f"no flight log directory {self.dir}")
        self.files = sorted(self.dir.glob(MCAP_PATTERN))
        if not self.files:
            raise FileNotFoundError(f"{self.dir} holds no {MCAP_PATTERN} files")
        self.tlog_path = self.dir / TLOG_NAME
        self.window_ns = int(reorder_window_s * 1e9)
        self.skipped: list[str] = []
        self.out_of_order = 0
        self._session: dict | None = None

    @property
    def session(self) -> dict:
        """The `session` metadata of the first file that has it ({} when none)."""
        if self._session is None:
            self._session = {}
            for path in self.files:
                for rec in self._records(path, quiet=True):
                    if isinstance(rec, Metadata) and rec.name == "session":
                        try:
                            self._session = {k: json.loads(v) for k, v in rec.metadata.items()}
                            return self._session
                        except ValueError as e:
                            self._skip(f"{path.name}: unreadable session metadata: {e}")
                    if isinstance(rec, Message):
                        break
        return self._session

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages of `topics` (all when None) in log-time order."""
        wanted = None if topics is None else set(topics)
        heap: list[tuple[int, int, str, bytes]] = []
        order = 0
        newest = None
        last_out = None
        for topic, t_ns, data in self._raw(wanted):
            heapq.heappush(heap, (t_ns, order, topic, data))
            order += 1
            newest = t_ns if newest is None else max(newest, t_ns)
            while heap and heap[0][0] <= newest - self.window_ns:
                msg, last_out = self._emit(heapq.heappop(heap), last_out)
                if msg is not None:
                    yield msg
        while heap:
            msg, last_out = self._emit(heapq.heappop(heap), last_out)
            if msg is not None:
                yield msg

    def __iter__(self) -> Iterator[LogMessage]:
        return self.messages()

    def _emit(self, item: tuple[int, int, str, bytes], last_out: int | None) -> tuple[LogMessage | None, int]:
        t_ns, _, topic, data = item
        if last_out is not None and t_ns < last_out:
            self.out_of_order += 1
        try:
            value = decode_message(topic, data)
        except (ValueError, KeyError, TypeError, IndexError) as e:
            self._skip(f"{topic} message at t={t_ns} ns: {e}")
            return None, max(t_ns, last_out if last_out is not None else t_ns)
        return LogMessage(topic, t_ns, value), max(t_ns, last_out if last_out is not None else t_ns)

    def _raw(self, wanted: set[str] | None) -> Iterator[tuple[str, int, bytes]]:
        for path in self.files:
            channels: dict[int, str] = {}
            for rec in self._records(path):
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is None:
                        self._skip(f"{path.name}: message on unknown channel {rec.channel_id}")
                    elif wanted is None or topic in wanted:
                        yield topic, int(rec.log_time), rec.data

    def _records(self, path: Path, *, quiet: bool = False) -> Iterator[Any]:
        n = 0
        with open(path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True)
            it = iter(reader.records)
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    return
                except (McapError, struct.error, ValueError, EOFError, OSError, RuntimeError,
                        zstandard.ZstdError) as e:  # lz4 raises RuntimeError
                    if not quiet:
                        self._skip(f"{path.name}: damaged or truncated after {n} records "
                                   f"(byte {f.tell()} of {path.stat().st_size}): {type(e).__name__} {e}")
                    return
                n += 1
                if isinstance(rec, Schema):
                    continue
                yield rec

    def _skip(self, what: str) -> None:
        self.skipped.append(what)
        log.warning("flight log: skipped %s", what)
