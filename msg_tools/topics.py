"""Topic names, frame ids and stamps used by ``kitti2bag``, ``replay`` and the node.

Frames (REP-103 / REP-105):

* ``map`` - world frame of the ground truth and of map poses: the first frame's ``base_link``.
* ``odom`` - frame of the odometry (``/odom``): starts at the first frame's ``base_link`` and drifts from ``map``.
* ``base_link`` - the vehicle, at KITTI's cam0, x forward, y left, z up.
* ``camera_left_optical_frame`` / ``camera_right_optical_frame`` - KITTI cam2 / cam3
  (rectified colour cameras), x right, y down, z forward.
* ``velodyne`` - the HDL-64E, x forward, y left, z up.

The live node's publications are relative names (``candidates``, ...); in a results bag they
appear resolved in the root namespace (``/candidates``, ...), as ``ros2 bag record`` of a node
started without a namespace would store them.
"""

from __future__ import annotations

__all__ = [
    'BASE_FRAME',
    'BEST_POSE_TOPIC',
    'BEV_TOPIC',
    'CANDIDATES_TOPIC',
    'GROUND_TRUTH_TOPIC',
    'INITIALPOSE_TOPIC',
    'LEFT_FRAME',
    'LEFT_IMAGE_TOPIC',
    'LEFT_INFO_TOPIC',
    'MAP_FRAME',
    'ODOMETRY_EPOCH_NS',
    'ODOM_FRAME',
    'ODOM_TOPIC',
    'OUTPUT_TOPICS',
    'RIGHT_FRAME',
    'RIGHT_IMAGE_TOPIC',
    'RIGHT_INFO_TOPIC',
    'SCORED_TOPIC',
    'TF_STATIC_TOPIC',
    'VELODYNE_FRAME',
    'VELODYNE_TOPIC',
]

MAP_FRAME = 'map'
ODOM_FRAME = 'odom'
BASE_FRAME = 'base_link'
LEFT_FRAME = 'camera_left_optical_frame'
RIGHT_FRAME = 'camera_right_optical_frame'
VELODYNE_FRAME = 'velodyne'

# Input topics written by kitti2bag and read by replay.
LEFT_IMAGE_TOPIC = '/kitti/camera_left/image_rect'
LEFT_INFO_TOPIC = '/kitti/camera_left/camera_info'
RIGHT_IMAGE_TOPIC = '/kitti/camera_right/image_rect'
RIGHT_INFO_TOPIC = '/kitti/camera_right/camera_info'
VELODYNE_TOPIC = '/kitti/velodyne/points'
GROUND_TRUTH_TOPIC = '/kitti/ground_truth/pose'
#: nav_msgs/Odometry of base_link in odom: the ground truth with an odometry's error (kitti2bag --odometry-noise)
ODOM_TOPIC = '/odom'
TF_STATIC_TOPIC = '/tf_static'

# Output topics of the node / the replay (node-relative names, resolved at the root).
CANDIDATES_TOPIC = '/candidates'
SCORED_TOPIC = '/scored_candidates'
BEST_POSE_TOPIC = '/best_pose'
INITIALPOSE_TOPIC = '/initialpose'
BEV_TOPIC = '/bev'
#: msg_tools.frame's output name -> its topic in a results bag
OUTPUT_TOPICS = {'candidates': CANDIDATES_TOPIC, 'scored_candidates': SCORED_TOPIC, 'best_pose': BEST_POSE_TOPIC,
                 'initialpose': INITIALPOSE_TOPIC, 'bev': BEV_TOPIC}

#: KITTI odometry times.txt holds seconds since the drive's start; stamps add this fixed epoch
#: (2011-09-26T01:20:00Z, near when KITTI was recorded) so no stamp is 0 ("unset" in ROS).
ODOMETRY_EPOCH_NS = 1_317_000_000 * 1_000_000_000
