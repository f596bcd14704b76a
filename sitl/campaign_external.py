"""Campaign runs against an external PX4 or ArduPilot SITL (`companion campaign --autopilot URL`).

Real time, one run at a time. For each encounter the harness does what a ground station
does (uploads the host's mission with the MAVLink mission protocol, arms, takes off, starts
it), the threaded companion flies it with the simulated camera rendering the scenario's
intruders from the pose the autopilot reports, and the separation is computed from that
pose. Between runs the vehicle is landed where it is (the scenario is relative to home, so
the next run starts with a fresh mission from the landing point's home).
"""

from __future__ import annotations

import argparse
import json
import logging
import time

from companion.camera_sim import ScenarioClock
from companion.separation import SeparationMonitor
from companion.session import SessionOptions, build_companion, run_until_done, separation_summary
from sitl.encounters import make_scenario, make_spec

log = logging.getLogger("companion.campaign.external")


def _land_and_wait(link, timeout_s: float = 120.0) -> None:
    from companion.autopilot_modes import modes_for
    from companion.mission_client import set_mode_and_wait

    try:
        set_mode_and_wait(link, modes_for(link.autopilot).land)
    except Exception as e:  # noqa: BLE001 - report and go on: the next run re-arms anyway
        log.warning("could not switch to land: %s", e)
    link.wait_for(lambda: not link.armed, timeout_s)


def run_one_external(url: str, job: dict) -> dict:
    from companion.detector_onnx import DEFAULT_PROVIDERS
    from companion.mavlink_link import MavlinkLink
    from companion.mission_client import arm_and_takeoff, start_mission, upload_mission

    spec = make_spec(job["geometry"], job["seed"])
    scenario = make_scenario(spec)
    link = MavlinkLink(url)
    link.start()
    comp = None
    t0 = time.monotonic()
    try:
        if not link.wait_heartbeat(timeout_s=30.0):
            return {**job, "error": f"no HEARTBEAT on {url}"}
        clock, monitor = ScenarioClock(), SeparationMonitor()
        opts = SessionOptions(output=job["mode"], detector=job["detector"], model_path=job.get("model_path"),
                              confidence=job.get("confidence"), seed=job["seed"],
                              providers=tuple(job.get("providers", DEFAULT_PROVIDERS)),
                              depth_source=job.get("depth_source", "model"),
                              cued_detection=job.get("cued_detection", True))
        comp = build_companion(link, scenario, opts, clock, monitor)
        comp.start()
        upload_mission(link, list(scenario.mission_ned_m), speed_m_s=scenario.cruise_speed_m_s)
        arm_and_takeoff(link, scenario.takeoff_alt_m)
        start_mission(link)
        ended = run_until_done(comp, clock, scenario, start_timeout_s=120.0)
        comp.stop()
        result = {**job, "ended": ended, **separation_summary(monitor, scenario.safety_radius_m),
                  **{k: v for k, v in comp.summary().items() if k in ("frames", "detections")},
                  "wall_s": round(time.monotonic() - t0, 1)}
        _land_and_wait(link)
        return result
    finally:
        if comp is not None:
            comp.stop()
        link.close()


def run_external(args: argparse.Namespace) -> int:
    from sitl.campaign import aggregate, envelope_check, make_jobs

    jobs = make_jobs(args)
    results = []
    for i, job in enumerate(jobs):
        log.warning("run %d/%d: %s %s on %s", i + 1, len(jobs), job["geometry"], job["mode"],
                    args.autopilot)
        spec = make_spec(job["geometry"], job["seed"])
        env = envelope_check(spec, detection_range_m=job["detection_range_m"],
                             latency_s=job["latency_s"])
        results.append({**env, **run_one_external(args.autopilot, job)})
    summary = aggregate(results)
    summary["autopilot_url"] = args.autopilot
    print(json.dumps(summary, default=float))
    return 0
