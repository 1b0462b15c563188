"""i2p_rec_ros: the rclpy adapter around the core's Localizer (``place_node``).

Importing the package does not import rclpy; ``i2p_rec_ros.place_node`` does. The frame path the node
shares with the offline replay (messages -> Localizer -> messages, stereo pairing) is in :mod:`msg_tools`.
"""

from .worker import LatestFrameWorker

__all__ = ['LatestFrameWorker']
