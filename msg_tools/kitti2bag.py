"""KITTI odometry sequences and raw drives -> rosbag2 (MCAP or sqlite3), readable by Jazzy's ``ros2 bag``.

Per frame (topics and frames in :mod:`msg_tools.topics`):

* ``/kitti/camera_left/image_rect``, ``/kitti/camera_right/image_rect``: sensor_msgs/Image rgb8,
  the rectified colour PNGs' pixels unchanged (KITTI cam2 / cam3, optical frames).
* ``/kitti/camera_left/camera_info``, ``/kitti/camera_right/camera_info``: rectified CameraInfo,
  ``P = [K | (Tx, 0, 0)]`` with left ``Tx = 0`` and right ``Tx = -fx * baseline`` (ROS convention);
  where the cameras sit relative to cam0 and the Velodyne goes to ``/tf_static``.
* ``/kitti/velodyne/points``: PointCloud2 x, y, z, intensity (float32), frame ``velodyne``.
* ``/kitti/ground_truth/pose``: PoseStamped of ``base_link`` in ``map`` (when poses exist).
* ``/odom``: nav_msgs/Odometry of ``base_link`` in ``odom``: the ground truth as a robot's odometry would give it,
  each frame step off by :class:`~i2p_rec_core.depth.OdometryNoise` (default: 2 % of its length, 2 cm and 0.1 deg
  per axis), starting at the first frame; what mono motion stereo takes its baseline from.

Once, at the first stamp: ``/tf_static`` (tf2_msgs/TFMessage, latched QoS) with
``base_link -> camera_left_optical_frame``, ``-> camera_right_optical_frame`` and ``-> velodyne``.

Stamps: odometry ``times.txt`` seconds + :data:`~msg_tools.topics.ODOMETRY_EPOCH_NS`; raw
drives their own per-sensor timestamps. Message receive times equal header stamps. The bag's
``custom_data`` records the source and the frame numbers (``i2p_rec.frames``, JSON, in image order), and the
frame the drive shares with other drives of its place when it declares one (``i2p_rec.common_frame``, JSON: a
sequence's common_frame.json or a synthetic town's T_town_base0; a raw drive's with ``--common-latitude``), so
another drive's map can score the bag.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from i2p_rec_core.calib import StereoCalib
from i2p_rec_core.datasets.kitti import OPTICAL_TO_FLU, CommonFrame, KittiOdometry, read_image, read_velodyne
from i2p_rec_core.depth.motion import OdometryNoise
from i2p_rec_core.errors import ConfigError, DataError, run_command

from . import topics as T
from .bag import COMMON_FRAME_KEY, BagWriter, latched_qos
from .camera_info import camera_to_camera_info
from .image import numpy_to_image
from .kitti_raw import RawFrame, read_kitti_raw_drive
from .odometry import matrix_to_odometry
from .pointcloud import numpy_to_pointcloud2
from .poses import matrix_to_pose_stamped, matrix_to_transform_stamped
from .types import RosbagsTypes

__all__ = [
    'DESCRIPTION',
    'HELP',
    'BagFrame',
    'ConversionResult',
    'add_arguments',
    'convert_odometry',
    'convert_raw',
    'main',
    'run',
    'sensor_transforms',
    'write_kitti_bag',
]

#: /odom's error unless told otherwise: the noise evaluations add (i2p_rec_core.depth.OdometryNoise)
_DEFAULT_NOISE = OdometryNoise()


#: one frame the bag gets (files, stamps [ns], base_link -> map pose or None): a raw drive's frame type, which an
#: odometry sequence's frames are made into too
BagFrame = RawFrame


@dataclass(frozen=True)
class ConversionResult:
    """The written bag and how the conversion went."""

    path: Path
    frames: int
    messages: int
    bytes: int
    seconds: float

    @property
    def messages_per_second(self) -> float:
        return self.messages / self.seconds if self.seconds > 0 else float('inf')


def sensor_transforms(calib: StereoCalib) -> dict[str, np.ndarray]:
    """child frame -> float64 [4, 4] child -> base_link, for ``/tf_static``.

    ``base_link`` is rectified cam0 turned forward-left-up (the frame of KITTI's poses, see
    :mod:`i2p_rec_core.datasets.kitti`). Both cameras are placed where their rectified
    projections P2 / P3 put them (``P = K [I | t]``: centre at ``-t`` in cam0); the right
    camera's few-millimetre y/z offsets from the ideal rectified pair are kept, so the tree
    reproduces the calibration file exactly.
    """
    T_cam0_right = np.eye(4)
    T_cam0_right[:3, 3] = -np.linalg.solve(calib.P3[:, :3], calib.P3[:, 3])
    T_base_left = OPTICAL_TO_FLU @ calib.T_cam0_cam
    return {
        T.LEFT_FRAME: T_base_left,
        T.RIGHT_FRAME: OPTICAL_TO_FLU @ T_cam0_right,
        T.VELODYNE_FRAME: T_base_left @ calib.T_cam_velo,
    }


def _odometry(frames: Sequence[BagFrame], noise: Any) -> dict[int, np.ndarray] | None:
    """frame index -> T_odom_base: the frames' ground truth from the first frame on, with ``noise`` per step."""
    if noise is None or any(f.pose is None for f in frames):
        return None
    from i2p_rec_core.depth import noisy_odometry

    poses = np.stack([f.pose for f in frames])
    return dict(zip((f.index for f in frames), noisy_odometry(np.linalg.inv(poses[0]) @ poses, noise)))


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob('*') if f.is_file())


def write_kitti_bag(
    frames: Sequence[BagFrame], calib: StereoCalib, out: str | Path, storage: str = 'mcap',
    source: str = 'kitti', progress: bool = True, odometry_noise: Any = _DEFAULT_NOISE,
    common_frame: CommonFrame | None = None,
) -> ConversionResult:
    """Write the frames as a rosbag2 at ``out`` (refused if it exists; atomic).

    ``odometry_noise``: an :class:`~i2p_rec_core.depth.OdometryNoise` for ``/odom`` (None: no ``/odom``).
    ``common_frame``: the frame the drive shares with other drives of the place (its ground truth's ``map`` is the
    drive's first base_link), recorded as the ``i2p_rec.common_frame`` custom data for a cross-drive replay.
    """
    from tqdm import tqdm

    if not frames:
        msg = 'no frames to convert'
        raise DataError(msg)
    out = Path(out)
    types = RosbagsTypes()
    t0 = time.perf_counter()
    with BagWriter(out, storage, types) as bag:
        bag.set_custom_data('i2p_rec.source', source)
        bag.set_custom_data('i2p_rec.frames', json.dumps([f.index for f in frames]))
        if common_frame is not None:
            bag.set_custom_data(COMMON_FRAME_KEY, json.dumps(common_frame.to_dict()))
        first = frames[0].camera_stamp
        tf = types.cls('TFMessage')(transforms=[
            matrix_to_transform_stamped(M, first, T.BASE_FRAME, child, types)
            for child, M in sensor_transforms(calib).items()
        ])
        bag.add_topic(T.TF_STATIC_TOPIC, 'tf2_msgs/msg/TFMessage', qos=latched_qos())
        bag.write(T.TF_STATIC_TOPIC, tf, first)
        camera = calib.camera
        odometry = _odometry(frames, odometry_noise)
        if odometry is not None:
            bag.add_topic(T.ODOM_TOPIC, 'nav_msgs/msg/Odometry')
        for f in tqdm(frames, desc=f'kitti2bag {out.name}', unit='frame', disable=not progress, file=sys.stderr):
            left, right = read_image(f.left), read_image(f.right)
            for img, path in ((left, f.left), (right, f.right)):
                if img.ndim != 3 or (img.shape[1], img.shape[0]) != camera.size:
                    msg = (f'{path}: image is {img.shape[1]}x{img.shape[0]} '
                           f'({"colour" if img.ndim == 3 else "grey"}), expected colour {camera.width}x{camera.height}')
                    raise DataError(msg)
            s = f.camera_stamp
            # CameraInfo first: a node fed from this bag has the calibration when the first pair completes.
            bag.write(T.LEFT_INFO_TOPIC, camera_to_camera_info(camera, s, T.LEFT_FRAME, types), s)
            bag.write(T.RIGHT_INFO_TOPIC, camera_to_camera_info(camera, s, T.RIGHT_FRAME, types, right=True), s)
            bag.write(T.LEFT_IMAGE_TOPIC, numpy_to_image(left, 'rgb8', s, T.LEFT_FRAME, types), s)
            bag.write(T.RIGHT_IMAGE_TOPIC, numpy_to_image(right, 'rgb8', s, T.RIGHT_FRAME, types), s)
            v = f.velodyne_stamp
            bag.write(T.VELODYNE_TOPIC, numpy_to_pointcloud2(read_velodyne(f.velodyne), v, T.VELODYNE_FRAME, types), v)
            if f.pose is not None:
                bag.write(T.GROUND_TRUTH_TOPIC, matrix_to_pose_stamped(f.pose, s, T.MAP_FRAME, types), s)
            if odometry is not None:
                bag.write(T.ODOM_TOPIC, matrix_to_odometry(odometry[f.index], s, T.ODOM_FRAME, T.BASE_FRAME, types), s)
        messages = bag.message_count
    seconds = time.perf_counter() - t0
    return ConversionResult(out, len(frames), messages, _size(out), seconds)


def convert_odometry(
    kitti_root: str | Path, sequence: str, out: str | Path, frames: str | None = None, storage: str = 'mcap',
    progress: bool = True, odometry_noise: Any = _DEFAULT_NOISE,
) -> ConversionResult:
    """A KITTI odometry sequence (frame range ``a:b[:s]``) -> rosbag2."""
    seq = KittiOdometry(kitti_root, sequence)
    selected = [
        BagFrame(f.index, f.left, f.right, f.velodyne, stamp, stamp, f.pose)
        for f in seq.select(frames)
        for stamp in [T.ODOMETRY_EPOCH_NS + round(f.time * 1e9)]
    ]
    return write_kitti_bag(selected, seq.calib, out, storage, f'kitti_odometry:{seq.sequence}', progress,
                           odometry_noise, seq.common_frame)


def convert_raw(
    drive: str | Path, out: str | Path, frames: str | None = None, storage: str = 'mcap', progress: bool = True,
    odometry_noise: Any = _DEFAULT_NOISE, common_latitude_deg: float | None = None,
) -> ConversionResult:
    """A KITTI raw synced drive (frame range ``a:b[:s]``) -> rosbag2; ``common_latitude_deg``: record the frame
    drives projected at that latitude's Mercator scale share (:func:`~msg_tools.kitti_raw.read_kitti_raw_drive`)."""
    raw, calib, common = read_kitti_raw_drive(drive, frames, common_latitude_deg)
    return write_kitti_bag(raw, calib, out, storage, f'kitti_raw:{Path(drive).name}', progress, odometry_noise,
                           common)


# The command line (``i2p-rec kitti2bag`` registers this module as its subcommand) ------------------------

HELP = 'convert a KITTI odometry sequence or raw drive to a rosbag2 (MCAP or sqlite3)'
DESCRIPTION = """\
Writes a rosbag2 (format version 9, as Jazzy's `ros2 bag` writes) with, per frame:
  /kitti/camera_left/image_rect    sensor_msgs/Image rgb8 (KITTI cam2, rectified colour)
  /kitti/camera_left/camera_info   sensor_msgs/CameraInfo (P = [K | 0])
  /kitti/camera_right/image_rect   sensor_msgs/Image rgb8 (cam3)
  /kitti/camera_right/camera_info  sensor_msgs/CameraInfo (P = [K | (-fx*baseline, 0, 0)])
  /kitti/velodyne/points           sensor_msgs/PointCloud2 x, y, z, intensity (frame velodyne)
  /kitti/ground_truth/pose         geometry_msgs/PoseStamped of base_link in map (if poses exist)
  /odom                            nav_msgs/Odometry of base_link in odom (if poses exist): the ground
                                   truth with an odometry's error per frame step (--odometry-noise)
and once /tf_static (base_link -> camera_left_optical_frame, camera_right_optical_frame, velodyne).
The metadata's custom_data records the source, the frame numbers and, when the drive declares a
frame other drives of the place share (an odometry sequence's common_frame.json or a synthetic
town's synth.json; a raw drive converted with --common-latitude), that frame (i2p_rec.common_frame),
so `i2p-rec replay --protocol cross-drive` can score the bag against a map of another drive.
Odometry stamps are times.txt seconds + 1317000000 s (a fixed epoch, so no stamp is 0); raw
drives keep their own timestamps. The output must not exist; the bag is written under a
temporary name beside it and renamed when complete, so an interrupted run leaves no bag.

Examples:
  i2p-rec kitti2bag --kitti-root ../shared/data/kitti_odometry --sequence 04 --out kitti04_bag
  i2p-rec kitti2bag --raw-drive 2011_09_26/2011_09_26_drive_0001_sync --storage sqlite3 --out raw_bag
  i2p-rec kitti2bag --raw-drive 2011_09_26/2011_09_26_drive_0019_sync --common-latitude 49.0 --out map_bag
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--kitti-root', type=Path, help='KITTI odometry root (holds sequences/ and poses/)')
    src.add_argument('--raw-drive', type=Path,
                     help='KITTI raw synced drive directory (<date>/<date>_drive_NNNN_sync; calib files in <date>/)')
    p.add_argument('--common-latitude', type=float, default=None, metavar='DEG',
                   help="raw drives: project the OXTS poses with this latitude's Mercator scale (instead of the "
                        "drive's first latitude, the devkit's) and record the drive's first pose in that projection "
                        'as its common frame, so drives converted with the same DEG (within 0.1 deg of each one\'s '
                        'start, e.g. 49.0 around Karlsruhe) can be a map and its queries (replay --protocol '
                        'cross-drive)')
    p.add_argument('--sequence', default='04', help='odometry sequence (default: %(default)s)')
    p.add_argument('--frames', default=None, help='frame range a:b[:s] (Python slice; default: all)')
    p.add_argument('--out', required=True, type=Path, help='output bag directory (must not exist)')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'],
                   help='rosbag2 storage plugin (default: %(default)s)')
    p.add_argument('--odometry-noise', default='default', type=_noise,
                   help='error of /odom per frame step: default (2 %% of the step\'s length, 2 cm and 0.1 deg per '
                        'axis, 1 sigma), none, scale=S,translation_m=M,rotation_deg=D[,seed=N], or off (no /odom) '
                        '(default: %(default)s)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')


def _noise(text: str):
    from i2p_rec_core.depth import OdometryNoise

    if text.strip().lower() == 'off':
        return None
    try:
        return OdometryNoise.parse(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def run(args: argparse.Namespace) -> int:
    """``i2p-rec kitti2bag`` / ``python -m msg_tools.kitti2bag``: convert, then print what was written."""
    if args.common_latitude is not None and args.raw_drive is None:
        msg = ('--common-latitude is for raw drives (--raw-drive); an odometry sequence declares its frame in '
               'sequences/XX/common_frame.json')
        raise ConfigError(msg)
    if args.raw_drive is not None:
        res = convert_raw(args.raw_drive, args.out, args.frames, args.storage, progress=not args.no_progress,
                          odometry_noise=args.odometry_noise, common_latitude_deg=args.common_latitude)
    else:
        res = convert_odometry(args.kitti_root, args.sequence, args.out, args.frames, args.storage,
                               progress=not args.no_progress, odometry_noise=args.odometry_noise)
    print(f'wrote {res.path}: {res.frames} frames, {res.messages} messages, {res.bytes / 1e6:.1f} MB '
          f'in {res.seconds:.1f} s ({res.messages_per_second:.0f} msgs/s, {res.bytes / 1e6 / res.seconds:.0f} MB/s)')
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m msg_tools.kitti2bag ...`` = ``i2p-rec kitti2bag ...``."""
    parser = argparse.ArgumentParser(prog='python -m msg_tools.kitti2bag', description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_command('kitti2bag', lambda: run(args))


if __name__ == '__main__':
    sys.exit(main())
