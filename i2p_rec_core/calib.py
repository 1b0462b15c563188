"""Camera calibration in one record type, from KITTI odometry, KITTI raw or CameraInfo numbers.

Frames used throughout the project:

* camera optical frame (REP-103 ``*_optical``): x right, y down, z forward.
* BEV frame: x right, y forward, z up, origin at the camera centre; the x-y plane is the
  ground plane. Without a mount the camera is assumed level, as KITTI's are to within a degree;
  with a :class:`CameraMount` (the camera's pose on its robot) the BEV frame is the camera's
  *level* frame: its heading, the robot's up, so a pitched or rolled camera still gives a
  gravity-aligned BEV.
* Velodyne frame: x forward, y left, z up.

``CameraModel.T_bev_cam`` maps camera optical coordinates into the BEV frame; it is the
``R, t`` of the paper's eq. 2 (``X_bev = R^-1 (X_cam - t)``, here written as one 4x4).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CalibrationError

__all__ = [
    'FLU_TO_BEV',
    'OPTICAL_TO_BEV',
    'OPTICAL_TO_FLU',
    'CameraModel',
    'CameraMount',
    'StereoCalib',
    'camera_from_camera_info',
    'read_kitti_odometry_calib',
    'read_kitti_raw_calib',
    'read_kitti_rig_mount',
]

# Optical (x right, y down, z forward) -> BEV (x right, y forward, z up).
OPTICAL_TO_BEV = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
)
# Optical -> the camera's body frame (REP-103: x forward, y left, z up).
OPTICAL_TO_FLU = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
)
# FLU (x forward, y left, z up) -> BEV (x right, y forward, z up).
FLU_TO_BEV = np.array(
    [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
)


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """float64 [3, 3] R = Rz(yaw) Ry(pitch) Rx(roll) (REP-103 / URDF roll-pitch-yaw)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass(frozen=True)
class CameraMount:
    """Where a camera sits on its robot: ``T_base_cam``, float64 [4, 4], camera optical frame -> base_link.

    base_link is REP-103 (x forward, y left, z up; the robot's up is gravity's on level ground). From the
    mount come the camera's **level frame** (origin at the camera centre, x along the optical axis projected
    onto the base's x-y plane, z the base's up) and the BEV rotation that removes the camera's pitch and
    roll. Make one from a pose (:meth:`from_xyz_rpy`, :meth:`parse`) or a transform (a rig's tf).
    """

    T_base_cam: np.ndarray

    def __post_init__(self) -> None:
        T = np.asarray(self.T_base_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            msg = f'a camera mount must be a finite 4x4 rigid transform, got {T.tolist()}'
            raise CalibrationError(msg)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            msg = 'the camera mount\'s rotation is not a rotation (orthonormal, determinant +1)'
            raise CalibrationError(msg)
        if np.linalg.norm(R[:2, 2]) < 1e-3:
            msg = 'the camera looks straight up or down: its heading on the ground is not defined'
            raise CalibrationError(msg)
        object.__setattr__(self, 'T_base_cam', T)

    @classmethod
    def from_xyz_rpy(cls, xyz, rpy) -> CameraMount:
        """The camera's body frame (x forward, y left, z up; the optical frame turned the REP-103 way) at
        ``xyz`` metres and ``rpy`` (roll, pitch, yaw) radians in base_link. Zeros: level at the origin."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1)
        rpy = np.asarray(rpy, dtype=np.float64).reshape(-1)
        if xyz.shape != (3,) or rpy.shape != (3,) or not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(rpy))):
            msg = f'a camera mount needs finite x y z and roll pitch yaw, got {xyz.tolist()} and {rpy.tolist()}'
            raise CalibrationError(msg)
        T_base_body = np.eye(4)
        T_base_body[:3, :3] = _rpy_matrix(*rpy)
        T_base_body[:3, 3] = xyz
        return cls(T_base_body @ OPTICAL_TO_FLU)

    @classmethod
    def parse(cls, text: str) -> CameraMount:
        """``'x y z roll pitch yaw'`` (metres, radians), as :meth:`from_xyz_rpy`."""
        try:
            values = [float(v) for v in str(text).replace(',', ' ').split()]
        except ValueError:
            values = []
        if len(values) != 6:
            msg = f'camera mount {text!r}: expected six numbers "x y z roll pitch yaw" (metres, radians)'
            raise CalibrationError(msg)
        return cls.from_xyz_rpy(values[:3], values[3:])

    @property
    def T_base_level(self) -> np.ndarray:
        """float64 [4, 4], the camera's level frame (FLU: heading, left, up) -> base_link."""
        R = self.T_base_cam[:3, :3]
        forward = R[:, 2].copy()  # the optical axis in base coordinates
        forward[2] = 0.0
        forward /= np.linalg.norm(forward)
        up = np.array([0.0, 0.0, 1.0])
        T = np.eye(4)
        T[:3, :3] = np.stack([forward, np.cross(up, forward), up], axis=1)
        T[:3, 3] = self.T_base_cam[:3, 3]
        return T

    @property
    def T_bev_cam(self) -> np.ndarray:
        """float64 [4, 4], camera optical frame -> the gravity-aligned BEV frame at the camera (rotation only)."""
        T_level_cam = np.linalg.inv(self.T_base_level) @ self.T_base_cam
        T = FLU_TO_BEV @ T_level_cam
        T[:3, 3] = 0.0
        return T

    def to_dict(self) -> dict:
        return {'T_base_cam': self.T_base_cam[:3].reshape(-1).tolist()}

    @classmethod
    def from_dict(cls, d: dict, source: str = 'camera mount') -> CameraMount:
        try:
            T = np.eye(4)
            T[:3] = np.asarray(d['T_base_cam'], dtype=np.float64).reshape(3, 4)
        except (KeyError, TypeError, ValueError):
            msg = f'{source}: expected {{"T_base_cam": 12 numbers}}, got {d!r}'
            raise CalibrationError(msg) from None
        return cls(T)


@dataclass(frozen=True)
class CameraModel:
    """A rectified pinhole camera, optionally the left of a stereo pair.

    Attributes:
        K: float64 [3, 3] intrinsics.
        width, height: image size in pixels.
        baseline: stereo baseline in metres (0 for a mono camera).
        T_bev_cam: float64 [4, 4], camera optical frame -> BEV frame.
    """

    K: np.ndarray
    width: int
    height: int
    baseline: float = 0.0
    T_bev_cam: np.ndarray = field(default_factory=lambda: OPTICAL_TO_BEV.copy())

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            msg = f'camera intrinsics must be a finite 3x3 matrix with positive focal lengths, got {K.tolist()}'
            raise CalibrationError(msg)
        if self.width <= 0 or self.height <= 0:
            msg = f'camera image size must be positive, got {self.width}x{self.height}'
            raise CalibrationError(msg)
        if not np.isfinite(self.baseline) or self.baseline < 0:
            msg = f'stereo baseline must be finite and >= 0, got {self.baseline}'
            raise CalibrationError(msg)
        T = np.asarray(self.T_bev_cam, dtype=np.float64)
        if T.shape != (4, 4):
            msg = f'T_bev_cam must be 4x4, got shape {T.shape}'
            raise CalibrationError(msg)
        object.__setattr__(self, 'K', K)
        object.__setattr__(self, 'T_bev_cam', T)
        object.__setattr__(self, 'width', int(self.width))
        object.__setattr__(self, 'height', int(self.height))
        object.__setattr__(self, 'baseline', float(self.baseline))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def with_size(self, width: int, height: int) -> CameraModel:
        """The same camera for an image of another size (K unchanged; images are cropped, not scaled)."""
        return CameraModel(self.K, width, height, self.baseline, self.T_bev_cam)

    def with_mount(self, mount: CameraMount | None) -> CameraModel:
        """The same camera with its BEV gravity-aligned by ``mount`` (None: level, the default)."""
        T = OPTICAL_TO_BEV if mount is None else mount.T_bev_cam
        return CameraModel(self.K, self.width, self.height, self.baseline, T.copy())


@dataclass(frozen=True)
class StereoCalib:
    """KITTI-style calibration of a stereo rig with a Velodyne.

    Attributes:
        camera: the left colour camera (KITTI cam2) with the cam2/cam3 baseline.
        T_cam_velo: float64 [4, 4], Velodyne -> left camera optical frame.
        T_cam0_cam: float64 [4, 4], left camera -> cam0 (the frame KITTI's poses refer to).
        P2, P3: float64 [3, 4] rectified projections of the left and right cameras.
    """

    camera: CameraModel
    T_cam_velo: np.ndarray
    T_cam0_cam: np.ndarray
    P2: np.ndarray
    P3: np.ndarray

    @property
    def T_bev_velo(self) -> np.ndarray:
        """float64 [4, 4], Velodyne -> BEV frame of the left camera."""
        return self.camera.T_bev_cam @ self.T_cam_velo

    def with_mount(self, mount: CameraMount | None) -> StereoCalib:
        """The same rig with the left camera's BEV gravity-aligned by ``mount`` (the left camera's)."""
        return StereoCalib(self.camera.with_mount(mount), self.T_cam_velo, self.T_cam0_cam, self.P2, self.P3)


def _camera_offset(P: np.ndarray) -> np.ndarray:
    """Translation t with X_cam = X_rect0 + t, from a rectified projection P = K [I | t]."""
    return np.linalg.solve(P[:, :3], P[:, 3])


def _stereo_from_projections(
    P2: np.ndarray, P3: np.ndarray, T_rect0_velo: np.ndarray, width: int, height: int, source: str,
) -> StereoCalib:
    K = P2[:, :3].copy()
    if abs(K[2, 2] - 1.0) > 1e-9 or not np.allclose(P3[:, :3], K, atol=1e-6):
        msg = f'{source}: P2 and P3 are not rectified projections with one shared K'
        raise CalibrationError(msg)
    t2 = _camera_offset(P2)
    t3 = _camera_offset(P3)
    baseline = float(t2[0] - t3[0])
    if baseline <= 0:
        msg = f'{source}: right camera is not to the right of the left one (baseline {baseline:.4f} m)'
        raise CalibrationError(msg)
    T_cam_rect0 = np.eye(4)
    T_cam_rect0[:3, 3] = t2
    camera = CameraModel(K, width, height, baseline)
    return StereoCalib(camera, T_cam_rect0 @ T_rect0_velo, np.linalg.inv(T_cam_rect0), P2, P3)


def _read_key_values(path: Path) -> dict[str, np.ndarray]:
    try:
        text = Path(path).read_text()
    except OSError as err:
        msg = f'{path}: cannot read calibration file ({err.strerror or err})'
        raise CalibrationError(msg) from None
    except UnicodeDecodeError:
        msg = f'{path}: not a text calibration file (it holds binary data)'
        raise CalibrationError(msg) from None
    values: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(':')
        if not sep:
            msg = f'{path}:{lineno}: expected "KEY: numbers", got {line[:60]!r}'
            raise CalibrationError(msg)
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            # calib_cam_to_cam.txt has a non-numeric calib_time line; keep only numbers.
            continue
    return values


def _matrix(values: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    if key not in values:
        msg = f'{path}: missing {key}'
        raise CalibrationError(msg)
    arr = values[key]
    if arr.size != shape[0] * shape[1] or not np.all(np.isfinite(arr)):
        msg = f'{path}: {key} must hold {shape[0] * shape[1]} finite numbers, got {arr.size}'
        raise CalibrationError(msg)
    return arr.reshape(shape)


def read_kitti_odometry_calib(path: str | Path, image_size: tuple[int, int]) -> StereoCalib:
    """Read a KITTI odometry ``calib.txt`` (P0..P3, Tr).

    Args:
        path: the sequence's calib.txt.
        image_size: (width, height) of the colour images (calib.txt does not hold it).
    """
    path = Path(path)
    values = _read_key_values(path)
    P2 = _matrix(values, 'P2', (3, 4), path)
    P3 = _matrix(values, 'P3', (3, 4), path)
    Tr = np.eye(4)
    Tr[:3] = _matrix(values, 'Tr', (3, 4), path)
    return _stereo_from_projections(P2, P3, Tr, image_size[0], image_size[1], str(path))


def read_kitti_rig_mount(path: str | Path) -> np.ndarray | None:
    """float64 [4, 4] cam0 optical -> base_link of a calib.txt's ``T_base_cam0`` line, None without one."""
    path = Path(path)
    values = _read_key_values(path)
    if 'T_base_cam0' not in values:
        return None
    T = np.eye(4)
    T[:3] = _matrix(values, 'T_base_cam0', (3, 4), path)
    try:
        CameraMount(T)  # a rigid transform that gives a heading
    except CalibrationError as err:
        msg = f'{path}: T_base_cam0: {err}'
        raise CalibrationError(msg) from None
    return T


def read_kitti_raw_calib(cam_to_cam: str | Path, velo_to_cam: str | Path) -> StereoCalib:
    """Read KITTI raw ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``."""
    cam_to_cam, velo_to_cam = Path(cam_to_cam), Path(velo_to_cam)
    cc = _read_key_values(cam_to_cam)
    vc = _read_key_values(velo_to_cam)
    P2 = _matrix(cc, 'P_rect_02', (3, 4), cam_to_cam)
    P3 = _matrix(cc, 'P_rect_03', (3, 4), cam_to_cam)
    size = _matrix(cc, 'S_rect_02', (1, 2), cam_to_cam)[0]
    R_rect = np.eye(4)
    R_rect[:3, :3] = _matrix(cc, 'R_rect_00', (3, 3), cam_to_cam)
    T_cam0_velo = np.eye(4)
    T_cam0_velo[:3, :3] = _matrix(vc, 'R', (3, 3), velo_to_cam)
    T_cam0_velo[:3, 3] = _matrix(vc, 'T', (3, 1), velo_to_cam)[:, 0]
    return _stereo_from_projections(
        P2, P3, R_rect @ T_cam0_velo, round(size[0]), round(size[1]), str(cam_to_cam),
    )


def camera_from_camera_info(
    k: np.ndarray | list[float],
    p: np.ndarray | list[float],
    width: int,
    height: int,
    right_p: np.ndarray | list[float] | None = None,
) -> CameraModel:
    """A camera from the numeric fields of a CameraInfo (and the right camera's for stereo).

    Rectified images are described by P, so K is taken from P's left 3x3; ``k`` is only
    checked. The baseline comes from the right camera's ``P[0, 3] = Tx = -fx * B``
    (ROS convention, with the left camera's Tx = 0).
    """
    P = np.asarray(p, dtype=np.float64).reshape(-1)
    if P.size != 12:
        msg = f'CameraInfo.p must hold 12 numbers, got {P.size}'
        raise CalibrationError(msg)
    P = P.reshape(3, 4)
    K = P[:, :3].copy()
    if not np.any(K):
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    baseline = 0.0
    if right_p is not None:
        Pr = np.asarray(right_p, dtype=np.float64).reshape(-1)
        if Pr.size != 12:
            msg = f'right CameraInfo.p must hold 12 numbers, got {Pr.size}'
            raise CalibrationError(msg)
        Pr = Pr.reshape(3, 4)
        fx = Pr[0, 0]
        if fx <= 0:
            msg = f'right CameraInfo.p has a non-positive fx ({fx})'
            raise CalibrationError(msg)
        baseline = (P[0, 3] - Pr[0, 3]) / fx
        if baseline <= 0:
            msg = (f'right CameraInfo.p Tx={Pr[0, 3]:.3f} gives a non-positive baseline {baseline:.4f} m '
                   '(expected Tx = -fx * B)')
            raise CalibrationError(msg)
    return CameraModel(K, width, height, baseline)
