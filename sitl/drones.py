"""Drone models and non-drone distractors built from the primitives of `sitl.scene`.

Each drone model is written once in body FRD (x forward, y right, z down) around the drone's
geometric centre, then placed by a pose (`p_ned_m`, `R_ned_body`). Sizes follow the real
airframes they imitate (rotor-centre radius, prop radius, hull rings, landing gear); they are
shapes for a depth camera, not mass models.

`TRAIN_MODELS` is the training airframe (the paper's Parrot AR.Drone 2.0), which the network
is trained on; since session 12 the verifier is also mined on the procedural airframes of
other families in `sitl.airframe_families` (`wide~K`). `HELDOUT_MODELS` are other shapes that no
training frame holds, kept back to measure generalisation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from companion.frames import R_from_euler, euler_from_R
from sitl.airframe_families import WIDE_VARIANTS, build_wide, wide_airframe
from sitl.scene import Box, Cylinder, Disc, Primitive, Sphere

_UP = (0.0, 0.0, -1.0)  # body "up" (FRD z is down)


@dataclass(frozen=True)
class DroneInstance:
    """One drone in the world: model name, centre in local NED and body->NED rotation."""

    model: str
    p_ned_m: np.ndarray
    R_ned_body: np.ndarray

    def __post_init__(self) -> None:
        _builder(self.model)  # ValueError naming the known models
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


@dataclass(frozen=True)
class QuadShape:
    """Proportions of an AR.Drone-like quadrotor, metres; the defaults are the AR.Drone 2.0 with
    its indoor hull. `ring_r_m` = 0: the outdoor hull (no guard rings, no hull bars)."""

    body_m: tuple[float, float, float] = (0.30, 0.10, 0.12)
    dome_at_m: tuple[float, float] | None = (0.11, -0.065)  # nose dome of the shell (x, z)
    arm_m: float = 0.19                  # centre to rotor centre
    arm_radius_m: float = 0.007
    motor_r_m: float = 0.014
    motor_h_m: float = 0.03
    prop_r_m: float = 0.10
    phase_rad: float = np.pi / 4
    ring_r_m: float = 0.125
    ring_h_m: float = 0.045
    bar_offset_m: float = 0.25           # hull bars along both sides and across the nose
    bar_len_m: float = 0.26
    nose_bar_x_m: float = 0.24


AR_DRONE = QuadShape()
QUAD_VARIANTS = 64  # `quad~0` .. `quad~63`: fixed, seeded variations of the training quad
QUAD_VARIED = "quad-varied"  # a dataset model name: each drone one of the QUAD_VARIANTS


@cache  # a variant is fixed by k: `DroneInstance` checks and builds it once, not each frame
def quad_variant(k: int) -> QuadShape:
    """Variant `k` of the training quad: the same airframe family (four rotors on an X frame,
    body shell, guard rings on about 60 %), with every proportion drawn around the AR.Drone's
    from a generator seeded by `k` (arm 0.75-1.5x, props 0.7-1.4x, body 0.6-1.8x per axis,
    thicker arms and motors). Shape variety for training, never another airframe's shape."""
    if not 0 <= k < QUAD_VARIANTS:
        raise ValueError(f"quad variant must be in [0, {QUAD_VARIANTS}), got {k}")
    rng = np.random.default_rng([0x9AD, k])
    d = AR_DRONE
    arm = d.arm_m * float(rng.uniform(0.75, 1.5))
    prop = min(d.prop_r_m * float(rng.uniform(0.7, 1.4)), 0.6 * arm)
    rings = rng.random() < 0.6
    ring_r = prop + 0.025 if rings else 0.0
    reach = arm * np.sin(np.pi / 4) + ring_r
    body = tuple(float(b * rng.uniform(lo, hi)) for b, (lo, hi) in
                 zip(d.body_m, ((0.6, 1.4), (0.7, 1.8), (0.6, 1.4)), strict=True))
    dome = (0.11 * body[0] / d.body_m[0], -0.065 * body[2] / d.body_m[2]) if rng.random() < 0.7 else None
    return QuadShape(body_m=body, dome_at_m=dome, arm_m=arm,
                     arm_radius_m=d.arm_radius_m * float(rng.uniform(1.0, 2.5)),
                     motor_r_m=d.motor_r_m * float(rng.uniform(0.8, 1.6)),
                     motor_h_m=d.motor_h_m * float(rng.uniform(0.7, 1.5)), prop_r_m=prop,
                     phase_rad=np.pi / 4 + float(rng.uniform(-0.2, 0.2)), ring_r_m=ring_r,
                     ring_h_m=d.ring_h_m * float(rng.uniform(0.6, 1.5)),
                     bar_offset_m=float(reach - 0.01),
                     bar_len_m=float(2.0 * arm * np.sin(np.pi / 4)), nose_bar_x_m=float(reach - 0.02))


def _quad(pl: _Placer, q: QuadShape = AR_DRONE) -> None:
    """Parrot AR.Drone 2.0 with the indoor hull: ~0.52 x 0.52 m, X-frame, four guard rings
    (other proportions with `q`, see `quad_variant`)."""
    pl.box((0.0, 0.0, 0.0), q.body_m)                    # body shell with battery bay
    if q.dome_at_m is not None:
        pl.box((q.dome_at_m[0], 0.0, q.dome_at_m[1]), (0.08, 0.08, 0.02))
    centres = _rotors(pl, 4, q.arm_m, -0.01, q.arm_radius_m, q.motor_r_m, q.motor_h_m, q.prop_r_m,
                      q.phase_rad)
    if q.ring_r_m <= 0.0:
        return
    for c in centres:
        # expanded-foam guard ring around each rotor, open at top and bottom
        pl.cyl(c + np.array([0.0, 0.0, 0.02]), _UP, q.ring_r_m, q.ring_h_m, capped=False)
    # hull bars joining the rings along both sides and across the nose
    o, n = q.bar_offset_m, q.bar_len_m
    pl.box((0.0, o, -0.02), (n, 0.02, 0.03))
    pl.box((0.0, -o, -0.02), (n, 0.02, 0.03))
    pl.box((q.nose_bar_x_m, 0.0, -0.02), (0.02, n, 0.03))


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


def _builder(model: str) -> Callable[[_Placer], None]:
    """The builder of a named airframe, a training-quad variant `quad~K` or a procedural airframe
    of another family `wide~K` (`sitl.airframe_families`)."""
    build = _BUILDERS.get(model)
    if build is not None:
        return build
    base, sep, k = model.partition("~")
    if base == "quad" and sep and k.isdigit() and int(k) < QUAD_VARIANTS:
        shape = quad_variant(int(k))
        return lambda pl: _quad(pl, shape)
    if base == "wide" and sep and k.isdigit() and int(k) < WIDE_VARIANTS:
        return lambda pl: build_wide(pl, int(k))
    raise ValueError(f"unknown drone model {model!r}; known: {', '.join(DRONE_MODELS)}"
                     f" (and quad~0 .. quad~{QUAD_VARIANTS - 1}, wide~0 .. wide~{WIDE_VARIANTS - 1})")


def base_model(model: str) -> str:
    """The airframe a model name is (what labels name): `quad~7` -> `quad`, `wide~K` -> its
    family (`tri`, `heli`, ...)."""
    base, _, k = model.partition("~")
    if base == "wide" and k.isdigit():
        return wide_airframe(int(k))[0]
    return base


def drone_primitives(model: str, p_ned_m, R_ned_body) -> tuple[Primitive, ...]:
    """The primitives of drone `model` with its centre at `p_ned_m` and attitude `R_ned_body`."""
    pl = _Placer(p_ned_m, R_ned_body)
    _builder(model)(pl)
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
