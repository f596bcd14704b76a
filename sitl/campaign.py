"""`companion campaign`: randomised closed-loop encounters with the full perception chain.

Every run is `run_spec(spec)`: a pure function of its (geometry, seed, mode, options) tuple,
so the list of specs maps onto a local process pool (`--workers K`) or, unchanged, onto a
cluster engine (`dask.distributed.Client().map(run_spec, specs)`, `ray.util.multiprocessing.Pool`).

Modes, side by side on the same encounters:
- `none`: no avoidance (the baseline a threat is measured against);
- `obstacle-distance`: the companion publishes tracked intruders as OBSTACLE_DISTANCE and the
  simulated autopilot's collision prevention slows/stops (what PX4 CP users get today);
- `velocity`: the companion takes over with velocity setpoints and hands back.

Runs outside the physical envelope (avoidance/envelope.py: seen too late for the vehicle's
acceleration to open the safety radius) are reported apart, not hidden.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path

import numpy as np

from sitl.encounters import GEOMETRIES, MAX_ACCEL_M_S2, EncounterSpec, make_scenario, make_spec

log = logging.getLogger("companion.campaign")
MODES = ("none", "obstacle-distance", "velocity")


# --- The physical envelope: what this sensor and vehicle can avoid at all -------------------------
# Assumptions (each a measured or configured property of the system, not a tuning knob):
# - detection range: a confirmed track exists once the intruder is within DETECTION_RANGE_M. Measured
#   in closed loop with the classical detector (the runs' `first_confirmed` records: range at the
#   capture time of the first confirmed track): intruders that came into view beyond 20 m were
#   confirmed at 20.5-26.6 m (median 23 m, development seed 3), so 20 m is below every one of them;
#   the camera's usable depth (25 m) caps it anyway.
# - field of view: the camera preset's (zed-vga: +-43.8 deg horizontally, +-28.2 deg vertically, looking
#   along the host's heading, level), shrunk by FOV_MARGIN_DEG on every side: a drone cut by the image
#   border is not boxed whole, and one whose centre is within its own angular half-size of the edge
#   (1.4 deg at 12 m for a 0.6 m hexarotor) plus the detector's border ring is not detected.
# - latency: LATENCY_S from capture until the vehicle's velocity responds: perception 0.12 s (the
#   lockstep model of capture->decision), 3-of-5 confirmation at 10 Hz (0.2 s after the first hit),
#   2 threat decisions at 20 Hz before a take-over (0.1 s), and the velocity loop's first-order lag
#   (tau 0.35 s: under a first-order lag the displacement trails the commanded one by tau).
# - acceleration: the avoider's limit (3 m/s^2, MAX_ACCEL_M_S2), lateral escape only, speed cap 4 m/s;
#   intruders hold their course (after a turn, the leg that leads into the conflict is judged).
# An encounter is inside the envelope when every intruder is seen, inside that field of view and
# range, early enough that the lateral displacement reachable in (time to breach of the safety
# radius - latency) covers what the safety radius needs (avoidance/envelope.py).
CAMERA_HALF_FOV_DEG = (43.8, 28.2)  # zed-vga: atan(336 / 350.4), atan(188 / 350.4)
FOV_MARGIN_DEG = 3.0
DETECTION_RANGE_M = 20.0
LATENCY_S = 0.8


def envelope_check(spec: EncounterSpec, *, detection_range_m: float = DETECTION_RANGE_M,
                   latency_s: float = LATENCY_S, safety_radius_m: float = 2.0,
                   max_speed_m_s: float = 4.0, fov_margin_deg: float = FOV_MARGIN_DEG) -> dict:
    """Is every intruder of this encounter avoidable at all? (assumptions above)."""
    from avoidance.envelope import detectable_in_time
    from sitl.encounters import conflict_leg_start_s, host_nominal_n

    scenario = make_scenario(spec)
    h_half = max(CAMERA_HALF_FOV_DEG[0] - fov_margin_deg, 0.0)
    v_half = max(CAMERA_HALF_FOV_DEG[1] - fov_margin_deg, 0.0)
    v_host = np.array([spec.host_speed_m_s, 0.0, 0.0])
    checks = []
    for path in scenario.intruders:
        # judge from the part of the path that leads into the conflict (turning: after the turn)
        t_k = conflict_leg_start_s(path, spec.host_speed_m_s, scenario.takeoff_alt_m)
        p_h = np.array([host_nominal_n(t_k, spec.host_speed_m_s), 0.0, -scenario.takeoff_alt_m])
        chk = detectable_in_time(p_h, v_host, path.position(t_k), path.velocity(t_k + 1e-3),
                                 fov_deg_body=(-h_half, h_half) if h_half > 0 else (-1e-9, 1e-9),
                                 detection_range_m=detection_range_m,
                                 safety_radius_m=safety_radius_m, latency_s=latency_s,
                                 max_accel_m_s2=MAX_ACCEL_M_S2, max_speed_m_s=max_speed_m_s,
                                 yaw_rad=0.0, vfov_deg=2.0 * v_half)
        checks.append(chk)
    inside = all(c.avoidable for c in checks)
    reason = None
    if not inside:
        reason = "not seen" if any(c.conflict and not c.detected for c in checks) else "seen too late"
    closing = max((c.closing_speed_m_s for c in checks if np.isfinite(c.closing_speed_m_s)),
                  default=float("nan"))
    return {"in_envelope": bool(inside), "envelope_reason": reason,
            "closing_speed_m_s": round(float(closing), 2),
            "margin_m": round(float(min(c.margin_m for c in checks)), 2) if checks else None}


def run_spec(job: dict) -> dict:
    """One run. `job` = {"geometry", "seed", "mode", "flavour", "detector", ...} (plain data)."""
    from companion.detector_onnx import DEFAULT_PROVIDERS
    from sitl.lockstep import LockstepOptions, run_encounter

    spec = make_spec(job["geometry"], job["seed"])
    scenario = make_scenario(spec)
    opts = LockstepOptions(output=job["mode"], flavour=job.get("flavour", "px4"),
                           detector=job.get("detector", "onnx"), model_path=job.get("model_path"),
                           confidence=job.get("confidence"),
                           providers=tuple(job.get("providers", DEFAULT_PROVIDERS)),
                           camera_hz=job.get("camera_hz", 10.0),
                           depth_source=job.get("depth_source", "model"),
                           perception=job["mode"] != "none",
                           cued_detection=job.get("cued_detection", True))
    try:
        result = run_encounter(scenario, seed=job["seed"], opts=opts,
                               record_trajectory=job.get("record_trajectory", False))
    except Exception as e:  # noqa: BLE001 - one broken run is reported, the campaign goes on
        log.exception("run %s failed", job)
        result = {"error": f"{type(e).__name__}: {e}", "collided": False,
                  "min_separation_m": float("nan")}
    env = envelope_check(spec, detection_range_m=job.get("detection_range_m", DETECTION_RANGE_M),
                         latency_s=job.get("latency_s", LATENCY_S))
    return {**job, **asdict(spec), **env, **result}


def parse_modes(text: str) -> tuple[str, ...]:
    """`all`, one mode, or a comma list (`none,velocity`: the baseline that mission delay is measured
    against, without the obstacle-distance runs)."""
    if text == "all":
        return MODES
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise argparse.ArgumentTypeError(f"unknown mode(s) {bad or text!r}; "
                                         f"choose from {', '.join(MODES)} or all")
    return modes


def make_jobs(args: argparse.Namespace) -> list[dict]:
    geoms = args.geometry or list(GEOMETRIES)
    modes = parse_modes(args.mode)
    jobs = []
    for i in range(args.start, args.start + args.runs):
        g = geoms[i % len(geoms)]
        seed = args.seed * 100_000 + i
        for m in modes:
            jobs.append({"geometry": g, "seed": seed, "mode": m, "flavour": args.flavour,
                         "detector": args.detector, "model_path": args.model,
                         "confidence": args.confidence, "providers": list(args.providers),
                         "cued_detection": args.cued_detection,
                         "camera_hz": args.camera_hz, "depth_source": args.depth,
                         "detection_range_m": args.detection_range, "latency_s": args.latency,
                         "record_trajectory": bool(args.plots) and i - args.start < 6})
    return jobs


def _pct(xs: list[float], q: float) -> float | None:
    a = np.asarray([x for x in xs if np.isfinite(x)], float)
    return round(float(np.percentile(a, q)), 3) if a.size else None


def aggregate(results: list[dict], safety_radius_m: float = 2.0) -> dict:
    """The campaign summary, per mode and per geometry."""
    out: dict = {"runs": 0, "per_mode": {}}
    by_mode: dict[str, list[dict]] = {}
    for r in results:
        by_mode.setdefault(r["mode"], []).append(r)
    nominal = {r["seed"]: r.get("mission_finished_t_s") for r in by_mode.get("none", [])}
    for mode, rs in by_mode.items():
        out["per_mode"][mode] = _mode_stats(rs, nominal if mode != "none" else {}, safety_radius_m)
    main_mode = "velocity" if "velocity" in by_mode else next(iter(by_mode), None)
    if main_mode is not None:
        out.update({k: v for k, v in out["per_mode"][main_mode].items()})
        out["mode"] = main_mode
    out["runs_total"] = len(results)
    return out


SEEN_SHARE = 0.5  # an intruder depth-visible in at least this share of its frames in view was "seen"


def sensor_saw_intruders(r: dict) -> bool | None:
    """Whether the sensor showed every intruder of run `r` in at least `SEEN_SHARE` of the frames it
    was in view within 20 m (the record's `intruder_depth_visible`); None for records without it
    (external SITL runs, older files) or when no intruder came into view."""
    shares = [v for v in r.get("intruder_depth_visible") or () if v is not None]
    return None if not shares else min(shares) >= SEEN_SHARE


def _pooled(rs: list[dict], key: str) -> dict[str, list[int]]:
    """Per bin, the sums over the runs of record `key`'s [count, total] pairs."""
    out: dict[str, list[int]] = {}
    for r in rs:
        for b, (k, n) in (r.get(key) or {}).items():
            acc = out.setdefault(b, [0, 0])
            acc[0] += int(k)
            acc[1] += int(n)
    return out


def tracked_recall_and_precision(rs: list[dict]) -> dict:
    """The loop's counterparts of a detector's recall by range and precision, pooled over the runs'
    tracker updates (`sitl.lockstep.TrackHolding`): per range bin of the intruder's distance, the
    share of its frames in view in which a confirmed track held it; and the share of confirmed
    tracks, summed over updates, that held an intruder, overall and by the track's own distance
    from the host (">=20": beyond the bins). None where no run has the counts (external SITL runs,
    older records) or a bin has no frame."""
    held = _pooled(rs, "track_held_by_range_m")
    false_by_range = _pooled(rs, "confirmed_tracks_by_range_m")
    # the runs' confirmed_track_updates / false_confirmed_track_updates are these sums too
    false = sum(f for f, _ in false_by_range.values())
    confirmed = sum(n for _, n in false_by_range.values())
    return {"tracked_recall_by_range_m": {b: (round(h / n, 4) if n else None) for b, (h, n) in held.items()},
            "tracked_frames_by_range_m": {b: n for b, (_, n) in held.items()},
            "tracked_precision": round(1.0 - false / confirmed, 4) if confirmed else None,
            "tracked_precision_by_range_m": {b: (round(1.0 - f / n, 4) if n else None)
                                             for b, (f, n) in false_by_range.items()}}


def _mode_stats(rs: list[dict], nominal_finish: dict, safety_radius_m: float) -> dict:
    inside = [r for r in rs if r.get("in_envelope")]
    seps = [float(r["min_separation_m"]) for r in rs]
    held = [float(h) for r in rs for h in r.get("intruder_track_held") or () if h is not None]
    false_share = [float(r["false_track_share"]) for r in rs if r.get("false_track_share") is not None]
    delays = [r["mission_finished_t_s"] - nominal_finish[r["seed"]] for r in rs
              if r.get("mission_finished_t_s") is not None and nominal_finish.get(r["seed"]) is not None]
    stats = {
        "runs": len(rs),
        "errors": sum(1 for r in rs if "error" in r),
        "collisions": sum(1 for r in rs if r.get("collided")),
        "collisions_in_envelope": sum(1 for r in inside if r.get("collided")),
        # of those, the ones whose intruders the depth showed (the detector or the loop failed, not
        # the sensor); runs with no visibility record count in neither
        "collisions_in_envelope_seen_by_sensor": sum(
            1 for r in inside if r.get("collided") and sensor_saw_intruders(r) is True),
        "collisions_in_envelope_not_seen_by_sensor": sum(
            1 for r in inside if r.get("collided") and sensor_saw_intruders(r) is False),
        "near_misses_in_envelope": sum(1 for r in inside if r["min_separation_m"] < safety_radius_m),
        "runs_outside_envelope": len(rs) - len(inside),
        "collisions_outside_envelope": sum(1 for r in rs if not r.get("in_envelope") and r.get("collided")),
        "min_separation_m": {"min": _pct(seps, 0), "p5": _pct(seps, 5), "median": _pct(seps, 50)},
        "min_separation_in_envelope_m": {"min": _pct([float(r["min_separation_m"]) for r in inside], 0)},
        "mission_finished": sum(1 for r in rs if r.get("mission_finished")),
        "handed_back": sum(1 for r in rs if r.get("handed_back", True)),
        "took_over": sum(1 for r in rs if r.get("took_over")),
        # false alarms in the loop: more confirmed tracks at once than there are intruders (a false
        # track, or one intruder tracked twice)
        "runs_with_more_tracks_than_intruders": sum(
            1 for r in rs if r.get("max_confirmed_tracks", 0) > len(r.get("intruder_speeds_m_s", ()))),
        # runs with a confirmed track that held no intruder (sitl.lockstep.TrackHolding: a false track,
        # not a second track on one intruder); records without it (external SITL, older files) count not
        "runs_with_a_false_track": sum(1 for r in rs if r.get("max_false_tracks", 0) > 0),
        "false_track_share": {"median": _pct(false_share, 50), "p90": _pct(false_share, 90)},
        # per intruder, the share of its frames in view in which a confirmed track held it
        "intruder_track_held": {"median": _pct(held, 50), "p10": _pct(held, 10)},
        **tracked_recall_and_precision(rs),
        "mission_delay_s": {"median": _pct(delays, 50), "p95": _pct(delays, 95)},
        "path_deviation_m": {"median": _pct([r.get("path_deviation_m", np.nan) for r in rs], 50),
                             "max": _pct([r.get("path_deviation_m", np.nan) for r in rs], 100)},
        "wall_s_per_run": _pct([r.get("wall_s", np.nan) for r in rs], 50),
        "per_geometry": {},
    }
    for g in sorted({r["geometry"] for r in rs}):
        gr = [r for r in rs if r["geometry"] == g]
        gi = [r for r in gr if r.get("in_envelope")]
        stats["per_geometry"][g] = {
            "runs": len(gr), "collisions": sum(1 for r in gr if r.get("collided")),
            "collisions_in_envelope": sum(1 for r in gi if r.get("collided")),
            "near_misses_in_envelope": sum(1 for r in gi if r["min_separation_m"] < safety_radius_m),
            "outside_envelope": len(gr) - len(gi),
            "min_separation_m_median": _pct([float(r["min_separation_m"]) for r in gr], 50)}
    return stats


def write_plots(results: list[dict], out_dir: str, safety_radius_m: float = 2.0) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[str] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        paths.append(str(out / name))
        fig.savefig(paths[-1])
        plt.close(fig)

    modes = [m for m in MODES if any(r["mode"] == m for r in results)]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    bins = np.linspace(0, 15, 61)
    for m in modes:
        seps = [min(float(r["min_separation_m"]), 15.0) for r in results if r["mode"] == m
                and np.isfinite(r["min_separation_m"])]
        ax.hist(seps, bins=bins, histtype="step", lw=1.5, label=m)
    ax.axvline(1.0, color="k", ls="--", lw=1, label="collision (1 m)")
    ax.axvline(safety_radius_m, color="tab:orange", ls=":", lw=1, label="safety radius")
    ax.set_xlabel("minimum centre separation [m]")
    ax.set_ylabel("runs")
    ax.legend()
    save(fig, "separation_hist.png")
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for m in modes:
        rs = [r for r in results if r["mode"] == m]
        ax.scatter([r["closing_speed_m_s"] for r in rs], [r["min_separation_m"] for r in rs], s=10,
                   label=m, alpha=0.7)
    ax.axhline(safety_radius_m, color="tab:orange", ls=":", lw=1)
    ax.axhline(1.0, color="k", ls="--", lw=1)
    ax.set_xlabel("closing speed at detection [m/s]")
    ax.set_ylabel("minimum separation [m]")
    ax.legend()
    save(fig, "closing_vs_separation.png")
    traj = [r for r in results if r.get("trajectory")]
    if traj:
        n = min(6, len(traj))
        fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 4), dpi=100, squeeze=False)
        for ax, r in zip(axes[0], traj[:n], strict=False):
            host = np.asarray(r["trajectory"]["host"])
            ax.plot(host[:, 1], host[:, 0], color="tab:blue")
            for intr in np.asarray(r["trajectory"]["intruders"]).transpose(1, 0, 2):
                ax.plot(intr[:, 1], intr[:, 0], color="tab:red")
            ax.set_title(f"{r['geometry']} {r['mode']}\nmin {r['min_separation_m']:.1f} m", fontsize=8)
            ax.set_aspect("equal", adjustable="datalim")
        save(fig, "trajectories.png")
    return paths


def parse_args(argv: list[str]) -> argparse.Namespace:
    from companion.session import add_depth_argument, add_detector_arguments

    ap = argparse.ArgumentParser(prog="companion campaign", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=24, help="encounters (each flown in every --mode)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0,
                    help="index of the first encounter: --start 150 --runs 150 is the second half of a "
                         "300-run campaign of the same seed (run the parts anywhere, then --summarize)")
    ap.add_argument("--summarize", nargs="+", default=None, metavar="RESULTS",
                    help="fly nothing: summarize (and plot) the records of earlier --results files")
    ap.add_argument("--geometry", action="append", choices=GEOMETRIES,
                    help="restrict to these geometries (repeatable); default: all, round-robin")
    ap.add_argument("--mode", default="all",
                    help="none | obstacle-distance | velocity | all, or a comma list (e.g. none,velocity); "
                         "mission delay needs the none runs")
    ap.add_argument("--flavour", default="px4", choices=("px4", "ardupilot"))
    add_detector_arguments(ap)
    add_depth_argument(ap)
    ap.add_argument("--camera-hz", type=float, default=10.0)
    ap.add_argument("--detection-range", type=float, default=DETECTION_RANGE_M,
                    help="detection range assumed by the envelope [m]")
    ap.add_argument("--latency", type=float, default=LATENCY_S,
                    help="capture-to-response latency assumed by the envelope [s]")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plots", default=None, help="folder for plots")
    ap.add_argument("--results", default=None, help="write every run's record here (JSON lines)")
    ap.add_argument("--autopilot", default=None,
                    help="URL of an external PX4/ArduPilot SITL (real time, one run at a time)")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    try:
        parse_modes(args.mode)
    except argparse.ArgumentTypeError as e:
        print(f"companion campaign: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    if args.autopilot:
        from sitl.campaign_external import run_external

        return run_external(args)
    if args.summarize:
        results = read_results(args.summarize)
    else:
        results = []
        out = open(args.results, "w") if args.results else None  # noqa: SIM115 - written as runs end
        try:
            for r in run_jobs(make_jobs(args), args.workers):
                results.append(r)
                if out is not None:  # one line per finished run: a cut-off campaign keeps its runs
                    out.write(json.dumps(r, default=float) + "\n")
                    out.flush()
        finally:
            if out is not None:
                out.close()
    summary = aggregate(results)
    if args.plots:
        summary["plots"] = write_plots(results, args.plots)
    print(json.dumps(summary, default=float) if args.json else _table(summary))
    return 0


def run_jobs(jobs: list[dict], workers: int) -> Iterator[dict]:
    """Run records in job order, each as soon as it (and those before it) have finished."""
    from tqdm import tqdm

    if workers <= 1:
        yield from (run_spec(j) for j in tqdm(jobs, desc="campaign", file=sys.stderr))
        return
    import multiprocessing as mp

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from tqdm(pool.imap(run_spec, jobs), total=len(jobs), desc="campaign", file=sys.stderr)


def read_results(paths: list[str]) -> list[dict]:
    """Run records from --results files (JSON lines); a later record of the same (seed, mode) wins,
    so parts of a campaign can be re-run and merged."""
    by_key: dict[tuple, dict] = {}
    for path in paths:
        with open(path) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                    by_key[(r["seed"], r["mode"])] = r
                except (json.JSONDecodeError, KeyError, TypeError) as e:
                    log.warning("%s:%d: skipped a bad record (%s)", path, n, e)
    return list(by_key.values())


def _table(summary: dict) -> str:
    rows = ["mode                runs  coll  coll_in_env  near_in_env  outside  "
            "min_sep(min/p5/med)  delay_med  extra_tracks"]
    for m, s in summary["per_mode"].items():
        ms = s["min_separation_m"]
        rows.append(f"{m:<18} {s['runs']:>5} {s['collisions']:>5} {s['collisions_in_envelope']:>12} "
                    f"{s['near_misses_in_envelope']:>12} {s['runs_outside_envelope']:>8}  "
                    f"{ms['min']}/{ms['p5']}/{ms['median']}  {s['mission_delay_s']['median']}  "
                    f"{s['runs_with_more_tracks_than_intruders']}")
    return "\n".join(rows)
