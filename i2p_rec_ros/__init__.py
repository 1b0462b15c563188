"""i2p_rec_ros: the rclpy adapter around the core's Localizer (``place_node``).

Importing the package does not import rclpy; ``i2p_rec_ros.place_node`` does.
"""

from .sync import Drop, StereoPair, StereoSynchronizer
from .worker import LatestFrameWorker

__all__ = ['Drop', 'LatestFrameWorker', 'StereoPair', 'StereoSynchronizer']
