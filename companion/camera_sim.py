"""A simulated depth camera: renders a scenario from the host pose heard over MAVLink.

It needs no simulator internals, only a pose provider (the link's pose history) and the
vehicle state, so it works the same against the built-in simulated autopilot and against a
real PX4 or ArduPilot SITL: the intruders exist only in the scenario, and this source draws
them where the scenario puts them at the current scenario time.

Scenario time 0 is the moment the host is first seen armed in its mission mode (see
sitl/scenario.py); before that the intruders sit at their first knot.

The depth comes from the parametric stereo noise model (`depth_source="model"`, the default)
or from a real stereo matcher run on a rendered, textured pair ("sgbm": OpenCV semi-global
matching, "bm": OpenCV block matching; `sitl.stereo_sgbm`), the matcher's and the images'
settings drawn once per source from its rng (`randomised`), as one camera keeps its settings
through a flight. Matching costs about 130 ms (SGBM) or 80 ms (BM) a ZED VGA frame on one
core, too slow for a live 15 Hz camera (live, the frames then come at the rate matching allows;
lockstep runs wait for it).

With `judge_visibility`, each capture also records whether each intruder was depth-visible in
the frame the detector got (`companion.visibility`, the rule the model card's "depth-visible"
uses), so a campaign can tell a sensor that never saw the intruder from a detector that missed it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from companion.autopilot_modes import modes_for
from companion.types import CameraModel, DepthFrame, Pose, VehicleState, camera_preset
from companion.visibility import MIN_PIXELS, drone_visibility
from sitl.drones import DroneInstance
from sitl.render import DepthRenderer, RenderedFrame
from sitl.scenario import Scenario
from sitl.stereo import StereoNoiseModel
from sitl.stereo_sgbm import randomised_matcher

log = logging.getLogger(__name__)


class ScenarioClock:
    """Maps companion time onto scenario time, anchored at the first armed mission-mode state."""

    def __init__(self) -> None:
        self._t0_ns: int | None = None
        self._lock = threading.Lock()

    @property
    def t0_ns(self) -> int | None:
        return self._t0_ns

    def observe(self, vehicle: VehicleState | None, t_ns: int) -> None:
        if vehicle is None or self._t0_ns is not None or not vehicle.armed:
            return
        if vehicle.autopilot not in ("px4", "ardupilot"):
            return
        if vehicle.mode == modes_for(vehicle.autopilot).mission:
            with self._lock:
                if self._t0_ns is None:
                    self._t0_ns = int(t_ns)
                    log.info("scenario clock started (mission mode %s)", vehicle.mode)

    def start_at(self, t_ns: int) -> None:
        with self._lock:
            self._t0_ns = int(t_ns)

    def scenario_time_s(self, t_ns: int) -> float:
        """Seconds since mission start; negative (clamped by the paths) before it."""
        t0 = self._t0_ns
        return -1.0 if t0 is None else (t_ns - t0) * 1e-9


def intruder_attitude(v_ned_m_s: np.ndarray) -> np.ndarray:
    """Body->NED rotation of a multicopter flying at v: nose along track, tilted ~3° per m/s."""
    from companion.frames import R_from_euler

    speed = float(np.hypot(v_ned_m_s[0], v_ned_m_s[1]))
    yaw = float(np.arctan2(v_ned_m_s[1], v_ned_m_s[0])) if speed > 0.05 else 0.0
    pitch = -np.deg2rad(min(3.0 * speed, 20.0))
    return R_from_euler(0.0, pitch, yaw)


class SimCameraSource:
    """Renders depth frames of a scenario at the host pose at capture time.

    `pose_at(t_ns)` gives the host pose at capture (interpolated by the link); frames for
    which no pose is known yet are skipped with a logged reason. `depth_source`: one of
    `sitl.stereo_sgbm.DEPTH_SOURCES` (module docstring); `noise` applies to "model" only.
    `judge_visibility`: after each capture, `last_intruder_visible[k]` says whether intruder k
    was depth-visible in that frame (None: fewer than `MIN_PIXELS` of it in the image, or
    farther than `visibility_range_m`). Not thread-safe: one capturing thread per source.
    """

    def __init__(self, *, scenario: Scenario, pose_at: Callable[[int], Pose | None],
                 clock: ScenarioClock, rng: np.random.Generator,
                 camera: CameraModel | None = None, noise: StereoNoiseModel | None = None,
                 depth_source: str = "model", judge_visibility: bool = False,
                 visibility_range_m: float = 20.0) -> None:
        self.scenario = scenario
        self.camera = camera or camera_preset(scenario.camera)
        self._renderer = DepthRenderer(self.camera)
        self._noise = noise or StereoNoiseModel()
        # drawn only for a matcher, so "model" runs keep the rng stream they always had
        self._matcher = randomised_matcher(depth_source, self.camera, rng)
        self._pose_at = pose_at
        self._clock = clock
        self._rng = rng
        self._seq = 0
        self.skipped_no_pose = 0
        self.judge_visibility = bool(judge_visibility)
        self.visibility_range_m = float(visibility_range_m)
        self.last_intruder_visible: list[bool | None] = []

    def intruders_at(self, t_ns: int) -> list[DroneInstance]:
        t_s = self._clock.scenario_time_s(t_ns)
        out = []
        for path in self.scenario.intruders:
            p = path.position(t_s)
            out.append(DroneInstance(path.model, p, intruder_attitude(path.velocity(t_s))))
        return out

    def capture(self, t_ns: int) -> DepthFrame | None:
        pose = self._pose_at(t_ns)
        if pose is None:
            self.skipped_no_pose += 1
            if self.skipped_no_pose in (1, 10, 100):
                log.info("camera: no host pose yet at capture; frame skipped (%d so far)",
                         self.skipped_no_pose)
            return None
        drones = self.intruders_at(t_ns)
        if self._matcher is not None:
            depth_m, rendered = self._matcher.depth(self.scenario.scene, pose, drones, rng=self._rng)
        else:
            rendered = self._renderer.render(self.scenario.scene, pose, drones=drones)
            depth_m = self._noise.apply(rendered, self.camera, self._rng)
        if self.judge_visibility:
            self.last_intruder_visible = self._visibility(depth_m, rendered)
        self._seq += 1
        return DepthFrame(t_ns=int(t_ns), depth_m=depth_m, camera=self.camera, pose=pose,
                          seq=self._seq)

    def _visibility(self, depth_m: np.ndarray, rendered: RenderedFrame) -> list[bool | None]:
        """Depth-visible flag of each intruder in `depth_m` (the frame the detector gets), judged
        with the rendered truth's mask; None when too little of it is in the image or it is
        beyond `visibility_range_m`."""
        out: list[bool | None] = []
        for k, truth in enumerate(rendered.drones):
            z_m = float(truth.center_cam_m[2])
            if truth.bbox is None or truth.visible_px < MIN_PIXELS or not 0 < z_m <= self.visibility_range_m:
                out.append(None)
                continue
            vis = drone_visibility(depth_m, rendered.seg, k + 1, z_m, truth.bbox, self.camera.fx,
                                   self.camera.baseline_m)
            out.append(vis.visible)
        return out
