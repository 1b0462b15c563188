"""The geometric half of the data path as two calls: images -> BEV and LiDAR scan -> BEV."""

from __future__ import annotations

import numpy as np

from .bev import BevConfig, bev_from_xy, bev_image
from .calib import CameraModel, StereoCalib
from .cloud import CropMode, bev_view_transform, depth_window_xy, lidar_points, visible_points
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
    T = calib.T_bev_velo
    if not (view_yaw or view_left_m):
        return bev_image(lidar_points(scan, T, config, calib.camera, crop), config)
    pts = lidar_points(scan, bev_view_transform(view_yaw, view_left_m) @ T, config, calib.camera, crop)
    return bev_image(visible_points(pts, calib.camera) if seen else pts, config)
