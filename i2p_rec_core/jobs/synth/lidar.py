"""A spinning 64-beam LiDAR like KITTI's Velodyne HDL-64E, raycast into the scene.

The HDL-64E has two laser blocks: 32 upper beams from +2.0 deg down to -8.33 deg (1/3 deg apart)
and 32 lower ones from -8.83 deg to -24.8 deg (about 1/2 deg apart); it spins at 10 Hz and fires
every ~0.17 deg. Range is 120 m with ~2 cm noise; some returns drop out (dark or glancing
surfaces, and at random). Points come out in the Velodyne frame (x forward, y left, z up) as
KITTI's ``.bin``: float32 x, y, z, reflectance in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .render import REFLECTIVITY, surface_frames
from .scene import Scene, cast

__all__ = ['LidarModel', 'SphericalGrid', 'scan']


@dataclass(frozen=True)
class LidarModel:
    """Beam layout and noise of the simulated scanner."""

    upper: tuple[float, float, int] = (2.0, -8.33, 32)
    lower: tuple[float, float, int] = (-8.83, -24.8, 32)
    azimuth_step_deg: float = 360.0 / 2083  # 0.1728 deg, ~133k rays per turn
    max_range: float = 120.0
    min_range: float = 2.5  # the car's own roof and body
    range_noise: float = 0.02
    dropout: float = 0.04

    @property
    def elevations(self) -> np.ndarray:
        """float64 [64] beam elevations in radians, top beam first."""
        deg = np.concatenate([np.linspace(*self.upper), np.linspace(*self.lower)])
        return np.deg2rad(deg)

    @property
    def columns(self) -> int:
        return round(360.0 / self.azimuth_step_deg)


_BEAMS: dict[tuple, np.ndarray] = {}


def _beam_dirs(elevations: np.ndarray, columns: int) -> np.ndarray:
    """float32 [3, R*C] unit beam directions in the sensor frame, cached per layout."""
    key = (elevations.tobytes(), columns)
    dirs = _BEAMS.get(key)
    if dirs is None:
        az = np.arange(columns) * (2 * np.pi / columns)
        el = elevations[:, None]
        dirs = np.stack([(np.cos(el) * np.cos(az)).ravel(), (np.cos(el) * np.sin(az)).ravel(),
                         np.broadcast_to(np.sin(el), (len(el), columns)).ravel()]).astype(np.float32)
        if len(_BEAMS) > 4:
            _BEAMS.clear()
        _BEAMS[key] = dirs
    return dirs


class SphericalGrid:
    """Rays of a spinning LiDAR: rows = beams (top first), columns = azimuth 0..2pi (counter-clockwise
    from the sensor's x axis).

    Args:
        elevations: float64 [R] beam elevations, descending.
        columns: azimuth steps per turn.
        T_world_sensor: float64 [4, 4] sensor frame -> world.
    """

    wrap_cols = True

    def __init__(self, elevations: np.ndarray, columns: int, T_world_sensor: np.ndarray) -> None:
        self.elevations = np.asarray(elevations, dtype=np.float64)
        self.columns = int(columns)
        self.shape = (len(self.elevations), self.columns)
        self.R = np.asarray(T_world_sensor[:3, :3], dtype=np.float64)
        self.origin = np.asarray(T_world_sensor[:3, 3], dtype=np.float64)
        self.step = 2 * np.pi / self.columns
        self.local_dirs = _beam_dirs(self.elevations, self.columns)
        self.dirs = self.R.astype(np.float32) @ self.local_dirs

    def rects(self, corners: np.ndarray, tmax: float):
        """Beam x azimuth rectangles of bounding boxes (columns may run past the wrap; see scene.RayGrid)."""
        pl = (corners - self.origin) @ self.R  # world -> sensor
        x, y, z = pl[..., 0], pl[..., 1], pl[..., 2]
        # Azimuth interval around the box centre's azimuth (the extremes of a convex set's azimuth
        # are at its vertices, so the corners bound it).
        ctr = np.arctan2(y.mean(axis=1), x.mean(axis=1))
        rel = np.mod(np.arctan2(y, x) - ctr[:, None] + np.pi, 2 * np.pi) - np.pi
        a0 = ctr + rel.min(axis=1)
        a1 = ctr + rel.max(axis=1)
        # Distance in plan view from the sensor to the corners' bounding rectangle: bounds the
        # elevation from above and below (elevation is not extreme at the corners).
        dx = np.maximum(np.maximum(x.min(axis=1), -x.max(axis=1)), 0.0)
        dy = np.maximum(np.maximum(y.min(axis=1), -y.max(axis=1)), 0.0)
        rmin = np.hypot(dx, dy)
        rmax = np.hypot(x, y).max(axis=1)
        inside = rmin <= 1e-6
        zmax, zmin = z.max(axis=1), z.min(axis=1)
        with np.errstate(divide='ignore'):
            e1 = np.arctan2(zmax, np.where(zmax > 0, rmin, rmax))
            e0 = np.arctan2(zmin, np.where(zmin < 0, rmin, rmax))
        full = inside | (a1 - a0 >= 2 * np.pi - 2 * self.step)
        c0 = np.where(full, 0, np.floor(a0 / self.step)).astype(np.int64)
        c1 = np.where(full, self.columns, np.ceil(a1 / self.step) + 1).astype(np.int64)
        # Column indices may be negative or past the turn; the caster wraps them.
        c0m = np.mod(c0, self.columns)
        c1 = c1 - (c0 - c0m)
        asc = self.elevations[::-1]  # ascending
        n = len(asc)
        # rows with e0 <= elevation <= e1 (rows are descending elevation)
        lo = np.searchsorted(asc, e0 - 1e-9, side='left')
        hi = np.searchsorted(asc, e1 + 1e-9, side='right')
        r0 = (n - hi).astype(np.int64)
        r1 = (n - lo).astype(np.int64)
        # t is range here: no hit is nearer than the corners' bounding box.
        dz = np.maximum(np.maximum(zmin, -zmax), 0.0)
        tmin = np.sqrt(rmin * rmin + dz * dz)
        return r0, r1, c0m, c1, tmin


def scan(
    scene: Scene, ground_material, T_world_velo: np.ndarray, rng: np.random.Generator,
    model: LidarModel | None = None,
) -> np.ndarray:
    """float32 [N, 4] (x, y, z, reflectance) in the Velodyne frame: one turn of the scanner.

    Points are ordered beam by beam (top beam first), each beam by azimuth.
    """
    model = model or LidarModel()
    grid = SphericalGrid(model.elevations, model.columns, T_world_velo)
    t, gid = cast(scene, grid, model.max_range)
    hit = np.nonzero(np.isfinite(t) & (t >= model.min_range))[0]
    th = t[hit]
    dirs = grid.dirs[:, hit]
    normal, _, _, mat, _, _ = surface_frames(scene, ground_material, grid.origin, dirs, th, gid[hit], texture=False)
    cos_in = np.abs((normal * dirs).sum(axis=0))
    refl = REFLECTIVITY[mat] * (0.35 + 0.65 * cos_in)
    # Weak returns at long range drop out more often; the rest at random.
    p_drop = model.dropout + 0.3 * np.clip((th / model.max_range) ** 2 - refl, 0.0, 1.0)
    keep = rng.random(len(hit)) >= p_drop
    noise = rng.normal(0.0, model.range_noise, len(hit))
    refl = np.clip(refl + rng.normal(0.0, 0.03, len(hit)), 0.0, 1.0)
    hit, rng_m, refl = hit[keep], (th + noise)[keep], refl[keep]
    out = np.empty((len(hit), 4), dtype=np.float32)
    out[:, :3] = (grid.local_dirs[:, hit] * rng_m.astype(np.float32)).T
    out[:, 3] = refl
    return out
