"""KITTI odometry layout on disk: what :class:`~i2p_rec_core.datasets.kitti.KittiOdometry` reads.

::

    root/sequences/XX/image_2/000000.png   left colour camera (cam2), RGB PNG
    root/sequences/XX/image_3/000000.png   right colour camera (cam3)
    root/sequences/XX/velodyne/000000.bin  float32 x, y, z, reflectance (Velodyne frame)
    root/sequences/XX/depth_2/000000.png   cam2 depth, uint16 metres x 256, 0 = none (KITTI depth benchmark)
    root/sequences/XX/calib.txt            P0..P3 (rectified projections), Tr (Velodyne -> cam0)
    root/sequences/XX/times.txt            seconds
    root/sequences/XX/synth.json           how it was generated (written last: the sequence is complete)
    root/poses/XX.txt                      cam0 poses in the first frame's cam0 frame, 3x4 row-major

Calibration follows KITTI: four rectified cameras sharing one K, cam0 at the origin of the
rectified frame, cam1 0.54 m to its right, cam2 (colour left) 0.06 m to its left and cam3 0.48 m
to its right, so cam2-cam3 is the 0.54 m colour baseline; ``P_i = K [I | t_i]`` with
``t_i = -centre_i`` (``P[0, 3] = -fx * x_i``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ...errors import DataError
from ...io import atomic_write_bytes
from .drive import T_CAM0_VELO

__all__ = ['CAMERA_X', 'depth_png', 'kitti_calib_text', 'kitti_intrinsics', 'write_frame', 'write_sequence_meta']

#: x of each camera centre in the cam0 (rectified) frame, metres: cam0, cam1, cam2, cam3
CAMERA_X = (0.0, 0.54, -0.06, 0.48)


def kitti_intrinsics(width: int, height: int) -> np.ndarray:
    """float64 [3, 3] K like KITTI odometry sequence 00's (1241x376), scaled to the image width.

    Pixels stay square (one focal length); the principal point keeps KITTI's relative position.
    """
    f = 718.856 * width / 1241.0
    return np.array([[f, 0.0, 607.1928 * width / 1241.0], [0.0, f, 185.2157 * height / 376.0], [0.0, 0.0, 1.0]])


def kitti_calib_text(K: np.ndarray, T_cam0_velo: np.ndarray = T_CAM0_VELO,
                     T_base_cam0: np.ndarray | None = None) -> str:
    """calib.txt contents: P0..P3 and Tr, 12 numbers each, KITTI's number format; with a rig that is not KITTI's,
    also ``T_base_cam0`` (cam0 optical -> base_link)."""
    lines = []
    for i, x in enumerate(CAMERA_X):
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = -K[0, 0] * x
        lines.append(f'P{i}: ' + ' '.join(f'{v:.12e}' for v in P.ravel()))
    lines.append('Tr: ' + ' '.join(f'{v:.12e}' for v in np.asarray(T_cam0_velo)[:3].ravel()))
    if T_base_cam0 is not None:
        lines.append('T_base_cam0: ' + ' '.join(f'{v:.12e}' for v in np.asarray(T_base_cam0)[:3].ravel()))
    return '\n'.join(lines) + '\n'


def depth_png(depth: np.ndarray) -> bytes:
    """16-bit PNG of float [H, W] depth: round(metres x 256), 0 where none or beyond 255.99 m."""
    d = np.asarray(depth, dtype=np.float64)
    q = np.round(d * 256.0)
    q[(d <= 0) | (q > 65535)] = 0
    ok, buf = cv2.imencode('.png', q.astype(np.uint16))
    if not ok:
        msg = 'cannot encode a depth PNG'
        raise DataError(msg)
    return buf.tobytes()


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        msg = 'cannot encode an image PNG'
        raise DataError(msg)
    return buf.tobytes()


def write_frame(seq_dir: Path, index: int, left: np.ndarray, right: np.ndarray, depth: np.ndarray,
                scan: np.ndarray) -> None:
    """One frame's four files (atomically each)."""
    name = f'{index:06d}'
    atomic_write_bytes(seq_dir / 'image_2' / f'{name}.png', _png(left))
    atomic_write_bytes(seq_dir / 'image_3' / f'{name}.png', _png(right))
    atomic_write_bytes(seq_dir / 'depth_2' / f'{name}.png', depth_png(depth))
    atomic_write_bytes(seq_dir / 'velodyne' / f'{name}.bin', np.ascontiguousarray(scan, dtype='<f4').tobytes())


def write_sequence_meta(root: Path, sequence: str, K: np.ndarray, times: np.ndarray, kitti_poses: np.ndarray,
                        manifest: dict, T_cam0_velo: np.ndarray = T_CAM0_VELO,
                        T_base_cam0: np.ndarray | None = None) -> None:
    """calib.txt, times.txt, poses/XX.txt, then synth.json (the completion mark)."""
    seq_dir = root / 'sequences' / sequence
    atomic_write_bytes(seq_dir / 'calib.txt', kitti_calib_text(K, T_cam0_velo, T_base_cam0).encode())
    atomic_write_bytes(seq_dir / 'times.txt', ''.join(f'{t:.6e}\n' for t in times).encode())
    rows = ''.join(' '.join(f'{v:.9e}' for v in T[:3].ravel()) + '\n' for T in kitti_poses)
    atomic_write_bytes(root / 'poses' / f'{sequence}.txt', rows.encode())
    atomic_write_bytes(seq_dir / 'synth.json', (json.dumps(manifest, indent=2, sort_keys=True) + '\n').encode())
