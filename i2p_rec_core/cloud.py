"""Depth maps and LiDAR scans -> points in the BEV frame (x right, y forward, z up), and crops.

Back-projection is the paper's eq. 2: ``X_bev = R^-1 (K^-1 [u d, v d, d]^T - t)``, written
here with ``T_bev_cam`` (see :mod:`i2p_rec_core.calib`). LiDAR points go into the same frame
through the Velodyne->camera extrinsics, so a stereo cloud and the scan of one frame overlap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from .bev import BevConfig
from .calib import CameraModel
from .errors import ConfigError

__all__ = [
    'DEPTH_GROUND',
    'LIDAR_GROUND',
    'TRAINING_LIDAR_EDGE_DEG',
    'CropMode',
    'GroundFit',
    'backproject',
    'below_ceiling',
    'bev_view_transform',
    'crop_frustum',
    'crop_window',
    'cut_depth',
    'cut_depth_ground',
    'cut_lidar_ground',
    'depth_to_points',
    'depth_window_xy',
    'depth_window_xyz',
    'follow_lidar_edge',
    'ground_plane',
    'lidar_points',
    'lidar_upper_edge',
    'lidar_view_points',
    'points_to_camera',
    'project',
    'transform',
    'visible_points',
]

#: the z-buffer pixel of :func:`visible_points`, in degrees: a little finer than a 64-beam LiDAR's 0.4 deg between
#: rings (much finer lets hidden points show through the gaps between rings). Chosen on validation town 77 from
#: 0.16-0.64 deg (docs/design.md, "Views that see what a camera there would see").
VISIBLE_PIXEL_DEG = 0.32
#: a point is hidden when it lies more than this share of the nearest depth in its pixel behind it ...
VISIBLE_TOLERANCE = 0.10
#: ... plus this many metres
VISIBLE_MARGIN_M = 0.3


@dataclass(frozen=True)
class GroundFit:
    """How a cloud's ground plane is fitted (:func:`ground_plane`): each cell's ``quantile`` of height, over every
    ``stride``-th point."""

    quantile: float
    stride: int


#: The ground plane of a window with a ground cut (:func:`ground_plane`, ``BevConfig.ground_cut``): the points
#: that may be ground lie at least this far below the camera (z up, metres): a car camera sits about 1.65 m above the
#: road, and a metre is left for the road's slope and the camera's pitch over the window's 50 m.
GROUND_BELOW_Z = -0.6
#: the plane is fitted to one height per cell of this side (metres) ...
GROUND_CELL_M = 2.0
#: ... the cell's lowest LiDAR point (a LiDAR return lies on the surface it hit) or the 10th percentile of a depth
#: cloud's points (stereo points scatter below the surface as well as above it); a depth cloud's plane is fitted
#: to every 4th of its points (in their order): a stereo frame gives some 200,000 below the camera, hundreds a
#: cell, and the fit of all of them would be a query's slowest step
LIDAR_GROUND = GroundFit(quantile=0.0, stride=1)
DEPTH_GROUND = GroundFit(quantile=0.1, stride=4)
#: least squares, then the cells more than this far from the plane are dropped and it is fitted again, this often
GROUND_INLIER_M = 0.3
GROUND_ROUNDS = 4


class CropMode(StrEnum):
    """How the LiDAR scan is cut to what the camera can see."""

    #: the paper's window crop only (LiDAR keeps its 360 deg view inside the window)
    WINDOW = 'window'
    #: window crop plus the camera's view frustum: both modalities see the same cone (default)
    FRUSTUM = 'frustum'


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to float [N, 3] points (float64 result).

    Written coordinate by coordinate rather than ``points @ R.T``: a 3x3 GEMM over 10^5 points goes through
    multi-threaded BLAS, which on a loaded 2-core machine costs 10x more than the arithmetic.
    """
    p = np.asarray(points, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    cols = (p[:, 0], p[:, 1], p[:, 2])
    out = np.empty((len(p), 3))
    for j in range(3):
        out[:, j] = _coordinate(T, j, cols)
    return out


def _coordinate(T: np.ndarray, j: int, cols) -> np.ndarray:
    """float64 coordinate ``j`` of ``T`` applied to points given as their three coordinate arrays, summed in one
    fixed order (``x R_j0 + y R_j1 + z R_j2 + t_j``), so every path through here gives the same numbers."""
    out = cols[0] * T[j, 0]
    out += cols[1] * T[j, 1]
    out += cols[2] * T[j, 2]
    out += T[j, 3]
    return out


def _directions(u: np.ndarray, v: np.ndarray, camera: CameraModel) -> np.ndarray:
    """float64 [..., 3] BEV-frame direction ``R K^-1 [u, v, 1]`` of pixels (u, v): the point at unit depth,
    less the camera centre. The one place eq. 2's ``K^-1`` and ``R`` are applied."""
    cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(np.shape(u))], axis=-1)
    return cam @ camera.T_bev_cam[:3, :3].T


def backproject(u: np.ndarray, v: np.ndarray, depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """float64 [N, 3] BEV-frame points of pixels (u, v) at depths d (paper eq. 2): ``R K^-1 [u d, v d, d] + t``.

    For any pixel coordinates; :func:`depth_to_points` and :func:`depth_window_xy` are the same formula
    over a whole depth map, through per-pixel rays cached per camera.
    """
    z = np.asarray(depth, dtype=np.float64)[:, None]
    return _directions(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64), camera) * z \
        + camera.T_bev_cam[:3, 3]


def project(points_bev: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of :func:`backproject`: float64 (u, v, depth) of BEV-frame points."""
    p = points_to_camera(points_bev, camera)
    return camera.fx * p[:, 0] / p[:, 2] + camera.cx, camera.fy * p[:, 1] / p[:, 2] + camera.cy, p[:, 2]


_RAY_CACHE: dict[tuple, np.ndarray] = {}


def _pixel_rays(camera: CameraModel) -> np.ndarray:
    """float32 [3, H, W]: :func:`_directions` of every pixel, each component contiguous; cached per camera
    (the oldest of 8 entries goes first), because every query frame needs them."""
    key = (camera.K.tobytes(), camera.width, camera.height, camera.T_bev_cam.tobytes())
    rays = _RAY_CACHE.get(key)
    if rays is None:
        v, u = np.mgrid[0:camera.height, 0:camera.width]
        rays = np.ascontiguousarray(np.moveaxis(_directions(u, v, camera).astype(np.float32), -1, 0))
        if len(_RAY_CACHE) >= 8:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = rays
    return rays


def depth_to_points(depth: np.ndarray, camera: CameraModel, stride: int = 1) -> np.ndarray:
    """float32 [N, 3] BEV-frame points of every valid (> 0) depth pixel (every ``stride``-th), row-major order.

    :func:`backproject` of the valid pixels (to float32 precision), computed as ``ray(u, v) * d + t``.
    """
    d = np.ascontiguousarray(depth[::stride, ::stride]).ravel()
    idx = np.flatnonzero(d > 0)
    rays = _pixel_rays(camera)[:, ::stride, ::stride].reshape(3, -1)
    pts = np.ascontiguousarray(rays[:, idx].T)
    pts *= d[idx, None]
    pts += camera.T_bev_cam[:3, 3].astype(np.float32)
    return pts


def depth_window_xy(depth: np.ndarray, camera: CameraModel, config: BevConfig) -> tuple[np.ndarray, np.ndarray]:
    """float32 x and y [N] of the valid depth pixels whose point lies inside the BEV window.

    Exactly ``crop_window(depth_to_points(depth, camera), config)[:, :2]`` (same float32 arithmetic,
    same order, the same ground cut and ceiling), computed per component on the whole image instead of gathering
    [N, 3] points first: ~6x faster on a 1226x370 frame, and this runs on every query. It is :func:`cut_depth` of
    :func:`depth_window_xyz`.
    """
    return cut_depth(*depth_window_xyz(depth, camera, config), config)


def depth_window_xyz(depth: np.ndarray, camera: CameraModel, config: BevConfig, columns: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float32 x, y and z [N] of the valid depth pixels whose point lies inside the BEV window's bounds, before any
    ground cut or ceiling (windows that differ only in those share it: :func:`cut_depth`). ``columns``: only the
    image's leftmost ``columns`` columns (the same values as those pixels' points of the whole image)."""
    d = np.asarray(depth, dtype=np.float32)
    rays = _pixel_rays(camera)
    if columns is not None:
        d, rays = d[:, :columns], rays[:, :, :columns]
    t = camera.T_bev_cam[:3, 3].astype(np.float32)
    x = rays[0] * d
    x += t[0]
    y = rays[1] * d
    y += t[1]
    z = rays[2] * d
    z += t[2]
    keep = d > 0
    keep &= x >= config.x_min
    keep &= x < config.x_max
    keep &= y >= config.y_min
    keep &= y < config.y_max
    keep &= z >= config.z_min
    keep &= z < config.z_max
    return x[keep], y[keep], z[keep]


def cut_depth_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, config: BevConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """x and y of a depth cloud's window points (:func:`depth_window_xyz`) more than the window's ``ground_cut``
    above their ground plane (:func:`ground_plane`, fitted as to a depth cloud); all of them without a cut."""
    if config.ground_cut is None:
        return x, y
    above = _above_ground(x, y, z, config.ground_cut, DEPTH_GROUND)
    return x[above], y[above]


def below_ceiling(x: np.ndarray, y: np.ndarray, z: np.ndarray, config: BevConfig) -> np.ndarray:
    """bool [N]: the points at most the window's ``ceiling_deg`` above the horizontal seen from its
    ``ceiling_origin`` (all of them without a ceiling): what a LiDAR there, whose upper beam points that far up,
    could see of a depth cloud. The synthetic towns' LiDAR has its upper beam at +2.0 deg (the HDL-64E's data
    sheet); KITTI's, seen in the level camera frame, reaches about 4.3 deg (:func:`lidar_upper_edge`)."""
    if config.ceiling_deg is None:
        return np.ones(len(z), dtype=bool)
    ox, oy, oz = (np.float32(v) for v in config.ceiling_origin)
    tan = np.float32(math.tan(math.radians(config.ceiling_deg)))
    return (z - oz) <= tan * np.hypot(x - ox, y - oy)


#: degrees: the upper edge of the LiDAR every network here was trained against (the synthetic towns' rigs, +2.0, the
#: HDL-64E's data sheet); a window's ``ceiling_deg`` is set against it and moves with a map's own edge
#: (:func:`follow_lidar_edge`)
TRAINING_LIDAR_EDGE_DEG = 2.0


def lidar_upper_edge(points: np.ndarray, config: BevConfig, min_range_m: float = 5.0) -> float | None:
    """Degrees: where a LiDAR scan's points end upwards, seen from the window's ``ceiling_origin`` in the BEV frame:
    the 99.9th percentile of the elevation of its points (float [N, >=3], BEV frame) inside the window's bounds at
    ``min_range_m`` or more of horizontal range (nearer, the ground's steep angles say nothing of the upper beam);
    None when it has none there."""
    x, y, z = crop_window(np.asarray(points, dtype=np.float64)[:, :3], config.bounds).T
    ox, oy, oz = config.ceiling_origin
    r = np.hypot(x - ox, y - oy)
    far = r >= min_range_m
    if not far.any():
        return None
    return float(np.degrees(np.percentile(np.arctan2(z[far] - oz, r[far]), 99.9)))


def follow_lidar_edge(config: BevConfig, edge_deg: float | None) -> BevConfig:
    """The window with its ceiling moved to a map whose LiDAR ends at ``edge_deg`` (its upper edge, recorded by
    build-map): ``ceiling_deg`` less :data:`TRAINING_LIDAR_EDGE_DEG` plus the edge, the same margin above what that
    LiDAR could see. A window without a ceiling, or a map without an edge (None), is kept as it is."""
    if config.ceiling_deg is None or edge_deg is None:
        return config
    return replace(config, ceiling_deg=round(config.ceiling_deg - TRAINING_LIDAR_EDGE_DEG + float(edge_deg), 6))


def cut_depth(x: np.ndarray, y: np.ndarray, z: np.ndarray, config: BevConfig) -> tuple[np.ndarray, np.ndarray]:
    """x and y of a depth cloud's window points (:func:`depth_window_xyz`) that the window keeps: below its ceiling
    (:func:`below_ceiling`) and more than its ``ground_cut`` above their ground plane (:func:`cut_depth_ground`)."""
    if config.ceiling_deg is not None:
        keep = below_ceiling(x, y, z, config)
        x, y, z = x[keep], y[keep], z[keep]
    return cut_depth_ground(x, y, z, config)


def points_to_camera(points_bev: np.ndarray, camera: CameraModel) -> np.ndarray:
    """BEV-frame points back into the camera's optical frame (float64 [N, 3])."""
    return transform(np.linalg.inv(camera.T_bev_cam), points_bev.astype(np.float64))


def bev_view_transform(view_yaw: float = 0.0, view_left_m: float = 0.0) -> np.ndarray:
    """float64 [4, 4] BEV frame -> the BEV frame of a camera moved ``view_left_m`` metres to the left and turned
    ``view_yaw`` radians to the left about its vertical (a view of a 360 deg LiDAR scan the camera did not face).

    The BEV frame is x right, y forward, z up: a camera moved left (-x) sees every point further right."""
    c, s = np.cos(view_yaw), np.sin(view_yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, s], [-s, c]]
    T[:2, 3] = T[:2, :2] @ [view_left_m, 0.0]
    return T


def crop_window(points: np.ndarray, config: BevConfig, ground: GroundFit = DEPTH_GROUND) -> np.ndarray:
    """Points of a depth cloud (or any cloud a query gives) inside the BEV window ``[x_min, x_max) x [y_min, y_max)
    x [z_min, z_max)`` and below its ceiling (:func:`below_ceiling`); with the window's ``ground_cut``, only those of
    them more than that high above their ground plane (:func:`ground_plane`, fitted as ``ground`` says: as to a depth
    cloud by default). The LiDAR's crops (:func:`lidar_points`) do not pass here: they have no ceiling."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    keep = ((x >= config.x_min) & (x < config.x_max) & (y >= config.y_min) & (y < config.y_max)
            & (z >= config.z_min) & (z < config.z_max))
    if config.ceiling_deg is not None:
        keep &= below_ceiling(x, y, z, config)
    inside = points[keep]
    if config.ground_cut is None:
        return inside
    return inside[_above_ground(inside[:, 0], inside[:, 1], inside[:, 2], config.ground_cut, ground)]


def ground_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray, quantile: float) -> tuple[float, float, float] | None:
    """(a, b, c) of the ground plane ``z = a + b x + c y`` fitted to BEV-frame points, or None when too little of
    the cloud can be ground to fit one (fewer than 50 points below :data:`GROUND_BELOW_Z`, or 10 cells).

    The fit: the points below ``GROUND_BELOW_Z`` binned in :data:`GROUND_CELL_M` cells; each cell of 3 or more
    gives one point (its points' mean x and y, the ``quantile`` of their z, numpy's linear quantile); a plane
    ``z = a + b x + c y`` by least squares over those, then :data:`GROUND_ROUNDS` rounds that refit to the cells
    within :data:`GROUND_INLIER_M` of the last plane (a round left with fewer than 10 keeps the last plane). A
    real road is not flat in the camera's frame: in a KITTI scan its lowest points rise from -1.62 m near the
    camera to -0.98 m 40-50 m ahead; a flat cut keeps the far ground (docs/design.md, "The same, with the ground
    cut relative to a plane")."""
    low = np.flatnonzero(np.asarray(z) < GROUND_BELOW_Z)
    if len(low) < 50:
        return None
    lx, ly, lz = (np.asarray(c)[low].astype(np.float64) for c in (x, y, z))
    ix, iy = np.floor(lx / GROUND_CELL_M).astype(np.int64), np.floor(ly / GROUND_CELL_M).astype(np.int64)
    ix -= ix.min()
    iy -= iy.min()
    key = ix * (int(iy.max()) + 1) + iy
    # The heights sorted by cell, then by height within the cell, in one sort of ``cell x span + height offset``
    # (span exceeds the heights' range, so no two cells mix; equal heights give one quantile in either order).
    span = float(lz.max() - lz.min()) + 1.0
    zs = lz[np.argsort(key * span + (lz - lz.min()))]
    counts = np.bincount(key)
    sx, sy = np.bincount(key, weights=lx), np.bincount(key, weights=ly)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    full = counts >= 3
    starts, counts = starts[full], counts[full]
    if len(starts) < 10:
        return None
    pos = quantile * (counts - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, counts - 1)
    gz = zs[starts + lo] + (pos - lo) * (zs[starts + hi] - zs[starts + lo])
    gx, gy = sx[full] / counts, sy[full] / counts
    keep = np.ones(len(gz), dtype=bool)
    for _ in range(GROUND_ROUNDS):
        A = np.stack([np.ones(int(keep.sum())), gx[keep], gy[keep]], axis=1)
        coef = np.linalg.lstsq(A, gz[keep], rcond=None)[0]
        keep = np.abs(gz - (coef[0] + coef[1] * gx + coef[2] * gy)) < GROUND_INLIER_M
        if keep.sum() < 10:
            break
    return float(coef[0]), float(coef[1]), float(coef[2])


def _above_ground(x, y, z, cut: float, ground: GroundFit) -> np.ndarray:
    """bool [N]: the points more than ``cut`` metres above the ground plane fitted to them as ``ground`` says (all
    of them when none fits)."""
    k = ground.stride
    plane = ground_plane(x[::k], y[::k], z[::k], ground.quantile)
    if plane is None:
        return np.ones(len(z), dtype=bool)
    a, b, c = plane
    return z - (a + b * x + c * y) > cut


def crop_frustum(points_bev: np.ndarray, camera: CameraModel, min_depth: float = 0.1) -> np.ndarray:
    """Points that project inside the camera image (in front of it, within its width and height)."""
    p = np.asarray(points_bev, dtype=np.float64)
    return points_bev[_in_frustum((p[:, 0], p[:, 1], p[:, 2]), camera, min_depth)]


def _in_frustum(cols, camera: CameraModel, min_depth: float = 0.1) -> np.ndarray:
    """Indices of the float64 BEV-frame points (their three coordinate arrays) that project inside the image:
    the depth first, the image coordinates only for the points in front."""
    T = np.linalg.inv(camera.T_bev_cam)
    z = _coordinate(T, 2, cols)
    front = np.flatnonzero(z > min_depth)
    sub = [c[front] for c in cols]
    zf = z[front]
    u = camera.fx * _coordinate(T, 0, sub) / zf + camera.cx
    v = camera.fy * _coordinate(T, 1, sub) / zf + camera.cy
    return front[(u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)]


def visible_points(points_bev: np.ndarray, camera: CameraModel, pixel_deg: float = VISIBLE_PIXEL_DEG,
                   tolerance: float = VISIBLE_TOLERANCE, margin_m: float = VISIBLE_MARGIN_M) -> np.ndarray:
    """The BEV-frame points a camera would see: those not hidden behind a nearer point of the same z-buffer pixel.

    A view of a LiDAR scan from a place the LiDAR was not (:func:`bev_view_transform`, the rear view from the next
    lane) holds points the LiDAR saw round obstacles that stand between them and that place; a camera there, and
    so a stereo query, sees first surfaces only. The z-buffer is the camera's image at ``pixel_deg`` a pixel
    (whatever its resolution); a point in it is kept when its depth is at most ``(1 + tolerance) * nearest +
    margin_m``. Points behind the camera or outside its image are left as they are (the frustum crop decides
    those).

    Args:
        points_bev: float [N, 3] points in the camera's BEV frame.
    Returns:
        the kept rows of ``points_bev``, in order.
    """
    pts = np.asarray(points_bev)
    if not (pixel_deg > 0 and tolerance >= 0 and margin_m >= 0):
        msg = (f'visible points: the pixel must be > 0 deg, the tolerance and margin >= 0; got {pixel_deg}, '
               f'{tolerance}, {margin_m}')
        raise ConfigError(msg)
    if len(pts) == 0:
        return points_bev
    p = points_to_camera(pts[:, :3], camera)
    z = p[:, 2]
    scale = 1.0 / (camera.fx * np.radians(pixel_deg))  # z-buffer pixels per image pixel
    w, h = max(int(np.ceil(camera.width * scale)), 1), max(int(np.ceil(camera.height * scale)), 1)
    keep = np.ones(len(pts), dtype=bool)
    front = np.flatnonzero(z > 1e-3)
    zf = z[front]
    u = np.floor((camera.fx * p[front, 0] / zf + camera.cx) * scale)
    v = np.floor((camera.fy * p[front, 1] / zf + camera.cy) * scale)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    front, zf = front[inside], zf[inside]
    pixel = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
    nearest = np.full(h * w, np.inf)
    np.minimum.at(nearest, pixel, zf)
    keep[front] = zf <= nearest[pixel] * (1.0 + tolerance) + margin_m
    return points_bev[keep]


def lidar_points(
    scan: np.ndarray,
    T_bev_velo: np.ndarray,
    config: BevConfig,
    camera: CameraModel | None = None,
    crop: CropMode | str = CropMode.FRUSTUM,
) -> np.ndarray:
    """float32 [N, 3] LiDAR points in the BEV frame, cropped like the camera cloud.

    Args:
        scan: float [N, >=3] Velodyne points (x, y, z, ...).
        T_bev_velo: Velodyne -> BEV frame.
        camera: needed for the frustum crop.
        crop: ``window`` or ``frustum``.

    A window with a ``ground_cut`` keeps the points above the ground plane fitted to what the crops leave
    (:func:`ground_plane`, each cell's lowest point).
    """
    pts = _lidar_points(scan, T_bev_velo, config, camera, crop)
    return pts if config.ground_cut is None else cut_lidar_ground(pts, config)


def _lidar_points(scan, T_bev_velo, config: BevConfig, camera, crop) -> np.ndarray:
    """:func:`lidar_points` before the window's ground cut."""
    crop = CropMode(crop)
    if crop is CropMode.FRUSTUM and camera is None:
        msg = 'the frustum crop needs the camera model'
        raise ConfigError(msg)
    cols = _window_points(scan, T_bev_velo, config)
    if crop is CropMode.FRUSTUM:
        keep = _in_frustum(cols, camera)
        cols = [c[keep] for c in cols]
    return np.stack(cols, axis=1).astype(np.float32)


def cut_lidar_ground(pts: np.ndarray, config: BevConfig) -> np.ndarray:
    """The LiDAR points (BEV frame, already cropped) more than the window's ``ground_cut`` above their ground
    plane (:func:`ground_plane`, each cell's lowest point); all of them for a window without a cut."""
    if config.ground_cut is None:
        return pts
    return pts[_above_ground(pts[:, 0], pts[:, 1], pts[:, 2], config.ground_cut, LIDAR_GROUND)]


def lidar_view_points(
    scan: np.ndarray,
    T_bev_velo: np.ndarray,
    config: BevConfig,
    camera: CameraModel | None = None,
    crop: CropMode | str = CropMode.FRUSTUM,
    view_yaw: float = 0.0,
    view_left_m: float = 0.0,
    seen: bool = True,
) -> np.ndarray:
    """float32 [N, 3] :func:`lidar_points` in the BEV frame of a camera moved ``view_left_m`` metres to the left and
    turned ``view_yaw`` radians to the left (:func:`bev_view_transform`; both 0 = the camera's own view). A moved or
    turned view with ``seen`` keeps only the points a camera there would see (:func:`visible_points`)."""
    if not (view_yaw or view_left_m):
        return lidar_points(scan, T_bev_velo, config, camera, crop)
    pts = _lidar_points(scan, bev_view_transform(view_yaw, view_left_m) @ T_bev_velo, config, camera, crop)
    if seen:
        if camera is None:
            msg = 'a view that keeps what a camera there would see needs the camera model'
            raise ConfigError(msg)
        pts = visible_points(pts, camera)
    # the ground of what the view's camera would see, fitted after the culling (as the query's)
    return pts if config.ground_cut is None else cut_lidar_ground(pts, config)


def _window_points(scan: np.ndarray, T: np.ndarray, config: BevConfig) -> list[np.ndarray]:
    """The float64 x, y, z of ``crop_window(transform(T, scan[:, :3]), config)``, the same numbers with less
    work: the forward coordinate first, for every point, and the other two only for the points inside the
    window's depth range (about half of a 360 deg scan)."""
    s = np.asarray(scan)
    cols = [np.asarray(s[:, k], dtype=np.float64) for k in range(3)]
    T = np.asarray(T, dtype=np.float64)
    y = _coordinate(T, 1, cols)
    near = np.flatnonzero((y >= config.y_min) & (y < config.y_max))
    sub = [c[near] for c in cols]
    x, z = _coordinate(T, 0, sub), _coordinate(T, 2, sub)
    keep = np.flatnonzero((x >= config.x_min) & (x < config.x_max) & (z >= config.z_min) & (z < config.z_max))
    return [x[keep], y[near[keep]], z[keep]]
