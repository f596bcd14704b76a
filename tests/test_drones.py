import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import R_from_euler
from sitl.drones import (
    ALL_DISTRACTOR_KINDS,
    DISTRACTOR_KINDS,
    DRONE_MODELS,
    HARD_NEGATIVE_KINDS,
    HELDOUT_DISTRACTOR_KINDS,
    HELDOUT_MODELS,
    QUAD_VARIANTS,
    TRAIN_MODELS,
    DroneInstance,
    base_model,
    distractor_primitives,
    drone_primitives,
    quad_variant,
)
from sitl.scene import Box, Cylinder, Disc, Sphere


def _points(prims) -> np.ndarray:
    """Points that bound each primitive (box corners, cylinder end rims, disc rims, spheres)."""
    pts = []
    for p in prims:
        if isinstance(p, Box):
            R = R_from_euler(p.roll_rad, p.pitch_rad, p.yaw_rad)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    for sz in (-1, 1):
                        pts.append(np.asarray(p.center_ned_m) + R @ (np.array([sx, sy, sz]) * p.size_m / 2))
        elif isinstance(p, Sphere):
            c = np.asarray(p.center_ned_m)
            pts += [c + s * p.radius_m * e for e in np.eye(3) for s in (-1, 1)]
        elif isinstance(p, Cylinder | Disc):
            n = np.asarray(p.axis_ned if isinstance(p, Cylinder) else p.normal_ned)
            c = np.asarray(p.base_ned_m if isinstance(p, Cylinder) else p.center_ned_m)
            ends = [c, c + n * p.length_m] if isinstance(p, Cylinder) else [c]
            u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            w = np.cross(n, u)
            for e in ends:
                pts += [e + p.radius_m * (np.cos(a) * u + np.sin(a) * w)
                        for a in np.linspace(0, 2 * np.pi, 24)]
    return np.array(pts)


# Tip-to-tip size across the horizontal plane, from the briefs of the imitated airframes.
SPAN_M = {"quad": (0.48, 0.56), "hex": (0.75, 0.85), "x-quad": (0.30, 0.50), "octo": (0.95, 1.05),
          "fpv": (0.25, 0.33), "vtol": (1.5, 1.7)}


def test_model_lists_partition_train_and_heldout():
    assert TRAIN_MODELS == ("quad",)
    assert set(TRAIN_MODELS) | set(HELDOUT_MODELS) == set(DRONE_MODELS)
    assert not set(TRAIN_MODELS) & set(HELDOUT_MODELS)
    assert len(HELDOUT_MODELS) >= 3
    assert set(SPAN_M) == set(DRONE_MODELS)


@pytest.mark.parametrize("model", DRONE_MODELS)
def test_model_size_matches_airframe(model):
    pts = _points(drone_primitives(model, np.zeros(3), np.eye(3)))
    assert np.all(np.isfinite(pts))
    span = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]))
    lo, hi = SPAN_M[model]
    assert lo <= span <= hi, span
    # built around the geometric centre: the bounding box centre is near the origin
    mid = (pts.max(axis=0) + pts.min(axis=0)) / 2
    assert np.all(np.abs(mid) < 0.25 * span)


def test_quad_has_four_rotor_discs_and_open_guard_rings():
    prims = drone_primitives("quad", np.zeros(3), np.eye(3))
    assert sum(isinstance(p, Disc) for p in prims) == 4
    # spinning rotors are textureless blurs to a matcher; the airframe itself is textured
    assert all(not p.textured for p in prims if isinstance(p, Disc))
    assert all(p.textured for p in prims if not isinstance(p, Disc))
    assert sum(isinstance(p, Cylinder) and not p.capped for p in prims) == 4


def test_hex_has_six_rotors():
    prims = drone_primitives("hex", np.zeros(3), np.eye(3))
    assert sum(isinstance(p, Disc) for p in prims) == 6


@given(st.floats(-3, 3), st.floats(-1.4, 1.4), st.floats(-3, 3),
       st.tuples(*[st.floats(-100, 100)] * 3), st.sampled_from(DRONE_MODELS))
@settings(max_examples=40, deadline=None)
def test_placement_is_a_rigid_motion(roll, pitch, yaw, p, model):
    R = R_from_euler(roll, pitch, yaw)
    p = np.array(p)
    body = drone_primitives(model, np.zeros(3), np.eye(3))
    placed = drone_primitives(model, p, R)
    assert [type(a) for a in body] == [type(b) for b in placed]
    for a, b in zip(body, placed, strict=True):
        if isinstance(a, Box):
            np.testing.assert_allclose(b.center_ned_m, R @ a.center_ned_m + p, atol=1e-6)
            np.testing.assert_allclose(R_from_euler(b.roll_rad, b.pitch_rad, b.yaw_rad),
                                       R @ R_from_euler(a.roll_rad, a.pitch_rad, a.yaw_rad), atol=1e-6)
        elif isinstance(a, Sphere):
            np.testing.assert_allclose(b.center_ned_m, R @ a.center_ned_m + p, atol=1e-6)
        elif isinstance(a, Cylinder):
            np.testing.assert_allclose(b.base_ned_m, R @ a.base_ned_m + p, atol=1e-6)
            np.testing.assert_allclose(b.axis_ned, R @ a.axis_ned, atol=1e-9)
        else:
            np.testing.assert_allclose(b.center_ned_m, R @ a.center_ned_m + p, atol=1e-6)
            np.testing.assert_allclose(b.normal_ned, R @ a.normal_ned, atol=1e-9)


@pytest.mark.parametrize("k", [0, 1, 17, QUAD_VARIANTS - 1])
def test_quad_variants_stay_four_rotor_quads_of_a_drones_size(k):
    prims = drone_primitives(f"quad~{k}", np.zeros(3), np.eye(3))
    assert prims == drone_primitives(f"quad~{k}", np.zeros(3), np.eye(3))  # seeded by k alone
    assert sum(isinstance(p, Disc) for p in prims) == 4
    pts = _points(prims)
    span = max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]))
    assert 0.3 <= span <= 1.1, span
    assert base_model(f"quad~{k}") == "quad" and base_model("hex") == "hex"


def test_quad_variants_differ_and_are_not_airframes():
    shapes = {quad_variant(k) for k in range(QUAD_VARIANTS)}
    assert len(shapes) == QUAD_VARIANTS
    assert any(s.ring_r_m == 0 for s in shapes) and any(s.ring_r_m > 0 for s in shapes)
    assert not any(m.startswith("quad~") for m in DRONE_MODELS)  # never a held-out model
    for bad in (f"quad~{QUAD_VARIANTS}", "quad~", "quad~x", "hex~1"):
        with pytest.raises(ValueError, match="unknown drone model"):
            DroneInstance(bad, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError):
        quad_variant(-1)


def test_drone_instance_validates():
    d = DroneInstance("hex", [1, 2, 3], np.eye(3))
    assert d.p_ned_m.dtype == np.float64 and len(d.primitives()) > 10
    with pytest.raises(ValueError, match="unknown drone model"):
        DroneInstance("blimp", np.zeros(3), np.eye(3))
    with pytest.raises(ValueError):
        DroneInstance("quad", np.zeros(2), np.eye(3))
    with pytest.raises(ValueError):
        DroneInstance("quad", np.array([np.nan, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="unknown drone model"):
        drone_primitives("blimp", np.zeros(3), np.eye(3))


@pytest.mark.parametrize("kind", ALL_DISTRACTOR_KINDS)
def test_distractors_build_deterministically_near_their_point(kind):
    p = np.array([20.0, -3.0, -6.0])
    a = distractor_primitives(kind, p, np.random.default_rng(5))
    b = distractor_primitives(kind, p, np.random.default_rng(5))
    assert a == b and len(a) >= 1
    pts = _points(a)
    assert np.all(np.isfinite(pts))
    # every distractor touches the 3 m neighbourhood of its point (a wire or pole passes it)
    assert np.min(np.linalg.norm(pts - p, axis=1)) < 3.0 or kind in ("wire", "pole")
    if kind in ("pole", "lamp", "sign"):  # they stand on the ground and reach the point's height
        assert a[0].base_ned_m[2] == 0.0 and a[0].length_m >= 6.0 - 0.01


def test_the_held_out_distractors_are_not_training_kinds():
    assert set(HELDOUT_DISTRACTOR_KINDS).isdisjoint(DISTRACTOR_KINDS)
    assert set(HARD_NEGATIVE_KINDS).isdisjoint(DISTRACTOR_KINDS + HELDOUT_DISTRACTOR_KINDS)
    assert ALL_DISTRACTOR_KINDS == DISTRACTOR_KINDS + HELDOUT_DISTRACTOR_KINDS + HARD_NEGATIVE_KINDS


def test_distractor_sizes_vary_with_rng():
    sizes = {distractor_primitives("ball", np.zeros(3), np.random.default_rng(s))[0].radius_m
             for s in range(5)}
    assert len(sizes) == 5


def test_distractor_bad_input():
    with pytest.raises(ValueError, match="unknown distractor"):
        distractor_primitives("ufo", np.zeros(3), np.random.default_rng(0))
    with pytest.raises(ValueError):
        distractor_primitives("ball", np.array([np.inf, 0, 0]), np.random.default_rng(0))
