"""KITTI raw drives (``YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync``): frames, stamps and OXTS poses.

Layout read::

    <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
    <date>/<drive>_sync/image_02/{timestamps.txt, data/0000000000.png ...}   left colour (rectified)
    <date>/<drive>_sync/image_03/...                                          right colour
    <date>/<drive>_sync/velodyne_points/{timestamps.txt, data/0000000000.bin ...}
    <date>/<drive>_sync/oxts/{timestamps.txt, data/0000000000.txt ...}        GPS/IMU (optional)

Timestamps (``2011-09-26 13:02:25.964389445``) are read as UTC nanoseconds. Ground-truth
poses come from OXTS as in the KITTI devkit's ``convertOxtsToPose``: a Mercator projection
with the scale of the first latitude, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, then expressed as
the project's ``base_link`` (rectified cam0, forward-left-up) relative to the first frame.

Drives of one place share a frame when they are projected alike: with ``common_latitude_deg`` every drive takes
the Mercator scale of that latitude instead of its own first one, and its first base_link in that projection is
its :class:`~i2p_rec_core.datasets.kitti.CommonFrame` (named by the latitude), so a map of one drive can score
another (``replay --protocol cross-drive``). The scale is exact at that latitude and off by about
tan(latitude) x the difference (in radians) elsewhere: 0.2 % at 49 deg, 0.1 deg away, the most allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from i2p_rec_core.calib import StereoCalib, read_kitti_raw_calib
from i2p_rec_core.datasets.kitti import OPTICAL_TO_FLU, CommonFrame, parse_frames
from i2p_rec_core.errors import DataError

__all__ = ['EARTH_RADIUS', 'MAX_LATITUDE_OFF_DEG', 'RawFrame', 'oxts_to_poses', 'raw_common_frame_name',
           'read_kitti_raw_drive', 'read_raw_timestamps']

#: equatorial radius used by the KITTI devkit's Mercator projection [m]
EARTH_RADIUS = 6378137.0
#: the farthest a drive's first latitude may lie from the common Mercator scale's (degrees)
MAX_LATITUDE_OFF_DEG = 0.1


@dataclass(frozen=True)
class RawFrame:
    """One frame of a raw drive: sensor files, per-sensor stamps [ns], base_link -> map pose or None."""

    index: int
    left: Path
    right: Path
    velodyne: Path
    camera_stamp: int
    velodyne_stamp: int
    pose: np.ndarray | None


def read_raw_timestamps(path: Path) -> np.ndarray:
    """int64 [N] UTC nanoseconds of a raw ``timestamps.txt``."""
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as err:
        msg = f'{path}: cannot read timestamps ({err.strerror or err})'
        raise DataError(msg) from None
    out = np.empty(len(lines), np.int64)
    for i, line in enumerate(lines):
        day, _, frac = line.partition('.')
        try:
            whole = datetime.strptime(day, '%Y-%m-%d %H:%M:%S').replace(tzinfo=UTC)
            nanos = int((frac + '000000000')[:9]) if frac else 0
        except ValueError:
            msg = f'{path}:{i + 1}: expected "YYYY-MM-DD HH:MM:SS.fffffffff", got {line[:40]!r}'
            raise DataError(msg) from None
        out[i] = int(whole.timestamp()) * 1_000_000_000 + nanos
    return out


def _rt(path: Path) -> np.ndarray:
    """float64 [4, 4] of a raw calib file holding ``R`` (9) and ``T`` (3)."""
    values: dict[str, list[float]] = {}
    try:
        text = path.read_text()
    except OSError as err:
        msg = f'{path}: cannot read calibration file ({err.strerror or err})'
        raise DataError(msg) from None
    for line in text.splitlines():
        key, sep, rest = line.partition(':')
        try:
            values[key.strip()] = [float(v) for v in rest.split()] if sep else []
        except ValueError:
            continue
    if len(values.get('R', [])) != 9 or len(values.get('T', [])) != 3:
        msg = f'{path}: expected R (9 numbers) and T (3 numbers)'
        raise DataError(msg)
    T = np.eye(4)
    T[:3, :3] = np.reshape(values['R'], (3, 3))
    T[:3, 3] = values['T']
    return T


def oxts_to_poses(oxts: np.ndarray, scale_latitude_deg: float | None = None) -> np.ndarray:
    """float64 [N, 4, 4] IMU -> world (local Mercator, x east, y north, z up) from OXTS rows.

    ``oxts``: float [N, >=6] with lat, lon [deg], alt [m], roll, pitch, yaw [rad] first. The projection's scale is
    that of ``scale_latitude_deg`` (None: the first row's latitude, as the devkit does).
    """
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    roll, pitch, yaw = oxts[:, 3], oxts[:, 4], oxts[:, 5]
    scale = np.cos(np.deg2rad(lat[0] if scale_latitude_deg is None else scale_latitude_deg))
    tx = scale * np.deg2rad(lon) * EARTH_RADIUS
    ty = scale * EARTH_RADIUS * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    n = len(oxts)
    Rx = np.zeros((n, 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, cr, -sr, sr, cr
    Ry = np.zeros((n, 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, 1, -sp, cp
    Rz = np.zeros((n, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cy, -sy, sy, cy, 1
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rz @ Ry @ Rx
    T[:, :3, 3] = np.stack([tx, ty, alt], axis=1)
    return T


def _read_oxts(files: list[Path]) -> np.ndarray:
    rows = []
    for f in files:
        try:
            row = [float(v) for v in f.read_text().split()]
        except (OSError, ValueError):
            msg = f'{f}: cannot read an OXTS record (expected 30 numbers)'
            raise DataError(msg) from None
        if len(row) < 6 or not np.all(np.isfinite(row[:6])):
            msg = f'{f}: OXTS record has {len(row)} numbers, expected 30 (lat lon alt roll pitch yaw ...)'
            raise DataError(msg)
        rows.append(row[:6])
    return np.array(rows, dtype=np.float64)


def _files(directory: Path, suffix: str) -> list[Path]:
    files = sorted((directory / 'data').glob(f'*{suffix}'))
    if not files:
        msg = f'{directory / "data"}: no {suffix} files'
        raise DataError(msg)
    return files


def raw_common_frame_name(latitude_deg: float) -> str:
    """The name of the frame raw drives projected with the Mercator scale of ``latitude_deg`` share."""
    return f'KITTI raw OXTS, Mercator scaled at {latitude_deg:.6f} deg'


def read_kitti_raw_drive(
    drive: str | Path, spec: str | None = None, common_latitude_deg: float | None = None,
) -> tuple[list[RawFrame], StereoCalib, CommonFrame | None]:
    """Frames (a ``a:b:s`` selection), calibration and common frame of a synced raw drive directory.

    ``common_latitude_deg``: project with that latitude's Mercator scale (the module docstring) and return the
    drive's :class:`~i2p_rec_core.datasets.kitti.CommonFrame`; None: the devkit's scale and no common frame.
    DataError when it is not a latitude, the drive has no OXTS, or its first latitude is more than
    :data:`MAX_LATITUDE_OFF_DEG` from it."""
    drive = Path(drive)
    if common_latitude_deg is not None and not (np.isfinite(common_latitude_deg) and abs(common_latitude_deg) < 85):
        msg = f'common latitude must be a latitude in degrees (|x| < 85), got {common_latitude_deg!r}'
        raise DataError(msg)
    if not (drive / 'image_02').is_dir():
        msg = f'{drive}: not a KITTI raw drive (no image_02/; expected .../<date>/<date>_drive_NNNN_sync)'
        raise DataError(msg)
    calib_dir = next((d for d in (drive, drive.parent) if (d / 'calib_cam_to_cam.txt').is_file()), None)
    if calib_dir is None:
        msg = f'{drive}: calib_cam_to_cam.txt found neither in the drive nor in {drive.parent}'
        raise DataError(msg)
    calib = read_kitti_raw_calib(calib_dir / 'calib_cam_to_cam.txt', calib_dir / 'calib_velo_to_cam.txt')
    left = _files(drive / 'image_02', '.png')
    right = _files(drive / 'image_03', '.png')
    velo = _files(drive / 'velodyne_points', '.bin')
    cam_t = read_raw_timestamps(drive / 'image_02' / 'timestamps.txt')
    velo_t = read_raw_timestamps(drive / 'velodyne_points' / 'timestamps.txt')
    counts = {'image_02': len(left), 'image_03': len(right), 'velodyne_points': len(velo),
              'image_02 stamps': len(cam_t), 'velodyne stamps': len(velo_t)}
    if len(set(counts.values())) != 1:
        msg = f'{drive}: sensors disagree on the number of frames: {counts}'
        raise DataError(msg)
    poses, common = None, None
    if common_latitude_deg is not None and not (drive / 'oxts' / 'data').is_dir():
        msg = f'{drive}: no oxts/ (GPS/IMU): the drive has no pose to share a frame with other drives'
        raise DataError(msg)
    if (drive / 'oxts' / 'data').is_dir():
        oxts = _read_oxts(_files(drive / 'oxts', '.txt'))
        if len(oxts) != len(left):
            msg = f'{drive / "oxts"}: {len(oxts)} records for {len(left)} frames'
            raise DataError(msg)
        T_imu_velo = np.linalg.inv(_rt(calib_dir / 'calib_imu_to_velo.txt'))
        # base_link (rectified cam0, FLU) -> IMU: velo <- rect0 <- base_link. The Velodyne is
        # at the left camera's T_cam_velo; rect0 = T_cam0_cam @ left camera.
        T_rect0_velo = calib.T_cam0_cam @ calib.T_cam_velo
        T_imu_base = T_imu_velo @ np.linalg.inv(T_rect0_velo) @ OPTICAL_TO_FLU.T
        if common_latitude_deg is not None and abs(oxts[0, 0] - common_latitude_deg) > MAX_LATITUDE_OFF_DEG:
            msg = (f'{drive / "oxts"}: the drive starts at latitude {oxts[0, 0]:.4f} deg, more than '
                   f'{MAX_LATITUDE_OFF_DEG:g} deg from the common latitude {common_latitude_deg:g}: its distances '
                   'would be scaled wrongly; name a latitude near it (the same for every drive of the place)')
            raise DataError(msg)
        T_world_base = oxts_to_poses(oxts, common_latitude_deg) @ T_imu_base
        poses = np.linalg.inv(T_world_base[0]) @ T_world_base
        if common_latitude_deg is not None:
            common = CommonFrame(raw_common_frame_name(common_latitude_deg), T_world_base[0])
    frames = [
        RawFrame(i, left[i], right[i], velo[i], int(cam_t[i]), int(velo_t[i]), None if poses is None else poses[i])
        for i in parse_frames(spec, len(left))
    ]
    return frames, calib, common
