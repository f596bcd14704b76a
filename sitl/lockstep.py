"""One closed-loop encounter in lockstep: a pure function of (scenario, options, seed).

The simulated autopilot and the companion exchange real MAVLink 2 bytes through an
in-memory pipe, and one simulated clock drives both, so a run is deterministic and faster
than real time. The companion's stages (camera source, detector, localizer, tracker,
avoider, hand-over) are the same objects that run threaded live; only the scheduling
differs. Perception latency is modelled: a frame captured at t is acted on at
t + `perception_latency_s` (set it from the live capture-to-send figures), so the
avoidance has to make up for latency as it would onboard.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from avoidance.planner import AvoidanceConfig, Avoider
from companion.app import Companion, CompanionConfig, TrackSet
from companion.camera_sim import ScenarioClock, SimCameraSource
from companion.detector_onnx import DEFAULT_PROVIDERS
from companion.frameset import RANGE_BINS_M, range_bin, range_bin_label
from companion.handover import Handover
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.mavlink_link import MavlinkLink
from companion.mission_client import arm_and_takeoff, start_mission, upload_mission
from companion.session import make_detector
from companion.tracker import Tracker
from sitl.autopilot import SimAutopilot
from sitl.scenario import Scenario

log = logging.getLogger(__name__)
NS = 1_000_000_000
_MAV_CMD_SET_MESSAGE_INTERVAL = 511


@dataclass(frozen=True)
class LockstepOptions:
    output: str = "velocity"  # velocity | obstacle-distance | none
    flavour: str = "px4"
    detector: str = "onnx"
    model_path: str | None = None
    confidence: float | None = None  # ONNX detector threshold; None = session.TRACKING_CONFIDENCE
    providers: tuple[str, ...] = DEFAULT_PROVIDERS  # onnxruntime execution providers
    camera_hz: float = 15.0
    depth_source: str = "model"  # the simulated camera's depth (sitl.stereo_sgbm.DEPTH_SOURCES)
    avoid_hz: float = 20.0
    out_hz: float = 20.0
    physics_dt_s: float = 0.01
    perception_latency_s: float = 0.12
    perception: bool = True  # False: no camera/perception at all (the no-avoidance baseline)
    cued_detection: bool = True  # live tracks cue the detector (CompanionConfig.cued_detection)
    cp_dist_m: float | None = None  # default: 3 m in obstacle-distance mode, off otherwise
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    max_extra_s: float = 40.0  # after the scenario's duration, wait this long at most for the
    # mission to finish and the companion to hand control back
    # Streams the companion turns off (SET_MESSAGE_INTERVAL -1), as an onboard link would: ATTITUDE
    # repeats ATTITUDE_QUATERNION (same stamp, same attitude) and the autopilot's own OBSTACLE_DISTANCE
    # is not read: 60 of the ~184 messages a second (PX4 flavour's default streams) left unparsed.
    quiet_streams: tuple[int, ...] = (30, 330)


class _Pipe:
    """Bytes from the companion to the autopilot, delivered at the next physics step."""

    def __init__(self) -> None:
        self.q: deque[bytes] = deque()

    def send(self, data: bytes) -> None:
        self.q.append(bytes(data))


class LockstepWorld:
    """Owns the simulated clock, the autopilot and the companion's link."""

    def __init__(self, scenario: Scenario, opts: LockstepOptions) -> None:
        self.t_ns = 0
        self.opts = opts
        cp = opts.cp_dist_m if opts.cp_dist_m is not None else (
            3.0 if opts.output == "obstacle-distance" else 0.0)
        self.autopilot = SimAutopilot(flavour=opts.flavour, scenario=scenario, cp_dist_m=cp)
        self._to_ap = _Pipe()
        self.link = MavlinkLink.from_transport(self._to_ap.send, clock_ns=lambda: self.t_ns,
                                               pump=self.advance)
        self._dt_ns = int(opts.physics_dt_s * NS)

    def advance(self, dt_s: float) -> None:
        """Move the world forward by dt (at least one physics step), exchanging bytes."""
        t_end = self.t_ns + max(self._dt_ns, int(dt_s * NS))
        while self.t_ns < t_end:
            self.t_ns = min(t_end, self.t_ns + self._dt_ns)
            while self._to_ap.q:
                self.autopilot.feed(self._to_ap.q.popleft(), self.t_ns)
            for packet in self.autopilot.step(self.t_ns):
                self.link.feed(packet)
            self.link.tick()


def _build(world: LockstepWorld, scenario: Scenario, opts: LockstepOptions, seed: int,
           clock: ScenarioClock) -> tuple[Companion, SimCameraSource]:
    link = world.link
    source = SimCameraSource(scenario=scenario, pose_at=link.pose_at, clock=clock,
                             rng=np.random.default_rng(seed), depth_source=opts.depth_source,
                             judge_visibility=True)
    comp = Companion(
        link=link, capture=source.capture,
        detector=make_detector(opts.detector, model_path=opts.model_path, confidence=opts.confidence,
                               providers=opts.providers),
        localizer=Localizer(), tracker=Tracker(), avoider=Avoider(opts.avoidance),
        handover=Handover(autopilot=opts.flavour),
        intent=MissionIntent(list(scenario.mission_ned_m), cruise_speed_m_s=scenario.cruise_speed_m_s),
        config=CompanionConfig(output=opts.output, camera_hz=opts.camera_hz,
                               avoidance=opts.avoidance, cued_detection=opts.cued_detection),
        clock_ns=lambda: world.t_ns)
    comp.camera = source.camera
    return comp, source


def run_encounter(scenario: Scenario, *, seed: int, opts: LockstepOptions | None = None,
                  record_trajectory: bool = False) -> dict:
    """Fly one encounter; returns its summary (separation, collision, mission timing, ...).
    With `record_trajectory`, host and intruder NED positions at 5 Hz are included."""
    opts = opts or LockstepOptions()
    wall0 = time.perf_counter()
    world = LockstepWorld(scenario, opts)
    clock = ScenarioClock()
    comp, source = _build(world, scenario, opts, seed, clock)
    link = world.link
    if not link.wait_heartbeat(timeout_s=5.0):
        raise RuntimeError("lockstep: no heartbeat from the simulated autopilot")
    _quiet(link, opts.quiet_streams, opts.flavour)
    upload_mission(link, list(scenario.mission_ned_m), speed_m_s=scenario.cruise_speed_m_s)
    arm_and_takeoff(link, scenario.takeoff_alt_m)
    start_mission(link)

    cam_dt = int(NS / opts.camera_hz)
    avoid_dt = int(NS / opts.avoid_hz)
    out_dt = int(NS / opts.out_hz)
    lat_ns = int(opts.perception_latency_s * NS)
    next_cam = next_avoid = next_out = world.t_ns
    pending: deque[tuple[int, object, list[bool] | None]] = deque()  # (ready_t_ns, Perceived, in view)
    trackset: TrackSet | None = None
    decision = None
    max_deviation = 0.0
    traj_host: list[list[float]] = []
    traj_intr: list[list[list[float]]] = []
    next_traj = 0
    took_over = False
    t_limit = None
    first_seen: dict[int, dict] = {}  # intruder index -> geometry when a confirmed track first matched it
    in_view = [0] * len(scenario.intruders)  # frames with the intruder in the image, within 20 m
    depth_visible = [0] * len(scenario.intruders)  # ... and depth-visible in them
    held = TrackHolding(len(scenario.intruders))  # how well confirmed tracks held the intruders
    while True:
        t = world.t_ns
        vehicle = link.vehicle
        clock.observe(vehicle, t)
        if clock.t0_ns is not None and t_limit is None:
            t_limit = clock.t0_ns + int(scenario.duration_s * NS)
        if t_limit is not None and t >= t_limit:
            done = world.autopilot.truth.mission_finished and not comp.handover.in_control
            if done or t >= t_limit + int(opts.max_extra_s * NS):
                break
        if clock.t0_ns is None and t > 120 * NS:
            raise RuntimeError("lockstep: the mission never started")
        if opts.perception and t >= next_cam:
            next_cam += cam_dt
            frame = comp.capture(t)
            started = frame is not None and clock.t0_ns is not None
            if started:
                _count_visible(source.last_intruder_visible, in_view, depth_visible)
            if frame is not None:
                # cued by the newest track set the tracker has produced, as the threads would be
                p = comp.perceive(frame, trackset.tracks if trackset is not None else ())
                if p is not None:
                    seen = [v is not None for v in source.last_intruder_visible] if started else None
                    pending.append((t + lat_ns, p, seen))
        while pending and pending[0][0] <= t:
            _, p, seen = pending.popleft()
            tracks = comp.tracker.update(p.t_capture_ns, p.targets)
            # the host now, a perception latency after the capture: close enough for a range gate
            held.add(tracks, world.autopilot.intruder_positions(p.t_capture_ns),
                     world.autopilot.vehicle.p_ned_m, seen)
            trackset = TrackSet(p.t_capture_ns, tuple(tracks))
            comp.counters.max_confirmed_tracks = max(comp.counters.max_confirmed_tracks,
                                                     sum(tr.confirmed for tr in tracks))
            _note_first_confirmed(first_seen, world.autopilot, tracks, p.t_capture_ns, clock)
        if vehicle is not None and t >= next_avoid:
            next_avoid += avoid_dt
            decision = comp.decide(t, vehicle, trackset)
        if vehicle is not None and t >= next_out:
            next_out += out_dt
            comp.act(t, vehicle, decision)
            took_over = took_over or comp.handover.in_control
            if clock.t0_ns is not None:
                max_deviation = max(max_deviation, _deviation(vehicle.p_ned_m, scenario))
                if record_trajectory and t >= next_traj:
                    next_traj = t + NS // 5
                    traj_host.append([round(float(x), 3) for x in world.autopilot.vehicle.p_ned_m])
                    traj_intr.append(world.autopilot.intruder_positions(t).round(3).tolist())
        world.advance(opts.physics_dt_s)

    truth = world.autopilot.truth_summary()
    d = truth["min_separation_m"]
    d = float("inf") if d is None else float(d)
    result = {
        "scenario": scenario.name, "seed": seed, "mode": opts.output, "flavour": opts.flavour,
        "collided": d < 1.0, "min_separation_m": round(d, 3),
        "near_miss": d < scenario.safety_radius_m,
        "mission_finished": bool(truth["mission_finished"]),
        "mission_finished_t_s": truth["mission_finished_scenario_t_s"],
        "took_over": took_over, "handed_back": not comp.handover.in_control,
        "final_mode": truth["mode"], "path_deviation_m": round(max_deviation, 2),
        "frames": comp.counters.frames, "detections": comp.counters.detections,
        "max_confirmed_tracks": comp.counters.max_confirmed_tracks,
        "first_confirmed": [first_seen.get(k) for k in range(len(scenario.intruders))],
        # per intruder: frames it was in the image within 20 m, and the share of them in which it
        # was depth-visible (None: never in view); 0 means the sensor never showed it
        "intruder_frames_in_view": in_view,
        "intruder_depth_visible": [round(v / n, 3) if n else None
                                   for v, n in zip(depth_visible, in_view, strict=True)],
        **held.summary(),
        "sim_s": round((world.t_ns - (clock.t0_ns or 0)) / NS, 2),
        "wall_s": round(time.perf_counter() - wall0, 2),
    }
    if record_trajectory:
        result["trajectory"] = {"host": traj_host, "intruders": traj_intr}
    return result


FAR_LABEL = f">={RANGE_BINS_M[-1][1]:g}"  # beyond the last bin


class TrackHolding:
    """How well the tracks hold the intruders, judged against the truth at each tracker update.
    A confirmed track holds an intruder when it lies within `match_m`, or `match_frac` of the
    intruder's range from the host, of it (stereo depth error grows with the square of range:
    matched depth is metres off at 15 m). Reported: per intruder, the share of its tracked frames
    in view (in the image, within 20 m) in which a track held it; the same pooled over intruders
    by the intruder's distance from the host in FRAMESET.md's range bins (the loop's counterpart of a
    detector's recall by range); the most confirmed tracks at once that held no intruder (false
    tracks, as against a second track on one intruder); the share of tracker updates that had
    one; and the confirmed tracks summed over updates, with those that held no intruder (the
    loop's counterpart of a detector's precision), also by the track's own distance from the host
    (the bins, and one for 20 m and beyond)."""

    def __init__(self, n_intruders: int, match_m: float = 3.0, match_frac: float = 0.2) -> None:
        self.match_m, self.match_frac = match_m, match_frac
        self.frames = [0] * n_intruders
        self.held = [0] * n_intruders
        self.bin_frames = [0] * len(RANGE_BINS_M)
        self.bin_held = [0] * len(RANGE_BINS_M)
        self.max_false_tracks = 0
        self.updates = self.updates_with_false = 0
        self.bin_confirmed = [0] * (len(RANGE_BINS_M) + 1)  # the last: beyond the bins
        self.bin_false = [0] * (len(RANGE_BINS_M) + 1)

    def add(self, tracks, intruders_ned: np.ndarray, host_ned: np.ndarray,
            in_view: list[bool] | None) -> None:
        """One tracker update: its tracks, the intruders at its frame's capture, the host, and which
        intruders were in view in that frame (None: before the mission started, not counted)."""
        if in_view is None:
            return
        ranges = [float(np.linalg.norm(q - host_ned)) for q in intruders_ned]
        gate = [max(self.match_m, self.match_frac * r) for r in ranges]
        confirmed = [tr for tr in tracks if tr.confirmed]
        near = [[float(np.linalg.norm(tr.p_ned_m - q)) <= g for q, g in zip(intruders_ned, gate, strict=True)]
                for tr in confirmed]
        n_false = sum(not any(n) for n in near)
        for tr, n in zip(confirmed, near, strict=True):
            b = range_bin(float(np.linalg.norm(tr.p_ned_m - host_ned)))
            b = len(RANGE_BINS_M) if b is None else b
            self.bin_confirmed[b] += 1
            self.bin_false[b] += not any(n)
        self.max_false_tracks = max(self.max_false_tracks, n_false)
        self.updates += 1
        self.updates_with_false += n_false > 0
        for k, v in enumerate(in_view[:len(self.frames)]):
            if v:
                hit = any(n[k] for n in near)
                self.frames[k] += 1
                self.held[k] += hit
                b = range_bin(ranges[k])
                if b is not None:
                    self.bin_frames[b] += 1
                    self.bin_held[b] += hit

    def summary(self) -> dict:
        return {"intruder_track_held": [round(h / n, 3) if n else None
                                        for h, n in zip(self.held, self.frames, strict=True)],
                # [frames held, frames in view] per range bin, to be pooled over runs
                "track_held_by_range_m": {range_bin_label(k): [h, n] for k, (h, n)
                                          in enumerate(zip(self.bin_held, self.bin_frames, strict=True))},
                "max_false_tracks": self.max_false_tracks,
                "false_track_share": (round(self.updates_with_false / self.updates, 4)
                                      if self.updates else None),
                "confirmed_track_updates": sum(self.bin_confirmed),
                "false_confirmed_track_updates": sum(self.bin_false),
                # [false, confirmed] track updates by the track's distance from the host
                "confirmed_tracks_by_range_m": {
                    (range_bin_label(k) if k < len(RANGE_BINS_M) else FAR_LABEL): [f, n]
                    for k, (f, n) in enumerate(zip(self.bin_false, self.bin_confirmed, strict=True))}}


def _count_visible(flags: list[bool | None], in_view: list[int], depth_visible: list[int]) -> None:
    """Add one frame's `SimCameraSource.last_intruder_visible` to the per-intruder counts."""
    for k, v in enumerate(flags[:len(in_view)]):
        if v is not None:
            in_view[k] += 1
            depth_visible[k] += bool(v)


def _quiet(link: MavlinkLink, msg_ids: tuple[int, ...], flavour: str) -> None:
    """Turn off telemetry streams the companion does not need (ArduPilot sends none of the PX4-only
    ones, and refuses to be asked)."""
    for msg_id in msg_ids:
        if flavour != "px4" and msg_id in (330, 331):
            continue
        result = link.command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), -1.0), timeout_s=1.0)
        if result != 0:  # MAV_RESULT_ACCEPTED
            log.warning("could not turn off stream %d: MAV_RESULT %s", msg_id, result)


def _note_first_confirmed(first_seen: dict[int, dict], autopilot: SimAutopilot, tracks, t_capture_ns: int,
                          clock: ScenarioClock, match_m: float = 3.0) -> None:
    """Record, per intruder, the truth geometry (range, bearing off the nose, elevation) at the capture
    time of the first confirmed track within `match_m` of it: the detection range and field of view the
    perception chain really achieves, which the envelope's assumptions are checked against."""
    confirmed = [tr for tr in tracks if tr.confirmed]
    if not confirmed or clock.t0_ns is None:
        return
    truth = autopilot.intruder_positions(t_capture_ns)
    veh = autopilot.vehicle
    for k, p_i in enumerate(truth):
        if k in first_seen:
            continue
        if min(float(np.linalg.norm(tr.p_ned_m - p_i)) for tr in confirmed) > match_m:
            continue
        rel = p_i - veh.p_ned_m  # host now (acting time): within latency x speed of the capture pose
        c, s = np.cos(veh.yaw_rad), np.sin(veh.yaw_rad)
        fwd, right = rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c
        elevation = np.arctan2(-rel[2], np.hypot(fwd, right))
        first_seen[k] = {"t_s": round((t_capture_ns - clock.t0_ns) / NS, 2),
                         "range_m": round(float(np.linalg.norm(rel)), 2),
                         "bearing_deg": round(float(np.degrees(np.arctan2(right, fwd))), 1),
                         "elevation_deg": round(float(np.degrees(elevation)), 1)}


def _deviation(p_ned_m: np.ndarray, scenario: Scenario) -> float:
    """Horizontal distance from the mission's polyline (home, waypoints...)."""
    pts = [np.array([0.0, 0.0])] + [np.asarray(w[:2], float) for w in scenario.mission_ned_m]
    p = np.asarray(p_ned_m[:2], float)
    best = float("inf")
    for a, b in zip(pts, pts[1:], strict=False):
        ab = b - a
        s = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-9), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (a + s * ab))))
    return best
