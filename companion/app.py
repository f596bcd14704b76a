"""The onboard program: stages wired into threads around one MAVLink link.

    camera ──> perception (detect + localize) ──> tracker ──> avoidance ──> MAVLink out
                                                                 ^              │
    vehicle state (link reader thread) ──────────────────────────┴──────────────┘

Each arrow is a `LatestSlot`. Every value carries the capture time of the frame it came
from, so the capture-to-send latency is measured where the MAVLink message leaves.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from avoidance.planner import AvoidanceConfig, Avoider
from avoidance.sectors import obstacle_points_3d, obstacle_sectors
from companion.cues import CueConfig, track_cues
from companion.detector import CuedDetector, Detector, validate_frame
from companion.gcs_notify import Collision, Notice, ThreatNotifier
from companion.handover import Handover, SendVelocity, SetMode, StatusText
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.pipeline import LatencyStats, LatestSlot, NewsOrTick, RateLimiter, StageThread
from companion.tracker import Tracker
from companion.types import CameraModel, DepthFrame, Pose, Target, Track, VehicleState, VelocityCommand

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Perceived:
    t_capture_ns: int
    targets: tuple[Target, ...]
    n_detections: int


@dataclass(frozen=True)
class TrackSet:
    t_capture_ns: int
    tracks: tuple[Track, ...]


@dataclass(frozen=True)
class Decision:
    t_capture_ns: int
    command: VelocityCommand
    tracks: tuple[Track, ...]


@dataclass
class CompanionConfig:
    """How the companion acts. `output`: velocity | obstacle-distance | none."""

    output: str = "velocity"
    camera_hz: float = 15.0
    avoid_hz: float = 20.0
    out_hz: float = 20.0
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    max_sector_range_m: float = 20.0
    # each live track cues the detector in the next frame (companion.cues; a detector that is a
    # companion.detector.CuedDetector): False for the detector alone, frame by frame
    cued_detection: bool = True
    cues: CueConfig = field(default_factory=CueConfig)

    def __post_init__(self) -> None:
        if self.output not in ("velocity", "obstacle-distance", "none"):
            raise ValueError(f"output must be velocity | obstacle-distance | none, not {self.output!r}")


@dataclass
class Counters:
    frames: int = 0
    frames_skipped: int = 0
    detections: int = 0
    targets: int = 0
    max_confirmed_tracks: int = 0
    threat_decisions: int = 0
    setpoints_sent: int = 0
    obstacle_distance_sent: int = 0
    skip_reasons: dict[str, int] = field(default_factory=dict)


class Companion:
    """Owns the threads; the stages are injected so the same objects run live, in SITL, in
    lockstep campaigns and in replay."""

    def __init__(self, *, link, capture: Callable[[int], DepthFrame | None], detector: Detector,
                 localizer: Localizer, tracker: Tracker, avoider: Avoider, handover: Handover,
                 intent: MissionIntent, config: CompanionConfig,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 on_tick: Callable[[int, VehicleState | None], None] | None = None,
                 recorder=None, camera: CameraModel | None = None) -> None:
        self.link = link
        self.camera = camera  # sets which OBSTACLE_DISTANCE sectors count as seen
        self.capture = capture
        self.detector = detector
        self.localizer = localizer
        self.tracker = tracker
        self.avoider = avoider
        self.handover = handover
        self.intent = intent
        self.config = config
        self.clock_ns = clock_ns
        self.on_tick = on_tick
        # a companion.flightlog.FlightLogWriter (or anything with its write_* methods): it
        # only queues what it is given, so recording adds no work to the stages
        self.recorder = recorder
        self.stats = LatencyStats()
        self.counters = Counters()
        self._stop = threading.Event()
        self.frames: LatestSlot[DepthFrame] = LatestSlot("frames")
        self.perceived: LatestSlot[Perceived] = LatestSlot("perceived")
        self.tracksets: LatestSlot[TrackSet] = LatestSlot("tracks")
        self.decisions: LatestSlot[Decision] = LatestSlot("decisions")
        self._threads: list[StageThread] = []
        self._camera_rate = RateLimiter(config.camera_hz, self._stop)
        # avoidance runs on each new track set, output on each new decision, both at least at their
        # rate: a track reaches the autopilot without waiting for two timers
        self._avoid_rate = NewsOrTick(self.tracksets, config.avoid_hz, self._stop)
        self._out_rate = NewsOrTick(self.decisions, config.out_hz, self._stop)
        self.events: list[str] = []
        self.notifier = ThreatNotifier(safety_radius_m=config.avoidance.safety_radius_m,
                                       acting=config.output != "none")

    # --- stage steps (each returns True when it did work) -------------------------------
    def _camera_step(self) -> bool:
        if not self._camera_rate.wait():
            return False
        with self.stats.timed("camera"):
            frame = self.capture(self.clock_ns())
        if frame is None:
            return False
        self.frames.put(frame)
        return True

    def _skip(self, reason: str) -> None:
        self.counters.frames_skipped += 1
        n = self.counters.skip_reasons.get(reason, 0) + 1
        self.counters.skip_reasons[reason] = n
        if n in (1, 10, 100, 1000):
            log.warning("frame skipped (%d times so far): %s", n, reason)

    def cues_for(self, frame: DepthFrame, pose: Pose | None, tracks: Sequence[Track] | None = None
                 ) -> list[tuple[int, int, int, int]]:
        """Where the live tracks put their drones in `frame` (`companion.cues.track_cues`), for a
        detector that takes cues; `tracks` None: the newest track set the tracker has put."""
        if not (self.config.cued_detection and isinstance(self.detector, CuedDetector)):
            return []
        if tracks is None:
            latest = self.tracksets.peek()
            tracks = latest.tracks if latest is not None else ()
        return track_cues(tracks, frame.t_ns, frame.camera, pose, self.config.cues)

    def perceive(self, frame: DepthFrame, cue_tracks: Sequence[Track] | None = None,
                 cues: Sequence[tuple[int, int, int, int]] | None = None) -> Perceived | None:
        """Detect + localize one frame; None (logged) for a frame that must be skipped. The
        detector is cued by `cue_tracks` (None: the newest track set, as the threads run), or
        given `cues` as they are (a replay's recorded ones)."""
        reason = validate_frame(frame)
        if reason is not None:
            if self.recorder is not None:  # a replay must skip it again
                self.recorder.write_frame(frame)
            self._skip(reason)
            return None
        # the host pose at capture time, interpolated from the telemetry stream (a camera that
        # did not stamp one gets it from the link), never the latest pose
        pose = frame.pose if frame.pose is not None else self.link.pose_at(frame.t_ns)
        cues = list(self.cues_for(frame, pose, cue_tracks) if cues is None else cues)
        cued = bool(cues) and isinstance(self.detector, CuedDetector)
        detections = self.detector.detect_cued(frame, cues) if cued else self.detector.detect(frame)
        targets = self.localizer.localize(frame, detections, pose)
        if self.recorder is not None:  # with the pose it was localized with, for replay
            self.recorder.write_frame(frame if frame.pose is pose else replace(frame, pose=pose))
            self.recorder.write_detections(frame.t_ns, frame.seq, detections, cues)
            self.recorder.write_targets(frame.t_ns, frame.seq, targets)
        self.counters.frames += 1
        self.counters.detections += len(detections)
        self.counters.targets += len(targets)
        return Perceived(frame.t_ns, tuple(targets), len(detections))

    def _perception_step(self) -> bool:
        frame = self.frames.get(timeout_s=0.2)
        if frame is None:
            return False
        with self.stats.timed("perception"):
            p = self.perceive(frame)
        if p is not None:
            self.perceived.put(p)
            self.stats.add("capture_to_perceived", (self.clock_ns() - frame.t_ns) * 1e-6)
        return p is not None

    def _tracker_step(self) -> bool:
        p = self.perceived.get(timeout_s=0.2)
        if p is None:
            return False
        with self.stats.timed("tracker"):
            trackset = self.track(p)
        self.tracksets.put(trackset)
        return True

    def track(self, p: Perceived) -> TrackSet:
        """One tracker update with the targets of one frame."""
        tracks = self.tracker.update(p.t_capture_ns, p.targets)
        confirmed = sum(1 for t in tracks if t.confirmed)
        self.counters.max_confirmed_tracks = max(self.counters.max_confirmed_tracks, confirmed)
        if self.recorder is not None:
            self.recorder.write_tracks(p.t_capture_ns, tracks)
        return TrackSet(p.t_capture_ns, tuple(tracks))

    def decide(self, t_ns: int, vehicle: VehicleState, trackset: TrackSet | None) -> Decision:
        tracks = trackset.tracks if trackset is not None else ()
        in_control = self.handover.in_control
        self.intent.observe(vehicle, in_control)
        v_desired = self.intent.desired_velocity(vehicle)
        cmd = self.avoider.decide(t_ns, [t for t in tracks if t.confirmed], vehicle, v_desired)
        if cmd.threat:
            self.counters.threat_decisions += 1
        t_cap = trackset.t_capture_ns if trackset is not None else t_ns
        if self.recorder is not None:
            self.recorder.write_decision(
                t_ns, cmd, t_capture_ns=trackset.t_capture_ns if trackset is not None else None,
                vehicle=vehicle)
        return Decision(t_cap, cmd, tracks)

    def _avoid_step(self) -> bool:
        if not self._avoid_rate.wait():
            return False
        vehicle = self.link.vehicle
        if vehicle is None:
            return False
        with self.stats.timed("avoidance"):
            decision = self.decide(self.clock_ns(), vehicle, self.tracksets.peek())
        self.decisions.put(decision)
        return True

    def act(self, t_ns: int, vehicle: VehicleState, decision: Decision | None) -> None:
        """Turn the newest decision into MAVLink: setpoints / mode changes, the sector map
        (always streamed: ArduPilot will not arm without proximity data), OBSTACLE_DISTANCE_3D
        for ArduPilot in obstacle-distance mode, and the ground-station notices."""
        cmd = decision.command if decision is not None else None
        actions = self.handover.step(t_ns, vehicle, cmd) if self.config.output == "velocity" else []
        if self.recorder is not None:
            self.recorder.write_act(t_ns, vehicle, actions, command=cmd)
        for action in actions:
            self._execute(action, decision)
        for note in self.notifier.step(t_ns, cmd):
            self._notify(note)
        tracks = decision.tracks if decision is not None else ()
        confirmed = [t for t in tracks if t.confirmed]
        if (self.config.output == "obstacle-distance" and vehicle.autopilot == "ardupilot"
                and confirmed):
            points = obstacle_points_3d(confirmed, vehicle, t_ns, object_radius_m=0.5)
            self.link.send_obstacle_distance_3d(np.asarray(points), [t.track_id for t in confirmed],
                                                min_distance_m=0.2,
                                                max_distance_m=self.config.max_sector_range_m)
        sectors = obstacle_sectors(confirmed, vehicle, t_ns,
                                   fov_deg_body=self._fov_deg(),
                                   min_distance_cm=20,
                                   max_distance_cm=int(self.config.max_sector_range_m * 100))
        self.link.send_obstacle_distance(
            sectors.distances_cm, increment_deg=sectors.increment_deg,
            angle_offset_deg=sectors.angle_offset_deg, min_distance_cm=sectors.min_distance_cm,
            max_distance_cm=sectors.max_distance_cm, t_us=t_ns // 1000)
        self.counters.obstacle_distance_sent += 1
        if decision is not None and decision.tracks:
            self.stats.add("capture_to_send", (self.clock_ns() - decision.t_capture_ns) * 1e-6)

    def _execute(self, action, decision: Decision | None) -> None:
        if isinstance(action, SendVelocity):
            self.link.send_velocity_ned(np.asarray(action.v_ned_m_s, float))
            self.counters.setpoints_sent += 1
        elif isinstance(action, SetMode):
            self.link.set_mode_async(action.name)
            self.events.append(f"set mode {action.name}")
        elif isinstance(action, StatusText):
            self.link.send_statustext(action.text, action.severity)
            self.events.append(action.text)

    def _notify(self, note: Collision | Notice) -> None:
        if isinstance(note, Notice):
            self.link.send_statustext(note.text, note.severity)
            self.events.append(note.text)
        else:
            self.link.send_collision(note.id, note.action, note.threat_level, note.time_to_min_s,
                                     note.alt_min_m, note.horiz_min_m)

    def _fov_deg(self) -> tuple[float, float]:
        """Body-frame yaw angles of the image's left and right edges (at the principal row),
        through the camera mount; ±45° when the camera is not known."""
        cam = self.camera
        if cam is None:
            return (-45.0, 45.0)
        yaws = []
        for u in (0.0, float(cam.width)):
            d_body = cam.R_body_cam @ np.array([(u - cam.cx) / cam.fx, 0.0, 1.0])
            yaws.append(float(np.degrees(np.arctan2(d_body[1], d_body[0]))))
        return (min(yaws), max(yaws))

    def _out_step(self) -> bool:
        if not self._out_rate.wait():
            return False
        vehicle = self.link.vehicle
        t_ns = self.clock_ns()
        if self.on_tick is not None:
            self.on_tick(t_ns, vehicle)
        if vehicle is None:
            return False
        with self.stats.timed("mavlink_out"):
            self.act(t_ns, vehicle, self.decisions.peek())
        return True

    # --- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        steps = [("camera", self._camera_step), ("perception", self._perception_step),
                 ("tracker", self._tracker_step), ("avoidance", self._avoid_step),
                 ("mavlink_out", self._out_step)]
        self._threads = [StageThread(n, s, self._stop) for n, s in steps]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for slot in (self.frames, self.perceived, self.tracksets, self.decisions):
            slot.close()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.recorder is not None:
            self.recorder.close()

    def _latency_summary(self) -> dict:
        """Capture-to-send latency at the top (p50, p99), every stage's own work below."""
        stages = self.stats.summary()
        e2e = stages.pop("capture_to_send", {"p50": None, "p99": None, "n": 0})
        return {"p50": e2e["p50"], "p99": e2e["p99"], "n": e2e["n"],
                "measured": "capture to MAVLink send", "stages": stages}

    def summary(self) -> dict:
        c = self.counters
        return {
            "frames": c.frames, "frames_skipped": c.frames_skipped, "skip_reasons": c.skip_reasons,
            "detections": c.detections, "targets": c.targets,
            "max_confirmed_tracks": c.max_confirmed_tracks,
            "threat_decisions": c.threat_decisions, "setpoints_sent": c.setpoints_sent,
            "obstacle_distance_sent": c.obstacle_distance_sent,
            # tracks and decisions are read as latest values (peek) at the consumer's rate
            "dropped": {s.name: s.dropped for s in (self.frames, self.perceived)},
            "stage_errors": {t.name: t.errors for t in self._threads},
            "latency_ms": self._latency_summary(),
            "events": self.events[-50:],
        }
