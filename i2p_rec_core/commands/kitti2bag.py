"""i2p-rec kitti2bag: a KITTI odometry sequence or raw drive -> rosbag2 (thin wrapper of msg_tools.kitti2bag)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'convert a KITTI odometry sequence or raw drive to a rosbag2 (MCAP or sqlite3)'
DESCRIPTION = """\
Writes a rosbag2 (format version 9, as Jazzy's `ros2 bag` writes) with, per frame:
  /kitti/camera_left/image_rect    sensor_msgs/Image rgb8 (KITTI cam2, rectified colour)
  /kitti/camera_left/camera_info   sensor_msgs/CameraInfo (P = [K | 0])
  /kitti/camera_right/image_rect   sensor_msgs/Image rgb8 (cam3)
  /kitti/camera_right/camera_info  sensor_msgs/CameraInfo (P = [K | (-fx*baseline, 0, 0)])
  /kitti/velodyne/points           sensor_msgs/PointCloud2 x, y, z, intensity (frame velodyne)
  /kitti/ground_truth/pose         geometry_msgs/PoseStamped of base_link in map (if poses exist)
and once /tf_static (base_link -> camera_left_optical_frame, camera_right_optical_frame, velodyne).
Odometry stamps are times.txt seconds + 1317000000 s (a fixed epoch, so no stamp is 0); raw
drives keep their own timestamps. The output must not exist; the bag is written under a
temporary name beside it and renamed when complete, so an interrupted run leaves no bag.

Examples:
  i2p-rec kitti2bag --kitti-root ../shared/data/kitti_odometry --sequence 04 --out kitti04_bag
  i2p-rec kitti2bag --raw-drive 2011_09_26/2011_09_26_drive_0001_sync --storage sqlite3 --out raw_bag
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--kitti-root', type=Path, help='KITTI odometry root (holds sequences/ and poses/)')
    src.add_argument('--raw-drive', type=Path,
                     help='KITTI raw synced drive directory (<date>/<date>_drive_NNNN_sync; calib files in <date>/)')
    p.add_argument('--sequence', default='04', help='odometry sequence (default: %(default)s)')
    p.add_argument('--frames', default=None, help='frame range a:b[:s] (Python slice; default: all)')
    p.add_argument('--out', required=True, type=Path, help='output bag directory (must not exist)')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'],
                   help='rosbag2 storage plugin (default: %(default)s)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    from msg_tools.kitti2bag import convert_odometry, convert_raw

    if args.raw_drive is not None:
        res = convert_raw(args.raw_drive, args.out, args.frames, args.storage, progress=not args.no_progress)
    else:
        res = convert_odometry(args.kitti_root, args.sequence, args.out, args.frames, args.storage,
                               progress=not args.no_progress)
    print(f'wrote {res.path}: {res.frames} frames, {res.messages} messages, {res.bytes / 1e6:.1f} MB '
          f'in {res.seconds:.1f} s ({res.messages_per_second:.0f} msgs/s, {res.bytes / 1e6 / res.seconds:.0f} MB/s)')
    return 0
