"""Localizer candidates -> the three messages the node and the replay publish.

* ``candidates``: geometry_msgs/PoseArray of the top-K map poses (base_link -> map), best first.
* ``candidate_scores``: std_msgs/Float32MultiArray, one dimension labelled ``candidates``,
  ``data[i]`` = descriptor distance of ``candidates.poses[i]`` (L2 between normalised
  descriptors: smaller is better, 0..2). Float32MultiArray has no header, so the pair is
  matched by publication order: scores are published right after their PoseArray.
* ``best_pose``: geometry_msgs/PoseWithCovarianceStamped, the top-1 pose with a covariance
  from the spread of the top candidates (see :func:`candidates_covariance`).

A candidate is anything with ``pose`` (float64 [4, 4]) and ``distance`` attributes, such as
``i2p_rec_core.localizer.Candidate``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from i2p_rec_core.geometry import matrix_to_quaternion

from .errors import MessageError
from .header import Stamp, make_header
from .poses import matrices_to_poses, matrix_to_pose
from .types import MessageTypes

__all__ = [
    'COVARIANCE_TOP',
    'MIN_SIGMA_POSITION',
    'MIN_SIGMA_ROTATION',
    'candidates_covariance',
    'candidates_to_pose_array',
    'candidates_to_pose_with_covariance',
    'candidates_to_scores',
    'scores_to_numpy',
]

#: how many of the best candidates the covariance is computed from
COVARIANCE_TOP = 5
#: floor of the position standard deviation [m]: retrieval returns a map scan's pose, not the
#: query's, so even a perfect match is off by up to half the map's scan spacing
MIN_SIGMA_POSITION = 1.0
#: floor of the rotation standard deviation [rad] (about 6 degrees)
MIN_SIGMA_ROTATION = 0.1


def _poses(candidates: Sequence[Any]) -> np.ndarray:
    if not candidates:
        return np.zeros((0, 4, 4))
    poses = np.stack([np.asarray(c.pose, dtype=np.float64) for c in candidates])
    if poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
        msg = f'candidate poses must be finite 4x4 matrices, got {poses.shape}'
        raise MessageError(msg)
    return poses


def _rotation_vectors(R: np.ndarray) -> np.ndarray:
    """float64 [N, 3] axis * angle of float [N, 3, 3] rotations."""
    q = matrix_to_quaternion(R)  # qw >= 0: angle in [0, pi]
    v = q[:, :3]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, q[:, 3])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return v * scale[:, None]


def candidates_covariance(
    poses: np.ndarray, top: int = COVARIANCE_TOP,
    min_sigma_position: float = MIN_SIGMA_POSITION, min_sigma_rotation: float = MIN_SIGMA_ROTATION,
) -> np.ndarray:
    """float64 [6, 6] covariance (x, y, z, rot x, rot y, rot z; map axes) around the best pose.

    ``poses``: float [N, 4, 4], best first. The position block is the mean outer product of the
    top ``top`` candidates' offsets from the best one plus ``min_sigma_position**2 * I``; the
    rotation block likewise from the rotation vectors of ``R_i R_best^T``. Position/rotation
    cross terms are 0. A lone candidate gets the floors only.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        msg = f'covariance needs at least one 4x4 pose, got shape {poses.shape}'
        raise MessageError(msg)
    sel = poses[:max(1, int(top))]
    dp = sel[:, :3, 3] - sel[0, :3, 3]
    w = _rotation_vectors(sel[:, :3, :3] @ sel[0, :3, :3].T)
    cov = np.zeros((6, 6))
    cov[:3, :3] = dp.T @ dp / len(sel) + min_sigma_position ** 2 * np.eye(3)
    cov[3:, 3:] = w.T @ w / len(sel) + min_sigma_rotation ** 2 * np.eye(3)
    return cov


def candidates_to_pose_array(candidates: Sequence[Any], stamp: Stamp, frame_id: str, types: MessageTypes) -> Any:
    """geometry_msgs/PoseArray of the candidates' poses, order kept (best first)."""
    return types.cls('PoseArray')(header=make_header(stamp, frame_id, types),
                                  poses=matrices_to_poses(_poses(candidates), types))


def candidates_to_scores(candidates: Sequence[Any], types: MessageTypes) -> Any:
    """std_msgs/Float32MultiArray of the candidates' descriptor distances, aligned with the PoseArray."""
    distances = np.array([float(c.distance) for c in candidates], dtype=np.float32)
    n = len(distances)
    layout = types.cls('MultiArrayLayout')(
        dim=[types.cls('MultiArrayDimension')(label='candidates', size=n, stride=n)], data_offset=0,
    )
    return types.cls('Float32MultiArray')(layout=layout, data=types.array(distances, np.float32))


def scores_to_numpy(msg: Any) -> np.ndarray:
    """float32 [N] distances of a ``candidate_scores`` message (layout checked)."""
    data = np.asarray(msg.data, dtype=np.float32).reshape(-1)
    dims = list(msg.layout.dim)
    offset = int(msg.layout.data_offset)
    if len(dims) != 1 or int(dims[0].size) != data.size - offset:
        sizes = [int(d.size) for d in dims]
        msg_ = f'candidate scores layout {sizes} (offset {offset}) does not fit {data.size} values'
        raise MessageError(msg_)
    return data[offset:]


def candidates_to_pose_with_covariance(
    candidates: Sequence[Any], stamp: Stamp, frame_id: str, types: MessageTypes, top: int = COVARIANCE_TOP,
) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped: the best candidate, covariance from the top ones."""
    poses = _poses(candidates)
    if len(poses) == 0:
        msg = 'no candidates: there is no best pose to publish'
        raise MessageError(msg)
    cov = candidates_covariance(poses, top)
    inner = types.cls('PoseWithCovariance')(pose=matrix_to_pose(poses[0], types),
                                            covariance=types.array(cov, np.float64))
    return types.cls('PoseWithCovarianceStamped')(header=make_header(stamp, frame_id, types), pose=inner)
