"""`companion sim`: the closed-loop SITL demo on the built-in simulated autopilot.

Starts the simulated autopilot as a separate process (PX4 flavour on UDP by default, or
ArduPilot on TCP), does what a ground station would (upload the mission, arm, take off,
start it), runs the companion against it over MAVLink with the simulated camera, and prints
a JSON summary (last line with --json) and a top-down plot of both trajectories.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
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

log = logging.getLogger("companion.sim")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="companion sim", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="head-on", choices=sorted(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--autopilot", default="px4", choices=("px4", "ardupilot"),
                    help="flavour of the built-in simulated autopilot")
    ap.add_argument("--mode", default="velocity", choices=("velocity", "obstacle-distance", "none"),
                    help="avoidance output (none = no avoidance)")
    ap.add_argument("--no-avoidance", action="store_true", help="same as --mode none")
    add_detector_arguments(ap)
    add_depth_argument(ap)
    ap.add_argument("--cp-dist", type=float, default=None,
                    help="collision-prevention distance of the simulated autopilot "
                         "(default: 3 m in obstacle-distance mode, off otherwise)")
    ap.add_argument("--log", default=None, metavar="DIR",
                    help="record a flight log (MCAP + .tlog) in DIR, for `companion replay DIR`")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON (last line)")
    ap.add_argument("--plot", default="out/sim.png", help="top-down trajectory plot (PNG)")
    ap.add_argument("--verbose", "-v", action="store_true")
    return ap.parse_args(argv)


def start_autopilot(args: argparse.Namespace, truth_path: str) -> tuple[subprocess.Popen, str]:
    """Spawn the simulated autopilot; returns the process and the companion's connection URL."""
    if args.autopilot == "px4":
        port = _free_port(socket.SOCK_DGRAM)
        ap_url, our_url = f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}"
    else:
        port = _free_port(socket.SOCK_STREAM)
        ap_url, our_url = f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}"
    mode = "none" if args.no_avoidance else args.mode
    cp = args.cp_dist if args.cp_dist is not None else (3.0 if mode == "obstacle-distance" else 0.0)
    cmd = [sys.executable, "-m", "sitl.autopilot_server", "--flavour", args.autopilot,
           "--scenario", args.scenario, "--seed", str(args.seed), "--url", ap_url,
           "--cp-dist", str(cp), "--truth-log", truth_path]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                            stderr=None if args.verbose else subprocess.DEVNULL)
    return proc, our_url


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from companion.mavlink_link import MavlinkLink
    from companion.mission_client import arm_and_takeoff, start_mission, upload_mission

    scenario = get_scenario(args.scenario, args.seed)
    mode = "none" if args.no_avoidance else args.mode
    truth_path = os.path.join(tempfile.mkdtemp(prefix="companion-sim-"), "truth.json")
    proc, url = start_autopilot(args, truth_path)
    link = MavlinkLink(url)
    t_wall = time.monotonic()
    comp = None
    try:
        link.start()
        if not link.wait_heartbeat(timeout_s=20.0):
            raise RuntimeError(f"no HEARTBEAT from the simulated autopilot on {url}")
        clock, monitor = ScenarioClock(), SeparationMonitor()
        opts = SessionOptions(output=mode, detector=args.detector, model_path=args.model,
                              confidence=args.confidence, providers=args.providers,
                              cued_detection=args.cued_detection,
                              seed=args.seed, depth_source=args.depth, log_dir=args.log)
        comp = build_companion(link, scenario, opts, clock, monitor)
        comp.start()  # stream OBSTACLE_DISTANCE from the start (ArduPilot needs proximity data)
        upload_mission(link, list(scenario.mission_ned_m), speed_m_s=scenario.cruise_speed_m_s)
        arm_and_takeoff(link, scenario.takeoff_alt_m)
        start_mission(link)
        ended = run_until_done(comp, clock, scenario,
                               stop_early=lambda: proc.poll() is not None)
        comp.stop()
        summary = {"scenario": scenario.name, "seed": args.seed, "autopilot": args.autopilot,
                   "mode": mode, "detector": args.detector, "ended": ended,
                   **separation_summary(monitor, scenario.safety_radius_m),
                   **comp.summary(), "link": link.stats(),
                   "wall_s": round(time.monotonic() - t_wall, 1)}
        if comp.recorder is not None:
            summary["flight_log"] = comp.recorder.stats()
    finally:
        if comp is not None:
            comp.stop()
        link.close()
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
    truth = _read_truth(truth_path)
    if truth is not None:
        summary["autopilot_truth"] = truth
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_top_down(monitor, args.plot, safety_radius_m=scenario.safety_radius_m,
                      title=f"{scenario.name} seed {args.seed}: {mode} "
                            f"(min sep {monitor.min_separation_m:.2f} m)")
        summary["plot"] = args.plot
    _print_summary(summary, args.json)
    return 0


def _read_truth(path: str) -> dict | None:
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return d.get("summary", d) if isinstance(d, dict) else None


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, default=float))
        return
    lat = summary.get("latency_ms", {})
    print(f"{summary['scenario']} (seed {summary['seed']}, {summary['autopilot']}, {summary['mode']}): "
          f"min separation {summary['min_separation_m']} m, collided={summary['collided']}, "
          f"frames {summary['frames']}, detections {summary['detections']}, "
          f"capture->send p50 {lat.get('p50')} ms p99 {lat.get('p99')} ms; plot {summary.get('plot')}")
