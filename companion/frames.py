"""Rotations and frame changes: camera optical -> body FRD -> local NED.

Quaternions are [w, x, y, z] (MAVLink ATTITUDE_QUATERNION order) and rotate body vectors
into NED. Euler angles are MAVLink's roll, pitch, yaw (ZYX, aerospace convention).
"""

from __future__ import annotations

import numpy as np

from companion.types import CameraModel, Pose


def R_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body->NED rotation from roll, pitch, yaw (radians, ZYX)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])


def euler_from_R(R: np.ndarray) -> tuple[float, float, float]:
    pitch = float(-np.arcsin(np.clip(R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def R_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """[w, x, y, z] with w >= 0 (Shepperd's method, stable for all rotations)."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(dot)
    return (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)


def interpolate_pose(p0: Pose, p1: Pose, t_ns: int) -> Pose:
    """Pose at t_ns: linear in position, slerp in attitude; clamped outside [p0.t, p1.t]."""
    span = p1.t_ns - p0.t_ns
    a = 0.0 if span <= 0 else float(np.clip((t_ns - p0.t_ns) / span, 0.0, 1.0))
    p = (1 - a) * np.asarray(p0.p_ned_m) + a * np.asarray(p1.p_ned_m)
    q = slerp(quat_from_R(p0.R_ned_body), quat_from_R(p1.R_ned_body), a)
    return Pose(t_ns, p, R_from_quat(q))


def cam_to_body(camera: CameraModel, p_cam_m: np.ndarray) -> np.ndarray:
    return camera.R_body_cam @ np.asarray(p_cam_m, float) + camera.t_body_cam_m


def cam_to_ned(camera: CameraModel, pose: Pose, p_cam_m: np.ndarray) -> np.ndarray:
    return pose.R_ned_body @ cam_to_body(camera, p_cam_m) + pose.p_ned_m


def R_ned_cam(camera: CameraModel, pose: Pose) -> np.ndarray:
    return pose.R_ned_body @ camera.R_body_cam


def ned_to_cam(camera: CameraModel, pose: Pose, p_ned_m: np.ndarray) -> np.ndarray:
    """Inverse of cam_to_ned for points given as (..., 3)."""
    p = np.asarray(p_ned_m, float) - pose.p_ned_m
    p_body = p @ pose.R_ned_body  # == R^T p for row vectors
    return (p_body - camera.t_body_cam_m) @ camera.R_body_cam
