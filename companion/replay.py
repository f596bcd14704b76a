"""`companion replay LOGDIR`: feed a recorded flight through fresh stages, in lockstep.

openpilot's process replay, for our stages: the recorded inputs (depth frames with the pose
at capture, vehicle states) go through new detector, localizer, tracker, avoider and
hand-over objects with the recorded timestamps (no threads, no wall clock), so a replay is
a pure function of the log and the code. The recorded outputs say which inputs each stage
consumed live, and the replay follows them:

- the tracker is updated only for the frames it was updated for live (a frame the threaded
  tracker never saw, because a newer one replaced it in its slot, is perceived but not
  tracked); a tracker update whose frame the log lacks (dropped by a busy writer) is fed
  the recorded targets instead, and counted;
- each frame's detector is given the cues the flight's detector had (`companion.cues`,
  recorded with its detections), so a changed detector is replayed on the same cues; a log
  without them (older ones, flown before cues) replays without cues;
- each decision is made at its recorded time, for the recorded vehicle state, on the
  replayed track set of the frame the live decision used;
- each output step runs the hand-over state machine on the command it acted on live.

With `--diff` the replayed detections, tracks, decisions and hand-over actions are compared
with the recorded ones (keys in `IGNORED_KEYS` skipped, numbers equal within `rtol`/`atol`)
and the differences reported; the exit status is 1 when there are any, so a change in
behaviour is a visible diff. Depth is logged to the millimetre, so a replay of a live run
can differ from it by what a 0.5 mm depth change does; a replay of a replay is bit-exact.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from avoidance.planner import AvoidanceConfig, Avoider
from companion.app import Companion, CompanionConfig, Perceived, TrackSet
from companion.detector import CuedDetector, Detector, validate_frame
from companion.flightlog import (
    ActRecord,
    DecisionRecord,
    DetectionsRecord,
    FlightLogReader,
    TargetsRecord,
    TracksRecord,
    VehicleRecord,
    _detection_json,
    _track_json,
    action_json,
    command_json,
)
from companion.handover import SendVelocity, SetMode, StatusText
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.tracker import Tracker
from companion.types import DepthFrame, VehicleState

log = logging.getLogger(__name__)

# Keys never compared. Our records carry no processing times (every t_ns is an input's), so
# only the free text of the ground-station notices is left out by default: it is for people.
IGNORED_KEYS: frozenset[str] = frozenset({"text"})
MAX_REPORTED_DIFFS = 50


def session_info(*, detector: str, model_path: str | None, output: str, camera_hz: float,
                 confidence: float | None = None,
                 avoidance: AvoidanceConfig, mission_ned_m: list, cruise_speed_m_s: float,
                 **extra: Any) -> dict:
    """What a replay needs to rebuild the companion, for `FlightLogWriter(session=...)`."""
    return {"detector": detector, "model_path": model_path, "confidence": confidence, "output": output,
            "camera_hz": float(camera_hz), "avoidance": asdict(avoidance),
            "mission_ned_m": [[float(x) for x in w] for w in mission_ned_m],
            "cruise_speed_m_s": float(cruise_speed_m_s), **extra}


class _NoLink:
    """Replay has no autopilot: the frames carry the pose they were localized with."""

    vehicle = None

    def pose_at(self, t_ns: int) -> None:
        return None


def build_replay_companion(session: dict, *, detector: Detector | None = None,
                           detector_name: str | None = None) -> tuple[Companion, Callable]:
    """Fresh stages configured as the recorded session was. Returns the companion and a
    setter for the vehicle state the hand-over falls back on for the autopilot's name."""
    from companion.session import make_detector

    if detector is None:
        name = detector_name or session.get("detector", "onnx")
        same = name == session.get("detector")
        detector = make_detector(name, model_path=session.get("model_path") if same else None,
                                 confidence=session.get("confidence") if same else None)
    avoidance = AvoidanceConfig(**session.get("avoidance", {}))
    current: dict[str, VehicleState | None] = {"vehicle": None}

    def autopilot() -> str:  # as session.py: the link's latest vehicle, else px4
        v = current["vehicle"]
        return v.autopilot if v is not None else "px4"

    from companion.handover import Handover

    comp = Companion(
        link=_NoLink(), capture=lambda t_ns: None, detector=detector, localizer=Localizer(),
        tracker=Tracker(), avoider=Avoider(avoidance), handover=Handover(autopilot=autopilot),
        intent=MissionIntent([tuple(w) for w in session.get("mission_ned_m", [])],
                             cruise_speed_m_s=float(session.get("cruise_speed_m_s", 2.0))),
        config=CompanionConfig(output=session.get("output", "velocity"),
                               camera_hz=float(session.get("camera_hz", 15.0)), avoidance=avoidance))
    return comp, lambda v: current.__setitem__("vehicle", v)


# --- comparison -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Difference:
    topic: str
    t_ns: int
    path: str
    recorded: Any
    replayed: Any

    def __str__(self) -> str:
        return f"{self.topic} t={self.t_ns / 1e9:.3f}s {self.path}: recorded {self.recorded!r}, " \
               f"replayed {self.replayed!r}"


def compare(a: Any, b: Any, *, rtol: float = 1e-6, atol: float = 1e-6,
            ignored: frozenset[str] = IGNORED_KEYS, path: str = "") -> list[tuple[str, Any, Any]]:
    """Differences between two JSON-like values: (path, a, b) for each leaf that differs.
    Numbers match within `atol + rtol * |a|`; strings "inf"/"nan" are our non-finite floats."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in ignored:
                continue
            if k not in a or k not in b:
                out.append((f"{path}.{k}", a.get(k, "<missing>"), b.get(k, "<missing>")))
            else:
                out += compare(a[k], b[k], rtol=rtol, atol=atol, ignored=ignored, path=f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [(f"{path}[len]", len(a), len(b))]
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += compare(x, y, rtol=rtol, atol=atol, ignored=ignored, path=f"{path}[{i}]")
        return out
    if _is_number(a) and _is_number(b):
        x, y = float(a), float(b)
        if math.isnan(x) and math.isnan(y):
            return []
        if x == y or (math.isfinite(x) and math.isfinite(y) and abs(x - y) <= atol + rtol * abs(x)):
            return []
        return [(path, a, b)]
    if isinstance(a, bool) != isinstance(b, bool):  # True == 1 in Python, not in a log
        return [(path, a, b)]
    return [] if a == b else [(path, a, b)]


def _is_number(v: Any) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, float)):
        return True
    return isinstance(v, str) and v in ("inf", "-inf", "nan")


# --- the replay -------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    summary: dict
    differences: list[Difference] = field(default_factory=list)
    n_differences: int = 0
    differences_by_topic: dict[str, int] = field(default_factory=dict)
    log_skipped: list[str] = field(default_factory=list)


class _Replayer:
    """One pass over the log in time order (see the module docstring for what follows what)."""

    def __init__(self, comp: Companion, set_vehicle: Callable, *, diff: bool, rtol: float,
                 atol: float, ignored: frozenset[str]) -> None:
        self.comp = comp
        self.set_vehicle = set_vehicle
        self.diff = diff
        self.tol = {"rtol": rtol, "atol": atol, "ignored": ignored}
        self.vehicles: OrderedDict[int, VehicleState] = OrderedDict()
        self.pending: OrderedDict[int, Perceived | None] = OrderedDict()  # t_capture -> perceived
        self.waiting: OrderedDict[int, DepthFrame] = OrderedDict()  # frames awaiting /detections
        self.replayed_dets: OrderedDict[int, list] = OrderedDict()
        self.recorded_targets: OrderedDict[int, TargetsRecord] = OrderedDict()
        self.tracksets: OrderedDict[int, TrackSet] = OrderedDict()
        self.commands: OrderedDict[int, Any] = OrderedDict()  # decide t_ns -> replayed command
        self.deferred_acts: dict[int, list[ActRecord]] = {}
        self.differences: list[Difference] = []
        self.n_diff = 0
        self.by_topic: dict[str, int] = {}
        self.counts = {"tracker_updates": 0, "tracker_fed_recorded_targets": 0, "decisions": 0,
                       "output_steps": 0, "setpoints": 0, "mode_requests": 0, "statustexts": 0,
                       "missing_inputs": 0, "frames_without_detections_record": 0}
        self.track_ids: set[int] = set()
        self.confirmed_ids: set[int] = set()

    def feed(self, topic: str, t_ns: int, value: Any) -> None:
        if topic == "/vehicle":
            self._vehicle(value)
        elif topic == "/camera/depth":
            self._frame(value)
        elif topic == "/detections":
            self._detections(value)
        elif topic == "/targets":
            _bounded_put(self.recorded_targets, value.t_ns, value)
        elif topic == "/tracks":
            self._tracks(value)
        elif topic == "/decision":
            self._decision(value)
        elif topic == "/act":
            self._act(value)

    def _vehicle(self, rec: VehicleRecord) -> None:
        _bounded_put(self.vehicles, rec.vehicle_id, rec.vehicle, limit=1000)

    def _frame(self, frame: DepthFrame) -> None:
        if validate_frame(frame) is None:
            # perceived once its /detections record says which cues the flight's detector had
            self.waiting[frame.t_ns] = frame
            while len(self.waiting) > MAX_WAITING_FRAMES:  # their records are lost: perceive, not drop
                _, oldest = self.waiting.popitem(last=False)
                self.counts["frames_without_detections_record"] += 1
                self._perceive(oldest, None)
        else:
            self._perceive(frame, None)

    def _perceive(self, frame: DepthFrame, cues) -> None:
        # the recorded cues as they were; none where the log has none (older logs, a lost record)
        p = self.comp.perceive(frame, cues=[] if cues is None else list(cues))
        _bounded_put(self.pending, frame.t_ns, p)
        if p is not None and self.diff:
            _bounded_put(self.replayed_dets, frame.t_ns, self.comp.detector.last)

    def flush_waiting(self, before_ns: int | None = None) -> None:
        """Perceive the frames still waiting for their /detections record (all, or those
        captured before `before_ns`): the record is lost, and with it their cues."""
        for t_ns in [t for t in self.waiting if before_ns is None or t < before_ns]:
            self.counts["frames_without_detections_record"] += 1
            self._perceive(self.waiting.pop(t_ns), None)

    def _detections(self, rec: DetectionsRecord) -> None:
        frame = self.waiting.pop(rec.t_ns, None)
        if frame is not None:
            self._perceive(frame, rec.cues)
        if not self.diff:
            return
        replayed = self.replayed_dets.pop(rec.t_ns, None)
        if replayed is None:
            return  # its frame is not in the log (dropped by a busy writer): nothing to compare
        self._compare("/detections", rec.t_ns, [_detection_json(d) for d in rec.detections], replayed)

    def _tracks(self, rec: TracksRecord) -> None:
        self.flush_waiting(before_ns=rec.t_ns + 1)
        if rec.t_ns in self.pending:
            p = self.pending.pop(rec.t_ns)
            if p is None:  # perceived live, skipped now: the recorded targets keep the tracker going
                p = self._recorded_perceived(rec.t_ns)
        else:
            p = self._recorded_perceived(rec.t_ns)
        if p is None:
            self.counts["missing_inputs"] += 1
            log.warning("replay: no frame or targets for the tracker update at t=%d ns", rec.t_ns)
            return
        trackset = self.comp.track(p)
        self.counts["tracker_updates"] += 1
        _bounded_put(self.tracksets, rec.t_ns, trackset)
        for t in trackset.tracks:
            self.track_ids.add(t.track_id)
            if t.confirmed:
                self.confirmed_ids.add(t.track_id)
        if self.diff:
            self._compare("/tracks", rec.t_ns, [_track_json(t) for t in rec.tracks],
                          [_track_json(t) for t in trackset.tracks])

    def _recorded_perceived(self, t_ns: int) -> Perceived | None:
        rec = self.recorded_targets.get(t_ns)
        if rec is None:
            return None
        self.counts["tracker_fed_recorded_targets"] += 1
        return Perceived(t_ns, rec.targets, len(rec.targets))

    def _decision(self, rec: DecisionRecord) -> None:
        vehicle = self._lookup_vehicle(rec.vehicle_id, "/decision", rec.t_ns)
        if vehicle is None:
            return
        trackset = None
        if rec.t_capture_ns is not None:
            trackset = self.tracksets.get(rec.t_capture_ns)
            if trackset is None:
                self.counts["missing_inputs"] += 1
                log.warning("replay: decision at t=%d ns used tracks of t=%d ns, not replayed",
                            rec.t_ns, rec.t_capture_ns)
        self.set_vehicle(vehicle)
        decision = self.comp.decide(rec.t_ns, vehicle, trackset)
        self.counts["decisions"] += 1
        _bounded_put(self.commands, rec.t_ns, decision.command)
        for act in self.deferred_acts.pop(rec.t_ns, []):
            self._act(act)
        if self.diff:
            self._compare("/decision", rec.t_ns, command_json(rec.command), command_json(decision.command))

    def _act(self, rec: ActRecord) -> None:
        velocity = self.comp.config.output == "velocity"  # else the step sends no commands
        cmd = None
        if velocity and rec.command_t_ns is not None:
            cmd = self.commands.get(rec.command_t_ns)
            if cmd is None and rec.command_t_ns > rec.t_ns:
                # threads: the step read the clock, then a decision stamped later landed in
                # its slot before it looked; act once that decision has been replayed
                self.deferred_acts.setdefault(rec.command_t_ns, []).append(rec)
                return
            if cmd is None:
                self.counts["missing_inputs"] += 1
                log.warning("replay: output step at t=%d ns acted on the decision of t=%d ns, "
                            "not in the log", rec.t_ns, rec.command_t_ns)
        vehicle = self._lookup_vehicle(rec.vehicle_id, "/act", rec.t_ns)
        if vehicle is None:
            return
        self.counts["output_steps"] += 1
        if not velocity:
            return
        self.set_vehicle(vehicle)
        actions = self.comp.handover.step(rec.t_ns, vehicle, cmd)
        if self.comp.recorder is not None:
            self.comp.recorder.write_act(rec.t_ns, vehicle, actions, command=cmd)
        for a in actions:
            key = {SendVelocity: "setpoints", SetMode: "mode_requests", StatusText: "statustexts"}[type(a)]
            self.counts[key] += 1
        if self.diff:
            self._compare("/act", rec.t_ns, [action_json(a) for a in rec.actions],
                          [action_json(a) for a in actions])

    def _lookup_vehicle(self, vid: int | None, topic: str, t_ns: int) -> VehicleState | None:
        v = self.vehicles.get(vid) if vid is not None else None
        if v is None:
            self.counts["missing_inputs"] += 1
            log.warning("replay: %s at t=%d ns refers to vehicle state %s, not in the log", topic, t_ns, vid)
        return v

    def _compare(self, topic: str, t_ns: int, recorded: Any, replayed: Any) -> None:
        for path, a, b in compare(recorded, replayed, **self.tol):
            self.n_diff += 1
            self.by_topic[topic] = self.by_topic.get(topic, 0) + 1
            if len(self.differences) < MAX_REPORTED_DIFFS:
                self.differences.append(Difference(topic, t_ns, path, a, b))


MAX_WAITING_FRAMES = 32  # frames held for their /detections record (it follows its frame in the log)


def _bounded_put(d: OrderedDict, key: Any, value: Any, limit: int = 500) -> None:
    """Keep the newest `limit` entries: lookups only ever go back a few seconds."""
    d[key] = value
    d.move_to_end(key)
    while len(d) > limit:
        d.popitem(last=False)


class _DetectionTap:
    """Wraps the detector so the replay sees each frame's detections for the diff."""

    def __init__(self, inner: Detector) -> None:
        self.inner = inner
        self.last: list = []

    def detect(self, frame: DepthFrame) -> list:
        return self._tap(self.inner.detect(frame))

    def detect_cued(self, frame: DepthFrame, cues) -> list:
        cued = isinstance(self.inner, CuedDetector)
        return self._tap(self.inner.detect_cued(frame, cues) if cued else self.inner.detect(frame))

    def _tap(self, dets: list) -> list:
        self.last = [_detection_json(d) for d in dets]
        return dets


def replay(log_dir: str, *, detector: Detector | None = None, detector_name: str | None = None,
           diff: bool = False, rtol: float = 1e-6, atol: float = 1e-6,
           ignored: frozenset[str] = IGNORED_KEYS, write_dir: str | None = None) -> ReplayResult:
    """Replay a flight log (see the module docstring). `detector` overrides the recorded
    one (e.g. with other thresholds); `detector_name` picks `onnx` | `classical`.
    `write_dir`: write the replay as a new flight log there (same inputs, the replayed
    outputs), the reference for later replays: its depth is already millimetres, so
    replaying it again with unchanged code gives no differences at any tolerance."""
    reader = FlightLogReader(log_dir)
    comp, set_vehicle = build_replay_companion(reader.session, detector=detector,
                                               detector_name=detector_name)
    if write_dir is not None:
        from companion.flightlog import FlightLogWriter

        # a replay has no deadline: wait for the writer rather than drop a frame
        comp.recorder = FlightLogWriter(write_dir, session=reader.session, drop_frames=False)
    if diff:
        comp.detector = _DetectionTap(comp.detector)
    r = _Replayer(comp, set_vehicle, diff=diff, rtol=rtol, atol=atol, ignored=ignored)
    n_messages = 0
    try:
        for msg in reader.messages():
            n_messages += 1
            r.feed(msg.topic, msg.t_ns, msg.value)
        r.flush_waiting()
    finally:
        if comp.recorder is not None:
            comp.recorder.close(timeout_s=600.0)
    unmatched = sum(len(v) for v in r.deferred_acts.values())
    if unmatched:  # their decision never came (a damaged log)
        r.counts["missing_inputs"] += unmatched
        log.warning("replay: %d output steps acted on decisions not in the log", unmatched)
    c = comp.counters
    used = type(detector).__name__ if detector is not None else \
        detector_name or reader.session.get("detector", "onnx")
    summary = {
        "log_dir": str(log_dir), "files": len(reader.files), "messages": n_messages, "detector": used,
        "frames": c.frames, "frames_skipped": c.frames_skipped, "skip_reasons": dict(c.skip_reasons),
        "detections": c.detections, "targets": c.targets, "tracks": len(r.track_ids),
        "confirmed_tracks": len(r.confirmed_ids), "max_confirmed_tracks": c.max_confirmed_tracks,
        "threat_decisions": c.threat_decisions, **r.counts,
        "log_damage": len(reader.skipped),
    }
    return ReplayResult(summary, r.differences, r.n_diff, r.by_topic, list(reader.skipped))


# --- CLI ----------------------------------------------------------------------------------------
def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="companion replay", description=__doc__.splitlines()[0])
    ap.add_argument("log_dir", metavar="LOGDIR", help="a flight log directory (companion sim/run --log)")
    ap.add_argument("--detector", choices=("onnx", "classical"), default=None,
                    help="detector to replay with (default: the recorded session's)")
    ap.add_argument("--diff", action="store_true",
                    help="compare with the recorded outputs; exit 1 when behaviour changed")
    ap.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance of --diff")
    ap.add_argument("--atol", type=float, default=1e-6, help="absolute tolerance of --diff")
    ap.add_argument("--ignore", default="", help="comma-separated extra keys --diff skips")
    ap.add_argument("--write", default=None, metavar="OUTDIR",
                    help="write the replay as a new flight log (a reference for later --diff)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON (last line)")
    ap.add_argument("--verbose", "-v", action="store_true")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    ignored = IGNORED_KEYS | {k.strip() for k in args.ignore.split(",") if k.strip()}
    try:
        result = replay(args.log_dir, detector_name=args.detector, diff=args.diff, rtol=args.rtol,
                        atol=args.atol, ignored=ignored, write_dir=args.write)
    except (FileNotFoundError, ValueError) as e:
        print(f"companion replay: {e}")
        return 2
    _print(result, args)
    return 1 if args.diff and result.n_differences else 0


def _print(result: ReplayResult, args: argparse.Namespace) -> None:
    if args.json:
        out = {**result.summary}
        if args.diff:
            out["diff"] = {"differences": result.n_differences, "by_topic": result.differences_by_topic,
                           "first": [str(d) for d in result.differences[:10]]}
        print(json.dumps(out, default=_json_default))
        return
    s = result.summary
    print(f"replayed {s['frames']} frames ({s['frames_skipped']} skipped), {s['detections']} detections, "
          f"{s['tracks']} tracks ({s['confirmed_tracks']} confirmed), {s['decisions']} decisions "
          f"({s['threat_decisions']} threats), {s['setpoints']} setpoints, "
          f"{s['mode_requests']} mode requests")
    for what in result.log_skipped:
        print(f"log damage: {what}")
    if args.diff:
        if not result.n_differences:
            print("no differences from the recording")
        else:
            print(f"{result.n_differences} differences ({result.differences_by_topic}); first:")
            for d in result.differences[:20]:
                print(f"  {d}")


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return str(v)
