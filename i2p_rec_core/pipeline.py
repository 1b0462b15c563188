"""The geometric half of the data path as two calls: images -> BEV and LiDAR scan -> BEV."""

from __future__ import annotations

import numpy as np

from .bev import BevConfig, bev_from_xy, bev_image
from .calib import CameraModel, StereoCalib
from .cloud import CropMode, depth_window_xy, lidar_view_points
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
    view_yaw: float = 0.0,
    view_left_m: float = 0.0,
    seen: bool = True,
) -> np.ndarray:
    """float32 [rows, cols] BEV of a Velodyne scan in the left camera's BEV frame, or in that of the camera
    moved ``view_left_m`` metres to its left and turned ``view_yaw`` radians to the left about its vertical (a
    view of the 360 deg scan it does not face, :class:`~i2p_rec_core.mapping.View`), then with ``seen`` only the
    points a camera there would see (:func:`~i2p_rec_core.cloud.visible_points`)."""
    return bev_image(lidar_view_points(scan, calib.T_bev_velo, config, calib.camera, crop, view_yaw, view_left_m,
                                       seen), config)
