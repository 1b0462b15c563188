"""sensor_msgs/PointCloud2 <-> float32 [N, 3] / [N, 4] arrays.

Reading honours each field's ``offset`` and ``datatype``, ``point_step``, ``row_step`` (rows
may be padded), ``height`` x ``width`` (organised clouds) and ``is_bigendian``; points with a
non-finite selected coordinate are dropped (``is_dense`` false clouds carry NaNs for missing
returns). A cloud without float-castable ``x``, ``y`` and ``z`` fields is refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import MessageError
from .header import Stamp, make_header
from .image import _buffer
from .types import MessageTypes

__all__ = ['POINT_FIELD_DTYPES', 'numpy_to_pointcloud2', 'pointcloud2_to_numpy']

#: sensor_msgs/PointField datatype -> numpy dtype (little-endian form)
POINT_FIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype('i1'), 2: np.dtype('u1'), 3: np.dtype('<i2'), 4: np.dtype('<u2'),
    5: np.dtype('<i4'), 6: np.dtype('<u4'), 7: np.dtype('<f4'), 8: np.dtype('<f8'),
}
_FLOAT32 = 7
_INTENSITY_NAMES = ('intensity', 'i', 'reflectance')


def pointcloud2_to_numpy(msg: Any, intensity: bool | None = None) -> np.ndarray:
    """Points of a PointCloud2 (rosbags or rclpy object).

    Args:
        msg: the cloud.
        intensity: True: also return the intensity field (named ``intensity``, ``i`` or
            ``reflectance``; missing -> error); False: x, y, z only; None: intensity when present.

    Returns:
        float32 [N, 3] (x, y, z) or [N, 4] (x, y, z, intensity), finite rows only.
    """
    fields = {str(f.name): f for f in msg.fields}
    missing = [n for n in ('x', 'y', 'z') if n not in fields]
    if missing:
        msg_ = f'PointCloud2 has no {"/".join(missing)} field (fields: {sorted(fields) or "none"})'
        raise MessageError(msg_)
    names = ['x', 'y', 'z']
    inten = next((n for n in _INTENSITY_NAMES if n in fields), None)
    if intensity and inten is None:
        msg_ = f'PointCloud2 has no intensity field (fields: {sorted(fields)})'
        raise MessageError(msg_)
    if intensity is not False and inten is not None:
        names.append(inten)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    big = bool(msg.is_bigendian)
    dtypes = []
    for name in names:
        f = fields[name]
        if int(f.datatype) not in POINT_FIELD_DTYPES:
            msg_ = f'PointCloud2 field {name!r} has unknown datatype {int(f.datatype)}'
            raise MessageError(msg_)
        dt = POINT_FIELD_DTYPES[int(f.datatype)]
        dt = dt.newbyteorder('>') if big and dt.itemsize > 1 else dt
        if int(f.offset) < 0 or int(f.offset) + dt.itemsize > point_step:
            msg_ = (f'PointCloud2 field {name!r} at offset {int(f.offset)} ({dt.itemsize} bytes) '
                    f'does not fit in point_step {point_step}')
            raise MessageError(msg_)
        dtypes.append(dt)
    if height * width == 0:
        return np.zeros((0, len(names)), np.float32)
    if row_step < width * point_step:
        msg_ = f'PointCloud2 row_step {row_step} is shorter than width x point_step = {width} x {point_step}'
        raise MessageError(msg_)
    buf = _buffer(msg.data)
    if buf.size != row_step * height:
        msg_ = (f'PointCloud2 data holds {buf.size} bytes, expected row_step x height = '
                f'{row_step} x {height} = {row_step * height}')
        raise MessageError(msg_)
    rows = buf.reshape(height, row_step)[:, :width * point_step]
    points = np.ascontiguousarray(rows).reshape(height * width, point_step)
    structured = np.dtype({'names': names, 'formats': dtypes,
                           'offsets': [int(fields[n].offset) for n in names], 'itemsize': point_step})
    view = points.reshape(-1).view(structured)
    out = np.empty((len(view), len(names)), np.float32)
    for i, name in enumerate(names):
        out[:, i] = view[name]
    return out[np.all(np.isfinite(out), axis=1)]


def numpy_to_pointcloud2(
    points: np.ndarray, stamp: Stamp, frame_id: str, types: MessageTypes,
    fields: Sequence[str] | None = None,
) -> Any:
    """An unorganised (height 1), little-endian float32 PointCloud2 of ``types``.

    Args:
        points: float [N, C] with C = 3 (x, y, z) or 4 (x, y, z, intensity).
        fields: field names (default x, y, z[, intensity]).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4) or not np.issubdtype(points.dtype, np.number):
        msg = f'points must be a numeric [N, 3] or [N, 4] array, got {points.dtype} {list(points.shape)}'
        raise MessageError(msg)
    names = list(fields) if fields is not None else ['x', 'y', 'z', 'intensity'][:points.shape[1]]
    if len(names) != points.shape[1] or names[:3] != ['x', 'y', 'z']:
        msg = f'fields {names} do not describe [N, {points.shape[1]}] points starting with x, y, z'
        raise MessageError(msg)
    data = np.ascontiguousarray(points, dtype='<f4')
    n, c = data.shape
    PointField = types.cls('PointField')
    return types.cls('PointCloud2')(
        header=make_header(stamp, frame_id, types),
        height=1,
        width=n,
        fields=[PointField(name=name, offset=4 * i, datatype=_FLOAT32, count=1) for i, name in enumerate(names)],
        is_bigendian=False,
        point_step=4 * c,
        row_step=4 * c * n,
        data=types.array(data.tobytes(), np.uint8),
        is_dense=bool(np.all(np.isfinite(data))),
    )
