"""i2p-rec synth: generate a synthetic KITTI odometry sequence (town + drive)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ...errors import ConfigError

HELP = 'generate a synthetic town and a drive through it as a KITTI odometry sequence'
DESCRIPTION = """\
Builds a procedural town from --town-seed (streets with loops, buildings, trees, poles, walls,
parked cars) and drives through it along a route from --drive-seed that revisits places, then
renders, per frame (~1 m apart): the rectified colour stereo pair, ground-truth depth of the left
camera and a 64-beam Velodyne scan. Output, in KITTI's odometry layout (KittiOdometry reads it):

  OUT/sequences/XX/image_2/*.png, image_3/*.png   left / right colour images
  OUT/sequences/XX/velodyne/*.bin                 float32 x, y, z, reflectance
  OUT/sequences/XX/depth_2/*.png                  uint16 depth of image_2, metres x 256, 0 = none
  OUT/sequences/XX/calib.txt, times.txt           P0..P3 + Tr (KITTI conventions), timestamps
  OUT/sequences/XX/synth.json                     parameters (written last)
  OUT/poses/XX.txt                                cam0 poses, KITTI convention

Same seeds and options give byte-identical files. Two drives (drive seeds) of one town share its
streets but not all its parked cars. A sequence already generated with the same parameters is
skipped; use --overwrite to replace one made with other parameters.

A second drive of one route, on another day (other parked cars, other lane and speed noise):
--route-seed S drives the route of drive seed S; add --reverse to drive it backwards (the other
lane). synth.json records the first frame's pose in the town frame (T_town_base0), so the drives
of one town share a ground truth: `i2p-rec evaluate --protocol cross-drive` scores a map of one
drive against the images of another.
"""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split('x'))
    except ValueError:
        msg = f'bad image size {text!r}: expected WIDTHxHEIGHT, e.g. 1242x375'
        raise argparse.ArgumentTypeError(msg) from None
    return w, h


def _blocks(text: str) -> tuple[int, int]:
    try:
        nx, ny = (int(v) for v in text.lower().split('x'))
    except ValueError:
        msg = f'bad town size {text!r}: expected NXxNY blocks, e.g. 5x5'
        raise argparse.ArgumentTypeError(msg) from None
    return nx, ny


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--out', required=True, type=Path, help='KITTI root to write (created if missing)')
    p.add_argument('--sequence', default='00', help='two-digit sequence name (default: %(default)s)')
    p.add_argument('--town-seed', type=int, default=0, help='seed of the town (default: %(default)s)')
    p.add_argument('--drive-seed', type=int, default=0, help='seed of the drive and its parked cars '
                   '(default: %(default)s)')
    p.add_argument('--frames', type=int, default=1000,
                   help='number of frames, ~1 m apart; 1000 is ~1 km with several revisits (default: %(default)s)')
    p.add_argument('--image-size', type=_size, default=(1242, 375),
                   help='camera image WIDTHxHEIGHT; K is KITTI-like, scaled (default: 1242x375)')
    p.add_argument('--blocks', type=_blocks, default=(5, 5),
                   help='town size in blocks NXxNY, ~90 m each (default: 5x5)')
    p.add_argument('--workers', type=int, default=min(2, os.cpu_count() or 1),
                   help='processes rendering frames in parallel, ~1 frame/s each at 1242x375 '
                        '(default: %(default)s, the CPUs up to 2)')
    p.add_argument('--camera-mount', default='',
                   help="where the cameras sit on the vehicle: 'x y z roll pitch yaw' (metres, radians) of cam0's "
                        "body frame (x forward, y left, z up) relative to KITTI's place for it (level, 1.65 m above "
                        "the road); e.g. '0 0 0.5 0 0.14 0' = 0.5 m higher, pitched 8 deg down. The LiDAR stays. "
                        "calib.txt then says T_base_cam0 (default: '' = KITTI's rig)")
    p.add_argument('--route-seed', type=int, default=None,
                   help='drive the route of this drive seed (with --frames as that drive had) instead of the '
                        "drive seed's own; the parked cars stay the drive seed's (default: the drive seed's route)")
    p.add_argument('--reverse', action='store_true',
                   help='drive the route backwards, in the other lane (with --route-seed: that route)')
    p.add_argument('--every', type=int, default=1,
                   help='write every n-th frame of the drive only (~n m apart; the drive is the one of --frames '
                        'frames, and the sequence holds ceil(frames / n) of them): a map or a test that reads '
                        'every n-th frame anyway renders that much less (default: %(default)s = every frame)')
    p.add_argument('--overwrite', action='store_true', help='replace a sequence made with other parameters')


def run(args: argparse.Namespace) -> int:
    from ...calib import CameraMount
    from ..synth import generate_sequence

    if args.frames < 1 or args.workers < 1 or args.every < 1:
        msg = f'--frames, --workers and --every must be >= 1 (got {args.frames}, {args.workers}, {args.every})'
        raise ConfigError(msg)
    if min(args.blocks) < 2:
        msg = f'--blocks must be at least 2x2 (got {args.blocks[0]}x{args.blocks[1]})'
        raise ConfigError(msg)
    mount = CameraMount.parse(args.camera_mount) if args.camera_mount.strip() else None
    root = generate_sequence(
        args.out, sequence=args.sequence, town_seed=args.town_seed, drive_seed=args.drive_seed,
        frames=args.frames, image_size=args.image_size, blocks=args.blocks, workers=args.workers,
        overwrite=args.overwrite, camera_mount=mount, route_seed=args.route_seed, reverse=args.reverse,
        every=args.every,
    )
    print(f'wrote {root / "sequences" / args.sequence}')
    return 0
