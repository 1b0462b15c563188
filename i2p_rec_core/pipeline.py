"""The geometric half of the data path as two calls: images -> BEV and LiDAR scan -> BEV."""

from __future__ import annotations

import numpy as np

from .bev import BevConfig, bev_from_xy, bev_image
from .calib import CameraModel, StereoCalib
from .cloud import CropMode, depth_window_xy, lidar_points
from .depth.base import DepthEstimator

__all__ = ['depth_bev', 'lidar_bev', 'stereo_bev']


def depth_bev(depth: np.ndarray, camera: CameraModel, config: BevConfig) -> np.ndarray:
    """float32 [rows, cols] BEV of a depth map (paper eq. 2, window crop, density)."""
    return bev_from_xy(*depth_window_xy(depth, camera, config), config)


def stereo_bev(
    left: np.ndarray, right: np.ndarray | None, camera: CameraModel, estimator: DepthEstimator,
    config: BevConfig,
) -> np.ndarray:
    """float32 [rows, cols] BEV of an image (pair) through a depth estimator."""
    return depth_bev(estimator.estimate(left, right, camera), camera, config)


def lidar_bev(
    scan: np.ndarray, calib: StereoCalib, config: BevConfig, crop: CropMode | str = CropMode.FRUSTUM,
) -> np.ndarray:
    """float32 [rows, cols] BEV of a Velodyne scan in the left camera's BEV frame."""
    return bev_image(lidar_points(scan, calib.T_bev_velo, config, calib.camera, crop), config)
