"""Message classes from either rosbags (pure Python typestore) or rclpy (the ROS 2 Python client).

The conversion functions build messages through a *types* object, so one function serves
the bag tools (rosbags dataclasses, serialised with ``typestore.serialize_cdr``) and the
live node (rclpy message objects)::

    types = RosbagsTypes()            # Jazzy typestore
    types = RclpyTypes()              # sensor_msgs.msg.Image & co.
    types.Image, types.Header, ...    # message classes by short name
    types.msgtype(msg)                # 'sensor_msgs/msg/Image'

The two families differ in how array fields want their values: rosbags serialises numpy
arrays of the exact dtype, rclpy takes ``bytes`` for ``uint8[]`` (assigning a numpy array
there costs ~200 ms per image) and numpy/array for the others. :meth:`array` hides that.
Readers never need a types object: they read attributes and buffers (duck typing).
"""

from __future__ import annotations

import importlib
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from .errors import MessageError

__all__ = ['MESSAGE_TYPES', 'MessageTypes', 'RclpyTypes', 'RosbagsTypes', 'msgtype_of']

#: short name -> ROS 2 message type of every message the project reads or writes
MESSAGE_TYPES: dict[str, str] = {
    'Time': 'builtin_interfaces/msg/Time',
    'Duration': 'builtin_interfaces/msg/Duration',
    'Header': 'std_msgs/msg/Header',
    'Image': 'sensor_msgs/msg/Image',
    'CompressedImage': 'sensor_msgs/msg/CompressedImage',
    'CameraInfo': 'sensor_msgs/msg/CameraInfo',
    'RegionOfInterest': 'sensor_msgs/msg/RegionOfInterest',
    'PointCloud2': 'sensor_msgs/msg/PointCloud2',
    'PointField': 'sensor_msgs/msg/PointField',
    'Point': 'geometry_msgs/msg/Point',
    'Quaternion': 'geometry_msgs/msg/Quaternion',
    'Vector3': 'geometry_msgs/msg/Vector3',
    'Pose': 'geometry_msgs/msg/Pose',
    'PoseStamped': 'geometry_msgs/msg/PoseStamped',
    'PoseArray': 'geometry_msgs/msg/PoseArray',
    'PoseWithCovariance': 'geometry_msgs/msg/PoseWithCovariance',
    'PoseWithCovarianceStamped': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'Transform': 'geometry_msgs/msg/Transform',
    'TransformStamped': 'geometry_msgs/msg/TransformStamped',
    'TFMessage': 'tf2_msgs/msg/TFMessage',
    'Twist': 'geometry_msgs/msg/Twist',
    'TwistWithCovariance': 'geometry_msgs/msg/TwistWithCovariance',
    'Odometry': 'nav_msgs/msg/Odometry',
}


class MessageTypes(Protocol):
    """What the message builders need: classes by short name and array-field values."""

    kind: str

    def cls(self, name: str) -> type: ...

    def array(self, values: Any, dtype: np.dtype | type) -> Any: ...

    def msgtype(self, msg: object) -> str: ...


def msgtype_of(msg: object) -> str:
    """'pkg/msg/Name' of a rosbags or rclpy message object."""
    name = getattr(msg, '__msgtype__', None)
    if isinstance(name, str):
        return name
    # rclpy classes live in modules like ``sensor_msgs.msg._image``.
    module = type(msg).__module__.split('.')
    if len(module) >= 2 and module[1] == 'msg':
        return f'{module[0]}/msg/{type(msg).__name__}'
    msg_ = f'{type(msg).__name__} is not a ROS message object'
    raise MessageError(msg_)


class _TypesBase:
    kind = ''

    def __getattr__(self, name: str) -> type:
        # Only short message names resolve; anything else is a normal AttributeError.
        if name in MESSAGE_TYPES:
            return self.cls(name)
        raise AttributeError(name)

    def cls(self, name: str) -> type:
        raise NotImplementedError

    def msgtype(self, msg: object) -> str:
        return msgtype_of(msg)


class RosbagsTypes(_TypesBase):
    """Message classes of a rosbags typestore (default: ROS 2 Jazzy)."""

    kind = 'rosbags'

    def __init__(self, typestore: Any = None) -> None:
        if typestore is None:
            from rosbags.typesys import Stores, get_typestore

            typestore = get_typestore(Stores.ROS2_JAZZY)
        self.typestore = typestore

    def cls(self, name: str) -> type:
        full = MESSAGE_TYPES.get(name, name)
        try:
            return self.typestore.types[full]
        except KeyError:
            msg = f'message type {full} is not in the rosbags typestore'
            raise MessageError(msg) from None

    def array(self, values: Any, dtype: np.dtype | type) -> np.ndarray:
        if isinstance(values, (bytes, bytearray, memoryview)):
            return np.frombuffer(values, dtype=dtype)
        return np.ascontiguousarray(values, dtype=dtype).reshape(-1)

    def deserialize(self, raw: bytes | memoryview, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)


class RclpyTypes(_TypesBase):
    """Message classes of the installed ROS 2 Python message packages (imported lazily)."""

    kind = 'rclpy'

    @cached_property
    def _classes(self) -> dict[str, type]:
        return {}

    def cls(self, name: str) -> type:
        full = MESSAGE_TYPES.get(name, name)
        if full not in self._classes:
            pkg, _, short = full.split('/')
            try:
                self._classes[full] = getattr(importlib.import_module(f'{pkg}.msg'), short)
            except (ImportError, AttributeError):
                msg = f'message type {full} is not importable (is the {pkg} package installed?)'
                raise MessageError(msg) from None
        return self._classes[full]

    def array(self, values: Any, dtype: np.dtype | type) -> Any:
        dtype = np.dtype(dtype)
        if dtype == np.uint8:
            # bytes is the fast path for rclpy uint8[] (a numpy array is checked element-wise).
            if isinstance(values, bytes):
                return values
            if isinstance(values, (bytearray, memoryview)):
                return bytes(values)
            return np.ascontiguousarray(values, dtype=np.uint8).tobytes()
        return np.ascontiguousarray(values, dtype=dtype).reshape(-1)
