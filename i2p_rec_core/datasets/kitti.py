"""KITTI odometry reader: frames of a sequence with images, Velodyne scans, times and poses.

Poses are given in the project's **map frame** (REP-103: x forward, y left, z up): the
first frame's ``base_link``. A frame's pose is the pose of its ``base_link`` in ``map``:
``T_map_base = B @ T_kitti @ B^-1``, ``T_kitti`` the cam0 pose of ``poses/XX.txt`` and ``B`` cam0 ->
base_link. In KITTI, base_link is cam0 with its optical axes turned to forward-left-up (``B`` = the
optical -> FLU rotation). A sequence whose cameras are mounted otherwise on the robot (a pitched or
raised camera) says so with an extra calib.txt line ``T_base_cam0:`` (12 numbers, cam0 optical ->
base_link, 3x4 row-major): then base_link is the robot's, and :attr:`KittiOdometry.mount` is the left
camera's mount, which makes its BEV gravity-aligned (:class:`~i2p_rec_core.calib.CameraMount`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..calib import CameraMount, StereoCalib, read_kitti_odometry_calib, read_kitti_rig_mount
from ..errors import DataError

__all__ = [
    'OPTICAL_TO_FLU',
    'CommonFrame',
    'KittiFrame',
    'KittiOdometry',
    'checked_common_frame',
    'parse_frames',
    'read_common_frame',
    'read_depth_png',
    'read_image',
    'read_velodyne',
]

# Optical (x right, y down, z forward) -> FLU (x forward, y left, z up).
OPTICAL_TO_FLU = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
)


def parse_frames(spec: str | None, count: int) -> list[int]:
    """Frame indices from a Python-style slice ``a:b:s`` (or a single index), within ``count``."""
    if spec is None or spec.strip() in ('', ':'):
        return list(range(count))
    parts = spec.split(':')
    try:
        if len(parts) == 1:
            index = int(parts[0])
            if not 0 <= index < count:
                msg = f'frame {index} is out of range 0..{count - 1}'
                raise DataError(msg)
            return [index]
        if len(parts) > 3:
            raise ValueError
        nums = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        msg = f'bad frame range {spec!r}: expected a:b or a:b:s with integers'
        raise DataError(msg) from None
    if len(nums) == 3 and nums[2] is not None and nums[2] <= 0:
        msg = f'bad frame range {spec!r}: the step must be positive'
        raise DataError(msg)
    indices = list(range(count))[slice(*nums)]
    if not indices:
        msg = f'frame range {spec!r} selects no frame of the {count} available'
        raise DataError(msg)
    return indices


def read_image(path: str | Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB image (or [H, W] for a grey PNG)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        msg = f'{path}: cannot read image (missing or not a PNG/JPEG)'
        raise DataError(msg)
    if img.dtype != np.uint8:
        msg = f'{path}: expected an 8-bit image, got {img.dtype}'
        raise DataError(msg)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def read_velodyne(path: str | Path) -> np.ndarray:
    """float32 [N, 4] Velodyne scan (x, y, z, reflectance) from a KITTI ``.bin``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        msg = f'{path}: cannot read Velodyne scan ({err.strerror or err})'
        raise DataError(msg) from None
    if len(raw) % 16:
        msg = f'{path}: size {len(raw)} bytes is not a multiple of 16 (4 float32 per point)'
        raise DataError(msg)
    scan = np.frombuffer(raw, dtype='<f4').reshape(-1, 4)
    if not np.all(np.isfinite(scan[:, :3])):
        msg = f'{path}: scan holds non-finite coordinates'
        raise DataError(msg)
    return scan


def read_depth_png(path: str | Path) -> np.ndarray:
    """float32 [H, W] metric depth from a KITTI-depth-style 16-bit PNG (metres x 256, 0 = none)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        msg = f'{path}: expected a 16-bit single-channel depth PNG'
        raise DataError(msg)
    return img.astype(np.float32) / 256.0


def _read_table(path: Path, width: int, what: str) -> np.ndarray:
    try:
        text = path.read_text()
    except OSError as err:
        msg = f'{path}: cannot read {what} ({err.strerror or err})'
        raise DataError(msg) from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            msg = f'{path}:{lineno}: non-numeric {what} line'
            raise DataError(msg) from None
        if len(row) != width:
            msg = f'{path}:{lineno}: expected {width} numbers, got {len(row)}'
            raise DataError(msg)
        rows.append(row)
    arr = np.array(rows, dtype=np.float64).reshape(-1, width)
    if not np.all(np.isfinite(arr)):
        msg = f'{path}: {what} holds non-finite numbers'
        raise DataError(msg)
    return arr


@dataclass(frozen=True)
class KittiFrame:
    """One frame of a KITTI odometry sequence.

    Attributes:
        index: frame number within the sequence.
        time: seconds since the sequence start.
        left, right: paths of the image_2 / image_3 PNGs.
        velodyne: path of the scan.
        pose: float64 [4, 4] base_link -> map (None when the sequence has no poses).
        depth: path of ``depth_2`` ground-truth depth, when present (synthetic sequences).
    """

    index: int
    time: float
    left: Path
    right: Path
    velodyne: Path
    pose: np.ndarray | None
    depth: Path | None = None

    def read_left(self) -> np.ndarray:
        return read_image(self.left)

    def read_right(self) -> np.ndarray:
        return read_image(self.right)

    def read_scan(self) -> np.ndarray:
        return read_velodyne(self.velodyne)


@dataclass(frozen=True)
class CommonFrame:
    """A frame several drives share (a town's): ``name`` tells which, ``T_common_base0`` float64 [4, 4] is the
    sequence's first base_link in it, so ``T_common_base0 @ pose`` puts a frame's pose there."""

    name: str
    T_common_base0: np.ndarray

    def to_dict(self) -> dict:
        return {'name': self.name, 'T_common_base0': [float(v) for v in self.T_common_base0[:3].ravel()]}

    def into(self, other: CommonFrame) -> np.ndarray:
        """float64 [4, 4] this drive's frame -> ``other``'s (both in the same common frame; the caller checks the
        names): ``into(other) @ pose`` is a pose of this drive in the other's frame."""
        return np.linalg.inv(other.T_common_base0) @ self.T_common_base0

    @classmethod
    def from_dict(cls, d: dict, where: str = 'common_frame') -> CommonFrame:
        values = d.get('T_common_base0') if isinstance(d, dict) else None
        if (not isinstance(d, dict) or not isinstance(d.get('name'), str) or not isinstance(values, list)
                or len(values) != 12
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
            msg = f'{where}: expected {{"name": str, "T_common_base0": 12 numbers}}, got {d!r}'
            raise DataError(msg)
        T = np.eye(4)
        T[:3] = np.asarray(values, dtype=np.float64).reshape(3, 4)
        return cls(d['name'], T)


def _read_json(path: Path) -> dict:
    """A JSON object from ``path``; DataError naming the file when it is not one."""
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        msg = f'{path}: not a readable JSON file ({err})'
        raise DataError(msg) from None
    if not isinstance(meta, dict):
        msg = f'{path}: expected a JSON object, got {type(meta).__name__}'
        raise DataError(msg)
    return meta


def read_common_frame(path: str | Path) -> CommonFrame:
    """A drive's ``common_frame.json``: its first base_link in a frame other drives of the place share.
    DataError naming the file when it is not a valid frame (:func:`checked_common_frame`)."""
    path = Path(path)
    return checked_common_frame(_read_json(path), str(path))


def checked_common_frame(d: Any, where: str) -> CommonFrame:
    """The :class:`CommonFrame` of a declaration ``d``; DataError naming ``where`` when it is not
    ``{"name": non-empty str, "T_common_base0": 12 finite numbers}`` with a rotation (orthonormal, determinant 1,
    to 1e-3) in its first 3 x 3."""
    frame = CommonFrame.from_dict(d, where)
    T = frame.T_common_base0
    if not frame.name.strip() or not np.all(np.isfinite(T)):
        msg = f'{where}: "name" must be non-empty and "T_common_base0" finite'
        raise DataError(msg)
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and abs(np.linalg.det(R) - 1.0) < 1e-3):
        msg = f'{where}: the first 3 x 3 of "T_common_base0" (row-major 3 x 4) is not a rotation'
        raise DataError(msg)
    return frame


class KittiOdometry:
    """A KITTI odometry sequence: ``root/sequences/XX/{image_2,image_3,velodyne,calib.txt,times.txt}``
    and ``root/poses/XX.txt``."""

    def __init__(self, root: str | Path, sequence: str | int) -> None:
        self.root = Path(root)
        self.sequence = f'{int(sequence):02d}' if str(sequence).isdigit() else str(sequence)
        self.seq_dir = self.root / 'sequences' / self.sequence
        if not self.seq_dir.is_dir():
            msg = f'{self.seq_dir}: no such KITTI sequence directory'
            raise DataError(msg)
        times = _read_table(self.seq_dir / 'times.txt', 1, 'times')[:, 0]
        n = len(times)
        if n == 0:
            msg = f'{self.seq_dir / "times.txt"}: no frames'
            raise DataError(msg)
        calib_path = self.seq_dir / 'calib.txt'
        #: cam0 optical -> base_link of a rig that declares its mount (calib.txt T_base_cam0), else None
        self._T_base_cam0 = read_kitti_rig_mount(calib_path) if calib_path.is_file() else None
        pose_path = self.root / 'poses' / f'{self.sequence}.txt'
        poses = None
        if pose_path.exists():
            rows = _read_table(pose_path, 12, 'poses')
            if len(rows) != n:
                msg = f'{pose_path}: {len(rows)} poses for {n} frames in times.txt'
                raise DataError(msg)
            kitti = np.tile(np.eye(4), (n, 1, 1))
            kitti[:, :3, :] = rows.reshape(n, 3, 4)
            B = self._T_base_cam0 if self._T_base_cam0 is not None else OPTICAL_TO_FLU
            poses = B @ kitti @ np.linalg.inv(B)
        self.times = times
        self.poses = poses
        depth_dir = self.seq_dir / 'depth_2'
        self.frames = [
            KittiFrame(
                index=i,
                time=float(times[i]),
                left=self.seq_dir / 'image_2' / f'{i:06d}.png',
                right=self.seq_dir / 'image_3' / f'{i:06d}.png',
                velodyne=self.seq_dir / 'velodyne' / f'{i:06d}.bin',
                pose=None if poses is None else poses[i],
                depth=(depth_dir / f'{i:06d}.png') if depth_dir.is_dir() else None,
            )
            for i in range(n)
        ]

    def __len__(self) -> int:
        return len(self.frames)

    def select(self, spec: str | None) -> list[KittiFrame]:
        """Frames of a slice spec ``a:b:s``."""
        return [self.frames[i] for i in parse_frames(spec, len(self.frames))]

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the left images, read from the first frame."""
        img = read_image(self.frames[0].left)
        return img.shape[1], img.shape[0]

    @cached_property
    def calib(self) -> StereoCalib:
        """The rig's calibration; with a declared mount, the left camera's BEV is gravity-aligned by it."""
        calib = read_kitti_odometry_calib(self.seq_dir / 'calib.txt', self.image_size)
        return calib if self.mount is None else calib.with_mount(self.mount)

    @cached_property
    def mount(self) -> CameraMount | None:
        """The left colour camera's mount on base_link, when calib.txt declares the rig's (``T_base_cam0``)."""
        if self._T_base_cam0 is None:
            return None
        raw = read_kitti_odometry_calib(self.seq_dir / 'calib.txt', self.image_size)
        return CameraMount(self._T_base_cam0 @ raw.T_cam0_cam)

    @cached_property
    def T_base_cam(self) -> np.ndarray:
        """float64 [4, 4]: the left colour camera's optical frame -> base_link (the frames' poses are base_link's,
        so ``frame.pose @ T_base_cam`` is the camera's pose, e.g. the odometry of motion stereo)."""
        B = self._T_base_cam0 if self._T_base_cam0 is not None else OPTICAL_TO_FLU
        raw = read_kitti_odometry_calib(self.seq_dir / 'calib.txt', self.image_size)
        return B @ raw.T_cam0_cam

    @cached_property
    def common_frame(self) -> CommonFrame | None:
        """The frame this sequence shares with other drives of the same place, when it declares one: any drive's
        ``common_frame.json`` (``{"name": ..., "T_common_base0": 12 numbers}``, the first frame's base_link in
        the frame ``name``, 3 x 4 row-major: a real drive's, e.g. from its GNSS), or a synthetic town's
        (synth.json ``T_town_base0``). None otherwise (a KITTI sequence's poses start at its own first frame)."""
        declared = self.seq_dir / 'common_frame.json'
        path = self.seq_dir / 'synth.json'
        if declared.is_file():
            if path.is_file() and 'T_town_base0' in _read_json(path):
                msg = f'{self.seq_dir}: declares two common frames (common_frame.json and synth.json T_town_base0)'
                raise DataError(msg)
            return read_common_frame(declared)
        if not path.is_file():
            return None
        meta = _read_json(path)
        if 'T_town_base0' not in meta:
            return None
        values = meta['T_town_base0']
        if (not isinstance(values, list) or len(values) != 12
                or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in values)):
            msg = f'{path}: T_town_base0 must be 12 finite numbers (a 3x4 pose), got {values!r}'
            raise DataError(msg)
        T = np.eye(4)
        T[:3] = np.asarray(values, dtype=np.float64).reshape(3, 4)
        name = (f"synth town {meta.get('town_seed')} {'x'.join(map(str, meta.get('blocks', [])))} "
                f"format {meta.get('format_version')}")
        return CommonFrame(name, T)

    def read_pair(self, frame: KittiFrame) -> tuple[np.ndarray, np.ndarray]:
        """Left and right RGB images of a frame, checked to be of one size."""
        left, right = frame.read_left(), frame.read_right()
        if left.shape != right.shape:
            msg = (f'{frame.right}: right image is {right.shape[1]}x{right.shape[0]}, '
                   f'left image {frame.left.name} is {left.shape[1]}x{left.shape[0]}')
            raise DataError(msg)
        return left, right
