"""`companion eval-tracker`: score the tracker on simulated multi-intruder scenarios.

A measurement simulator stands in for detector + localizer: the host flies north at
1 m/s, 5 m up, with a forward-looking stereo camera (zed-vga by default); each intruder
inside the camera's field of view (image bounds, depth between the camera's minimum and
`max_range_m`) is detected with probability P_D, its position perturbed with stereo noise
sigma_Z = Z^2 sigma_d / (f B) along the line of sight and ``Z sigma_px / f`` across it,
and that covariance is handed on (the localizer's job in the real pipeline). Clutter is
a Poisson number of false targets per frame, uniform in the field-of-view volume; the
tracker is told the true clutter density and P_D.

Scores, per frame and then averaged over the frames of a run and over runs:
- GOSPA (c = 5 m, p = 2, alpha = 2) between confirmed tracks and true intruders, both
  restricted to the field of view (a track coasting on an intruder that left the view is
  neither rewarded nor punished), with its localisation / missed / false parts in p-th
  power units as Stone Soup reports them (distance = (loc + missed + false)^(1/p));
- track id switches: an intruder's GOSPA-assigned confirmed track id changes between the
  frames where it has one;
- confirmation delay: from an intruder's first frame in view to the first frame it is
  assigned a confirmed track.

Prints a table, or with --json one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from companion.frames import R_ned_cam, cam_to_ned, ned_to_cam
from companion.tracker import Tracker, TrackerConfig
from companion.types import CameraModel, Detection, Pose, Target, camera_preset

FRAME_DT_NS = 100_000_000  # 10 Hz, a typical detector rate on a companion computer
GOSPA_C_M, GOSPA_P, GOSPA_ALPHA = 5.0, 2, 2.0


# --- scenarios ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Intruder:
    """Straight-line intruder in local NED; undetectable during the `dropouts` windows (s)."""

    p0_ned_m: tuple[float, float, float]
    v_ned_m_s: tuple[float, float, float]
    dropouts_s: tuple[tuple[float, float], ...] = ()

    def position(self, t_s: float) -> np.ndarray:
        return np.asarray(self.p0_ned_m) + np.asarray(self.v_ned_m_s) * t_s

    def hidden(self, t_s: float) -> bool:
        return any(a <= t_s < b for a, b in self.dropouts_s)


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    intruders: tuple[Intruder, ...]
    duration_s: float
    clutter_per_frame: float
    host_p0_ned_m: tuple[float, float, float] = (0.0, 0.0, -5.0)
    host_v_ned_m_s: tuple[float, float, float] = (1.0, 0.0, 0.0)
    notes: str = field(default="", compare=False)

    def host_pose(self, t_s: float) -> Pose:
        p = np.asarray(self.host_p0_ned_m) + np.asarray(self.host_v_ned_m_s) * t_s
        return Pose(round(t_s * 1e9), p, np.eye(3))  # heading north, level


def _converging(name: str) -> ScenarioSpec:
    meet, t_meet = np.array([15.0, 0.0, -5.0]), 4.0
    dirs = [np.array([-0.6, 0.8, 0.0]), np.array([-0.6, -0.8, 0.0]), np.array([-1.0, 0.0, 0.0])]
    offsets = [np.array([0.0, 0.0, -0.4]), np.array([0.0, 0.0, 0.4]), np.zeros(3)]
    intruders = tuple(Intruder(tuple(meet + o - 2.0 * d * t_meet), tuple(2.0 * d)) for d, o in zip(
        dirs, offsets, strict=True))
    return ScenarioSpec(name, intruders, 7.0, 0.2,
                        notes="three drones at 2 m/s converge within 0.4 m of one point at t=4 s")


SCENARIOS: dict[str, ScenarioSpec] = {
    "two-crossing": ScenarioSpec(
        "two-crossing",
        (Intruder((14.0, -6.0, -5.3), (0.0, 2.0, 0.0)), Intruder((14.0, 6.0, -4.7), (0.0, -2.0, 0.0))),
        6.0, 0.2, notes="two drones at 2 m/s cross in front of the host at t=3 s, 0.6 m apart vertically"),
    "three-converging": _converging("three-converging"),
    "clutter": ScenarioSpec(
        "clutter", (Intruder((18.0, -4.0, -6.0), (-1.2, 1.6, 0.1)),), 8.0, 3.0,
        notes="one drone at 2 m/s and 3 false targets per frame in the field of view"),
    "dropouts": ScenarioSpec(
        "dropouts",
        (Intruder((16.0, -3.0, -5.0), (-0.5, 1.9, 0.0), dropouts_s=((3.0, 4.0),)),
         Intruder((12.0, 3.0, -4.0), (0.5, -1.9, 0.2))),
        8.0, 0.2, notes="two drones at 2 m/s; the first is not detected for 1 s (t=3..4 s)"),
}


# --- measurement simulator ---------------------------------------------------------------
class MeasurementSimulator:
    """Detections of true NED positions from a camera on a moving host (see module doc).

    Assumes a pinhole camera with its model's mount and depth noise, isotropic pixel noise
    `sigma_px` for the box centre, and a drone of `drone_size_m` for the box size.
    """

    def __init__(self, camera: CameraModel, rng: np.random.Generator, *, p_detect: float = 0.9,
                 clutter_per_frame: float = 0.0, max_range_m: float = 20.0, sigma_px: float = 1.0,
                 drone_size_m: float = 0.5) -> None:
        self.camera, self.rng = camera, rng
        self.p_detect, self.clutter_per_frame = p_detect, clutter_per_frame
        self.max_range_m = min(max_range_m, camera.max_depth_m)
        self.sigma_px, self.drone_size_m = sigma_px, drone_size_m

    def fov_volume_m3(self) -> float:
        """Volume of the viewing frustum between the minimum depth and `max_range_m`."""
        cam = self.camera
        return (cam.width / cam.fx) * (cam.height / cam.fy) * (self.max_range_m**3 - cam.min_depth_m**3) / 3.0

    def clutter_density_per_m3(self) -> float:
        return self.clutter_per_frame / self.fov_volume_m3()

    def in_view(self, pose: Pose, p_ned_m: np.ndarray) -> np.ndarray:
        """Mask (k,) of NED points inside the field of view."""
        p_cam = np.atleast_2d(ned_to_cam(self.camera, pose, np.atleast_2d(p_ned_m)))
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.camera.fx * p_cam[:, 0] / z + self.camera.cx
            v = self.camera.fy * p_cam[:, 1] / z + self.camera.cy
        return ((z >= self.camera.min_depth_m) & (z <= self.max_range_m) & (u >= 0) & (u < self.camera.width)
                & (v >= 0) & (v < self.camera.height))

    def cov_cam(self, p_cam_m: np.ndarray) -> np.ndarray:
        """Stereo noise covariance at a camera-frame point: sigma_Z along the line of sight,
        Z sigma_px / f across it."""
        z = float(p_cam_m[2])
        los = p_cam_m / np.linalg.norm(p_cam_m)
        s_los = float(self.camera.depth_sigma_m(z))
        s_lat = z * self.sigma_px / self.camera.fx
        return s_lat**2 * np.eye(3) + (s_los**2 - s_lat**2) * np.outer(los, los)

    def _target(self, t_ns: int, pose: Pose, p_cam_true: np.ndarray, confidence: float) -> Target:
        cov_cam = self.cov_cam(p_cam_true)
        p_cam = self.rng.multivariate_normal(p_cam_true, cov_cam)
        R = R_ned_cam(self.camera, pose)
        return Target(t_ns, p_cam, cov_cam, self._bbox(p_cam, confidence),
                      cam_to_ned(self.camera, pose, p_cam), R @ cov_cam @ R.T)

    def _bbox(self, p_cam: np.ndarray, confidence: float) -> Detection:
        cam = self.camera
        z = max(float(p_cam[2]), cam.min_depth_m)
        u, v = cam.fx * p_cam[0] / z + cam.cx, cam.fy * p_cam[1] / z + cam.cy
        h = 0.5 * cam.fx * self.drone_size_m / z
        box = (int(max(0, u - h)), int(max(0, v - h)),
               int(min(cam.width, u + h + 1)), int(min(cam.height, v + h + 1)))
        return Detection(box, confidence)

    def observe(self, t_ns: int, pose: Pose, truth_ned_m: np.ndarray, hidden: np.ndarray) -> list[Target]:
        """Targets of one frame: detected intruders (in view, not hidden, with prob P_D) and
        clutter, in random order."""
        out = []
        seen = self.in_view(pose, truth_ned_m) & ~hidden if len(truth_ned_m) else np.zeros(0, bool)
        for p in truth_ned_m[seen]:
            if self.rng.random() < self.p_detect:
                out.append(self._target(t_ns, pose, ned_to_cam(self.camera, pose, p), 0.9))
        for _ in range(self.rng.poisson(self.clutter_per_frame)):
            out.append(self._target(t_ns, pose, self._uniform_in_view(), 0.5))
        return [out[i] for i in self.rng.permutation(len(out))]

    def _uniform_in_view(self) -> np.ndarray:
        cam = self.camera
        zmin, zmax = cam.min_depth_m, self.max_range_m
        z = (zmin**3 + self.rng.random() * (zmax**3 - zmin**3)) ** (1.0 / 3.0)  # volume grows as z^2 dz
        u, v = self.rng.uniform(0, cam.width), self.rng.uniform(0, cam.height)
        return np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z])


# --- metrics -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Gospa:
    """GOSPA distance and its alpha = 2 parts (p-th power units), plus the assignment:
    `truth_to_track[i]` is the index of the estimate assigned to truth i, or -1."""

    distance: float
    localisation: float
    missed: float
    false: float
    truth_to_track: np.ndarray


def gospa(estimates: np.ndarray, truths: np.ndarray, c: float = GOSPA_C_M, p: int = GOSPA_P) -> Gospa:
    """GOSPA with alpha = 2 between point sets ``estimates (k,3)`` and ``truths (t,3)``.

    Optimal assignment on min(d, c)^p; a pair at distance >= c counts as one miss and one
    false estimate (c^p / 2 each), which costs the same as leaving both unassigned.
    """
    est, tru = np.reshape(estimates, (-1, 3)), np.reshape(truths, (-1, 3))
    half = c**p / 2.0
    assign = np.full(len(tru), -1)
    if len(est) == 0 or len(tru) == 0:
        missed, false, loc = half * len(tru), half * len(est), 0.0
    else:
        d = np.linalg.norm(tru[:, None, :] - est[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(np.minimum(d, c) ** p)
        close = d[rows, cols] < c
        assign[rows[close]] = cols[close]
        loc = float(np.sum(d[rows[close], cols[close]] ** p))
        n_pairs = int(close.sum())
        missed, false = half * (len(tru) - n_pairs), half * (len(est) - n_pairs)
    return Gospa(float((loc + missed + false) ** (1.0 / p)), loc, missed, false, assign)


@dataclass
class RunScore:
    gospa: float
    localisation: float
    missed: float
    false: float
    id_switches: int
    confirmation_delay_s: list[float]
    never_confirmed: int
    fallback_clusters: int


def run_scenario(spec: ScenarioSpec, seed: int, *, camera: CameraModel | None = None,
                 config: TrackerConfig | None = None, p_detect: float = 0.9) -> RunScore:
    """Fly one seeded run of a scenario through a fresh tracker and score it."""
    rng = np.random.default_rng(seed)
    sim = MeasurementSimulator(camera or camera_preset("zed-vga"), rng, p_detect=p_detect,
                               clutter_per_frame=spec.clutter_per_frame)
    floor = 0.05 / sim.fov_volume_m3()  # the tracker needs some clutter density even without clutter
    # the tracker is told the simulator's true P_D and clutter density; the rest is `config`'s
    tracker = Tracker(replace(config or TrackerConfig(), p_detect=p_detect,
                              clutter_density_per_m3=max(sim.clutter_density_per_m3(), floor)))
    n_frames = int(round(spec.duration_s * 1e9 / FRAME_DT_NS)) + 1
    parts = np.zeros((n_frames, 4))
    last_id = [None] * len(spec.intruders)
    first_seen: list[float | None] = [None] * len(spec.intruders)
    confirmed_at: list[float | None] = [None] * len(spec.intruders)
    switches = fallbacks = 0
    for k in range(n_frames):
        t_ns = k * FRAME_DT_NS
        t_s = t_ns * 1e-9
        pose = spec.host_pose(t_s)
        truth = np.array([i.position(t_s) for i in spec.intruders]).reshape(-1, 3)
        hidden = np.array([i.hidden(t_s) for i in spec.intruders], dtype=bool)
        tracker.update(t_ns, sim.observe(t_ns, pose, truth, hidden))
        if tracker.last_association is not None:
            fallbacks += tracker.last_association.n_fallback
        conf = tracker.confirmed_tracks
        est = np.array([t.p_ned_m for t in conf]).reshape(-1, 3)
        t_view, e_view = sim.in_view(pose, truth), sim.in_view(pose, est) if len(est) else np.zeros(0, bool)
        g = gospa(est[e_view], truth[t_view])
        parts[k] = g.distance, g.localisation, g.missed, g.false
        ids_in_view = [t.track_id for t, v in zip(conf, e_view, strict=True) if v]
        for gi, ti in enumerate(np.flatnonzero(t_view)):
            if first_seen[ti] is None:
                first_seen[ti] = t_s
            j = g.truth_to_track[gi]
            if j < 0:
                continue
            tid = ids_in_view[j]
            if confirmed_at[ti] is None:
                confirmed_at[ti] = t_s
            if last_id[ti] is not None and last_id[ti] != tid:
                switches += 1
            last_id[ti] = tid
    delays = [c - f for c, f in zip(confirmed_at, first_seen, strict=True) if c is not None and f is not None]
    never = sum(1 for c, f in zip(confirmed_at, first_seen, strict=True) if f is not None and c is None)
    m = parts.mean(axis=0)
    return RunScore(float(m[0]), float(m[1]), float(m[2]), float(m[3]), switches, delays, never, fallbacks)


def evaluate(names: Sequence[str], seed: int, runs: int, config: TrackerConfig | None = None) -> dict:
    """Score each named scenario over `runs` seeds (seed, seed + 1, ...)."""
    out: dict = {}
    for name in names:
        scores = [run_scenario(SCENARIOS[name], seed + r, config=config) for r in range(runs)]
        delays = [d for s in scores for d in s.confirmation_delay_s]
        out[name] = {
            "gospa_m": float(np.mean([s.gospa for s in scores])),
            "gospa_localisation_m2": float(np.mean([s.localisation for s in scores])),
            "gospa_missed_m2": float(np.mean([s.missed for s in scores])),
            "gospa_false_m2": float(np.mean([s.false for s in scores])),
            "id_switches": int(sum(s.id_switches for s in scores)),
            "confirmation_delay_s_mean": float(np.mean(delays)) if delays else math.nan,
            "confirmation_delay_s_max": float(np.max(delays)) if delays else math.nan,
            "never_confirmed": int(sum(s.never_confirmed for s in scores)),
            "fallback_clusters": int(sum(s.fallback_clusters for s in scores)),
            "runs": runs,
            "notes": SCENARIOS[name].notes,
        }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion eval-tracker", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="all", choices=[*SCENARIOS, "all"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=5, help="seeded runs per scenario (seed, seed+1, ...)")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    names = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
    result = evaluate(names, args.seed, args.runs)
    summary = {"seed": args.seed, "runs": args.runs, "frame_rate_hz": 1e9 / FRAME_DT_NS,
               "gospa": {"c_m": GOSPA_C_M, "p": GOSPA_P, "alpha": GOSPA_ALPHA}, "scenarios": result}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{'scenario':<17} {'GOSPA m':>8} {'loc':>7} {'missed':>7} {'false':>7} {'switches':>8} "
          f"{'conf delay s':>12}")
    for name, r in result.items():
        print(f"{name:<17} {r['gospa_m']:8.3f} {r['gospa_localisation_m2']:7.3f} {r['gospa_missed_m2']:7.3f} "
              f"{r['gospa_false_m2']:7.3f} {r['id_switches']:8d} {r['confirmation_delay_s_mean']:12.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
