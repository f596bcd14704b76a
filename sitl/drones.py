"""Drone models and non-drone distractors built from the primitives of `sitl.scene`.

Each drone model is written once in body FRD (x forward, y right, z down) around the drone's
geometric centre, then placed by a pose (`p_ned_m`, `R_ned_body`). Sizes follow the real
airframes they imitate (rotor-centre radius, prop radius, hull rings, landing gear); they are
shapes for a depth camera, not mass models.

`TRAIN_MODELS` is what the detector may be trained on (the paper's Parrot AR.Drone 2.0);
`HELDOUT_MODELS` are other shapes kept back to measure generalisation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.frames import R_from_euler, euler_from_R
from sitl.scene import Box, Cylinder, Disc, Primitive, Sphere

_UP = (0.0, 0.0, -1.0)  # body "up" (FRD z is down)


@dataclass(frozen=True)
class DroneInstance:
    """One drone in the world: model name, centre in local NED and body->NED rotation."""

    model: str
    p_ned_m: np.ndarray
    R_ned_body: np.ndarray

    def __post_init__(self) -> None:
        if self.model not in _BUILDERS:
            raise ValueError(f"unknown drone model {self.model!r}; known: {', '.join(DRONE_MODELS)}")
        p = np.asarray(self.p_ned_m, dtype=np.float64)
        R = np.asarray(self.R_ned_body, dtype=np.float64)
        if p.shape != (3,) or R.shape != (3, 3) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise ValueError("DroneInstance needs a finite (3,) position and a (3, 3) rotation")
        object.__setattr__(self, "p_ned_m", p)
        object.__setattr__(self, "R_ned_body", R)

    def primitives(self) -> tuple[Primitive, ...]:
        return drone_primitives(self.model, self.p_ned_m, self.R_ned_body)


class _Placer:
    """Turns body-frame part descriptions into NED primitives for one drone pose."""

    def __init__(self, p_ned_m: np.ndarray, R_ned_body: np.ndarray, textured: bool = True):
        self.p = np.asarray(p_ned_m, dtype=np.float64)
        self.R = np.asarray(R_ned_body, dtype=np.float64)
        self.textured = textured
        self.parts: list[Primitive] = []

    def _pt(self, p_body) -> tuple[float, float, float]:
        q = self.R @ np.asarray(p_body, dtype=np.float64) + self.p
        return (float(q[0]), float(q[1]), float(q[2]))

    def _dir(self, v_body) -> tuple[float, float, float]:
        v = self.R @ np.asarray(v_body, dtype=np.float64)
        v = v / np.linalg.norm(v)
        return (float(v[0]), float(v[1]), float(v[2]))

    def box(self, c_body, size_m, yaw=0.0, roll=0.0, pitch=0.0) -> None:
        """A box with extents `size_m` along a part frame rotated (roll, pitch, yaw) in body."""
        roll_n, pitch_n, yaw_n = euler_from_R(self.R @ R_from_euler(roll, pitch, yaw))
        self.parts.append(Box(self._pt(c_body), tuple(float(s) for s in size_m), yaw_n,
                              self.textured, roll_n, pitch_n))

    def cyl(self, base_body, axis_body, radius_m, length_m, capped=True) -> None:
        self.parts.append(Cylinder(self._pt(base_body), self._dir(axis_body), float(radius_m),
                                   float(length_m), self.textured, capped))

    def rod(self, a_body, b_body, radius_m) -> None:
        """A capped cylinder between two body points."""
        a = np.asarray(a_body, dtype=np.float64)
        d = np.asarray(b_body, dtype=np.float64) - a
        self.cyl(a, d, radius_m, float(np.linalg.norm(d)))

    def disc(self, c_body, n_body, radius_m) -> None:
        self.parts.append(Disc(self._pt(c_body), self._dir(n_body), float(radius_m), self.textured))

    def rotor(self, c_body, n_body, radius_m) -> None:
        """A spinning rotor: its disc is a blur with no texture for a stereo matcher to lock
        on, so it is textureless and the noise model mostly drops it, as real depth does."""
        self.parts.append(Disc(self._pt(c_body), self._dir(n_body), float(radius_m), False))

    def sphere(self, c_body, radius_m) -> None:
        self.parts.append(Sphere(self._pt(c_body), float(radius_m), self.textured))


def _rotors(pl: _Placer, n: int, r_m: float, z_m: float, arm_r_m: float, motor_r_m: float,
            motor_h_m: float, prop_r_m: float, phase_rad: float) -> list[np.ndarray]:
    """Arms from the centre, motors and prop discs for an `n`-rotor star; returns rotor centres."""
    centres = []
    for k in range(n):
        a = phase_rad + 2.0 * np.pi * k / n
        u = np.array([np.cos(a), np.sin(a), 0.0])
        c = u * r_m + np.array([0.0, 0.0, z_m])
        pl.cyl((0.0, 0.0, z_m), u, arm_r_m, r_m)
        pl.cyl(c, _UP, motor_r_m, motor_h_m)
        pl.rotor(c + np.array([0.0, 0.0, -motor_h_m - 0.005]), _UP, prop_r_m)
        centres.append(c)
    return centres


def _quad(pl: _Placer) -> None:
    """Parrot AR.Drone 2.0 with the indoor hull: ~0.52 x 0.52 m, X-frame, four guard rings."""
    pl.box((0.0, 0.0, 0.0), (0.30, 0.10, 0.12))          # body shell with battery bay
    pl.box((0.11, 0.0, -0.065), (0.08, 0.08, 0.02))      # nose dome of the shell
    centres = _rotors(pl, 4, 0.19, -0.01, 0.007, 0.014, 0.03, 0.10, np.pi / 4)
    for c in centres:
        # expanded-foam guard ring around each rotor, open at top and bottom
        pl.cyl(c + np.array([0.0, 0.0, 0.02]), _UP, 0.125, 0.045, capped=False)
    # hull bars joining the rings along both sides and across the nose
    pl.box((0.0, 0.25, -0.02), (0.26, 0.02, 0.03))
    pl.box((0.0, -0.25, -0.02), (0.26, 0.02, 0.03))
    pl.box((0.24, 0.0, -0.02), (0.02, 0.26, 0.03))


def _hex(pl: _Placer) -> None:
    """Hexarotor, ~0.8 m across the props: round hub with dome, six arms, skid landing gear."""
    pl.cyl((0.0, 0.0, 0.03), _UP, 0.11, 0.06)
    pl.sphere((0.0, 0.0, -0.03), 0.07)
    _rotors(pl, 6, 0.30, -0.02, 0.012, 0.022, 0.035, 0.10, 0.0)
    for y in (-0.13, 0.13):
        pl.rod((0.06, y * 0.6, 0.03), (0.06, y, 0.20), 0.008)
        pl.rod((-0.06, y * 0.6, 0.03), (-0.06, y, 0.20), 0.008)
        pl.rod((-0.17, y, 0.20), (0.17, y, 0.20), 0.01)


def _x_quad(pl: _Placer) -> None:
    """DJI-like quad, 0.35 m motor to motor: shell with dome, landing gear, camera gimbal."""
    pl.box((0.0, 0.0, 0.0), (0.20, 0.12, 0.07))
    pl.sphere((0.0, 0.0, -0.03), 0.065)
    _rotors(pl, 4, 0.175, -0.02, 0.012, 0.018, 0.03, 0.12, np.pi / 4)
    for y in (-0.085, 0.085):
        pl.rod((0.0, y * 0.7, 0.035), (0.0, y, 0.15), 0.006)
        pl.rod((-0.10, y, 0.15), (0.10, y, 0.15), 0.006)
    pl.box((0.07, 0.0, 0.05), (0.02, 0.05, 0.03))        # gimbal yoke
    pl.sphere((0.07, 0.0, 0.085), 0.03)                   # camera


def _octo(pl: _Placer) -> None:
    """Octorotor, ~1.0 m across the props: stacked centre plates, battery, four splayed legs."""
    pl.cyl((0.0, 0.0, 0.0), _UP, 0.15, 0.012)
    pl.cyl((0.0, 0.0, -0.05), _UP, 0.15, 0.012)
    pl.box((0.0, 0.0, 0.06), (0.18, 0.08, 0.06))
    _rotors(pl, 8, 0.40, -0.03, 0.012, 0.025, 0.035, 0.10, 0.0)
    for k in range(4):
        a = np.pi / 4 + k * np.pi / 2
        u = np.array([np.cos(a), np.sin(a), 0.0])
        pl.rod(u * 0.1, u * 0.2 + np.array([0.0, 0.0, 0.28]), 0.01)


def _fpv(pl: _Placer) -> None:
    """5-inch FPV racer, 0.25 m motor to motor: flat carbon plate, camera pod, top battery."""
    pl.box((0.0, 0.0, 0.0), (0.14, 0.05, 0.006))
    for k in range(4):
        a = np.pi / 4 + k * np.pi / 2
        pl.box((0.0625 * np.cos(a), 0.0625 * np.sin(a), 0.0), (0.125, 0.014, 0.005), yaw=a)
        c = np.array([0.125 * np.cos(a), 0.125 * np.sin(a), 0.0])
        pl.cyl(c, _UP, 0.014, 0.018)
        pl.rotor(c + np.array([0.0, 0.0, -0.022]), _UP, 0.064)
    pl.box((0.05, 0.0, -0.02), (0.03, 0.03, 0.03), pitch=0.5)   # tilted FPV camera
    pl.box((-0.01, 0.0, -0.03), (0.075, 0.035, 0.03))          # battery strapped on top


def _vtol(pl: _Placer) -> None:
    """Quadplane VTOL, 1.6 m span: fuselage, wing, tailplane, two booms with lift rotors, pusher."""
    pl.cyl((-0.55, 0.0, 0.0), (1.0, 0.0, 0.0), 0.06, 1.1)
    pl.box((0.05, 0.0, -0.05), (0.22, 1.6, 0.025))
    pl.box((-0.52, 0.0, -0.03), (0.12, 0.50, 0.012))
    pl.box((-0.52, 0.0, -0.12), (0.14, 0.01, 0.18))
    for y in (-0.32, 0.32):
        pl.cyl((-0.40, y, -0.03), (1.0, 0.0, 0.0), 0.015, 0.85)
        for x in (-0.38, 0.43):
            pl.cyl((x, y, -0.03), _UP, 0.02, 0.03)
            pl.rotor((x, y, -0.065), _UP, 0.15)
    pl.rotor((-0.57, 0.0, 0.0), (1.0, 0.0, 0.0), 0.12)


_BUILDERS: dict[str, Callable[[_Placer], None]] = {
    "quad": _quad, "hex": _hex, "x-quad": _x_quad, "octo": _octo, "fpv": _fpv, "vtol": _vtol,
}
DRONE_MODELS: tuple[str, ...] = tuple(_BUILDERS)
TRAIN_MODELS: tuple[str, ...] = ("quad",)
HELDOUT_MODELS: tuple[str, ...] = tuple(m for m in DRONE_MODELS if m not in TRAIN_MODELS)


def drone_primitives(model: str, p_ned_m, R_ned_body) -> tuple[Primitive, ...]:
    """The primitives of drone `model` with its centre at `p_ned_m` and attitude `R_ned_body`."""
    try:
        build = _BUILDERS[model]
    except KeyError:
        raise ValueError(f"unknown drone model {model!r}; known: {', '.join(DRONE_MODELS)}") from None
    pl = _Placer(p_ned_m, R_ned_body)
    build(pl)
    return tuple(pl.parts)


# --- distractors: things a drone detector must learn to ignore ------------------------------

def _bird(pl: _Placer, rng: np.random.Generator) -> None:
    s = float(rng.uniform(0.04, 0.12))                     # body radius: sparrow to gull
    pl.sphere((0.0, 0.0, 0.0), s)
    pl.sphere((1.3 * s, 0.0, -0.3 * s), 0.5 * s)           # head
    span = float(rng.uniform(2.5, 4.5)) * s
    flap = float(rng.uniform(-0.6, 0.6))                   # wing beat phase as a dihedral angle
    for side in (-1.0, 1.0):
        y = side * (0.5 * s + 0.5 * span * np.cos(flap))
        z = -0.5 * span * np.sin(flap)
        pl.box((0.0, y, z), (1.4 * s, span, 0.01), roll=side * flap)
    pl.box((-1.5 * s, 0.0, 0.0), (1.2 * s, 0.8 * s, 0.008))  # tail


def _branch(pl: _Placer, rng: np.random.Generator) -> None:
    root = np.zeros(3)
    for _ in range(int(rng.integers(3, 7))):
        d = rng.normal(size=3)
        length = float(rng.uniform(0.3, 1.5))
        end = root + d / np.linalg.norm(d) * length
        pl.rod(root, end, float(rng.uniform(0.01, 0.04)))
        root = end if rng.random() < 0.5 else root


def _kite(pl: _Placer, rng: np.random.Generator) -> None:
    w = float(rng.uniform(0.5, 1.0))
    pl.box((0.0, 0.0, 0.0), (w, 0.8 * w, 0.01), yaw=np.pi / 4, pitch=float(rng.uniform(0.6, 1.2)))
    pl.rod((0.0, 0.0, 0.3 * w), (0.0, 0.0, 0.3 * w + 1.5), 0.01)


def _post(p: np.ndarray, radius_m: float, height_m: float) -> Cylinder:
    """A vertical post standing on D = 0 under `p`, `height_m` tall."""
    return Cylinder((float(p[0]), float(p[1]), 0.0), (0.0, 0.0, -1.0), radius_m, height_m)


def _lamp(p: np.ndarray, R: np.ndarray, rng: np.random.Generator) -> tuple[Primitive, ...]:
    """A street lamp standing on D = 0 below `p`: a post up to about `p`'s height, an arm at its
    top (heading `R`) and a lamp head at the arm's end."""
    top = float(max(2.0, -p[2] + rng.uniform(0.2, 1.0)))
    arm = float(rng.uniform(0.6, 1.5))
    post = _post(p, float(rng.uniform(0.05, 0.1)), top)
    pl = _Placer(np.array([p[0], p[1], -top]), R)
    pl.rod((0.0, 0.0, 0.0), (arm, 0.0, 0.0), 0.03)
    pl.box((arm, 0.0, 0.08), (0.5, 0.25, 0.12))
    return (post, *pl.parts)


def _sign(p: np.ndarray, R: np.ndarray, rng: np.random.Generator) -> tuple[Primitive, ...]:
    """A road sign standing on D = 0 below `p`: a thin post up to `p`'s height with a flat board
    (square or round, facing along `R`'s x) on top."""
    top = float(max(1.5, -p[2]))
    post = _post(p, 0.03, top)
    pl = _Placer(np.array([p[0], p[1], -top]), R)
    w = float(rng.uniform(0.4, 0.9))
    if rng.random() < 0.5:
        pl.box((0.0, 0.0, -w / 2), (0.02, w, w))
    else:
        pl.cyl((-0.01, 0.0, -w / 2), (1.0, 0.0, 0.0), w / 2, 0.02)
    return (post, *pl.parts)


def _bag(pl: _Placer, rng: np.random.Generator) -> None:
    """A windblown plastic bag or sheet: a few thin, tilted plates and lumps about 0.3-0.6 m."""
    size = float(rng.uniform(0.3, 0.6))
    for _ in range(int(rng.integers(2, 5))):
        c = rng.normal(0.0, 0.2 * size, 3)
        if rng.random() < 0.6:
            pl.box(tuple(c), (float(rng.uniform(0.3, 0.8)) * size, float(rng.uniform(0.3, 0.8)) * size, 0.01),
                   yaw=float(rng.uniform(-np.pi, np.pi)), pitch=float(rng.uniform(-1.2, 1.2)),
                   roll=float(rng.uniform(-1.2, 1.2)))
        else:
            pl.sphere(tuple(c), float(rng.uniform(0.1, 0.25)) * size)


def distractor_primitives(kind: str, p_ned_m, rng: np.random.Generator) -> tuple[Primitive, ...]:
    """Primitives of one non-drone object near `p_ned_m` with random size and heading.

    Assumes `p_ned_m` is above the ground (D < 0) for poles, which stand on D = 0.
    """
    p = np.asarray(p_ned_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError("distractor position must be a finite (3,) NED point")
    heading = float(rng.uniform(-np.pi, np.pi))
    pl = _Placer(p, R_from_euler(0.0, 0.0, heading))
    if kind == "bird":
        _bird(pl, rng)
    elif kind == "ball":
        pl.sphere((0.0, 0.0, 0.0), float(rng.uniform(0.1, 0.4)))
    elif kind == "pole":
        top = p[2] - float(rng.uniform(0.5, 3.0))
        return (_post(p, float(rng.uniform(0.05, 0.2)), float(max(1.0, -top))),)
    elif kind == "wire":
        length = float(rng.uniform(20.0, 60.0))
        for k in range(int(rng.integers(1, 4))):         # one to three parallel conductors
            pl.cyl((-length / 2, 0.6 * k, 0.0), (1.0, 0.0, 0.0), float(rng.uniform(0.005, 0.02)), length)
    elif kind == "branch":
        _branch(pl, rng)
    elif kind == "balloon":
        r = float(rng.uniform(0.15, 0.3))
        pl.sphere((0.0, 0.0, 0.0), r)
        pl.cyl((0.0, 0.0, r), (0.0, 0.0, 1.0), 0.003, float(rng.uniform(0.5, 1.5)))
    elif kind == "kite":
        _kite(pl, rng)
    elif kind == "lamp":
        return _lamp(p, pl.R, rng)
    elif kind == "sign":
        return _sign(p, pl.R, rng)
    elif kind == "bag":
        _bag(pl, rng)
    elif kind == "panel":  # a hard negative: a drone-sized flat board or parcel, any attitude
        a, b = float(rng.uniform(0.15, 0.5)), float(rng.uniform(0.1, 0.4))
        t = float(rng.uniform(0.01, 0.05)) if rng.random() < 0.5 else float(rng.uniform(0.1, 0.3))
        pl.box((0.0, 0.0, 0.0), (a, b, t), yaw=float(rng.uniform(-np.pi, np.pi)),
               pitch=float(rng.uniform(-1.5, 1.5)), roll=float(rng.uniform(-1.5, 1.5)))
    elif kind == "disc":  # a frisbee or a lid, tilted
        r = float(rng.uniform(0.1, 0.2))
        pl.cyl((0.0, 0.0, 0.0), (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)), 1.0), r, 0.03)
    else:
        raise ValueError(f"unknown distractor {kind!r}; known: {', '.join(ALL_DISTRACTOR_KINDS)}")
    return tuple(pl.parts)


DISTRACTOR_KINDS: tuple[str, ...] = ("bird", "ball", "pole", "wire", "branch", "balloon", "kite")
# never in the training frames (`companion dataset make --distractors`): false alarms on objects
# the detector never saw are measured, not assumed, as for the held-out airframes
HELDOUT_DISTRACTOR_KINDS: tuple[str, ...] = ("lamp", "sign", "bag", "disc")
# drone-sized flat boards and parcels: hard negatives a training run may add (rectangular, so
# the held-out disc stays unseen); not among the default kinds, so existing seeds render as before
HARD_NEGATIVE_KINDS: tuple[str, ...] = ("panel",)
ALL_DISTRACTOR_KINDS: tuple[str, ...] = DISTRACTOR_KINDS + HELDOUT_DISTRACTOR_KINDS + HARD_NEGATIVE_KINDS
