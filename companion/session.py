"""One companion session against a live autopilot (built-in simulator or real SITL).

Builds the stages from options, runs the threads until the scenario's duration has passed
since mission start (or until stopped), and records host/intruder separation from the host
pose heard over MAVLink, so the summary is the same whichever autopilot flew.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from avoidance.planner import AvoidanceConfig, Avoider
from companion.app import Companion, CompanionConfig
from companion.camera_sim import ScenarioClock, SimCameraSource
from companion.detector import Detector
from companion.detector_onnx import DEFAULT_PROVIDERS, parse_providers
from companion.handover import Handover
from companion.intent import MissionIntent
from companion.localizer import Localizer
from companion.separation import SeparationMonitor
from companion.tracker import Tracker
from companion.types import VehicleState
from sitl.scenario import Scenario
from sitl.stereo_sgbm import DEPTH_SOURCES

log = logging.getLogger(__name__)


# Operating point of the ONNX detector inside the companion (calibrated confidence). Lower than the
# 0.7 at which detectors are scored (FRAMESET.md): a box is not yet a decision, the tracker's M-of-N
# confirmation and clutter model stand between it and avoidance, and a missed intruder costs more
# than a false tentative track. 0.4 until session 21 (chosen against 0.3 on 48 development
# encounters of seed 7 with the noise model's depth: both without failure inside the envelope, 6
# against 17 runs with a spurious track). 0.2 since: on real stereo matching (`--depth sgbm`) 0.4
# confirmed intruders at a median 8.3 m and let 5 of 65 in-envelope encounters collide (seed 21);
# 0.2 confirmed at 14.4 m, 2 collisions, and on the noise model's depth kept 0 in-envelope runs below
# 2 m (150 encounters) with 1 run with a spurious track against 0 (README, "The loop on real stereo
# matching"; on SGBM depth 50 of 80 runs had one, against 19).
TRACKING_CONFIDENCE = 0.2


def loop_confidence(detector: str, confidence: float | None) -> float | None:
    """The threshold `make_detector(detector, confidence=confidence)` runs at: the ONNX
    detector's TRACKING_CONFIDENCE when none is given; anything else passes through."""
    return TRACKING_CONFIDENCE if detector == "onnx" and confidence is None else confidence


def make_detector(name: str, *, model_path: str | None = None, threads: int = 1,
                  confidence: float | None = None,
                  providers: Sequence[str] = DEFAULT_PROVIDERS) -> Detector:
    """`onnx` (the shipped model, default) or `classical` (depth discontinuities). `confidence`:
    the ONNX detector's threshold (default TRACKING_CONFIDENCE); the classical one has its own.
    `providers`: onnxruntime execution providers in order of preference (unavailable ones are
    skipped); they also choose the shipped network (`companion.detector_onnx.default_model`)."""
    if name == "classical":
        from companion.detector_classical import ClassicalDetector

        return ClassicalDetector()
    if name == "onnx":
        from companion.detector_onnx import OnnxDetector

        path = {"model_path": model_path} if model_path else {}  # else the class's shipped default
        conf = float(loop_confidence(name, confidence))
        return OnnxDetector(**path, intra_op_threads=threads, confidence=conf, providers=tuple(providers))
    raise ValueError(f"unknown detector {name!r} (onnx | classical)")


def add_detector_arguments(ap) -> None:
    """`--detector`, `--model`, `--confidence` and `--providers`, as `companion sim`, `run` and
    `campaign` take them."""
    ap.add_argument("--detector", default="onnx", choices=("onnx", "classical"))
    ap.add_argument("--model", default=None, help="ONNX model path (default: the shipped one)")
    ap.add_argument("--confidence", type=float, default=None,
                    help=f"ONNX detector threshold in the loop (default: {TRACKING_CONFIDENCE})")
    ap.add_argument("--providers", type=parse_providers, default=DEFAULT_PROVIDERS, metavar="A,B,...",
                    help="onnxruntime execution providers, in order of preference (default: CPU; "
                         "e.g. TensorrtExecutionProvider,CUDAExecutionProvider,CPUExecutionProvider "
                         "on a Jetson, which also picks the float network over the int8 one)")
    ap.add_argument("--no-cues", dest="cued_detection", action="store_false",
                    help="do not let the live tracks cue the detector in the next frame "
                         "(companion.cues): the detector alone, frame by frame")


def add_depth_argument(ap) -> None:
    """`--depth`: where the simulated camera's depth comes from, as `companion sim`, `run` and
    `campaign` take it (`companion.camera_sim`)."""
    ap.add_argument("--depth", default="model", choices=DEPTH_SOURCES,
                    help="simulated camera's depth: parametric stereo noise (model, default), or a "
                         "rendered textured pair matched by OpenCV SGBM (sgbm) or block matching (bm); "
                         "about 130 / 80 ms a frame to match")


@dataclass
class SessionOptions:
    output: str = "velocity"
    detector: str = "onnx"
    model_path: str | None = None
    confidence: float | None = None  # ONNX detector threshold; None = TRACKING_CONFIDENCE
    providers: tuple[str, ...] = DEFAULT_PROVIDERS
    cued_detection: bool = True  # live tracks cue the detector (CompanionConfig.cued_detection)
    seed: int = 1
    camera_hz: float = 15.0
    depth_source: str = "model"  # the simulated camera's depth (sitl.stereo_sgbm.DEPTH_SOURCES)
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    log_dir: str | None = None  # record a flight log there (companion.flightlog)


def make_recorder(link, scenario: Scenario, opts: SessionOptions):
    """A FlightLogWriter for `opts.log_dir` with what replay needs to rebuild the companion,
    tapping the link's raw MAVLink for the .tlog; None without a log directory."""
    if opts.log_dir is None:
        return None
    from companion.flightlog import FlightLogWriter
    from companion.replay import session_info

    # the threshold the detector runs at, so that a replay after a change of default runs the same
    info = session_info(detector=opts.detector, model_path=opts.model_path,
                        confidence=loop_confidence(opts.detector, opts.confidence),
                        output=opts.output,
                        camera_hz=opts.camera_hz, avoidance=opts.avoidance,
                        mission_ned_m=list(scenario.mission_ned_m),
                        cruise_speed_m_s=scenario.cruise_speed_m_s, scenario=scenario.name,
                        seed=opts.seed, depth_source=opts.depth_source,
                        cued_detection=opts.cued_detection)
    # the link's clock is time.monotonic_ns unless injected: the tlog wants Unix time
    live = getattr(link, "clock_ns", None) is time.monotonic_ns
    offset = time.time_ns() - time.monotonic_ns() if live else 0
    recorder = FlightLogWriter(opts.log_dir, session=info, epoch_offset_ns=offset)
    if hasattr(link, "add_raw_tap"):
        link.add_raw_tap(recorder.raw_tap)
    return recorder


def build_companion(link, scenario: Scenario, opts: SessionOptions, clock: ScenarioClock,
                    monitor: SeparationMonitor) -> Companion:
    rng = np.random.default_rng(opts.seed)
    source = SimCameraSource(scenario=scenario, pose_at=link.pose_at, clock=clock, rng=rng,
                             depth_source=opts.depth_source)

    def on_tick(t_ns: int, vehicle: VehicleState | None) -> None:
        clock.observe(vehicle, t_ns)
        if vehicle is None or clock.t0_ns is None:
            return
        t_s = clock.scenario_time_s(vehicle.t_ns)
        monitor.add(t_s, vehicle.p_ned_m, scenario.intruder_positions(t_s))

    comp = Companion(
        link=link, capture=source.capture,
        detector=make_detector(opts.detector, model_path=opts.model_path, confidence=opts.confidence,
                               providers=opts.providers),
        localizer=Localizer(), tracker=Tracker(), avoider=Avoider(opts.avoidance),
        handover=Handover(autopilot=lambda: (link.vehicle.autopilot if link.vehicle else "px4")),
        intent=MissionIntent(list(scenario.mission_ned_m), cruise_speed_m_s=scenario.cruise_speed_m_s),
        config=CompanionConfig(output=opts.output, camera_hz=opts.camera_hz,
                               avoidance=opts.avoidance, cued_detection=opts.cued_detection),
        on_tick=on_tick, recorder=make_recorder(link, scenario, opts), camera=source.camera)
    return comp


def run_until_done(comp: Companion, clock: ScenarioClock, scenario: Scenario, *,
                   start_timeout_s: float = 60.0, stop_early=None) -> str:
    """Block until the scenario's duration has passed since mission start. Returns why it ended."""
    t_start = time.monotonic()
    while True:
        time.sleep(0.05)
        if stop_early is not None and stop_early():
            return "stopped"
        if clock.t0_ns is None:
            if time.monotonic() - t_start > start_timeout_s:
                return "mission never started"
            continue
        if clock.scenario_time_s(time.monotonic_ns()) >= scenario.duration_s:
            return "duration reached"


def separation_summary(monitor: SeparationMonitor, safety_radius_m: float) -> dict:
    d = monitor.min_separation_m
    return {"collided": bool(d < 1.0), "min_separation_m": round(float(d), 3),
            "min_separation_t_s": round(float(monitor.min_t_s), 2),
            "safety_radius_m": safety_radius_m,
            "below_safety_radius": bool(d < safety_radius_m)}
