"""The camera dimension's geometry: the main-camera orbit (:func:`camera_pose`) and the
quaternion helpers LIBERO's camera shift uses too (:func:`quat_mul`, :func:`axis_quat`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_CAM_LOOKAT = np.array([0.0, 0.05, 0.0])
_CAM_DIST, _CAM_ELEV, _CAM_FOVY = 0.62, 50.0, 42.0


@dataclass
class CameraPose:
    pos: np.ndarray
    quat: np.ndarray
    fovy: float



def _lookat_quat(pos: np.ndarray, target: np.ndarray, roll_deg: float) -> np.ndarray:
    fwd = target - pos
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    r = math.radians(roll_deg)
    right, up = math.cos(r) * right + math.sin(r) * up, -math.sin(r) * right + math.cos(r) * up
    mat = np.stack([right, up, -fwd], axis=1)  # MuJoCo cameras look along their -z
    return _mat2quat(mat)


def _mat2quat(m: np.ndarray) -> np.ndarray:
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def camera_pose(
    yaw_deg: float = 0.0,
    elev_delta_deg: float = 0.0,
    dist_scale: float = 1.0,
    roll_deg: float = 0.0,
) -> CameraPose:
    """Main-camera pose orbiting the table centre (yaw 0 = front view).

    Examples:
        >>> camera_pose().pos.round(2).tolist()
        [0.0, -0.35, 0.47]
    """
    yaw, elev = math.radians(yaw_deg), math.radians(_CAM_ELEV + elev_delta_deg)
    d = _CAM_DIST * dist_scale
    offset = np.array(
        [math.sin(yaw) * math.cos(elev), -math.cos(yaw) * math.cos(elev), math.sin(elev)]
    )
    pos = _CAM_LOOKAT + d * offset
    return CameraPose(pos=pos, quat=_lookat_quat(pos, _CAM_LOOKAT, roll_deg), fovy=_CAM_FOVY)



def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # wxyz (MuJoCo)
    """Hamilton product of two ``wxyz`` quaternions (MuJoCo's order).

    Examples:
        >>> quat_mul(np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0])).tolist()
        [0.0, 1.0, 0.0, 0.0]
    """
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """The ``wxyz`` quaternion of a rotation by ``angle`` radians about ``axis``.

    Examples:
        >>> axis_quat(np.array([0.0, 0.0, 2.0]), 0.0).tolist()
        [1.0, 0.0, 0.0, 0.0]
    """
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
