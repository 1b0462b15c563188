"""Rotations and poses: 3x3 matrices <-> unit quaternions (ROS order ``qx, qy, qz, qw``), 4x4 <-> position + quaternion.

All functions take a single item or a stack (leading dimensions are kept). Quaternions come
out with ``qw >= 0`` so one rotation has one representation (handy for comparing and for JSON).
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError

__all__ = [
    'matrix_to_quaternion',
    'pose_from_position_quaternion',
    'pose_to_position_quaternion',
    'quaternion_to_matrix',
    'rotation_angle',
    'yaw',
]


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """float64 [..., 4] unit quaternions (qx, qy, qz, qw), qw >= 0, of float [..., 3, 3] rotation matrices.

    Shepperd's method: pick, per matrix, the largest of ``(trace, R00, R11, R22)`` as the pivot so
    the square root is taken of a number >= 1 and no component is recovered by a near-0/0 division.
    Slightly non-orthonormal input (KITTI's poses hold 1e-7 errors) gives the nearest unit quaternion.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        msg = f'rotation matrices must be [..., 3, 3], got shape {R.shape}'
        raise ConfigError(msg)
    lead = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    pivot = np.argmax(np.stack([trace, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1), axis=1)
    q = np.empty((len(m), 4))
    for case in range(4):
        sel = pivot == case
        if not np.any(sel):
            continue
        r = m[sel]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + trace[sel])
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s, 0.25 * s], axis=1)
        else:
            i = case - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, i, i] - r[:, j, j] - r[:, k, k], 0.0))
            out = np.empty((len(r), 4))
            out[:, i] = 0.25 * s
            out[:, j] = (r[:, j, i] + r[:, i, j]) / s
            out[:, k] = (r[:, k, i] + r[:, i, k]) / s
            out[:, 3] = (r[:, k, j] - r[:, j, k]) / s
            q[sel] = out
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*lead, 4)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """float64 [..., 3, 3] rotation matrices of float [..., 4] quaternions (qx, qy, qz, qw); normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        msg = f'quaternions must be [..., 4] (qx, qy, qz, qw), got shape {q.shape}'
        raise ConfigError(msg)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-12):
        msg = 'quaternions must be finite and non-zero'
        raise ConfigError(msg)
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return R.reshape(*q.shape[:-1], 3, 3)


def pose_to_position_quaternion(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(float64 [..., 3] position, float64 [..., 4] quaternion qx qy qz qw) of float [..., 4, 4] poses."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        msg = f'poses must be [..., 4, 4], got shape {T.shape}'
        raise ConfigError(msg)
    return T[..., :3, 3].copy(), matrix_to_quaternion(T[..., :3, :3])


def pose_from_position_quaternion(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """float64 [..., 4, 4] poses from float [..., 3] positions and [..., 4] quaternions (qx, qy, qz, qw)."""
    p = np.asarray(position, dtype=np.float64)
    R = quaternion_to_matrix(quaternion)
    if p.shape[-1:] != (3,) or p.shape[:-1] != R.shape[:-2]:
        msg = f'positions {p.shape} do not fit quaternions {np.shape(quaternion)}'
        raise ConfigError(msg)
    T = np.zeros((*p.shape[:-1], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """float64 [...] angle in radians of the relative rotation ``R_a^T R_b`` of float [..., 3, 3] matrices."""
    rel = np.swapaxes(np.asarray(R_a, dtype=np.float64), -1, -2) @ np.asarray(R_b, dtype=np.float64)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def yaw(T: np.ndarray) -> np.ndarray:
    """float64 [...] heading in radians of float [..., 4, 4] (or [..., 3, 3]) poses: the angle of their x axis
    in the x-y plane of the reference frame (REP-103 ``map``: x forward, y left, z up)."""
    T = np.asarray(T, dtype=np.float64)
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])
