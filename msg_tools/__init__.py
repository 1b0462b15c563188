"""ROS message tools on rosbags (pure Python, no ROS graph needed).

* Conversions between ROS messages and numpy / the core's records. Builders take a *types*
  object (:class:`RosbagsTypes` for bags, :class:`RclpyTypes` for the live node); readers
  accept either family's objects.
* :class:`StereoSynchronizer`: left/right images paired by stamp (the node's and the replay's).
* ``frame``: the one frame path of place_node and replay, messages -> Localizer -> messages.
* ``kitti2bag``: KITTI odometry / raw -> rosbag2 (MCAP or sqlite3).
* ``replay``: the Localizer over a bag's images -> a results bag with the node's topics.

Nothing here imports rclpy or the node package (an import-linter contract); ``frame`` and ``replay``
import the core's Localizer, so they are imported by name, not by this package.
"""

from __future__ import annotations

from .camera_info import camera_info_to_camera, camera_to_camera_info
from .candidates import (
    candidates_covariance,
    candidates_to_pose_array,
    candidates_to_pose_with_covariance,
    candidates_to_scored,
    scored_candidates_to_numpy,
)
from .errors import BagError, MessageError
from .header import make_header, make_time, stamp_to_ns
from .image import (
    IMAGE_ENCODINGS,
    camera_image_to_numpy,
    compressed_image_to_numpy,
    image_to_numpy,
    numpy_to_compressed_image,
    numpy_to_image,
)
from .pointcloud import numpy_to_pointcloud2, pointcloud2_to_numpy
from .poses import (
    matrices_to_pose_array,
    matrix_to_pose,
    matrix_to_pose_stamped,
    matrix_to_transform_stamped,
    pose_array_to_matrices,
    pose_to_matrix,
    pose_to_position_quaternion_msg,
    position_quaternion_to_pose,
    static_transform,
    transform_to_matrix,
)
from .sync import Drop, StampWatch, StereoPair, StereoSynchronizer
from .types import MESSAGE_TYPES, MessageTypes, RclpyTypes, RosbagsTypes, msgtype_of

__all__ = [
    'IMAGE_ENCODINGS',
    'MESSAGE_TYPES',
    'BagError',
    'Drop',
    'MessageError',
    'MessageTypes',
    'RclpyTypes',
    'RosbagsTypes',
    'StampWatch',
    'StereoPair',
    'StereoSynchronizer',
    'camera_image_to_numpy',
    'camera_info_to_camera',
    'camera_to_camera_info',
    'candidates_covariance',
    'candidates_to_pose_array',
    'candidates_to_pose_with_covariance',
    'candidates_to_scored',
    'compressed_image_to_numpy',
    'image_to_numpy',
    'make_header',
    'make_time',
    'matrices_to_pose_array',
    'matrix_to_pose',
    'matrix_to_pose_stamped',
    'matrix_to_transform_stamped',
    'msgtype_of',
    'numpy_to_compressed_image',
    'numpy_to_image',
    'numpy_to_pointcloud2',
    'pointcloud2_to_numpy',
    'pose_array_to_matrices',
    'pose_to_matrix',
    'pose_to_position_quaternion_msg',
    'position_quaternion_to_pose',
    'scored_candidates_to_numpy',
    'stamp_to_ns',
    'static_transform',
    'transform_to_matrix',
]
