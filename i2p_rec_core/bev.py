"""Points -> bird's-eye-view density image (the one image type both modalities meet in).

The image is ``rows x cols`` float32 in [0, 1]. Row 0 is the far edge (y = y_max), column 0
is x = x_min: the image reads like a map with the camera at the bottom centre, looking up.

Normalisation (identical for camera and LiDAR clouds): counts per cell are log-compressed,
``log(1 + n)``, then divided by the image's maximum. The log tames the orders-of-magnitude
density gap between a dense stereo cloud near the camera and a sparse far LiDAR ring; the
per-image maximum makes the image independent of the total number of points. It is the only
normalisation: ``BevConfig.norm`` stays in every map schema and checkpoint as the record of it (the
plain-count and binary variants it was chosen against are in docs/design.md).

A window may also leave out the ground (``BevConfig.ground_cut``): the points less than that many metres above a
ground plane fitted to each cloud (:func:`i2p_rec_core.cloud.ground_plane`) are dropped before counting. And it may
cut a depth cloud to what the map's LiDAR could see (``BevConfig.ceiling_deg``): the points more than that many
degrees above the horizontal seen from the LiDAR's origin (``ceiling_origin``) are dropped (LiDAR clouds keep theirs:
a LiDAR sees nothing above its upper beam).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from .errors import ConfigError

__all__ = ['BevConfig', 'bev_counts', 'bev_from_counts', 'bev_from_xy', 'bev_image']

_NORMS = ('log',)


@dataclass(frozen=True)
class BevConfig:
    """The BEV window and cells (defaults: the paper's 50 m x 50 m, 0.4 m -> 125 x 125).

    ``ground_cut``: None (the paper's window) or metres; then of the points inside the window only those more than
    this high above the ground plane fitted to their cloud are kept (:func:`i2p_rec_core.cloud.ground_plane`).
    ``ceiling_deg``: None or degrees; then of a depth cloud's points (stereo, mono) only those at most this far above
    the horizontal seen from ``ceiling_origin`` (the map LiDAR's origin in the BEV frame, metres: right, forward, up of
    the camera; KITTI's rig and the synthetic towns' by default) are kept: the cloud cut to what a LiDAR there, whose
    upper beam points ``ceiling_deg`` up, could see (:func:`i2p_rec_core.cloud.below_ceiling`).
    A window with a cut or a ceiling records it in ``to_dict``; one without records what every window did before
    they existed.
    """

    x_min: float = -25.0
    x_max: float = 25.0
    y_min: float = 0.0
    y_max: float = 50.0
    z_min: float = -5.0
    z_max: float = 5.0
    cell: float = 0.4
    norm: str = 'log'
    ground_cut: float | None = None
    ceiling_deg: float | None = None
    ceiling_origin: tuple[float, float, float] = (0.06, -0.27, 0.08)

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.z_max > self.z_min):
            msg = f'BEV window is empty: {self}'
            raise ConfigError(msg)
        if self.cell <= 0:
            msg = f'BEV cell size must be positive, got {self.cell}'
            raise ConfigError(msg)
        if self.norm not in _NORMS:
            msg = f'BEV norm must be one of {_NORMS}, got {self.norm!r}'
            raise ConfigError(msg)
        g = self.ground_cut
        if g is not None and (isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g)
                              or g < 0):
            msg = f'BEV ground_cut must be None or a height >= 0 in metres, got {g!r}'
            raise ConfigError(msg)
        c = self.ceiling_deg
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not -60 <= c <= 60):
            msg = f'BEV ceiling_deg must be None or an angle of -60 to 60 degrees, got {c!r}'
            raise ConfigError(msg)
        o = self.ceiling_origin
        try:
            origin = tuple(float(v) for v in o)
        except (TypeError, ValueError):
            origin = ()
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin) or any(isinstance(v, bool) for v in o):
            msg = f'BEV ceiling_origin must be 3 finite numbers (metres: right, forward, up), got {o!r}'
            raise ConfigError(msg)
        object.__setattr__(self, 'ceiling_origin', origin)  # a list from JSON becomes the tuple a hash needs

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (round((self.y_max - self.y_min) / self.cell), round((self.x_max - self.x_min) / self.cell))

    @property
    def bounds(self) -> BevConfig:
        """The window's bounds and cells alone, without its ground cut or ceiling: windows that differ only in those
        project a cloud to the same points before their cuts, so they share one projection."""
        return replace(self, ground_cut=None, ceiling_deg=None, ceiling_origin=BevConfig().ceiling_origin)

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.ground_cut is None:  # the window of every map and model from before the cut existed
            del d['ground_cut']
        else:
            d['ground_cut'] = float(self.ground_cut)
        if self.ceiling_deg is None:  # likewise: no ceiling, and then its origin means nothing
            del d['ceiling_deg'], d['ceiling_origin']
        else:
            d['ceiling_deg'] = float(self.ceiling_deg)
            d['ceiling_origin'] = list(self.ceiling_origin)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> BevConfig:
        try:
            return cls(**d)
        except TypeError as err:
            msg = f'bad BEV config {d}: {err}'
            raise ConfigError(msg) from None


def bev_image(points: np.ndarray, config: BevConfig | None = None) -> np.ndarray:
    """float32 [rows, cols] normalised density of float [N, >=3] BEV-frame points (out-of-window ignored; the
    ground cut of a window that has one is the cloud functions' to make, :mod:`i2p_rec_core.cloud`)."""
    config = config or BevConfig()
    p = np.asarray(points)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    keep = ((x >= config.x_min) & (x < config.x_max) & (y >= config.y_min) & (y < config.y_max)
            & (z >= config.z_min) & (z < config.z_max))
    return bev_from_xy(x[keep], y[keep], config)


def bev_counts(x: np.ndarray, y: np.ndarray, config: BevConfig | None = None) -> np.ndarray:
    """float32 [rows, cols] point counts per cell of points already inside the window, given as x and y [N]
    (exact integers: the counts of two sets of points add and subtract)."""
    config = config or BevConfig()
    rows, cols = config.shape
    col = ((x - config.x_min) / config.cell).astype(np.int64)
    row = ((config.y_max - y) / config.cell).astype(np.int64)
    np.clip(col, 0, cols - 1, out=col)
    np.clip(row, 0, rows - 1, out=row)
    return np.bincount(row * cols + col, minlength=rows * cols).reshape(rows, cols).astype(np.float32)


def bev_from_counts(counts: np.ndarray) -> np.ndarray:
    """float32 [rows, cols] normalised density (``log1p``, scaled to a peak of 1) of :func:`bev_counts`."""
    img = np.log1p(counts)
    peak = img.max()
    if peak > 0:
        img /= peak
    return img


def bev_from_xy(x: np.ndarray, y: np.ndarray, config: BevConfig | None = None) -> np.ndarray:
    """float32 [rows, cols] normalised density of points already inside the window, given as x and y [N]."""
    return bev_from_counts(bev_counts(x, y, config))
