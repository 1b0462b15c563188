"""Localizer candidates -> the messages the node and the replay publish.

* ``candidates``: geometry_msgs/PoseArray of the top-K map poses (base_link -> map), best first.
* ``scored_candidates``: sensor_msgs/PointCloud2, one point per candidate, best first, stamped like
  ``candidates``: a standard, stamped and self-describing table (:data:`CANDIDATE_FIELDS`: the pose, the
  descriptor distance, the BEV check's score, the answer's confidence, the map row and frame), so a consumer
  never has to match two topics by arrival order. Read it with :func:`scored_candidates_to_numpy`.
* ``best_pose`` / ``initialpose``: geometry_msgs/PoseWithCovarianceStamped, the top-1 pose with a covariance
  from the spread of the top candidates (see :func:`candidates_covariance`).

A candidate is anything with ``pose`` (float64 [4, 4]) and ``distance`` attributes (and, for the table,
``index``, ``frame`` and ``check``), such as ``i2p_rec_core.localizer.Candidate``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from i2p_rec_core.geometry import matrix_to_quaternion, pose_to_position_quaternion

from .errors import MessageError
from .header import Stamp, make_header
from .image import _buffer
from .poses import matrices_to_poses, matrix_to_pose
from .types import MessageTypes

__all__ = [
    'CANDIDATE_FIELDS',
    'COVARIANCE_TOP',
    'MIN_SIGMA_POSITION',
    'MIN_SIGMA_ROTATION',
    'candidates_covariance',
    'candidates_to_pose_array',
    'candidates_to_pose_with_covariance',
    'candidates_to_scored',
    'scored_candidates_to_numpy',
]

#: the fields of ``scored_candidates``, in order: name -> numpy dtype (little-endian). x..qw: the candidate's
#: pose (base_link in the map frame); distance: descriptor L2 distance (smaller is better, 0..2); check: the
#: BEV check's cosine (NaN where not checked); confidence: the answer's (the same in every row; NaN when it
#: cannot be told); map_index: the map row; frame: the map scan's source frame id; rank: 1 = best.
CANDIDATE_FIELDS: dict[str, str] = {
    'x': '<f8', 'y': '<f8', 'z': '<f8', 'qx': '<f8', 'qy': '<f8', 'qz': '<f8', 'qw': '<f8',
    'distance': '<f4', 'check': '<f4', 'confidence': '<f4', 'map_index': '<u4', 'frame': '<i4', 'rank': '<u4',
}
# numpy dtype -> sensor_msgs/PointField datatype
_DATATYPE = {'<f8': 8, '<f4': 7, '<u4': 6, '<i4': 5}
_TABLE = np.dtype([(name, dt) for name, dt in CANDIDATE_FIELDS.items()])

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


def candidates_to_scored(candidates: Sequence[Any], confidence: float | None, stamp: Stamp, frame_id: str,
                         types: MessageTypes) -> Any:
    """sensor_msgs/PointCloud2 ``scored_candidates``: one row of :data:`CANDIDATE_FIELDS` per candidate, best first."""
    poses = _poses(candidates)
    table = np.zeros(len(candidates), _TABLE)
    if len(candidates):
        xyz, q = pose_to_position_quaternion(poses)
        for i, name in enumerate(('x', 'y', 'z')):
            table[name] = xyz[:, i]
        for i, name in enumerate(('qx', 'qy', 'qz', 'qw')):
            table[name] = q[:, i]
        table['distance'] = [float(c.distance) for c in candidates]
        table['check'] = [np.nan if c.check is None else float(c.check) for c in candidates]
        table['confidence'] = np.nan if confidence is None else float(confidence)
        table['map_index'] = [int(c.index) for c in candidates]
        table['frame'] = [int(c.frame) for c in candidates]
        table['rank'] = np.arange(1, len(candidates) + 1)
    PointField = types.cls('PointField')
    fields = [PointField(name=name, offset=_TABLE.fields[name][1], datatype=_DATATYPE[dt], count=1)
              for name, dt in CANDIDATE_FIELDS.items()]
    return types.cls('PointCloud2')(
        header=make_header(stamp, frame_id, types), height=1, width=len(table), fields=fields, is_bigendian=False,
        point_step=_TABLE.itemsize, row_step=_TABLE.itemsize * len(table),
        data=types.array(table.tobytes(), np.uint8), is_dense=False)


def scored_candidates_to_numpy(msg: Any) -> np.ndarray:
    """The structured array (fields :data:`CANDIDATE_FIELDS`) of a ``scored_candidates`` message, best first."""
    have = {str(f.name): (int(f.offset), int(f.datatype)) for f in msg.fields}
    want = {name: (_TABLE.fields[name][1], _DATATYPE[dt]) for name, dt in CANDIDATE_FIELDS.items()}
    if have != want or int(msg.point_step) != _TABLE.itemsize or bool(msg.is_bigendian) or int(msg.height) != 1:
        msg_ = f'not a scored_candidates table (fields {sorted(have)}, point_step {int(msg.point_step)})'
        raise MessageError(msg_)
    data = _buffer(msg.data).tobytes()
    n = int(msg.width)
    if len(data) != n * _TABLE.itemsize:
        msg_ = f'scored_candidates holds {len(data)} bytes, {n} rows need {n * _TABLE.itemsize}'
        raise MessageError(msg_)
    return np.frombuffer(data, _TABLE).copy()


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
