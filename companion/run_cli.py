"""`companion run`: the companion against an autopilot reached over MAVLink (real or SITL).

With `--camera sim --scenario NAME` the depth frames are rendered from the host pose the
autopilot reports, with the scenario's intruders, so this works against a real PX4 or
ArduPilot SITL as well as against the built-in one. `--fly-mission` also does the ground
station's part (upload the scenario's mission, arm, take off, start it); without it the
companion waits for someone else to start the mission.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path

from companion.camera_sim import ScenarioClock
from companion.separation import SeparationMonitor, plot_top_down
from companion.session import (
    SessionOptions,
    add_depth_argument,
    add_detector_arguments,
    build_companion,
    run_until_done,
    separation_summary,
)
from sitl.scenario import SCENARIOS, get_scenario

log = logging.getLogger("companion.run")


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="companion run", description=__doc__.splitlines()[0])
    ap.add_argument("--mavlink", required=True,
                    help="udpin:0.0.0.0:14540 (PX4) | tcp:127.0.0.1:5760 (ArduPilot) | /dev/ttyTHS1,921600")
    ap.add_argument("--camera", default="sim", choices=("sim",),
                    help="depth source (sim: render the scenario from the reported pose)")
    ap.add_argument("--scenario", default="head-on", choices=sorted(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--mode", default="velocity", choices=("velocity", "obstacle-distance", "none"))
    add_detector_arguments(ap)
    add_depth_argument(ap)
    ap.add_argument("--fly-mission", action="store_true",
                    help="upload the scenario's mission, arm, take off and start it")
    ap.add_argument("--start-timeout", type=float, default=300.0,
                    help="seconds to wait for the mission to start")
    ap.add_argument("--log", default=None, metavar="DIR",
                    help="record a flight log (MCAP + .tlog) in DIR, for `companion replay DIR`")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plot", default=None)
    ap.add_argument("--verbose", "-v", action="store_true")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from companion.mavlink_link import MavlinkLink
    from companion.mission_client import arm_and_takeoff, start_mission, upload_mission

    scenario = get_scenario(args.scenario, args.seed)
    link = MavlinkLink(args.mavlink)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    link.start()
    comp = None
    try:
        if not link.wait_heartbeat(timeout_s=30.0):
            print(f"companion run: no autopilot HEARTBEAT on {args.mavlink}")
            return 1
        clock, monitor = ScenarioClock(), SeparationMonitor()
        opts = SessionOptions(output=args.mode, detector=args.detector, model_path=args.model,
                              confidence=args.confidence, providers=args.providers,
                              cued_detection=args.cued_detection,
                              seed=args.seed, depth_source=args.depth, log_dir=args.log)
        comp = build_companion(link, scenario, opts, clock, monitor)
        comp.start()
        if args.fly_mission:
            upload_mission(link, list(scenario.mission_ned_m), speed_m_s=scenario.cruise_speed_m_s)
            arm_and_takeoff(link, scenario.takeoff_alt_m)
            start_mission(link)
        ended = run_until_done(comp, clock, scenario, start_timeout_s=args.start_timeout,
                               stop_early=stop.is_set)
        comp.stop()
        summary = {"scenario": scenario.name, "mavlink": args.mavlink, "mode": args.mode,
                   "ended": ended, **separation_summary(monitor, scenario.safety_radius_m),
                   **comp.summary(), "link": link.stats()}
        if comp.recorder is not None:
            summary["flight_log"] = comp.recorder.stats()
    finally:
        if comp is not None:
            comp.stop()
        link.close()
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_top_down(monitor, args.plot, safety_radius_m=scenario.safety_radius_m,
                      title=f"{scenario.name} via {args.mavlink}")
    print(json.dumps(summary, default=float) if args.json else
          f"min separation {summary['min_separation_m']} m, collided={summary['collided']}")
    return 0
