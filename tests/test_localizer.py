"""Localizer: the paper's three reference-depth methods, our cluster method, reprojection,
covariance and the camera -> NED change."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.frames import R_from_euler, ned_to_cam
from companion.localizer import (
    METHODS,
    ClusterConfig,
    Localizer,
    nearest_dense_cluster,
    reference_depth,
    reproject_depth,
    reproject_disparity,
)
from companion.types import CameraModel, DepthFrame, Detection, Pose, camera_preset

CAM = CameraModel(name="test", width=40, height=30, fx=100.0, fy=100.0, cx=20.0, cy=15.0,
                  baseline_m=0.1, min_depth_m=0.3, max_depth_m=20.0)
BOX = (10, 10, 15, 14)  # 5 x 4 = 20 pixels


def _known_patch() -> np.ndarray:
    """17 valid depths + 3 invalid (0, NaN, inf) in BOX; the rest of the image far away.

    Sorted valid depths: 1.0, 2.0, 2.5, 2.6, 2.7, then 12 x 6.0. With 17 values the first
    quartile (linear) is the 5th value, 2.7, so the "at or below Q1" group is the first
    five: mean 2.16 -> nearest pixel 2.0; median 2.5 -> pixel 2.5; min -> pixel 1.0.
    """
    depth = np.full((CAM.height, CAM.width), 15.0, np.float32)
    patch = np.full((4, 5), 6.0, np.float32)
    patch[0, 0] = 1.0   # pixel (u=10, v=10)
    patch[1, 3] = 2.0   # (13, 11)
    patch[2, 1] = 2.5   # (11, 12)
    patch[3, 4] = 2.6
    patch[0, 4] = 2.7
    patch[3, 0], patch[2, 2], patch[1, 1] = 0.0, np.nan, np.inf
    depth[10:14, 10:15] = patch
    return depth


@pytest.mark.parametrize("method, uv, z", [("min", (10, 10), 1.0), ("q1-mean", (13, 11), 2.0),
                                           ("q1-median", (11, 12), 2.5)])
def test_paper_method_picks_the_expected_pixel_and_point(method, uv, z):
    point = Localizer(method=method).locate(_known_patch(), CAM, BOX)
    assert (point.u, point.v) == uv
    assert point.z_m == pytest.approx(z)
    expected = [(uv[0] - CAM.cx) * z / CAM.fx, (uv[1] - CAM.cy) * z / CAM.fy, z]
    np.testing.assert_allclose(point.p_cam_m, expected, rtol=1e-6)
    assert point.n_valid == 17


def test_reference_depths_of_the_known_patch():
    zs = np.array([1.0, 2.0, 2.5, 2.6, 2.7] + [6.0] * 12)
    assert reference_depth(zs, "min") == 1.0
    assert reference_depth(zs, "q1-mean") == pytest.approx(2.16)
    assert reference_depth(zs, "q1-median") == pytest.approx(2.5)
    with pytest.raises(ValueError, match="unknown"):
        reference_depth(zs, "cluster")


def test_tie_goes_to_the_pixel_nearest_the_box_centre():
    depth = np.full((CAM.height, CAM.width), 9.0, np.float32)
    depth[10, 10] = 2.0  # a corner of BOX
    depth[12, 12] = 2.0  # the centre of BOX (12, 11.5)
    point = Localizer(method="min").locate(depth, CAM, BOX)
    assert (point.u, point.v) == (12, 12)


def test_cluster_ignores_flying_pixels_and_a_dominant_background():
    rng = np.random.default_rng(3)
    cam = camera_preset("zed-vga")
    depth = np.full((cam.height, cam.width), 14.0, np.float32)
    box = (300, 180, 340, 200)
    depth[185:195, 310:330] = 5.0 + rng.normal(0, 0.02, (10, 20))  # drone surface, 25 % of box
    flying = rng.integers(0, 40 * 20, 12)
    for k in flying:  # stereo mixes at the silhouette, between the drone and the background
        depth[180 + k // 40, 300 + k % 40] = rng.uniform(2.0, 4.5)
    p_min = Localizer(method="min").locate(depth, cam, box)
    p_cluster = Localizer(method="cluster").locate(depth, cam, box)
    assert p_min.z_m < 4.6
    assert p_cluster.z_m == pytest.approx(5.0, abs=0.05)
    assert p_cluster.u == pytest.approx(319.5, abs=1.0)
    assert p_cluster.v == pytest.approx(189.5, abs=1.0)


def test_cluster_surface_offset_pushes_the_point_back_along_the_ray():
    depth = np.full((CAM.height, CAM.width), 4.0, np.float32)
    box = (0, 0, 10, 10)  # 10 px at 4 m with fx = 100: a 0.4 m drone
    base = Localizer(method="cluster", cluster=ClusterConfig(offset_per_size=0.0)).locate(depth, CAM, box)
    pushed = Localizer(method="cluster", cluster=ClusterConfig(offset_per_size=0.5)).locate(
        depth, CAM, box)
    delta = pushed.p_cam_m - base.p_cam_m
    assert base.z_m == pushed.z_m == pytest.approx(4.0)
    assert np.linalg.norm(delta) == pytest.approx(0.2)
    np.testing.assert_allclose(np.cross(delta, base.p_cam_m), 0.0, atol=1e-9)


def test_nearest_dense_cluster_of_two_groups_is_the_near_one():
    zs = np.array([3.0] * 20 + [10.0] * 80 + [1.0])  # one stray pixel at 1 m
    m = nearest_dense_cluster(zs, CAM, ClusterConfig())
    assert m[:20].all() and not m[20:].any()


# float32-exact values (hypothesis refuses elements the array's dtype would round)
patch_values = st.one_of(st.floats(float(np.float32(0.31)), float(np.float32(19.9)), width=32),
                         st.sampled_from([0.0, np.nan, np.inf, -np.inf, -1.0, 0.125, 50.0]))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, (6, 7), elements=patch_values), st.sampled_from(METHODS))
def test_invalid_depth_is_never_chosen(patch, method):
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    depth[5:11, 5:12] = patch
    point = Localizer(method=method).locate(depth, CAM, (5, 5, 12, 11))
    valid = CAM.valid_depth(patch)
    if not valid.any():
        assert point is None
        return
    assert CAM.min_depth_m <= point.z_m <= CAM.max_depth_m
    assert np.isfinite(point.p_cam_m).all()
    if method != "cluster":  # paper methods return an actual pixel of the box
        assert depth[int(point.v), int(point.u)] == pytest.approx(point.z_m)
    else:  # the cluster's median lies among the valid depths
        assert patch[valid].min() <= point.z_m <= patch[valid].max()


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 671), st.floats(0, 375), st.floats(0.3, 25.0), st.floats(-5.0, 5.0))
def test_the_two_reprojection_forms_agree(u, v, z, dcx):
    cam = camera_preset("zed-vga")
    # Rectified right camera with principal point cx_r = cx - dcx: the measured disparity
    # u_l - u_r = f B / Z + (cx_l - cx_r).
    d = cam.fx * cam.baseline_m / z + dcx
    p_disp = reproject_disparity(u, v, d, f=cam.fx, cx_l=cam.cx, cy_l=cam.cy, cx_r=cam.cx - dcx,
                                 T=-cam.baseline_m)
    np.testing.assert_allclose(p_disp, reproject_depth(u, v, z, cam), rtol=1e-9, atol=1e-9)


def test_covariance_grows_as_z_squared_and_is_symmetric_psd():
    cam = camera_preset("zed-vga")
    loc = Localizer(method="min", pixel_sigma_px=1.0, body_sigma_m=0.0)
    covs = {}
    for z in (2.0, 4.0, 8.0):
        depth = np.full((cam.height, cam.width), z, np.float32)
        box = (int(cam.cx), int(cam.cy), int(cam.cx) + 1, int(cam.cy) + 1)  # the centre pixel
        covs[z] = loc.localize(DepthFrame(0, depth, cam), [Detection(box, 1.0)])[0].cov_cam_m2
    for z, c in covs.items():
        np.testing.assert_allclose(c, c.T)
        assert np.linalg.eigvalsh(c).min() >= -1e-12
        assert np.sqrt(c[2, 2]) == pytest.approx(cam.depth_sigma_m(z))
    assert np.sqrt(covs[8.0][2, 2] / covs[2.0][2, 2]) == pytest.approx(16.0)  # sigma_Z ~ Z^2
    assert np.sqrt(covs[8.0][0, 0] / covs[2.0][0, 0]) == pytest.approx(4.0)   # sigma_X ~ Z


def test_off_axis_covariance_is_psd_with_body_term():
    loc = Localizer(method="cluster", pixel_sigma_px=2.0, body_sigma_m=0.1)
    depth = np.full((CAM.height, CAM.width), 12.0, np.float32)
    c = loc.localize(DepthFrame(0, depth, CAM), [Detection((0, 0, 5, 5), 1.0)])[0].cov_cam_m2
    np.testing.assert_allclose(c, c.T)
    assert np.linalg.eigvalsh(c).min() >= 0.1 ** 2 - 1e-12
    assert c[0, 2] != 0.0  # off-axis: X and Z errors are correlated


def test_cam_to_ned_with_a_known_pose():
    # Host at N=10, E=5, 20 m up, yawed 90 degrees: the forward camera looks East.
    pose = Pose(0, np.array([10.0, 5.0, -20.0]), R_from_euler(0.0, 0.0, np.pi / 2))
    depth = np.full((CAM.height, CAM.width), 6.0, np.float32)
    box = (20, 15, 21, 16)  # principal point: straight ahead
    [t] = Localizer(method="min").localize(DepthFrame(7, depth, CAM, pose=pose), [Detection(box, 0.9)])
    np.testing.assert_allclose(t.p_cam_m, [0.0, 0.0, 6.0], atol=1e-12)
    np.testing.assert_allclose(t.p_ned_m, [10.0, 11.0, -20.0], atol=1e-9)
    # Camera z (forward) is East now: the depth variance lands on the E-E entry.
    assert t.cov_ned_m2[1, 1] == pytest.approx(t.cov_cam_m2[2, 2])
    assert t.cov_ned_m2[2, 2] == pytest.approx(t.cov_cam_m2[1, 1])
    assert t.t_ns == 7 and t.detection.bbox == box


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
       arrays(np.float64, 3, elements=st.floats(-100, 100)), st.floats(1.0, 19.0))
def test_ned_point_maps_back_to_the_camera_point(yaw, pitch, roll, p_ned, z):
    pose = Pose(0, p_ned, R_from_euler(roll, pitch, yaw))
    depth = np.full((CAM.height, CAM.width), z, np.float32)
    [t] = Localizer().localize(DepthFrame(0, depth, CAM, pose=pose), [Detection((3, 4, 9, 8), 1.0)])
    np.testing.assert_allclose(ned_to_cam(CAM, pose, t.p_ned_m), t.p_cam_m, atol=1e-9)
    np.testing.assert_allclose(t.cov_ned_m2, t.cov_ned_m2.T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(t.cov_ned_m2), np.linalg.eigvalsh(t.cov_cam_m2),
                               rtol=1e-9, atol=1e-12)


def test_explicit_pose_overrides_frame_pose_and_no_pose_gives_none():
    depth = np.full((CAM.height, CAM.width), 6.0, np.float32)
    det = [Detection((20, 15, 21, 16), 0.9)]
    [t] = Localizer(method="min").localize(DepthFrame(0, depth, CAM), det)
    assert t.p_ned_m is None and t.cov_ned_m2 is None
    pose = Pose(0, np.zeros(3), np.eye(3))
    frame_pose = Pose(0, np.array([100.0, 0.0, 0.0]), np.eye(3))
    [t] = Localizer(method="min").localize(DepthFrame(0, depth, CAM, pose=frame_pose), det, pose=pose)
    np.testing.assert_allclose(t.p_ned_m, [6.0, 0.0, 0.0], atol=1e-9)  # forward = North


def test_empty_and_depthless_boxes_are_skipped_with_a_reason(caplog):
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    depth[:5, :5] = 3.0
    dets = [Detection((50, 50, 60, 60), 0.9), Detection((10, 10, 10, 20), 0.9),
            Detection((20, 20, 30, 30), 0.9), Detection((0, 0, 5, 5), 0.9)]
    with caplog.at_level(logging.INFO, logger="companion.localizer"):
        targets = Localizer().localize(DepthFrame(0, depth, CAM), dets)
    assert [t.detection.bbox for t in targets] == [(0, 0, 5, 5)]
    assert caplog.text.count("empty") == 2
    assert "no valid depth" in caplog.text


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="unknown localization method"):
        Localizer(method="mean")
    with pytest.raises(ValueError):
        Localizer(pixel_sigma_px=-1.0)
    assert Localizer().localize(DepthFrame(0, np.zeros(5, np.float32), CAM),
                                [Detection((0, 0, 1, 1), 1.0)]) == []


def test_a_frame_that_does_not_match_its_camera_is_skipped(caplog):
    wrong = DepthFrame(0, np.full((CAM.height + 1, CAM.width), 5.0, np.float32), CAM, seq=3)
    with caplog.at_level(logging.WARNING, logger="companion.localizer"):
        assert Localizer().localize(wrong, [Detection((0, 0, 5, 5), 1.0)]) == []
    assert "skipping frame 3" in caplog.text and "does not match" in caplog.text
