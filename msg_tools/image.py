"""sensor_msgs/Image <-> numpy for the encodings the project uses.

Supported: ``rgb8``, ``bgr8`` (uint8 [H, W, 3]), ``mono8`` (uint8 [H, W]), ``mono16``
(uint16 [H, W]) and ``32FC1`` (float32 [H, W], e.g. depth in metres). Anything else, a
``step`` shorter than a row, or a ``data`` length other than ``step * height`` raises
:class:`MessageError`: a garbled array is never returned. Rows padded beyond
``width * bytes_per_pixel`` (a legal ``step``) are honoured. Encoding parsing and colour
conversion come from ``rosbags.image``.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from .errors import MessageError
from .header import Stamp, make_header
from .types import MessageTypes

__all__ = [
    'IMAGE_ENCODINGS',
    'camera_image_to_numpy',
    'compressed_image_to_numpy',
    'image_to_numpy',
    'numpy_to_compressed_image',
    'numpy_to_image',
]

#: encoding -> (dtype, channels)
IMAGE_ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    'rgb8': (np.dtype(np.uint8), 3),
    'bgr8': (np.dtype(np.uint8), 3),
    'mono8': (np.dtype(np.uint8), 1),
    'mono16': (np.dtype(np.uint16), 1),
    '32FC1': (np.dtype(np.float32), 1),
}

_LITTLE = sys.byteorder == 'little'


def _layout(encoding: str) -> tuple[np.dtype, int]:
    if encoding not in IMAGE_ENCODINGS:
        msg = f'unsupported image encoding {encoding!r} (supported: {", ".join(IMAGE_ENCODINGS)})'
        raise MessageError(msg)
    from rosbags.image.image import to_cvtype

    # rosbags-image knows the ROS encodings; the table above is the subset we accept.
    _, _, typestr, channels = to_cvtype(encoding)
    dtype = np.dtype(typestr)
    if (dtype, channels) != IMAGE_ENCODINGS[encoding]:  # pragma: no cover - guards a rosbags-image change
        msg = f'rosbags-image reads {encoding!r} as {typestr} x{channels}, expected {IMAGE_ENCODINGS[encoding]}'
        raise MessageError(msg)
    return dtype, channels


def _buffer(data: Any) -> np.ndarray:
    """uint8 [n] view of a message's ``data`` (numpy array, array.array, bytes or list)."""
    if isinstance(data, np.ndarray) and data.dtype == np.uint8:
        return data.reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def image_to_numpy(msg: Any, encoding: str | None = None) -> np.ndarray:
    """Pixels of a sensor_msgs/Image (rosbags or rclpy object).

    Args:
        msg: the Image.
        encoding: convert to this encoding (one of :data:`IMAGE_ENCODINGS`, e.g. ``'rgb8'``
            for a ``bgr8`` or ``mono8`` image); None keeps the message's own.

    Returns:
        uint8 [H, W, 3] / uint8 [H, W] / uint16 [H, W] / float32 [H, W], native byte order.
        Without padding or conversion it is a read-only view of ``msg.data``: copy before
        writing to it.
    """
    src = str(msg.encoding)
    dtype, channels = _layout(src)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        msg_ = f'image has no pixels ({width}x{height}, {src})'
        raise MessageError(msg_)
    row = width * channels * dtype.itemsize
    if step < row:
        msg_ = f'image step {step} is shorter than a row of {width} {src} pixels ({row} bytes)'
        raise MessageError(msg_)
    buf = _buffer(msg.data)
    if buf.size != step * height:
        msg_ = (f'image data holds {buf.size} bytes, expected step x height = {step} x {height} = '
                f'{step * height} ({width}x{height} {src})')
        raise MessageError(msg_)
    rows = buf.reshape(height, step)
    if step != row:
        rows = np.ascontiguousarray(rows[:, :row])
    big = bool(msg.is_bigendian) and dtype.itemsize > 1
    arr = rows.view(dtype.newbyteorder('>' if big else '<'))
    arr = arr.reshape((height, width, channels) if channels > 1 else (height, width))
    if dtype.itemsize > 1 and big == _LITTLE:
        arr = arr.astype(dtype)  # to native byte order
    if encoding is not None and encoding != src:
        _layout(encoding)
        from rosbags.image.image import ImageError, convert_color

        try:
            arr = np.ascontiguousarray(convert_color(arr, src, encoding))
        except ImageError as err:
            msg_ = f'cannot convert a {src} image to {encoding}: {err}'
            raise MessageError(msg_) from None
    return arr


def compressed_image_to_numpy(msg: Any) -> np.ndarray:
    """uint8 RGB [H, W, 3] or grey [H, W] of a sensor_msgs/CompressedImage (JPEG or PNG, as image_transport's
    ``compressed`` plugin writes them: ``format`` like ``rgb8; jpeg compressed bgr8``, or just ``jpeg``)."""
    import cv2

    fmt = str(msg.format).lower()
    buf = _buffer(msg.data)
    if buf.size == 0:
        msg_ = f'compressed image holds no data (format {msg.format!r})'
        raise MessageError(msg_)
    if 'compresseddepth' in fmt.replace(' ', ''):
        msg_ = f'expected a compressed camera image, got a compressed depth image (format {msg.format!r})'
        raise MessageError(msg_)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        msg_ = f'cannot decode the compressed image (format {msg.format!r}, {buf.size} bytes)'
        raise MessageError(msg_)
    if img.dtype != np.uint8:
        msg_ = f'expected an 8-bit camera image, the compressed image decodes to {img.dtype}'
        raise MessageError(msg_)
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        return img.reshape(img.shape[:2])
    if img.ndim == 3 and img.shape[2] in (3, 4):
        # OpenCV decodes to BGR(A); image_transport encodes rgb8 images as such too.
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    msg_ = f'unsupported compressed image layout {img.shape}'
    raise MessageError(msg_)


def camera_image_to_numpy(msg: Any) -> np.ndarray:
    """A camera image as the core's depth estimators take it: uint8 RGB [H, W, 3] or grey [H, W].

    ``bgr8`` is turned to RGB; ``mono16`` / ``32FC1`` are not camera images and raise. A
    sensor_msgs/CompressedImage (it has ``format``, not ``encoding``) is decoded
    (:func:`compressed_image_to_numpy`).
    """
    if not hasattr(msg, 'encoding') and hasattr(msg, 'format'):
        return compressed_image_to_numpy(msg)
    src = str(msg.encoding)
    if src in ('rgb8', 'bgr8'):
        return image_to_numpy(msg, 'rgb8')
    if src == 'mono8':
        return image_to_numpy(msg)
    msg_ = f'expected a camera image (rgb8, bgr8 or mono8), got encoding {src!r}'
    raise MessageError(msg_)


def numpy_to_image(
    arr: np.ndarray, encoding: str, stamp: Stamp, frame_id: str, types: MessageTypes,
) -> Any:
    """A sensor_msgs/Image of ``types`` holding ``arr`` (little-endian, unpadded rows).

    Args:
        arr: uint8 [H, W, 3] for rgb8/bgr8, uint8 [H, W] for mono8, uint16 [H, W] for mono16,
            float32 [H, W] for 32FC1 (channel order is the caller's: no conversion happens).
        encoding: one of :data:`IMAGE_ENCODINGS`.
        stamp: integer nanoseconds or a Time.
        frame_id: the camera's optical frame.
        types: :class:`~msg_tools.types.RosbagsTypes` or :class:`~msg_tools.types.RclpyTypes`.
    """
    dtype, channels = _layout(encoding)
    arr = np.asarray(arr)
    want = 3 if channels > 1 else 2
    if arr.ndim != want or (channels > 1 and arr.shape[2] != channels) or arr.dtype != dtype:
        shape = '[H, W, 3]' if channels > 1 else '[H, W]'
        msg = f'{encoding} image must be {dtype} {shape}, got {arr.dtype} {list(arr.shape)}'
        raise MessageError(msg)
    height, width = arr.shape[:2]
    if height == 0 or width == 0:
        msg = f'image has no pixels ({width}x{height})'
        raise MessageError(msg)
    data = np.ascontiguousarray(arr, dtype=dtype.newbyteorder('<')).tobytes()
    return types.cls('Image')(
        header=make_header(stamp, frame_id, types),
        height=int(height),
        width=int(width),
        encoding=encoding,
        is_bigendian=0,
        step=int(width * channels * dtype.itemsize),
        data=types.array(data, np.uint8),
    )


def numpy_to_compressed_image(arr: np.ndarray, stamp: Stamp, frame_id: str, types: MessageTypes,
                              fmt: str = 'jpeg', quality: int = 95) -> Any:
    """sensor_msgs/CompressedImage of ``types`` from uint8 RGB [H, W, 3] or grey [H, W] pixels, as
    image_transport's ``compressed`` plugin writes it (``format`` ``rgb8; jpeg compressed bgr8``)."""
    import cv2

    a = np.asarray(arr)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        msg_ = f'expected uint8 [H, W] or [H, W, 3] pixels, got {a.dtype} {list(a.shape)}'
        raise MessageError(msg_)
    if fmt not in ('jpeg', 'png'):
        msg_ = f'compressed format must be jpeg or png, got {fmt!r}'
        raise MessageError(msg_)
    src = 'rgb8' if a.ndim == 3 else 'mono8'
    bgr = cv2.cvtColor(a, cv2.COLOR_RGB2BGR) if a.ndim == 3 else a
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpeg' else []
    ok, data = cv2.imencode(f'.{"jpg" if fmt == "jpeg" else "png"}', bgr, params)
    if not ok:
        msg_ = f'cannot encode a {a.shape} image as {fmt}'
        raise MessageError(msg_)
    target = 'bgr8' if a.ndim == 3 else 'mono8'
    return types.cls('CompressedImage')(header=make_header(stamp, frame_id, types),
                                        format=f'{src}; {fmt} compressed {target}',
                                        data=types.array(data.tobytes(), np.uint8))
