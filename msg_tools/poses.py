"""geometry_msgs poses <-> float64 4x4 matrices or (position, quaternion qx qy qz qw).

Readers take Pose, PoseStamped, PoseWithCovariance, PoseWithCovarianceStamped, Transform
and TransformStamped alike (duck typing: they unwrap ``.pose`` / ``.transform``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from i2p_rec_core.errors import DataError
from i2p_rec_core.geometry import (
    matrix_to_quaternion,
    pose_from_position_quaternion,
    pose_to_position_quaternion,
)

from .errors import MessageError
from .header import Stamp, make_header
from .types import MessageTypes

__all__ = [
    'matrices_to_pose_array',
    'matrices_to_poses',
    'matrix_to_pose',
    'matrix_to_pose_stamped',
    'matrix_to_transform_stamped',
    'pose_array_to_matrices',
    'pose_to_matrix',
    'pose_to_position_quaternion_msg',
    'position_quaternion_to_pose',
    'static_transform',
    'transform_to_matrix',
]


def _check_matrix(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        msg = f'a pose must be a finite 4x4 matrix, got shape {T.shape}'
        raise MessageError(msg)
    return T


def _unwrap_pose(msg: Any) -> Any:
    obj = msg
    for _ in range(3):
        if hasattr(obj, 'position') and hasattr(obj, 'orientation'):
            return obj
        if not hasattr(obj, 'pose'):
            break
        obj = obj.pose
    msg_ = f'{type(msg).__name__} holds no geometry_msgs/Pose'
    raise MessageError(msg_)


def pose_to_position_quaternion_msg(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(float64 [3] position, float64 [4] quaternion qx qy qz qw) of any pose-bearing message."""
    pose = _unwrap_pose(msg)
    p, q = pose.position, pose.orientation
    return (np.array([p.x, p.y, p.z], dtype=np.float64),
            np.array([q.x, q.y, q.z, q.w], dtype=np.float64))


def pose_to_matrix(msg: Any) -> np.ndarray:
    """float64 [4, 4] of any pose-bearing message (quaternion normalised; zero quaternion -> error)."""
    p, q = pose_to_position_quaternion_msg(msg)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or np.linalg.norm(q) < 1e-9:
        msg_ = f'pose has a non-finite position or an invalid quaternion {q.tolist()}'
        raise MessageError(msg_)
    return pose_from_position_quaternion(p, q)


def position_quaternion_to_pose(position: np.ndarray, quaternion: np.ndarray, types: MessageTypes) -> Any:
    """geometry_msgs/Pose of ``types`` from float [3] position and [4] quaternion (qx, qy, qz, qw)."""
    p = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quaternion, dtype=np.float64).reshape(4)
    return types.cls('Pose')(
        position=types.cls('Point')(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=types.cls('Quaternion')(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def matrix_to_pose(T: np.ndarray, types: MessageTypes) -> Any:
    """geometry_msgs/Pose of ``types`` from float [4, 4]."""
    p, q = pose_to_position_quaternion(_check_matrix(T))
    return position_quaternion_to_pose(p, q, types)


def matrix_to_pose_stamped(T: np.ndarray, stamp: Stamp, frame_id: str, types: MessageTypes) -> Any:
    """geometry_msgs/PoseStamped of ``types``: the pose ``T`` expressed in ``frame_id``."""
    return types.cls('PoseStamped')(header=make_header(stamp, frame_id, types), pose=matrix_to_pose(T, types))


def matrices_to_poses(poses: np.ndarray | Sequence[np.ndarray], types: MessageTypes) -> list[Any]:
    """geometry_msgs/Pose list of ``types`` from float [N, 4, 4], order kept: the same values as
    :func:`matrix_to_pose` of each, with the quaternions computed in one batch (the node does this
    every frame; one by one it cost ~2 ms for 10 candidates)."""
    T = np.asarray(poses, dtype=np.float64)
    if len(T) == 0:
        return []
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        msg = f'poses must be finite [N, 4, 4] matrices, got shape {T.shape}'
        raise MessageError(msg)
    positions, quats = pose_to_position_quaternion(T)
    return [position_quaternion_to_pose(p, q, types) for p, q in zip(positions, quats)]


def matrices_to_pose_array(
    poses: np.ndarray | Sequence[np.ndarray], stamp: Stamp, frame_id: str, types: MessageTypes,
) -> Any:
    """geometry_msgs/PoseArray of ``types`` from float [N, 4, 4] (order kept)."""
    return types.cls('PoseArray')(header=make_header(stamp, frame_id, types), poses=matrices_to_poses(poses, types))


def pose_array_to_matrices(msg: Any) -> np.ndarray:
    """float64 [N, 4, 4] of a PoseArray's poses, in order."""
    if not msg.poses:
        return np.zeros((0, 4, 4))
    return np.stack([pose_to_matrix(p) for p in msg.poses])


def transform_to_matrix(msg: Any) -> np.ndarray:
    """float64 [4, 4] of a Transform or TransformStamped (child -> parent)."""
    tf = getattr(msg, 'transform', msg)
    t, r = tf.translation, tf.rotation
    q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
    if np.linalg.norm(q) < 1e-9:
        msg_ = f'transform has an invalid quaternion {q.tolist()}'
        raise MessageError(msg_)
    return pose_from_position_quaternion(np.array([t.x, t.y, t.z], dtype=np.float64), q)


def matrix_to_transform_stamped(
    T: np.ndarray, stamp: Stamp, parent: str, child: str, types: MessageTypes,
) -> Any:
    """geometry_msgs/TransformStamped of ``types``: ``T`` maps ``child`` coordinates into ``parent``."""
    T = _check_matrix(T)
    q = matrix_to_quaternion(T[:3, :3])
    return types.cls('TransformStamped')(
        header=make_header(stamp, parent, types),
        child_frame_id=child,
        transform=types.cls('Transform')(
            translation=types.cls('Vector3')(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=types.cls('Quaternion')(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        ),
    )


def static_transform(tf_msgs: list[Any], target: str, source: str) -> np.ndarray:
    """float64 [4, 4] mapping ``source`` coordinates into ``target`` from /tf_static messages.

    Both frames must hang below one common root of the static tree.
    """
    parent: dict[str, tuple[str, np.ndarray]] = {}
    for m in tf_msgs:
        for t in m.transforms:
            parent[str(t.child_frame_id).lstrip('/')] = (str(t.header.frame_id).lstrip('/'), transform_to_matrix(t))

    def to_root(frame: str) -> tuple[str, np.ndarray]:
        M = np.eye(4)
        seen = set()
        while frame in parent:
            if frame in seen:
                msg = f'/tf_static has a loop through {frame!r}'
                raise DataError(msg)
            seen.add(frame)
            p, T_p_f = parent[frame]
            M = T_p_f @ M
            frame = p
        return frame, M

    target, source = target.lstrip('/'), source.lstrip('/')
    rt, T_rt_target = to_root(target)
    rs, T_rs_source = to_root(source)
    if rt != rs:
        known = sorted(set(parent) | {p for p, _ in parent.values()})
        msg = (f'/tf_static does not connect {source!r} to {target!r} (roots {rs!r} and {rt!r}); '
               f'frames known: {", ".join(known) or "none"}')
        raise DataError(msg)
    return np.linalg.inv(T_rt_target) @ T_rs_source
