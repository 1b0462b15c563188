"""Synthetic KITTI-format towns: procedural streets, stereo images, depth, LiDAR scans and poses.

``generate_sequence(out_root, ...)`` writes a sequence the KITTI reader opens unchanged; the
pieces (town, drive, renderer, LiDAR) are importable for tests and other tools.
"""

from __future__ import annotations

from .drive import CAMERA_HEIGHT, T_CAM0_VELO, Drive, plan_drive
from .generate import (
    DEFAULT_BLOCKS,
    DEFAULT_FRAMES,
    FORMAT_VERSION,
    FrameData,
    World,
    generate_sequence,
    make_world,
    render_frame,
)
from .lidar import LidarModel
from .town import Town, make_town, parked_cars
from .writer import kitti_calib_text, kitti_intrinsics

__all__ = [
    'CAMERA_HEIGHT',
    'DEFAULT_BLOCKS',
    'DEFAULT_FRAMES',
    'FORMAT_VERSION',
    'T_CAM0_VELO',
    'Drive',
    'FrameData',
    'LidarModel',
    'Town',
    'World',
    'generate_sequence',
    'kitti_calib_text',
    'kitti_intrinsics',
    'make_town',
    'make_world',
    'parked_cars',
    'plan_drive',
    'render_frame',
]
