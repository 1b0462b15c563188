"""Metric scale for relative-depth models, from the ground plane and the camera's height above it.

A relative model (MiDaS-style, Depth Anything "relative") gives depth up to a scale, or inverse depth up
to a scale and a shift. A car camera sees the road, and with the camera's height ``h`` and its attitude
(``CameraModel.T_bev_cam``: the BEV frame is level, z up, origin at the camera) the road's depth is known
along every pixel ray that hits it::

    ray (optical, z = 1) r = K^-1 [u, v, 1];  in the BEV frame d = R_bev_cam r;  road at z = -h
    depth of the road along that ray: z_road = h / (-d_z)          (rays with d_z < 0 only)

Road pixels are where the model agrees with that geometry, everything else (cars, walls, kerbs) lies in
front of the road. So the fit is robust, a consensus over the pixels whose rays meet the road between
``near`` and ``far`` metres:

* ``scale`` (depth outputs): ``z = s x``; ``s`` is the mode of ``z_road / x`` (obstacles only push the
  ratio one way), refined by the median over the inliers;
* ``scale_shift`` (inverse depth / disparity): ``1 / z = a x + b``, a deterministic RANSAC over pixel
  pairs, refined by least squares on the inliers.

An inlier agrees with the road depth to ``tolerance`` (relative). A fit needs at least ``min_inliers``
(fraction of the candidates); a frame that fails (the road hidden by a truck) reuses the last good fit of
the same aligner, and without one raises :class:`DepthError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..calib import CameraModel
from ..errors import DepthError

__all__ = ['GroundAligner', 'fit_ground', 'road_depth']


def road_depth(camera: CameraModel, camera_height: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """float64 [H, W] depth at which each pixel's ray meets the road plane (0 where it never does).

    ``shape`` is the (rows, cols) of the map to compute; the camera's intrinsics are scaled to it.
    """
    h, w = shape or (camera.height, camera.width)
    sx, sy = w / camera.width, h / camera.height
    fx, fy = camera.fx * sx, camera.fy * sy
    # Pixel centres of the scaled grid, in the scaled intrinsics (cx, cy move with the pixel grid).
    cx, cy = (camera.cx + 0.5) * sx - 0.5, (camera.cy + 0.5) * sy - 0.5
    u = (np.arange(w) - cx) / fx
    v = (np.arange(h) - cy) / fy
    R = camera.T_bev_cam[:3, :3]
    # d_z of the BEV-frame ray direction for r = (u, v, 1): a linear function of u and v.
    dz = R[2, 0] * u[None, :] + R[2, 1] * v[:, None] + R[2, 2]
    out = np.zeros((h, w))
    down = dz < -1e-6
    out[down] = camera_height / -dz[down]
    return out


@dataclass(frozen=True)
class GroundFit:
    """``a``, ``b`` of the fit, ``inliers`` its share of the candidate pixels."""

    a: float
    b: float
    inliers: float


def _candidates(x: np.ndarray, road: np.ndarray, near: float, far: float, max_points: int):
    sel = (road >= near) & (road <= far) & np.isfinite(x)
    idx = np.flatnonzero(sel)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(np.int64)]
    return x.reshape(-1)[idx].astype(np.float64), road.reshape(-1)[idx]


def fit_ground(
    x: np.ndarray,
    road: np.ndarray,
    fit: str,
    near: float = 3.0,
    far: float = 30.0,
    tolerance: float = 0.05,
    min_inliers: float = 0.15,
    iterations: int = 256,
    max_points: int = 4000,
) -> GroundFit | None:
    """Fit the model output ``x`` (float [H, W]) to the road depth ``road`` (same shape), or None.

    ``fit``: ``scale`` gives ``z = a x`` (b = 0); ``scale_shift`` gives ``1 / z = a x + b``.
    """
    xs, zs = _candidates(x, road, near, far, max_points)
    n = len(xs)
    if n < 20:
        return None
    need = max(20, int(min_inliers * n))
    if fit == 'scale':
        ok = xs > 0
        if ok.sum() < need:
            return None
        lr = np.log(zs[ok] / xs[ok])
        # Mode of the log-ratio on a 1 % grid, smoothed over +-2 bins; obstacles only add to one side.
        lo, hi = lr.min(), lr.max()
        bins = max(1, int(np.ceil((hi - lo) / 0.01)))
        hist, edges = np.histogram(lr, bins=bins, range=(lo, lo + bins * 0.01))
        smooth = np.convolve(hist, np.ones(5), mode='same')
        k = int(np.argmax(smooth))
        mode = 0.5 * (edges[k] + edges[k + 1])
        inl = np.abs(lr - mode) < np.log1p(tolerance)
        if inl.sum() < need:
            return None
        a = float(np.exp(np.median(lr[inl])))
        pred = a * xs
        final = np.abs(pred - zs) / zs < tolerance
        return GroundFit(a, 0.0, float(final.mean())) if final.sum() >= need else None
    t = 1.0 / zs
    rng = np.random.default_rng(0)  # deterministic: the same frame always gives the same scale
    i, j = rng.integers(0, n, size=(2, iterations))
    dx = xs[i] - xs[j]
    good = np.abs(dx) > 1e-12
    if not good.any():
        return None
    i, j, dx = i[good], j[good], dx[good]
    a = (t[i] - t[j]) / dx
    b = t[i] - a * xs[i]
    # Relative depth error of each hypothesis at every candidate: |z_pred - z| / z = |t - t_pred| / t_pred.
    tp = a[:, None] * xs[None, :] + b[:, None]
    with np.errstate(divide='ignore', invalid='ignore'):
        err = np.abs(t[None, :] - tp) / tp
    inl = (tp > 0) & (err < tolerance)
    counts = inl.sum(axis=1)
    counts[a <= 0] = 0  # inverse depth must grow with the model's inverse depth
    best = int(np.argmax(counts))
    if counts[best] < need:
        return None
    m = inl[best]
    A = np.stack([xs[m], np.ones(m.sum())], axis=1)
    # Weighted by z so that the residual is the relative depth error, as in the inlier test.
    (a1, b1), *_ = np.linalg.lstsq(A * zs[m, None], t[m] * zs[m], rcond=None)
    if a1 <= 0:
        a1, b1 = a[best], b[best]
    tp = a1 * xs + b1
    with np.errstate(divide='ignore', invalid='ignore'):
        final = (tp > 0) & (np.abs(t - tp) / tp < tolerance)
    if final.sum() < need:
        return None
    return GroundFit(float(a1), float(b1), float(final.mean()))


class GroundAligner:
    """Turns relative model output into metric depth, frame by frame (keeps the last good fit).

    Args:
        camera_height: metres from the camera centre down to the road.
        fit: ``scale`` or ``scale_shift`` (the latter only with ``inverse``).
        inverse: the output is inverse depth / disparity (up to ``a``, ``b``) rather than depth.
    """

    def __init__(self, camera_height: float, fit: str, inverse: bool, source: str = 'depth model') -> None:
        if fit not in ('scale', 'scale_shift') or (fit == 'scale_shift' and not inverse):
            msg = f'{source}: ground alignment fit must be scale, or scale_shift for inverse outputs, got {fit!r}'
            raise DepthError(msg)
        self.camera_height = float(camera_height)
        self.fit = fit
        self.inverse = inverse
        self.source = source
        self.last: GroundFit | None = None
        #: frames fitted / frames that reused the previous fit
        self.fitted = 0
        self.reused = 0

    def __call__(self, x: np.ndarray, camera: CameraModel) -> np.ndarray:
        """float32 [h, w] metric depth (0 = invalid) from the model output ``x`` float [h, w] (any size)."""
        x = x.astype(np.float64)
        if self.inverse and self.fit == 'scale':
            # 1/z = a x  <=>  z = (1/a) (1/x): a pure scale on the reciprocal.
            x = np.divide(1.0, x, out=np.zeros_like(x), where=x > 0)
        road = road_depth(camera, self.camera_height, x.shape)
        result = fit_ground(x, road, self.fit)
        if result is None:
            if self.last is None:
                msg = (f'{self.source}: ground-plane scale alignment failed (too few road pixels agree with a '
                       f'camera {self.camera_height} m above a flat road) and there is no earlier fit to reuse')
                raise DepthError(msg)
            result = self.last
            self.reused += 1
        else:
            self.last = result
            self.fitted += 1
        if self.fit == 'scale':
            depth = result.a * x
        else:
            inv = result.a * x + result.b
            depth = np.zeros_like(inv)
            np.divide(1.0, inv, out=depth, where=inv > 0)
        depth[~(depth > 0)] = 0.0
        return depth.astype(np.float32)
