"""i2p-rec bev: the stereo BEV and the LiDAR BEV of one frame, side by side, as a PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'write a PNG with the stereo BEV and the LiDAR BEV of one frame side by side'
DESCRIPTION = """\
Computes SGBM depth for one KITTI-format frame, back-projects it into the BEV frame and
renders its density image next to the LiDAR scan's (same crop and projection). When the
geometry is right, the two images show the same walls, kerbs and poles at the same places.
Camera at the bottom centre of each panel, looking up; 0.4 m cells, 50 m x 50 m.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--kitti-root', required=True, type=Path, help='KITTI odometry root')
    p.add_argument('--sequence', default='04', help='sequence (default: %(default)s)')
    p.add_argument('--frame', type=int, default=0, help='frame index (default: %(default)s)')
    p.add_argument('--crop', default='frustum', choices=['frustum', 'window'],
                   help='LiDAR crop (default: %(default)s)')
    p.add_argument('--out', required=True, type=Path, help='output PNG path')


def run(args: argparse.Namespace) -> int:
    from ...bev import BevConfig
    from ...datasets.kitti import KittiOdometry, parse_frames
    from ...depth import SgbmDepth
    from ...pipeline import lidar_bev, stereo_bev
    from ..viz import save_bev_pair

    seq = KittiOdometry(args.kitti_root, args.sequence)
    frame = seq.frames[parse_frames(str(args.frame), len(seq))[0]]
    config = BevConfig()
    left, right = seq.read_pair(frame)
    cam_bev = stereo_bev(left, right, seq.calib.camera, SgbmDepth(), config)
    lidar = lidar_bev(frame.read_scan(), seq.calib, config, args.crop)
    save_bev_pair(cam_bev, lidar, args.out,
                  titles=(f'stereo BEV, frame {frame.index}', f'LiDAR BEV ({args.crop} crop)'))
    print(f'wrote {args.out}')
    return 0
