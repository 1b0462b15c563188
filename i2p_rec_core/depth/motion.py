"""Motion stereo: metric depth from one moving camera and its ego-motion, no learning.

A camera that moves is a stereo rig over time: the ego-motion between the current frame and a past one
(wheel / visual / inertial odometry, ``nav_msgs/Odometry`` in the node, the sequence's poses with noise added
in evaluation) is a metric baseline. :class:`MotionStereoDepth` keeps the last frames it saw with their poses
and, for a new frame, sweeps fronto-parallel planes of the current camera through the chosen past frames
(uniform in inverse depth, ``near_m``..``far_m``): each plane is a homography ``K (R + t n^T / d) K^-1``; the
past image warped by it is compared with the current one (truncated absolute difference of local-mean-removed
grey images, box-aggregated), and every pixel takes the plane of least cost, refined to sub-plane depth.

Pixels are left empty (0) where the answer cannot be trusted: where the sweep moves the pixel less than
``min_sweep_px`` in every past frame (near the focus of expansion of a forward-driving car, or for a small
baseline), where the best plane is not clearly better than every plane 3 or more steps from it
(``uniqueness``), and at the sweep's ends. With no usable past frame (the first frame, standing still, no pose,
a gap or a clock jump in the stream) the frame goes to ``fallback`` (the learned mono network) when one is
given, else its depth is empty and the Localizer refuses it as carrying no place.

Poses are ``T_odom_cam``: float [4, 4], the camera's optical frame (x right, y down, z forward) -> any fixed
odometry frame; only the motion between nearby frames is used, so odometry drift does not matter, its
short-term error does (:class:`OdometryNoise` is the model evaluations add, docs/depth_backends.md).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..calib import CameraModel
from ..errors import ConfigError, DepthError
from .base import DepthEstimator, check_depth, check_pair

__all__ = ['MotionStereoConfig', 'MotionStereoDepth', 'OdometryNoise', 'noisy_odometry']


@dataclass(frozen=True)
class MotionStereoConfig:
    """How :class:`MotionStereoDepth` matches (defaults: docs/design.md, "Motion stereo")."""

    #: match on the image resized to this width (when wider): 616x186 for a 1226x370 KITTI image; the sweep's
    #: time grows with the pixels matched
    match_width: int = 616
    #: fronto-parallel planes, uniform in inverse depth from near_m to far_m
    planes: int = 48
    near_m: float = 4.0
    far_m: float = 60.0
    #: box window of the cost aggregation, pixels at matching resolution (odd)
    window: int = 9
    #: per-pixel cost cap (grey levels): occlusions and out-of-view pixels cost this much, not more
    truncate: float = 30.0
    #: best cost / best cost 3+ planes away must be below this for a pixel to keep its depth
    uniqueness: float = 0.8
    #: past frames matched against (nearest first among those usable)
    sources: int = 2
    #: a past frame is usable when the camera moved between min_ and max_baseline_m since it
    min_baseline_m: float = 0.3
    max_baseline_m: float = 6.0
    #: and it is at most this old
    max_age_s: float = 1.0
    #: pixels whose sweep (near plane to far plane) moves them less than this in every past frame stay empty
    min_sweep_px: float = 4.0
    #: refine each motion from the images (tracked corners, essential matrix): the odometry then gives only the
    #: baseline's length; a refinement further than max_refine_deg from the odometry (rotation, or direction
    #: of travel) is not believed
    refine: bool = True
    max_refine_deg: float = 5.0

    def __post_init__(self) -> None:
        checks = [
            (isinstance(self.match_width, int) and self.match_width >= 64, 'match_width must be an integer >= 64'),
            (isinstance(self.planes, int) and 8 <= self.planes <= 256, 'planes must be an integer 8..256'),
            (0 < self.near_m < self.far_m, 'need 0 < near_m < far_m'),
            (isinstance(self.window, int) and self.window >= 3 and self.window % 2 == 1,
             'window must be an odd integer >= 3'),
            (self.truncate > 0, 'truncate must be > 0'),
            (0 < self.uniqueness <= 1, 'uniqueness must be in (0, 1]'),
            (isinstance(self.sources, int) and 1 <= self.sources <= 8, 'sources must be an integer 1..8'),
            (0 < self.min_baseline_m < self.max_baseline_m, 'need 0 < min_baseline_m < max_baseline_m'),
            (self.max_age_s > 0, 'max_age_s must be > 0'),
            (self.min_sweep_px >= 0, 'min_sweep_px must be >= 0'),
        ]
        for ok, what in checks:
            if not ok:
                msg = f'motion stereo config: {what} ({self})'
                raise ConfigError(msg)


@dataclass
class _Past:
    stamp: float
    pose: np.ndarray  # T_odom_cam
    grey: np.ndarray  # float32, matching resolution, local mean removed


def _check_pose(pose, what: str = 'pose') -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        msg = f'motion stereo: {what} must be a finite 4x4 T_odom_cam, got shape {T.shape}'
        raise DepthError(msg)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or not np.allclose(T[3], [0, 0, 0, 1]):
        msg = f'motion stereo: {what} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)'
        raise DepthError(msg)
    return T


class MotionStereoDepth:
    """Depth of a mono camera from its motion; one instance per camera stream (it keeps the stream's past).

    Call :meth:`estimate` with each frame's pose and stamp, in order (a frame that is not to be localized can be
    given to :meth:`observe`, which only remembers it). ``last_source`` says what the last estimate used:
    ``'motion'`` (with ``last_baselines_m``), ``'fallback'`` or ``'none'`` (empty depth).
    """

    needs_right = False
    #: the Localizer passes the query's pose and stamp to estimate()
    needs_motion = True

    def __init__(self, config: MotionStereoConfig | None = None, fallback: DepthEstimator | None = None) -> None:
        self.config = config or MotionStereoConfig()
        if fallback is not None and (fallback.needs_right or getattr(fallback, 'needs_motion', False)):
            msg = 'motion stereo: the fallback must be a single-image mono estimator'
            raise ConfigError(msg)
        self.fallback = fallback
        self.last_source = 'none'
        self.last_baselines_m: tuple[float, ...] = ()
        self._past: deque[_Past] = deque()
        self._size: tuple[int, int] | None = None
        self._K: np.ndarray | None = None

    # -- the stream ------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the past frames (a new stream, a relocalization of the odometry)."""
        self._past.clear()

    def observe(self, left: np.ndarray, camera: CameraModel, pose, stamp: float) -> None:
        """Remember a frame (its pose ``T_odom_cam`` and time in seconds) without estimating its depth."""
        check_pair(left, None, camera, stereo=False)
        self._remember(self._prepare(left, camera), _check_pose(pose), float(stamp))

    def estimate(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel, *,
                 pose=None, stamp: float | None = None) -> np.ndarray:
        """float32 [H, W] depth of ``left`` (0 where unknown), from the past frames; then remembers ``left``.

        ``pose``: the camera's ``T_odom_cam`` at this frame; ``stamp``: its time in seconds. Without them
        (or without a usable past frame) the fallback answers, or the depth is empty.
        """
        check_pair(left, None, camera, stereo=False)
        self.last_baselines_m = ()
        if pose is None or stamp is None:
            return self._fall_back(left, camera)
        T = _check_pose(pose)
        stamp = float(stamp)
        grey = self._prepare(left, camera)
        sources = self._sources(T, stamp)
        if sources:
            depth = self._sweep(grey, sources, camera)
            self.last_source = 'motion'
            self.last_baselines_m = tuple(float(np.linalg.norm(T_src_ref[:3, 3])) for _, T_src_ref in sources)
        else:
            depth = self._fall_back(left, camera)
        self._remember(grey, T, stamp)
        return check_depth(depth, (camera.height, camera.width), 'motion stereo')

    # -- internals -------------------------------------------------------------------------------------

    def _fall_back(self, left: np.ndarray, camera: CameraModel) -> np.ndarray:
        if self.fallback is None:
            self.last_source = 'none'
            return np.zeros((camera.height, camera.width), np.float32)
        self.last_source = 'fallback'
        return self.fallback.estimate(left, None, camera)

    def _prepare(self, left: np.ndarray, camera: CameraModel) -> np.ndarray:
        size = (camera.width, camera.height)
        s = min(1.0, self.config.match_width / size[0])
        w, h = max(round(size[0] * s), 16), max(round(size[1] * s), 16)
        sx, sy = w / size[0], h / size[1]
        # pixel centres at integers at both resolutions: u' = (u + 0.5) * sx - 0.5
        K = camera.K.copy()
        K[0] = [K[0, 0] * sx, 0.0, (K[0, 2] + 0.5) * sx - 0.5]
        K[1] = [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5]
        if self._size != size or self._K is None or not np.allclose(self._K, K):
            self.reset()  # another camera (or a resized one): the past frames no longer fit
            self._size, self._K = size, K
        grey = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        grey = grey.astype(np.float32)
        if (w, h) != size:
            grey = cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA)
        # removing the local mean makes the cost blind to exposure changes between frames; uint8 around 128
        # (|difference| > 127 is rare and costs the cap anyway) keeps the sweep in fast integer arithmetic
        zero_mean = grey - cv2.blur(grey, (7, 7))
        return np.clip(zero_mean + 128.0, 0.0, 255.0).astype(np.uint8)

    def _remember(self, grey: np.ndarray, pose: np.ndarray, stamp: float) -> None:
        if self._past and stamp <= self._past[-1].stamp:
            self.reset()  # time went backwards (a bag looped, the clock jumped): the past is not this stream's
        self._past.append(_Past(stamp, pose, grey))
        while self._past and stamp - self._past[0].stamp > self.config.max_age_s:
            self._past.popleft()

    def _sources(self, T: np.ndarray, stamp: float) -> list[tuple[_Past, np.ndarray]]:
        """The past frames to match against, nearest first, each with its odometry motion T_src_ref."""
        cfg = self.config
        chosen = []
        for past in reversed(self._past):
            age = stamp - past.stamp
            if age <= 0 or age > cfg.max_age_s:
                continue
            T_src_ref = np.linalg.inv(past.pose) @ T
            if cfg.min_baseline_m <= np.linalg.norm(T_src_ref[:3, 3]) <= cfg.max_baseline_m:
                chosen.append((past, T_src_ref))
                if len(chosen) == cfg.sources:
                    break
        return chosen

    def _sweep(self, ref: np.ndarray, sources: list[tuple[_Past, np.ndarray]], camera: CameraModel) -> np.ndarray:
        cfg = self.config
        h, w = ref.shape
        K = self._K
        Kinv = np.linalg.inv(K)
        n_p = cfg.planes
        inv = np.linspace(1.0 / cfg.far_m, 1.0 / cfg.near_m, n_p)
        # H(q) = K R K^-1 + K t n^T K^-1 q (n = z axis): each past frame's two terms, once
        terms = []
        corners = cv2.goodFeaturesToTrack(ref, maxCorners=600, qualityLevel=0.01, minDistance=8, blockSize=5) \
            if cfg.refine else None
        for past, T_src_ref in sources:
            if corners is not None and len(corners) >= 40:
                T_src_ref = self._refine(ref, corners, past.grey, T_src_ref)
            A = K @ T_src_ref[:3, :3] @ Kinv
            B = K @ T_src_ref[:3, 3:4] @ Kinv[2:3]
            terms.append((past.grey, A, B))
        # uint8 per-pixel costs (capped at `truncate` per past frame), uint16 window sums: exact integers
        cap = min(round(cfg.truncate), 255 // len(terms))
        cost = np.empty((n_p, h, w), np.uint16)
        below = np.empty((n_p, h, w), np.uint16)  # below[p] = min(cost[:p + 1])
        acc = np.empty((h, w), np.uint8)
        tmp = np.empty((h, w), np.uint8)
        warped = np.empty((h, w), np.uint8)
        best = np.full((h, w), np.iinfo(np.uint16).max, np.uint16)
        best_i = np.zeros((h, w), np.uint8)  # planes <= 256
        better = np.empty((h, w), np.uint8)
        for p, q in enumerate(inv):
            for k, (grey, A, B) in enumerate(terms):
                # out of the past frame's view: border 0, far from any ~128 pixel, so it costs the cap
                cv2.warpPerspective(grey, A + B * q, (w, h), dst=warped, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                cv2.absdiff(warped, ref, dst=tmp)
                cv2.min(tmp, cap, dst=tmp if k else acc)
                if k:
                    cv2.add(acc, tmp, dst=acc)
            c = cost[p]
            cv2.boxFilter(acc, cv2.CV_16U, (cfg.window, cfg.window), dst=c, normalize=False)
            if p:
                cv2.min(below[p - 1], c, dst=below[p])
                cv2.compare(c, best, cv2.CMP_LT, dst=better)  # 255 where plane p is the best so far
                cv2.min(best, c, dst=best)
                best_i[better > 0] = p
            else:
                below[0] = c
                best[...] = c
        # above[p] = min(cost[p:]), walked down
        above = below  # below is no longer needed above the best: reuse its memory after taking what is needed
        band = 3
        flat = np.arange(h * w)
        bi = best_i.reshape(-1).astype(np.int64)
        lower = np.where(bi >= band, below.reshape(n_p, -1)[np.clip(bi - band, 0, None), flat], np.inf)
        above[-1] = cost[-1]
        for p in range(n_p - 2, -1, -1):
            cv2.min(above[p + 1], cost[p], dst=above[p])
        upper = np.where(bi + band < n_p, above.reshape(n_p, -1)[np.clip(bi + band, None, n_p - 1), flat], np.inf)
        second = np.minimum(lower, upper)
        # sub-plane refinement: the parabola through the best plane and its neighbours
        cf = cost.reshape(n_p, -1)
        bm = np.clip(bi, 1, n_p - 2)
        c_m, c_0, c_p = (cf[bm + d, flat].astype(np.float64) for d in (-1, 0, 1))
        den = c_m - 2.0 * c_0 + c_p
        off = np.where(den > 1e-6, 0.5 * (c_m - c_p) / np.maximum(den, 1e-6), 0.0)
        q = inv[bm] + np.clip(off, -1.0, 1.0) * (inv[1] - inv[0])
        ok = (bi > 0) & (bi < n_p - 1) & (best.reshape(-1) < cfg.uniqueness * second)
        ok &= self._sweep_px(terms, inv, w, h).reshape(-1) >= cfg.min_sweep_px
        depth = np.where(ok, 1.0 / q, 0.0).astype(np.float32).reshape(h, w)
        if (w, h) != (camera.width, camera.height):
            depth = cv2.resize(depth, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
        return depth

    def _refine(self, ref: np.ndarray, corners: np.ndarray, src: np.ndarray, T_src_ref: np.ndarray) -> np.ndarray:
        """T_src_ref with its rotation and direction of travel measured in the images, its length the odometry's.

        A 2 cm sideways error of a 1.4 m odometry step turns the direction of travel by 0.8 degrees and a 0.1 degree
        rotation error shifts a far point by half a pixel: both spoil a sweep. Corners tracked from the current
        frame into the past one (pyramidal Lucas-Kanade, kept when tracking back lands within half a pixel) fix
        them: the motion of least robust (Cauchy, 0.5 px) Sampson distance, Gauss-Newton from the odometry's.
        """
        cfg = self.config
        length = float(np.linalg.norm(T_src_ref[:3, 3]))
        lk = {'winSize': (11, 11), 'maxLevel': 3,
              'criteria': (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)}
        there, ok1, _ = cv2.calcOpticalFlowPyrLK(ref, src, corners, None, **lk)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(src, ref, there, None, **lk)
        good = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm((back - corners)[:, 0], axis=1) < 0.5)
        if good.sum() < 40:
            return T_src_ref
        Kinv = np.linalg.inv(self._K)
        a = np.c_[corners[good, 0], np.ones(good.sum())] @ Kinv.T
        b = np.c_[there[good, 0], np.ones(good.sum())] @ Kinv.T
        R, t = _refine_epipolar(a, b, T_src_ref[:3, :3], T_src_ref[:3, 3], float(self._K[0, 0]))
        R_odo, t_odo = T_src_ref[:3, :3], T_src_ref[:3, 3] / max(length, 1e-12)
        turn = np.degrees(np.arccos(np.clip((np.trace(R_odo.T @ R) - 1) / 2, -1, 1)))
        heading = np.degrees(np.arccos(np.clip(t @ t_odo, -1, 1)))
        if not (np.isfinite(turn) and np.isfinite(heading)) or max(turn, heading) > cfg.max_refine_deg:
            return T_src_ref
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, t * length
        return out

    @staticmethod
    def _sweep_px(terms, inv: np.ndarray, w: int, h: int, step: int = 8) -> np.ndarray:
        """float32 [h, w]: the most any past frame moves a pixel between the nearest and the farthest plane
        (computed every ``step`` pixels and interpolated: it varies smoothly over the image)."""
        gw, gh = -(-w // step) + 1, -(-h // step) + 1
        u, v = np.meshgrid(np.arange(gw, dtype=np.float64) * step, np.arange(gh, dtype=np.float64) * step)
        x = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        most = np.zeros(u.size)
        for _, A, B in terms:
            ends = []
            for q in (inv[0], inv[-1]):
                y = (A + B * q) @ x
                with np.errstate(divide='ignore', invalid='ignore'):
                    ends.append(y[:2] / y[2])
            d = np.hypot(*(ends[0] - ends[1]))
            most = np.fmax(most, np.nan_to_num(d, nan=0.0, posinf=0.0))
        grid = most.reshape(gh, gw).astype(np.float32)
        # grid node j sits at pixel j * step: map pixel centres onto it
        mx, my = np.meshgrid(np.arange(w, dtype=np.float32) / step, np.arange(h, dtype=np.float32) / step)
        return cv2.remap(grid, mx, my, cv2.INTER_LINEAR)


def _skew(t: np.ndarray) -> np.ndarray:
    """float [..., 3, 3] cross-product matrices of float [..., 3] vectors."""
    z = np.zeros(t.shape[:-1])
    return np.stack([np.stack([z, -t[..., 2], t[..., 1]], -1), np.stack([t[..., 2], z, -t[..., 0]], -1),
                     np.stack([-t[..., 1], t[..., 0], z], -1)], -2)


def _sampson(E: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float [K, N] Sampson distances (normalised image units) of correspondences a -> b (float [N, 3], z = 1)
    under each of the essential matrices float [K, 3, 3] (b^T E a = 0)."""
    Ea = np.einsum('kij,nj->kni', E, a)
    Etb = np.einsum('kji,nj->kni', E, b)
    num = np.einsum('nj,knj->kn', b, Ea)
    return num / np.sqrt(Ea[..., 0] ** 2 + Ea[..., 1] ** 2 + Etb[..., 0] ** 2 + Etb[..., 1] ** 2 + 1e-18)


def _rotations(r: np.ndarray) -> np.ndarray:
    """float [K, 3, 3] rotation matrices of float [K, 3] rotation vectors (Rodrigues)."""
    theta = np.linalg.norm(r, axis=1)[:, None, None]
    K = _skew(r / np.maximum(theta[:, :, 0], 1e-300))
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def _refine_epipolar(a: np.ndarray, b: np.ndarray, R0: np.ndarray, t0: np.ndarray, focal: float,
                     scale_px: float = 0.5, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(R, unit t) of least Cauchy-weighted Sampson distance (in pixels of ``focal``), from (R0, t0):
    5 parameters (a rotation increment, t moved in its tangent plane), iteratively re-weighted Gauss-Newton
    (forward-difference Jacobian, the 6 motions of an iteration evaluated together)."""
    t0 = t0 / max(np.linalg.norm(t0), 1e-12)
    u = np.cross(t0, [1.0, 0.0, 0.0] if abs(t0[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(t0, u)
    eps = 1e-6
    probes = np.vstack([np.zeros(5), np.eye(5) * eps])

    def motions(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = _rotations(x[:, :3]) @ R0
        t = t0 + x[:, 3:4] * u + x[:, 4:5] * v
        return R, t / np.linalg.norm(t, axis=1, keepdims=True)

    x = np.zeros(5)
    for _ in range(iterations):
        R, t = motions(x + probes)
        r_all = _sampson(_skew(t) @ R, a, b) * focal
        r = r_all[0]
        J = ((r_all[1:] - r) / eps).T
        w = np.sqrt(1.0 / (1.0 + (r / scale_px) ** 2))
        step = np.linalg.lstsq(J * w[:, None], -r * w, rcond=None)[0]
        x = x + step
        if np.linalg.norm(step) < 1e-9:
            break
    R, t = motions(x[None])
    return R[0], t[0]


@dataclass(frozen=True)
class OdometryNoise:
    """Short-term odometry error added to ground-truth poses in evaluation, per frame step (10 Hz).

    Defaults: a wheel + gyro or visual odometry of a car: 2 % of the step's length (1 sigma) on its scale,
    2 cm on each axis of the step, 0.1 degree about each axis (docs/depth_backends.md, "Motion stereo").
    """

    scale: float = 0.02
    translation_m: float = 0.02
    rotation_deg: float = 0.1
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> OdometryNoise:
        """``default``, ``none``, or ``scale=0.02,translation_m=0.02,rotation_deg=0.1[,seed=0]``."""
        text = text.strip().lower()
        if text == 'default':
            return cls()
        if text == 'none':
            return cls(0.0, 0.0, 0.0)
        values: dict = {}
        for part in text.split(','):
            key, sep, value = part.partition('=')
            key = key.strip()
            if not sep or key not in ('scale', 'translation_m', 'rotation_deg', 'seed'):
                msg = (f'odometry noise {text!r}: expected default, none or scale=S,translation_m=M,rotation_deg=D'
                       '[,seed=N]')
                raise ConfigError(msg)
            try:
                values[key] = int(value) if key == 'seed' else float(value)
            except ValueError:
                msg = f'odometry noise {text!r}: {key} must be a number, got {value!r}'
                raise ConfigError(msg) from None
        noise = replace(cls(), **values)
        if min(noise.scale, noise.translation_m, noise.rotation_deg) < 0:
            msg = f'odometry noise {text!r}: sigmas must be >= 0'
            raise ConfigError(msg)
        return noise

    def describe(self) -> dict:
        return {'scale': self.scale, 'translation_m': self.translation_m, 'rotation_deg': self.rotation_deg,
                'seed': self.seed}


def noisy_odometry(poses: np.ndarray, noise: OdometryNoise) -> np.ndarray:
    """float [N, 4, 4] poses -> an odometry of them: each step's motion perturbed by ``noise``, chained.

    The result drifts from ``poses`` as a real odometry does; the motion between nearby frames is what
    motion stereo uses, and it is off by about the noise of the steps between them.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        msg = f'noisy_odometry: poses must be [N, 4, 4], got {poses.shape}'
        raise ConfigError(msg)
    rng = np.random.default_rng(noise.seed)
    out = np.empty_like(poses)
    if not len(poses):
        return out
    out[0] = poses[0]
    sigma_r = np.deg2rad(noise.rotation_deg)
    for i in range(1, len(poses)):
        step = np.linalg.inv(poses[i - 1]) @ poses[i]
        bad = np.eye(4)
        bad[:3, :3] = _rotations(rng.normal(0.0, sigma_r, (1, 3)))[0] @ step[:3, :3]
        bad[:3, 3] = step[:3, 3] * (1.0 + rng.normal(0.0, noise.scale)) + rng.normal(0.0, noise.translation_m, 3)
        out[i] = out[i - 1] @ bad
    return out

