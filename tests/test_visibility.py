"""companion.visibility: which labelled drones left a trace in the depth map."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import visibility as vis
from companion.frameset import DroneLabel

FX, B = 350.0, 0.12
H, W = 120, 160
BOX = (60, 50, 90, 65)  # x0, y0, x1, y1


def _scene(drone_z: float | None, background_z: float | None):
    """Depth with a drone-sized rectangle at `drone_z` (None: no depth there) in front of a
    background at `background_z` (None: sky, no depth); the mask marks the rectangle as drone 1."""
    depth = np.full((H, W), 0.0 if background_z is None else background_z, np.float32)
    x0, y0, x1, y1 = BOX
    depth[y0:y1, x0:x1] = 0.0 if drone_z is None else drone_z
    seg = np.zeros((H, W), np.uint8)
    seg[y0:y1, x0:x1] = 1
    return depth, seg


def _visible(depth, seg, z=10.0):
    return vis.drone_visibility(depth, seg, 1, z, BOX, FX, B).visible


def test_a_drone_against_sky_or_a_far_wall_is_visible():
    assert _visible(*_scene(10.0, None))
    assert _visible(*_scene(10.0, 25.0))


def test_a_drone_with_no_depth_is_not():
    v = vis.drone_visibility(*_scene(None, None), 1, 10.0, BOX, FX, B)
    assert v.on_drone_px == 0 and not v.visible


def test_a_drone_merged_with_a_wall_at_its_own_depth_is_not():
    # 10 m against 10.5 m: 0.2 px of disparity apart, inside the drone's +-0.5 px band
    depth, seg = _scene(10.0, 10.5)
    v = vis.drone_visibility(depth, seg, 1, 10.0, BOX, FX, B)
    assert v.on_drone_px == seg.sum() and v.background_frac == 0.0 and not v.visible


def test_a_drone_with_depth_far_from_its_own_is_not():
    # the matcher put the background's depth on the drone's pixels
    assert not _visible(*_scene(25.0, 25.0))


def test_a_drone_mostly_hidden_by_no_depth_needs_a_fifth_of_its_mask():
    depth, seg = _scene(10.0, None)
    x0, y0, x1, y1 = BOX
    depth[y0:y1, x0:x1 - 4] = 0.0  # 4 of 30 columns keep depth: 60 px, 13 % of the mask
    v = vis.drone_visibility(depth, seg, 1, 10.0, BOX, FX, B)
    assert v.on_drone_px == 60 and not v.visible


def test_frame_visibility_needs_a_mask_of_the_depth_shape():
    depth, seg = _scene(10.0, None)
    drones = [DroneLabel(BOX, (0.0, 0.0, 10.0))]
    assert vis.frame_visibility(depth, seg, drones, FX, B) == [True]
    assert vis.frame_visibility(depth, None, drones, FX, B) == [None]
    assert vis.frame_visibility(depth, seg[:-1], drones, FX, B) == [None]
    # a label without mask pixels (the mask numbers drones 1..n in label order)
    two = drones + [DroneLabel((0, 0, 5, 5), (0.0, 0.0, 3.0))]
    assert vis.frame_visibility(depth, seg, two, FX, B) == [True, False]


@settings(max_examples=40, deadline=None)
@given(st.floats(0.5, 30.0), st.one_of(st.none(), st.floats(0.5, 40.0)), st.floats(0.5, 30.0),
       st.sampled_from([np.nan, np.inf, -1.0, 0.0]))
def test_any_depth_gives_a_verdict(drone_z, background_z, label_z, bad):
    depth, seg = _scene(drone_z, background_z)
    depth[0, :10] = bad  # invalid values in the ring or elsewhere never count as depth
    v = vis.drone_visibility(depth, seg, 1, label_z, BOX, FX, B)
    assert isinstance(v.visible, bool) and 0.0 <= v.background_frac <= 1.0
    assert 0 <= v.on_drone_px <= v.mask_px
