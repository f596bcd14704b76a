"""companion.types: the camera model's depth checks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.types import camera_preset


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.floats(0.0, 1.0), st.integers(0, 2**31 - 1))
def test_has_valid_depth_answers_as_the_mask_does(h, w, share, seed):
    cam = camera_preset("zed-vga")
    rng = np.random.default_rng(seed)
    edge = [0.0, np.nan, np.inf, -np.inf, -1.0, 50.0, cam.min_depth_m, cam.max_depth_m,
            np.nextafter(np.float32(cam.min_depth_m), np.float32(0)),
            np.nextafter(np.float32(cam.max_depth_m), np.float32(100))]
    d = rng.choice(np.array(edge, np.float32), (h, w))
    keep = rng.random((h, w)) < share
    d[keep] = rng.choice(np.array(edge[:6], np.float32), int(keep.sum()))  # mostly invalid
    as_mm = np.nan_to_num(d * 1000, posinf=0, neginf=0).astype(np.int32)
    for arr in (d, d.astype(np.float64), d[:, ::-1], d[1:, 1:], as_mm):
        assert cam.has_valid_depth(arr) == bool(cam.valid_depth_reference(arr).any())
        mask = cam.valid_depth(arr)
        assert mask.dtype == bool
        np.testing.assert_array_equal(mask, cam.valid_depth_reference(arr))


def test_valid_depth_of_other_shapes_and_bounds_takes_the_reference():
    cam = camera_preset("zed-vga")
    d = np.array([0.0, 1.0, np.nan, 30.0], np.float32)
    np.testing.assert_array_equal(cam.valid_depth(d), [False, True, False, False])
    odd = cam.scaled(cam.width, cam.height)
    object.__setattr__(odd, "min_depth_m", np.float64(0.3))  # a numpy bound: numpy compares in float64
    assert odd._f32_bounds(d.reshape(2, 2)) is None
    np.testing.assert_array_equal(odd.valid_depth(d.reshape(2, 2)), [[False, True], [False, False]])
