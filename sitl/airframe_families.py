"""Procedural airframes of families that are neither the training quad nor a held-out model.

`sitl.drones` keeps the named airframes: the training quad (the paper's AR.Drone) and the
held-out ones a detector is scored on (hexa- and octorotor stars, a DJI-like quad, an FPV
racer, a quadplane). This module draws *other* layouts, for training a detector that must
meet shapes it never saw: tricopters, Y6 and X8 coaxial frames, H-frame lifters, single-rotor
and coaxial helicopters, flying wings. Each `wide~K` (K < `WIDE_VARIANTS`) is one fixed draw
from a generator seeded by K: family, proportions (0.25-1.4 m across), body shape, and
optional legs, camera, payload and prop guards. No family is a 4-, 6- or 8-arm star of single
rotors or a quadplane, so the held-out airframes stay unseen.

Builders write parts in body FRD (x forward, y right, z down) through a placer with the
`sitl.drones._Placer` methods (`box`, `cyl`, `rod`, `rotor`, `sphere`); a variant is drawn
once into a `_Recorder` and replayed onto each pose's placer.
"""

from __future__ import annotations

from functools import cache

import numpy as np

WIDE_VARIANTS = 1280    # `wide~0` .. `wide~1279`
# dataset model names: each drone one of the variants in [lo, hi) (disjoint ranges, so sets
# drawn from a later one hold airframes the earlier ones never showed)
WIDE_AIRFRAMES = "wide-airframes"         # wide~0 .. wide~255 (session 12)
WIDE_AIRFRAMES_MORE = "wide-airframes-more"  # wide~256 .. wide~1023 (session 13)
# wide~1024 .. wide~1279 (session 25): in no training set; for fitting and checking what is
# fitted on frames of shapes the trained stages never saw, without touching the held-out airframes
WIDE_AIRFRAMES_VAL = "wide-airframes-val"
WIDE_RANGES: dict[str, tuple[int, int]] = {WIDE_AIRFRAMES: (0, 256),
                                           WIDE_AIRFRAMES_MORE: (256, 1024),
                                           WIDE_AIRFRAMES_VAL: (1024, WIDE_VARIANTS)}
WIDE_FAMILIES: tuple[str, ...] = ("tri", "y6", "x8", "h-frame", "heli", "coax", "wing")
_UP = np.array([0.0, 0.0, -1.0])


class _Recorder:
    """Stands in for a placer and records its calls, so a variant is drawn once."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple, dict]] = []

    def __getattr__(self, name: str):
        if name not in ("box", "cyl", "rod", "rotor", "sphere"):
            raise AttributeError(name)
        return lambda *a, **kw: self.calls.append((name, a, kw))


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _body(pl, rng: np.random.Generator, size_m: float) -> float:
    """A hub: box, cylinder or box with a dome; returns its half height (m)."""
    h = size_m * _u(rng, 0.25, 0.6)
    kind = int(rng.integers(3))
    if kind == 0:
        pl.box((0.0, 0.0, 0.0), (size_m * _u(rng, 0.8, 1.6), size_m * _u(rng, 0.5, 1.0), h))
    elif kind == 1:
        pl.cyl((0.0, 0.0, h / 2), _UP, size_m * _u(rng, 0.4, 0.7), h)
    else:
        pl.box((0.0, 0.0, 0.0), (size_m, size_m * 0.7, h))
        pl.sphere((0.0, 0.0, -h / 2), size_m * _u(rng, 0.25, 0.4))
    return h / 2


def _arm_rotor(pl, rng: np.random.Generator, angle_rad: float, arm_m: float, prop_m: float,
               arm_r_m: float, coax: bool, guard: bool) -> None:
    """One arm from the hub with a motor, its prop disc(s) and sometimes a guard ring."""
    u = np.array([np.cos(angle_rad), np.sin(angle_rad), 0.0])
    c = u * arm_m
    pl.cyl((0.0, 0.0, 0.0), u, arm_r_m, arm_m)
    motor_r = arm_r_m * _u(rng, 1.4, 2.4)
    pl.cyl(c + np.array([0.0, 0.0, 0.02]), _UP, motor_r, 0.04 if coax else 0.025)
    pl.rotor(c + np.array([0.0, 0.0, -0.03]), _UP, prop_m)
    if coax:
        pl.rotor(c + np.array([0.0, 0.0, 0.025]), _UP, prop_m)
    if guard:
        pl.cyl(c + np.array([0.0, 0.0, 0.02]), _UP, prop_m + 0.02, 0.03, capped=False)


def _legs(pl, rng: np.random.Generator, span_m: float, below_m: float) -> None:
    """Landing gear: two skids or three to four splayed legs, `below_m` under the hub."""
    h = span_m * _u(rng, 0.15, 0.35)
    r = max(0.004, span_m * 0.012)
    if rng.random() < 0.5:
        w, lx = span_m * _u(rng, 0.15, 0.3), span_m * _u(rng, 0.2, 0.35)
        for y in (-w, w):
            pl.rod((0.0, y * 0.5, below_m), (0.0, y, below_m + h), r)
            pl.rod((-lx, y, below_m + h), (lx, y, below_m + h), r)
    else:
        n = int(rng.integers(3, 5))
        for k in range(n):
            a = np.pi / n + 2 * np.pi * k / n
            u = np.array([np.cos(a), np.sin(a), 0.0])
            pl.rod(u * span_m * 0.05 + np.array([0.0, 0.0, below_m]),
                   u * span_m * _u(rng, 0.15, 0.3) + np.array([0.0, 0.0, below_m + h]), r)


def _extras(pl, rng: np.random.Generator, span_m: float, below_m: float) -> None:
    """Sometimes landing gear, a camera ball under the nose, a payload box."""
    if rng.random() < 0.5:
        _legs(pl, rng, span_m, below_m)
    if rng.random() < 0.4:
        pl.sphere((span_m * 0.08, 0.0, below_m + span_m * 0.05), span_m * _u(rng, 0.04, 0.08))
    if rng.random() < 0.25:
        s = span_m * _u(rng, 0.1, 0.25)
        pl.box((0.0, 0.0, below_m + s / 2), (s, s * _u(rng, 0.6, 1.2), s * _u(rng, 0.4, 0.9)))


def _star(pl, rng: np.random.Generator, angles_rad: list[float], coax: bool) -> None:
    """Tricopter (Y), Y6 and X8: arms at `angles_rad`, props sized to the arm."""
    span = _u(rng, 0.3, 1.3)
    arm = span / 2 * _u(rng, 0.6, 0.8)
    prop = arm * _u(rng, 0.35, 0.6)
    below = _body(pl, rng, span * _u(rng, 0.15, 0.3))
    arm_r = max(0.005, span * _u(rng, 0.01, 0.025))
    guard = rng.random() < 0.2
    for a in angles_rad:
        _arm_rotor(pl, rng, a, arm, prop, arm_r, coax, guard)
    _extras(pl, rng, span, below)


def _h_frame(pl, rng: np.random.Generator) -> None:
    """Two side rails and a centre plate, a rotor at each rail end (cinelifters, sprayers)."""
    span = _u(rng, 0.3, 1.2)
    lx, w = span / 2 * _u(rng, 0.6, 0.9), span / 2 * _u(rng, 0.5, 0.8)
    r = max(0.006, span * _u(rng, 0.012, 0.03))
    prop = min(lx, w) * _u(rng, 0.6, 0.9)
    for y in (-w, w):
        pl.box((0.0, y, 0.0), (2 * lx, 2 * r, 2 * r))
        for x in (-lx, lx):
            pl.cyl((x, y, 0.02), _UP, 1.8 * r, 0.03)
            pl.rotor((x, y, -0.03), _UP, prop)
    pl.box((0.0, 0.0, 0.0), (lx * _u(rng, 0.4, 1.0), 2 * w, 2 * r))
    below = _body(pl, rng, span * _u(rng, 0.12, 0.25))
    _extras(pl, rng, span, below)


def _heli(pl, rng: np.random.Generator) -> None:
    """Single-rotor helicopter: pod, tail boom, main and tail rotor, skids."""
    length = _u(rng, 0.4, 1.4)
    pod = length * _u(rng, 0.25, 0.4)
    pl.box((0.0, 0.0, 0.0), (pod * 1.3, pod * 0.6, pod * 0.7))
    pl.cyl((-pod * 0.5, 0.0, -pod * 0.1), (-1.0, 0.0, 0.0), pod * 0.08, length - pod * 0.5)
    pl.cyl((0.0, 0.0, -pod * 0.35), _UP, pod * 0.06, pod * 0.25)
    pl.rotor((0.0, 0.0, -pod * 0.62), _UP, length * _u(rng, 0.45, 0.6))
    pl.rotor((-length, pod * 0.1, -pod * 0.1), (0.0, 1.0, 0.0), length * 0.1)
    pl.box((-length, 0.0, -pod * 0.25), (pod * 0.3, 0.01, pod * 0.45))
    _legs(pl, rng, length, pod * 0.35)


def _coax(pl, rng: np.random.Generator) -> None:
    """Coaxial helicopter on a mast (Ingenuity-like): hub, two stacked big rotors, legs."""
    span = _u(rng, 0.4, 1.2)
    hub = span * _u(rng, 0.1, 0.18)
    if rng.random() < 0.5:
        pl.box((0.0, 0.0, 0.0), (2 * hub, 2 * hub, 1.4 * hub))
    else:
        pl.sphere((0.0, 0.0, 0.0), hub)
    mast = span * _u(rng, 0.12, 0.25)
    pl.cyl((0.0, 0.0, -hub * 0.7), _UP, span * 0.015, mast)
    for z in (-hub * 0.7 - mast * 0.5, -hub * 0.7 - mast):
        pl.rotor((0.0, 0.0, z), _UP, span / 2)
    _legs(pl, rng, span, hub * 0.7)
    if rng.random() < 0.5:
        pl.box((0.0, 0.0, -hub * 0.7 - mast - 0.02), (span * 0.12, span * 0.12, 0.01))


def _wing(pl, rng: np.random.Generator) -> None:
    """Flying wing: centre pod, two swept wing panels, winglets, a pusher prop."""
    span = _u(rng, 0.6, 1.4)
    chord = span * _u(rng, 0.15, 0.3)
    sweep = _u(rng, 0.2, 0.7)
    t = max(0.01, chord * 0.12)
    pl.box((0.0, 0.0, 0.0), (chord * 1.6, span * 0.12, t * 2.5))
    for s in (-1.0, 1.0):
        half = span / 2
        cx, cy = -np.tan(sweep) * half / 2, s * half / 2
        pl.box((cx, cy, 0.0), (chord, half / np.cos(sweep), t), yaw=-s * sweep)
        if rng.random() < 0.6:
            tip = (-np.tan(sweep) * half, s * half, -chord * 0.2)
            pl.box(tip, (chord * 0.6, 0.008, chord * 0.5))
    pl.rotor((-chord * 0.85, 0.0, 0.0), (1.0, 0.0, 0.0), span * _u(rng, 0.08, 0.14))


@cache
def wide_airframe(k: int) -> tuple[str, tuple[tuple[str, tuple, dict], ...]]:
    """Variant `k`: its family and the recorded placer calls that build it."""
    if not 0 <= k < WIDE_VARIANTS:
        raise ValueError(f"wide airframe variant must be in [0, {WIDE_VARIANTS}), got {k}")
    rng = np.random.default_rng([0xA1F, k])
    family = WIDE_FAMILIES[k % len(WIDE_FAMILIES)]
    rec = _Recorder()
    if family == "tri":
        _star(rec, rng, [np.pi / 3, -np.pi / 3, np.pi], coax=False)
    elif family == "y6":
        _star(rec, rng, [np.pi / 3, -np.pi / 3, np.pi], coax=True)
    elif family == "x8":
        _star(rec, rng, [np.pi / 4 + k2 * np.pi / 2 for k2 in range(4)], coax=True)
    elif family == "h-frame":
        _h_frame(rec, rng)
    elif family == "heli":
        _heli(rec, rng)
    elif family == "coax":
        _coax(rec, rng)
    else:
        _wing(rec, rng)
    return family, tuple(rec.calls)


def build_wide(pl, k: int) -> None:
    """Write variant `k`'s parts through placer `pl`."""
    for name, args, kwargs in wide_airframe(k)[1]:
        getattr(pl, name)(*args, **kwargs)
