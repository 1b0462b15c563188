"""The one depth interface every estimator implements.

An estimator takes the left image (and the right one for stereo) with its camera and gives
float32 [H, W] metric depth along the optical axis, 0 where it has no estimate.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..calib import CameraModel
from ..errors import DepthError

__all__ = ['DepthEstimator', 'check_depth', 'check_pair']


@runtime_checkable
class DepthEstimator(Protocol):
    """Image(s) -> metric depth."""

    #: True when ``estimate`` needs the right image.
    needs_right: bool

    def estimate(
        self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel,
    ) -> np.ndarray:
        """float32 [H, W] depth in metres, 0 where invalid."""
        ...


def check_pair(left: np.ndarray, right: np.ndarray | None, camera: CameraModel, stereo: bool) -> None:
    """Raise DepthError unless the images fit each other and the camera."""
    if left.dtype != np.uint8 or left.ndim not in (2, 3):
        msg = f'left image must be uint8 [H, W] or [H, W, 3], got {left.dtype} {left.shape}'
        raise DepthError(msg)
    h, w = left.shape[:2]
    if (w, h) != (camera.width, camera.height):
        msg = f'image is {w}x{h} but the camera calibration is {camera.width}x{camera.height}'
        raise DepthError(msg)
    if stereo:
        if right is None:
            msg = 'stereo depth needs a right image'
            raise DepthError(msg)
        if right.shape != left.shape or right.dtype != left.dtype:
            msg = f'left/right size mismatch: left {left.shape} {left.dtype}, right {right.shape} {right.dtype}'
            raise DepthError(msg)
        if camera.baseline <= 0:
            msg = 'stereo depth needs a camera with a positive baseline'
            raise DepthError(msg)


def check_depth(depth: np.ndarray, shape: tuple[int, int], source: str) -> np.ndarray:
    """Validate an estimator's output: float32 [H, W], finite, >= 0 (NaN/inf/negatives -> error)."""
    depth = np.asarray(depth)
    if depth.shape != shape:
        msg = f'{source}: depth has shape {depth.shape}, expected {shape}'
        raise DepthError(msg)
    if not np.all(np.isfinite(depth)):
        msg = f'{source}: depth holds NaN or inf'
        raise DepthError(msg)
    if np.any(depth < 0):
        msg = f'{source}: depth holds negative values'
        raise DepthError(msg)
    return depth.astype(np.float32, copy=False)
