"""Plain-data scene primitives in local NED metres (z down; the ground is the plane D = 0).

A scene is a tuple of primitives; the renderer in `sitl.render` draws them. Keep these
dataclasses free of behaviour so that a scenario can be written as data and shared by the
camera source and the simulated autopilot.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Ground:
    """Infinite horizontal plane at down coordinate `d_m` (0 = home altitude)."""

    d_m: float = 0.0
    textured: bool = True


@dataclass(frozen=True)
class Box:
    """Axis-aligned in a frame yawed by `yaw_rad` about NED down; `size_m` = (N, E, D) extents.

    `roll_rad` and `pitch_rad` (default 0, so a plain Box keeps the meaning above) tilt it
    further: the box frame is then `companion.frames.R_from_euler(roll, pitch, yaw)` and
    `size_m` are the extents along that frame's axes (used for tilted drone parts).
    """

    center_ned_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    textured: bool = True
    roll_rad: float = 0.0
    pitch_rad: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    """Finite cylinder with axis from `base_ned_m` along unit `axis_ned` for `length_m`."""

    base_ned_m: tuple[float, float, float]
    axis_ned: tuple[float, float, float]
    radius_m: float
    length_m: float
    textured: bool = True
    capped: bool = True
    """False: an open tube without end discs (a rotor guard ring)."""


@dataclass(frozen=True)
class Sphere:
    center_ned_m: tuple[float, float, float]
    radius_m: float
    textured: bool = True


@dataclass(frozen=True)
class Disc:
    """Flat disc (a rotor disc, a sign) with unit normal `normal_ned`."""

    center_ned_m: tuple[float, float, float]
    normal_ned: tuple[float, float, float]
    radius_m: float
    textured: bool = True


Primitive = Ground | Box | Cylinder | Sphere | Disc
