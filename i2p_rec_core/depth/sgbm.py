"""Stereo depth with OpenCV's semi-global block matching (StereoSGBM).

Parameters were chosen by measurement on the shared KITTI sample (see docs/design.md, "Stereo depth"):
96 disparities and a 5x5 block match KITTI's 0.54 m baseline down to ~4 m, P1/P2 follow
OpenCV's recommended 8/32 * channels * block^2, and the uniqueness / speckle filters mask the
ambiguous pixels instead of guessing. Disparity is sub-pixel (OpenCV's fixed point, 1/16 px).

``SgbmConfig.fast()`` (back-end ``sgbm-fast``) matches the pair at half resolution (area-averaged),
48 disparities there (the same 4 m minimum depth), and brings the disparity back to full
resolution by nearest-neighbour upsampling, so every later stage sees a full-size depth map.
About 5x faster; its accuracy and recall cost are measured in docs/design.md, "Stereo depth".
``SgbmConfig.three_quarter()`` (back-end ``sgbm-3q``) does the same at 3/4 resolution with 80 disparities
there (3.6 m minimum depth on KITTI).

``sgbm`` matches the pair padded on the left (``SgbmConfig.pad_left``), so the leftmost ``num_disparities``
columns, which have no full search range, get a depth where their match lies inside the right image; the two
faster back-ends mask that band. Its depths serve the descriptor; the Localizer's BEV check leaves them out
(``SgbmDepth.band_columns``), since on the real KITTI rig they are the image's least accurate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..calib import CameraModel
from ..errors import ConfigError
from .base import check_pair

__all__ = ['SgbmConfig', 'SgbmDepth', 'drop_depth_edges']


@dataclass(frozen=True)
class SgbmConfig:
    num_disparities: int = 96
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    mode: str = '3way'  # 'sgbm' (5 paths), 'hh' (8 paths, slower), '3way' (faster)
    min_depth: float = 1.0
    max_depth: float = 80.0
    #: 1 = match at full resolution; 2 = at half resolution, 4/3 at 3/4 (num_disparities counts the pixels of
    #: the resolution matched at)
    downscale: float = 1
    #: drop every pixel whose 3 x 3 neighbourhood of valid depths spans more than this many pixels of
    #: (full-resolution) disparity: depth edges, where the matcher puts points between the two surfaces, and
    #: noisy far matches; 0 = off. A level road spans baseline / camera height = 0.33 px a row, 0.65 px over
    #: three rows, whatever the focal length, so 1.0 keeps it (docs/design.md, "Stereo depth")
    edge_range_px: float = 0.0
    #: match the images padded on the left by ``num_disparities`` black columns, so that the image's own leftmost
    #: ``num_disparities`` columns (15 % of a 621-pixel-wide image, 8 % of KITTI's) get a depth where their match
    #: lies inside the right image, instead of none (a disparity that puts the match in the padding is dropped);
    #: False masks that band. On for ``sgbm``, off for ``sgbm-fast`` and ``sgbm-3q`` (docs/design.md, "The band
    #: SGBM leaves out"): the band's depths are the image's least accurate on a real rig, so the Localizer's BEV
    #: check leaves them out (:attr:`SgbmDepth.band_columns`)
    pad_left: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.downscale, bool) or not isinstance(self.downscale, (int, float)) \
                or not 1 <= self.downscale <= 4:
            msg = f'SGBM downscale must be a number 1 to 4 (1 = full resolution, 2 = half), got {self.downscale!r}'
            raise ConfigError(msg)
        if not isinstance(self.pad_left, bool):
            msg = f'SGBM pad_left must be True or False, got {self.pad_left!r}'
            raise ConfigError(msg)
        if not isinstance(self.num_disparities, int) or self.num_disparities < 16 or self.num_disparities % 16:
            msg = f'SGBM num_disparities must be a positive multiple of 16, got {self.num_disparities!r}'
            raise ConfigError(msg)
        if self.mode not in _MODES:
            msg = f'SGBM mode must be one of {sorted(_MODES)}, got {self.mode!r}'
            raise ConfigError(msg)
        e = self.edge_range_px
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) or e < 0:
            msg = f'SGBM edge range must be a number of pixels >= 0 (0 = off), got {self.edge_range_px!r}'
            raise ConfigError(msg)

    @classmethod
    def fast(cls) -> SgbmConfig:
        """Half-resolution matching (back-end ``sgbm-fast``): same minimum depth, ~5x less time."""
        return cls(num_disparities=48, downscale=2, pad_left=False)

    @classmethod
    def three_quarter(cls) -> SgbmConfig:
        """3/4-resolution matching (back-end ``sgbm-3q``): 80 disparities there, 3.6 m minimum depth on KITTI."""
        return cls(num_disparities=80, downscale=4 / 3, pad_left=False)


_MODES = {'sgbm': cv2.STEREO_SGBM_MODE_SGBM, 'hh': cv2.STEREO_SGBM_MODE_HH,
          '3way': cv2.STEREO_SGBM_MODE_SGBM_3WAY}


class SgbmDepth:
    """Depth = fx * B / d from StereoSGBM disparity on the grey left/right images."""

    needs_right = True

    def __init__(self, config: SgbmConfig | None = None) -> None:
        self.config = c = config or SgbmConfig()
        channels = 1
        self.matcher = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=c.num_disparities,
            blockSize=c.block_size,
            P1=8 * channels * c.block_size**2,
            P2=32 * channels * c.block_size**2,
            disp12MaxDiff=c.disp12_max_diff,
            preFilterCap=c.pre_filter_cap,
            uniquenessRatio=c.uniqueness_ratio,
            speckleWindowSize=c.speckle_window,
            speckleRange=c.speckle_range,
            mode=_MODES[c.mode],
        )

    @property
    def _band_width(self) -> int:
        """The leftmost full-resolution columns that have less than the full search range."""
        return math.ceil(self.config.num_disparities * self.config.downscale)

    @property
    def band_columns(self) -> int:
        """How many of the depth map's leftmost columns were matched with less than the full search range (the
        band of ``pad_left``): the Localizer's BEV check leaves them out. 0 when the band is masked."""
        return self._band_width if self.config.pad_left else 0

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """float32 [H, W] disparity in full-resolution pixels, <= 0 where invalid."""
        gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY) if left.ndim == 3 else left
        gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY) if right.ndim == 3 else right
        s = self.config.downscale
        if s == 1:
            return self._match(gl, gr) / 16.0
        h, w = gl.shape[:2]
        small = (max(int(w // s), 1), max(int(h // s), 1))
        gl = cv2.resize(gl, small, interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, small, interpolation=cv2.INTER_AREA)
        disp = self._match(gl, gr) * (s / 16.0)
        # Nearest neighbour: an invalid (negative) disparity never blends into a valid one.
        return cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST)

    def _match(self, gl: np.ndarray, gr: np.ndarray) -> np.ndarray:
        """float32 disparity x 16 of two grey images of one size (the matcher's fixed point), padded on the left
        first when the config says so."""
        if not self.config.pad_left:
            return self.matcher.compute(gl, gr).astype(np.float32)
        n = self.config.num_disparities
        pad = [cv2.copyMakeBorder(g, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0) for g in (gl, gr)]
        disp = self.matcher.compute(*pad)[:, n:].astype(np.float32)
        # a disparity above the pixel's column puts its match in the padding, outside the right image: no match
        band = disp[:, :n]
        band[band > 16.0 * np.arange(band.shape[1], dtype=np.float32)] = -16.0
        return disp

    def estimate(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel) -> np.ndarray:
        check_pair(left, right, camera, stereo=True)
        disp = self.disparity(left, right)
        depth = np.zeros_like(disp)
        valid = disp > 0
        depth[valid] = camera.fx * camera.baseline / disp[valid]
        c = self.config
        depth[(depth < c.min_depth) | (depth > c.max_depth)] = 0.0
        if not c.pad_left:  # the band has no full search range: masked
            depth[:, : self._band_width] = 0.0
        if c.edge_range_px > 0:
            depth = drop_depth_edges(depth, camera.fx * camera.baseline, c.edge_range_px)
        return depth


def drop_depth_edges(depth: np.ndarray, fx_baseline: float, max_range_px: float) -> np.ndarray:
    """float32 [H, W] ``depth`` with 0 wherever the valid disparities of a pixel's 3 x 3 neighbourhood (itself
    included; invalid pixels ignored) span more than ``max_range_px`` pixels; disparity = ``fx_baseline`` / depth.

    Disparity falls as depth grows, and float32 rounding keeps that order, so a neighbourhood's largest disparity
    is ``fx_baseline`` over its nearest valid depth and its smallest over its farthest: the same float32 values as
    the max and min of the disparities themselves, from one erosion and one dilation of the depth map (about 1.3x
    as fast as filtering a disparity map)."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0
    kernel = np.ones((3, 3), np.uint8)
    nearest = cv2.erode(np.where(valid, depth, np.float32(np.inf)), kernel)
    farthest = cv2.dilate(np.where(valid, depth, np.float32(0)), kernel)  # 0 loses to any valid neighbour
    fb = np.float32(fx_baseline)
    with np.errstate(divide='ignore', invalid='ignore'):
        span = fb / nearest
        span -= fb / farthest
    return np.where(valid & (span <= max_range_px), depth, np.float32(0))
