"""sensor_msgs/CameraInfo <-> :class:`i2p_rec_core.calib.CameraModel`.

Rectified images are described by ``P`` (ROS convention): ``P = [K' | t]`` with the left
camera's ``Tx = P[0, 3] = 0`` and the right camera's ``Tx = -fx * B``. The stereo baseline
``B`` is read from the pair's ``P`` matrices; ``K``, ``D`` and ``R`` of a rectified stream
are informative only. Binning and ROI (sub-windows of the sensor) are not supported by
the core's camera record and are refused rather than silently ignored.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from i2p_rec_core.calib import CameraModel, camera_from_camera_info
from i2p_rec_core.errors import CalibrationError

from .errors import MessageError
from .header import Stamp, make_header
from .types import MessageTypes

__all__ = ['camera_info_to_camera', 'camera_to_camera_info']


def _check_plain(info: Any, side: str) -> None:
    for name in ('binning_x', 'binning_y'):
        value = int(getattr(info, name, 0) or 0)
        if value > 1:
            msg = f'{side} CameraInfo has {name}={value}; binned images are not supported'
            raise MessageError(msg)
    roi = getattr(info, 'roi', None)
    if roi is not None and int(roi.width) and int(roi.height):
        full = (int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height))
        if full != (0, 0, int(info.width), int(info.height)):
            msg = f'{side} CameraInfo has a region of interest {full}; cropped streams are not supported'
            raise MessageError(msg)


def camera_info_to_camera(left_info: Any, right_info: Any = None) -> CameraModel:
    """The core's camera from a left CameraInfo (and the right one for a stereo pair).

    Raises:
        MessageError: size mismatch between left and right, binning or ROI in use.
        CalibrationError: P/K malformed, or a right camera that gives no positive baseline.
    """
    _check_plain(left_info, 'left')
    width, height = int(left_info.width), int(left_info.height)
    right_p = None
    if right_info is not None:
        _check_plain(right_info, 'right')
        rsize = (int(right_info.width), int(right_info.height))
        if rsize != (width, height):
            msg = f'left CameraInfo is {width}x{height} but the right one is {rsize[0]}x{rsize[1]}'
            raise MessageError(msg)
        right_p = np.asarray(right_info.p, dtype=np.float64)
        left_k = np.asarray(left_info.p, dtype=np.float64).reshape(-1)[[0, 2, 5, 6]]
        right_k = right_p.reshape(-1)[[0, 2, 5, 6]] if right_p.size == 12 else None
        if right_k is not None and not np.allclose(left_k, right_k, rtol=1e-6, atol=1e-6):
            msg = (f'left and right CameraInfo.p have different intrinsics (fx, cx, fy, cy) '
                   f'{left_k.tolist()} vs {right_k.tolist()}: not a rectified pair')
            raise CalibrationError(msg)
    return camera_from_camera_info(np.asarray(left_info.k, dtype=np.float64),
                                   np.asarray(left_info.p, dtype=np.float64), width, height, right_p)


def camera_to_camera_info(
    camera: CameraModel, stamp: Stamp, frame_id: str, types: MessageTypes, right: bool = False,
) -> Any:
    """A rectified CameraInfo of ``types`` for the left (or, with ``right=True``, the right) camera.

    ``K`` = the camera's K, ``D`` = 0 (plumb_bob), ``R`` = I, ``P = [K | (Tx, 0, 0)]`` with
    ``Tx = 0`` on the left and ``-fx * baseline`` on the right.
    """
    if right and camera.baseline <= 0:
        msg = 'a right CameraInfo needs a stereo camera with a positive baseline'
        raise CalibrationError(msg)
    P = np.zeros((3, 4))
    P[:, :3] = camera.K
    if right:
        P[0, 3] = -camera.fx * camera.baseline
    RegionOfInterest = types.cls('RegionOfInterest')
    return types.cls('CameraInfo')(
        header=make_header(stamp, frame_id, types),
        height=camera.height,
        width=camera.width,
        distortion_model='plumb_bob',
        d=types.array(np.zeros(5), np.float64),
        k=types.array(camera.K, np.float64),
        r=types.array(np.eye(3), np.float64),
        p=types.array(P, np.float64),
        binning_x=0,
        binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
