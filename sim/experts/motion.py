"""Cartesian servoing for OSC_POSE delta actions (1.0 = 0.05 m or 0.5 rad per step)."""

from __future__ import annotations

import math

import numpy as np

POS_SCALE = 0.05  # metres per unit action
ROT_SCALE = 0.5  # radians per unit action
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0

# Gripper pointing straight down with the fingers closing along world y (LIBERO's Panda at reset): 180 deg about x.
DOWN_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]])


def yaw_quat(theta: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)])


def down_quat(yaw: float) -> np.ndarray:
    """Gripper pointing down, turned by ``yaw`` about world z."""
    return quat_mul(yaw_quat(yaw), DOWN_QUAT)


def closing_axis(yaw: float) -> np.ndarray:
    """World xy direction along which the fingers close for ``down_quat(yaw)``."""
    return np.array([math.sin(yaw), -math.cos(yaw)])


def yaw_for_axis(axis_xy: np.ndarray) -> float:
    """The yaw in [-pi/2, pi/2) whose fingers close along ``axis_xy`` (either sign)."""
    yaw = math.atan2(axis_xy[0], -axis_xy[1])
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle (world frame) turning ``current`` into ``target``, the short way round."""
    err = quat_mul(target, quat_conj(current))
    if err[3] < 0:
        err = -err
    s = np.linalg.norm(err[:3])
    if s < 1e-9:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, err[3])
    return err[:3] / s * angle


def servo_action(
    pos: np.ndarray,
    quat: np.ndarray,
    target_pos: np.ndarray,
    target_quat: np.ndarray,
    grip: float,
    max_speed: float = 1.0,
) -> np.ndarray:
    """One 7-D action moving the end effector towards the target pose (proportional, clipped)."""
    dpos = (target_pos - pos) / POS_SCALE
    norm = np.linalg.norm(dpos)
    if norm > max_speed:
        dpos *= max_speed / norm
    drot = np.clip(rotation_error(quat, target_quat) / ROT_SCALE, -1.0, 1.0)
    return np.concatenate([dpos, drot, [grip]])
