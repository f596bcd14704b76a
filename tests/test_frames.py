import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.frames import (
    R_from_euler,
    R_from_quat,
    cam_to_ned,
    euler_from_R,
    interpolate_pose,
    ned_to_cam,
    quat_from_R,
    slerp,
)
from companion.types import Pose, camera_preset

angles = st.tuples(st.floats(-1.4, 1.4), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))


@given(angles)
def test_euler_quat_roundtrip(a):
    R = R_from_euler(*a)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.allclose(R_from_quat(quat_from_R(R)), R, atol=1e-9)
    assert np.allclose(euler_from_R(R), a, atol=1e-7)


def test_yaw_90_maps_body_forward_to_east():
    R = R_from_euler(0, 0, np.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_forward_camera_optical_axis_is_body_forward():
    cam = camera_preset("zed-vga")
    pose = Pose(0, np.array([1.0, 2.0, -5.0]), R_from_euler(0, 0, 0))
    # 10 m straight ahead on the optical axis, 1 m to the image right (optical x)
    p = cam_to_ned(cam, pose, np.array([1.0, 0.0, 10.0]))
    assert np.allclose(p, [11.0, 3.0, -5.0])
    assert np.allclose(ned_to_cam(cam, pose, p), [1.0, 0.0, 10.0])


def test_interpolate_pose_midpoint_and_clamp():
    p0 = Pose(0, np.zeros(3), R_from_euler(0, 0, 0))
    p1 = Pose(1_000_000_000, np.array([2.0, 0, 0]), R_from_euler(0, 0, 1.0))
    mid = interpolate_pose(p0, p1, 500_000_000)
    assert np.allclose(mid.p_ned_m, [1, 0, 0])
    assert abs(euler_from_R(mid.R_ned_body)[2] - 0.5) < 1e-9
    assert np.allclose(interpolate_pose(p0, p1, 2_000_000_000).p_ned_m, [2, 0, 0])
    q = slerp(quat_from_R(p0.R_ned_body), quat_from_R(p1.R_ned_body), 0.0)
    assert np.allclose(R_from_quat(q), p0.R_ned_body)
