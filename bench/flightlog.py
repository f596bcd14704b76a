"""Flight log costs: depth encoding per frame, writer CPU per second of flight, log size, and
read + decode speed, on rendered stereo depth of the head-on scenario (zed-vga).

Run: .venv/bin/python bench/flightlog.py [--frames 45] [--repeat 3]
Prints one JSON object (last line); times are medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.camera_sim import ScenarioClock, SimCameraSource
from companion.flightlog import FlightLogReader, FlightLogWriter, encode_depth_png
from companion.frames import R_from_euler
from companion.types import Pose, Track, VehicleState, VelocityCommand
from sitl.scenario import get_scenario

MS = 1_000_000


def _frames(n: int) -> list:
    """Rendered depth frames from 6 m up, looking north at the head-on intruder."""
    scenario = get_scenario("head-on", 1)
    clock = ScenarioClock()
    R = R_from_euler(0.0, 0.0, 0.0)

    def pose_at(t_ns: int) -> Pose:
        return Pose(t_ns, np.array([2.0 * t_ns / 1e9, 0.0, -6.0]), R)

    clock.start_at(0)
    source = SimCameraSource(scenario=scenario, pose_at=pose_at, clock=clock, rng=np.random.default_rng(0))
    out = []
    for i in range(n):
        f = source.capture(int(3e9) + i * 67 * MS)
        if f is not None:
            out.append(f)
    if not out:
        raise RuntimeError("the simulated camera gave no frames")
    return out


def _one_flight(frames: list, rng: np.random.Generator, d: Path, enqueue_us: list) -> float:
    """Write the frames with ~20 Hz of tracks, decisions and output steps, as the companion
    would; returns the CPU seconds of this process (the writer thread included). The
    caller-side cost of each write_frame (what a stage pays) goes to `enqueue_us`."""
    cpu0 = time.process_time()
    # room for every frame: the caller never waits, the writer thread catches up at close
    with FlightLogWriter(d, max_pending_frames=len(frames) + 1) as w:
        for i, f in enumerate(frames):
            t0 = time.perf_counter()
            w.write_frame(f)
            enqueue_us.append((time.perf_counter() - t0) * 1e6)
            w.write_detections(f.t_ns, f.seq, [])
            w.write_targets(f.t_ns, f.seq, [])
            A = rng.normal(size=(6, 6))
            w.write_tracks(f.t_ns, [Track(1, f.t_ns, rng.normal(size=6), A @ A.T, True, 5, 0)])
            for k in range(4 if i % 3 == 0 else 1):  # ~20 Hz of decisions and output steps
                t = f.t_ns + k * 17 * MS
                v = VehicleState(t, rng.normal(size=3), rng.normal(size=3), np.eye(3), True, False,
                                 "AUTO.MISSION", "px4")
                cmd = VelocityCommand(t, rng.normal(size=3), True, "avoid: right", 2.0, 3.0)
                w.write_decision(t, cmd, t_capture_ns=f.t_ns, vehicle=v)
                w.write_act(t, v, [], command=cmd)
    return time.process_time() - cpu0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=45)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    frames = _frames(args.frames)
    flight_s = len(frames) / 15.0
    encode_ms, encode_cpu_ms, sizes = [], [], []
    for f in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        png = encode_depth_png(f.depth_m)
        encode_ms.append((time.perf_counter() - t0) * 1e3)
        encode_cpu_ms.append((time.process_time() - c0) * 1e3)
        sizes.append(len(png))
    cpu_per_s, log_mb_per_s, read_ms, enqueue_us = [], [], [], []
    rng = np.random.default_rng(0)
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp) / "log"
            cpu_s = _one_flight(frames, rng, d, enqueue_us)
            cpu_per_s.append(cpu_s / flight_s)
            log_mb_per_s.append(sum(p.stat().st_size for p in d.iterdir()) / 1e6 / flight_s)
            t0 = time.perf_counter()
            n = sum(1 for m in FlightLogReader(d).messages(["/camera/depth"]))
            read_ms.append((time.perf_counter() - t0) * 1e3 / n)
    print(json.dumps({
        "camera": frames[0].camera.name, "frames": len(frames),
        "png_encode_ms_median": round(statistics.median(encode_ms), 2),
        "png_encode_cpu_ms_median": round(statistics.median(encode_cpu_ms), 2),
        "png_kb_median": round(statistics.median(sizes) / 1e3, 1),
        "write_frame_call_us_median": round(statistics.median(enqueue_us), 1),
        "writer_cpu_s_per_flight_s_median": round(statistics.median(cpu_per_s), 3),
        "log_mb_per_flight_s_median": round(statistics.median(log_mb_per_s), 2),
        "read_decode_ms_per_frame_median": round(statistics.median(read_ms), 2),
        "repeat": args.repeat,
    }))


if __name__ == "__main__":
    main()
