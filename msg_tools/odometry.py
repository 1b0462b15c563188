"""nav_msgs/Odometry <-> poses, and the camera's pose at an image's stamp, for mono motion stereo.

:class:`OdometryBuffer` keeps the last second of a robot's odometry (``T_odom_base``, float64 [4, 4]) and gives
the pose at any stamp inside it: the translation interpolated linearly, the rotation spherically between the
two messages around it. A stamp older than the last message resets the buffer (a bag looped, the clock jumped);
a stamp outside the buffer, or between messages more than ``max_gap_s`` apart, has no pose.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from i2p_rec_core.geometry import matrix_to_quaternion, pose_from_position_quaternion

from .errors import MessageError
from .header import Stamp, make_header, stamp_to_ns
from .poses import matrix_to_pose, pose_to_matrix
from .types import MessageTypes

__all__ = ['OdometryBuffer', 'matrix_to_odometry', 'odometry_to_matrix']


def odometry_to_matrix(msg: Any) -> tuple[int, np.ndarray]:
    """(stamp ns, float64 [4, 4] T_odom_base) of a nav_msgs/Odometry (its ``pose.pose``); MessageError if bad."""
    T = pose_to_matrix(msg.pose)  # PoseWithCovariance unwraps to its pose
    if not np.all(np.isfinite(T)):
        msg_ = 'odometry pose holds NaN or inf'
        raise MessageError(msg_)
    return stamp_to_ns(msg.header.stamp), T


def matrix_to_odometry(T_odom_base: np.ndarray, stamp: Stamp, frame_id: str, child_frame_id: str,
                       types: MessageTypes) -> Any:
    """nav_msgs/Odometry of ``types``: ``child_frame_id``'s pose in ``frame_id`` (no twist, covariances 0)."""
    zeros = types.array(np.zeros(36), np.float64)
    vec = types.cls('Vector3')
    twist = types.cls('Twist')(linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0))
    return types.cls('Odometry')(
        header=make_header(stamp, frame_id, types), child_frame_id=child_frame_id,
        pose=types.cls('PoseWithCovariance')(pose=matrix_to_pose(T_odom_base, types), covariance=zeros),
        twist=types.cls('TwistWithCovariance')(twist=twist, covariance=types.array(np.zeros(36), np.float64)))


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    if float(q0 @ q1) < 0.0:
        q1 = -q1
    d = float(np.clip(q0 @ q1, -1.0, 1.0))
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


class OdometryBuffer:
    """The recent odometry of one robot; :meth:`add` each message, :meth:`at` an image's stamp."""

    def __init__(self, keep_s: float = 2.0, max_gap_s: float = 0.25, max_extrapolate_s: float = 0.05) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.max_extrapolate_ns = int(max_extrapolate_s * 1e9)
        self._poses: deque[tuple[int, np.ndarray]] = deque()

    def __len__(self) -> int:
        return len(self._poses)

    def clear(self) -> None:
        self._poses.clear()

    def add(self, stamp_ns: int, T_odom_base: np.ndarray) -> None:
        if self._poses and stamp_ns <= self._poses[-1][0]:
            if stamp_ns == self._poses[-1][0]:
                return
            self._poses.clear()  # time went backwards: the old poses are not this run's
        self._poses.append((int(stamp_ns), np.asarray(T_odom_base, dtype=np.float64)))
        while self._poses and stamp_ns - self._poses[0][0] > self.keep_ns:
            self._poses.popleft()

    def add_message(self, msg: Any) -> None:
        self.add(*odometry_to_matrix(msg))

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """T_odom_base at ``stamp_ns``, or None when the buffer does not cover it."""
        if not self._poses:
            return None
        stamps = np.fromiter((s for s, _ in self._poses), dtype=np.int64, count=len(self._poses))
        j = int(np.searchsorted(stamps, stamp_ns))
        if j < len(stamps) and stamps[j] == stamp_ns:
            return self._poses[j][1].copy()
        if j == 0 or j == len(stamps):  # before the first or after the last: only a few ms of extrapolation
            s, T = self._poses[0 if j == 0 else -1]
            return T.copy() if abs(stamp_ns - s) <= self.max_extrapolate_ns else None
        (s0, T0), (s1, T1) = self._poses[j - 1], self._poses[j]
        if s1 - s0 > self.max_gap_ns:
            return None
        a = (stamp_ns - s0) / (s1 - s0)
        q = _slerp(matrix_to_quaternion(T0[:3, :3]), matrix_to_quaternion(T1[:3, :3]), a)
        return pose_from_position_quaternion(((1 - a) * T0[:3, 3] + a * T1[:3, 3])[None], q[None])[0]
