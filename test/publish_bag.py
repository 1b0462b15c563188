"""Publish a kitti2bag bag's stereo frames on the kitti2bag topic names, in a process of its own.

A helper of the DDS tests: a camera driver as a robot has it, with the QoS and the environment (Fast DDS
profile or none) the test gives, so the node under test meets a publisher it did not configure.

    python test/publish_bag.py --bag BAG --domain 91 [--reliability reliable|best_effort] [--rate 5]
        [--frames 10] [--stamp-offset SECONDS]

Waits until the node subscribes to every topic and, from place_node's /diagnostics (``matched <topic>``),
until the node's side of DDS has matched every publisher too (discovery finishes on the two sides at different
times, and a frame sent in between is not delivered), and one heartbeat period more, publishing the CameraInfos
meanwhile as a running driver does. Then it publishes each frame's CameraInfos and images, and prints one JSON
line with the stamps it sent.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from node_harness import STEREO_TOPICS, bag_frames, decoded_frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--bag', required=True, type=Path)
    ap.add_argument('--domain', required=True, type=int)
    ap.add_argument('--reliability', default='reliable', choices=['reliable', 'best_effort'])
    ap.add_argument('--rate', type=float, default=5.0)
    ap.add_argument('--frames', type=int, default=10)
    ap.add_argument('--timeout', type=float, default=60.0)
    ap.add_argument('--stamp-offset', type=float, default=0.0,
                    help='seconds added to every stamp (a later drive: no backward jump against an earlier one)')
    args = ap.parse_args()
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    frames = bag_frames(args.bag, args.frames)
    msgs = decoded_frames(frames)
    offset = round(args.stamp_offset * 1e9)
    rclpy.init(domain_id=args.domain)
    node = rclpy.create_node('bag_publisher')
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if args.reliability == 'reliable'
                     else ReliabilityPolicy.BEST_EFFORT)
    pubs = {k: node.create_publisher(CameraInfo if k.endswith('info') else Image, t, qos)
            for k, t in STEREO_TOPICS.items()}
    node_matched: dict[str, int] = {}

    def on_diagnostics(msg) -> None:
        for status in msg.status:
            if 'place_node' in status.name:
                node_matched.update({kv.key: int(kv.value) for kv in status.values if kv.key.startswith('matched ')})

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)

    def all_matched() -> bool:
        ours = all(p.get_subscription_count() > 0 for p in pubs.values())
        theirs = bool(node_matched) and all(n > 0 for n in node_matched.values())
        return ours and theirs

    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline and not all_matched():
        rclpy.spin_once(node, timeout_sec=0.05)
    matched = all_matched()
    # Even matched, a reliable writer's first samples to a new reader can wait a heartbeat period (3 s in Fast DDS)
    # (measured: the first right CameraInfos came 3-6 s late, in about half the runs even on an idle machine, and
    # frames were skipped for want of them). A camera driver publishes its CameraInfo all along, so the node has
    # it before the first frame that matters: so does this one, at 5 Hz through the wait, stamped before frame 0.
    warm = frames[0].stamp_ns + offset - 10**9
    t_end, next_info = time.monotonic() + 3.0, 0.0
    while time.monotonic() < t_end:
        if time.monotonic() >= next_info:
            for key in ('left_info', 'right_info'):
                msgs[0][key].header.stamp = Time(sec=warm // 10**9, nanosec=warm % 10**9)
                pubs[key].publish(msgs[0][key])
            next_info = time.monotonic() + 0.2
        rclpy.spin_once(node, timeout_sec=0.05)
    sent = []
    t0 = time.monotonic()
    for i, f in enumerate(frames):
        while time.monotonic() < t0 + i / args.rate:
            rclpy.spin_once(node, timeout_sec=0.01)
        stamp = f.stamp_ns + offset
        for key in ('left_info', 'right_info', 'left', 'right'):
            msgs[i][key].header.stamp = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
            pubs[key].publish(msgs[i][key])
        sent.append(stamp)
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:  # keep the participant up while the last messages go out
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({'matched': matched, 'sent': sent}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
