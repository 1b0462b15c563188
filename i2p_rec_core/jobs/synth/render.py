"""Rectified stereo images and ground-truth depth of a scene, by vectorised ray casting.

A camera is a :class:`PinholeGrid`: one ray per pixel centre through ``K``, in the world through
the camera's pose. Hits are shaded with Lambert lighting from a sun direction and a procedural,
band-limited texture: a periodic 1/f-like noise tile is kept as a pyramid of exactly band-limited
levels (spectrum crops), and each pixel reads the level whose texel matches its footprint on the
surface (trilinear mip-mapping with ``cv2.remap``). Texture detail therefore sits at about one
pixel at every distance and never aliases, which is what lets SGBM match the pair; and both
cameras see the same texture on a surface because it is attached to the surface, not the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import GROUND_GID, NO_HIT, Scene, cast

__all__ = [
    'MATERIALS',
    'Material',
    'PinholeGrid',
    'Textures',
    'render_camera',
    'surface_frames',
]


@dataclass(frozen=True)
class Material:
    """Appearance of a surface kind.

    Attributes:
        albedo: RGB in [0, 1].
        scale: texture texel multiplier (1 = 1 cm texels at the finest level).
        contrast: amplitude of the texture around the albedo.
        reflectivity: LiDAR reflectance at normal incidence.
        windows: vertical faces get a window grid (buildings).
    """

    albedo: tuple[float, float, float]
    scale: float
    contrast: float
    reflectivity: float
    windows: bool = False


#: material index -> appearance; names for the town generator
MATERIALS: dict[str, tuple[int, Material]] = {
    'asphalt': (0, Material((0.33, 0.33, 0.35), 1.0, 0.55, 0.12)),
    'sidewalk': (1, Material((0.62, 0.60, 0.57), 1.5, 0.45, 0.30)),
    'grass': (2, Material((0.32, 0.46, 0.22), 1.0, 0.60, 0.35)),
    'marking': (3, Material((0.88, 0.88, 0.86), 1.0, 0.25, 0.75)),
    'plaster': (4, Material((0.78, 0.74, 0.66), 2.0, 0.40, 0.40, True)),
    'brick': (5, Material((0.60, 0.36, 0.27), 1.5, 0.50, 0.35, True)),
    'concrete': (6, Material((0.58, 0.58, 0.55), 1.5, 0.45, 0.40)),
    'hedge': (7, Material((0.20, 0.36, 0.16), 0.8, 0.65, 0.30)),
    'bark': (8, Material((0.38, 0.28, 0.20), 0.7, 0.55, 0.30)),
    'foliage': (9, Material((0.22, 0.42, 0.17), 1.2, 0.70, 0.25)),
    'metal': (10, Material((0.52, 0.52, 0.54), 0.5, 0.35, 0.60)),
    'paint': (11, Material((0.70, 0.70, 0.70), 1.0, 0.30, 0.70)),
    'dirt': (12, Material((0.48, 0.40, 0.30), 1.0, 0.55, 0.30)),
    'roof': (13, Material((0.45, 0.40, 0.38), 2.0, 0.45, 0.30)),
    'paving': (14, Material((0.55, 0.50, 0.46), 1.2, 0.50, 0.30)),
}
_TABLE = sorted(MATERIALS.values())
ALBEDO = np.array([m.albedo for _, m in _TABLE], dtype=np.float32)
SCALE = np.array([m.scale for _, m in _TABLE], dtype=np.float32)
CONTRAST = np.array([m.contrast for _, m in _TABLE], dtype=np.float32)
REFLECTIVITY = np.array([m.reflectivity for _, m in _TABLE], dtype=np.float32)
WINDOWS = np.array([m.windows for _, m in _TABLE])

#: direction towards the sun (world, unit), ambient share, haze distance (m)
SUN = np.array([0.45, 0.30, 0.84]) / np.linalg.norm([0.45, 0.30, 0.84])
AMBIENT = 0.45
HAZE = 700.0
_HAZE_RGB = np.array([0.72, 0.78, 0.86], np.float32)  # horizon and fog colour
_SKY_RGB = np.array([0.42, 0.58, 0.85], np.float32)  # zenith
_GLASS = np.array([0.16, 0.19, 0.24], np.float32)  # window panes
_TEXEL = 0.01  # metres per texel of the finest level at scale 1


class Textures:
    """A periodic noise tile as a pyramid of band-limited levels (float32, zero mean, unit std).

    Level k has ``size >> k`` texels of ``2**k`` base texels each and holds exactly the
    frequencies the level can represent (the spectrum of one white-noise draw, shaped as
    ``f**-0.6`` and cropped), so reading level k at its own texel spacing never aliases.
    """

    def __init__(self, seed: int, size: int = 512, beta: float = 0.6) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E47]))
        spec = np.fft.fft2(rng.standard_normal((size, size)))
        f = np.hypot(*np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size), indexing='ij'))
        with np.errstate(divide='ignore'):
            spec *= np.where(f > 0, f, np.inf) ** -beta
        self.levels: list[np.ndarray] = []
        n = size
        while n >= 4:
            h = n // 2
            # Keep |freq| < n/2 (a strict crop; the Nyquist row/column would not be real-valued).
            idx = np.r_[0:h, size - h + 1:size] if h > 1 else np.r_[0:1]
            crop = spec[np.ix_(idx, idx)]
            padded = np.zeros((n, n), dtype=complex)
            sel = np.r_[0:h, n - h + 1:n]
            padded[np.ix_(sel, sel)] = crop
            level = np.fft.ifft2(padded).real
            level = (level - level.mean()) / max(level.std(), 1e-12)
            self.levels.append(level.astype(np.float32))
            n //= 2

    def sample(self, s: np.ndarray, t: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """float32 [N] texture at surface coordinates (s, t) (in base texels) for a pixel footprint (texels)."""
        n = len(s)
        out = np.zeros(n, dtype=np.float32)
        if n == 0:
            return out
        top = len(self.levels) - 1
        lvl = np.clip(np.log2(np.maximum(footprint, 1e-6)) + 0.5, 0.0, top - 0.001).astype(np.float32)
        lo = lvl.astype(np.int32)
        w = lvl - lo
        # Pixels grouped by their lower level: each group reads two levels and blends them.
        for k in range(top):
            sel = np.flatnonzero(lo == k)
            if len(sel) == 0:
                continue
            wk = w[sel]
            out[sel] = (1.0 - wk) * self._read(k, s[sel], t[sel]) + wk * self._read(k + 1, s[sel], t[sel])
        return out

    def _read(self, k: int, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bilinear, periodic read of level k at base-texel coordinates."""
        tile = self.levels[k]
        size = tile.shape[0]
        inv = np.float32(1.0 / (1 << k))
        m = len(s)
        width = 1024
        rows = -(-m // width)
        mx = np.zeros(rows * width, np.float32)
        my = np.zeros(rows * width, np.float32)
        # cv2.remap takes coordinates as 16-bit integers plus fraction: wrap them into the tile first.
        mx[:m] = np.mod(s * inv, size)
        my[:m] = np.mod(t * inv, size)
        val = cv2.remap(tile, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP)
        return val.reshape(-1)[:m]


_CAMERA_RAYS: dict[tuple, np.ndarray] = {}


def _camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """float32 [3, H*W] optical-frame rays (z = 1) of the pixel centres, cached per camera."""
    key = (K.tobytes(), width, height)
    rays = _CAMERA_RAYS.get(key)
    if rays is None:
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        rays = np.stack([((u - K[0, 2]) / K[0, 0]).ravel(), ((v - K[1, 2]) / K[1, 1]).ravel(),
                         np.ones(u.size)]).astype(np.float32)
        if len(_CAMERA_RAYS) > 8:
            _CAMERA_RAYS.clear()
        _CAMERA_RAYS[key] = rays
    return rays


class PinholeGrid:
    """A rectified pinhole camera's rays: one per pixel centre, z_optical = 1 (t is depth).

    Args:
        K: float64 [3, 3] intrinsics.
        width, height: image size.
        T_world_cam: float64 [4, 4] optical frame -> world.
    """

    wrap_cols = False

    def __init__(self, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.shape = (int(height), int(width))
        self.R = np.asarray(T_world_cam[:3, :3], dtype=np.float64)
        self.origin = np.asarray(T_world_cam[:3, 3], dtype=np.float64)
        rays = _camera_rays(self.K, int(width), int(height))
        R = self.R.astype(np.float32)
        # R @ rays with rays[2] == 1, row by row (a 3x3 @ 3xN matmul takes numpy's slow path).
        self.dirs = np.stack([R[i, 0] * rays[0] + R[i, 1] * rays[1] + R[i, 2] for i in range(3)])

    def rects(self, corners: np.ndarray, tmax: float):
        """Pixel rectangles of bounding boxes, clipped to the near plane (see :class:`.scene.RayGrid`)."""
        near = 0.05
        pc = (corners - self.origin) @ self.R  # world -> optical
        z = pc[..., 2]
        pts = [pc]
        valid = [z > near]
        # Where an edge crosses the near plane, its crossing point bounds the visible part.
        for a in range(8):
            for bit in (1, 2, 4):
                if a & bit:
                    continue
                b = a | bit
                za, zb = z[:, a], z[:, b]
                cross = (za > near) != (zb > near)
                with np.errstate(divide='ignore', invalid='ignore'):
                    s = np.where(cross, (near - za) / (zb - za), 0.0)
                pts.append((pc[:, a] + s[:, None] * (pc[:, b] - pc[:, a]))[:, None])
                valid.append(cross[:, None])
        p = np.concatenate(pts, axis=1)
        ok = np.concatenate(valid, axis=1)
        zz = np.where(ok, np.maximum(p[..., 2], near), 1.0)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u = fx * p[..., 0] / zz + cx
        v = fy * p[..., 1] / zz + cy
        big = 1e9
        umin = np.where(ok, u, big).min(axis=1)
        umax = np.where(ok, u, -big).max(axis=1)
        vmin = np.where(ok, v, big).min(axis=1)
        vmax = np.where(ok, v, -big).max(axis=1)
        h, w = self.shape
        c0 = np.clip(np.floor(umin), 0, w).astype(np.int64)
        c1 = np.clip(np.ceil(umax) + 1, 0, w).astype(np.int64)
        r0 = np.clip(np.floor(vmin), 0, h).astype(np.int64)
        r1 = np.clip(np.ceil(vmax) + 1, 0, h).astype(np.int64)
        # t is depth here: no hit on the box is nearer than its clipped hull's nearest z.
        tmin = np.where(ok, np.maximum(p[..., 2], near), np.inf).min(axis=1)
        return r0, r1, c0, c1, tmin


def surface_frames(scene: Scene, ground_material, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                   gid: np.ndarray, texture: bool = True):
    """Per-hit surface data for shading.

    Args:
        ground_material: callable (x, y) -> int material index of the ground.
        dirs: float32 [3, N] ray directions of the hits, t: float32 [N] their distances, gid: int32 [N].
        texture: also compute texture coordinates, tints and windows (a LiDAR needs only normals
            and materials).

    Returns:
        (normal float32 [3, N], s, t texture coordinates float32 [N] in metres, material int [N],
         tint float32 [N, 3], window mask bool [N]); the last four are None without ``texture``.
    """
    n = len(t)
    o = np.asarray(origin, dtype=np.float64)
    # Hit points relative to the sensor in float32 (sub-millimetre within 250 m); object-local
    # coordinates add the (float64) sensor-to-object offset, so they stay exact far from the origin.
    rel = dirs * t
    normal = np.zeros((3, n), dtype=np.float32)
    mat = np.zeros(n, dtype=np.int64)
    if texture:
        ts = np.zeros(n, dtype=np.float32)
        tt = np.zeros(n, dtype=np.float32)
        tint = np.ones((n, 3), dtype=np.float32)
        window = np.zeros(n, dtype=bool)
    else:
        ts = tt = tint = window = None

    g = np.nonzero(gid == GROUND_GID)[0]
    if len(g):
        px = rel[0, g] + o[0]
        py = rel[1, g] + o[1]
        gx, gy = scene.ground.gradient(px, py)
        nz = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
        normal[0, g] = -gx * nz
        normal[1, g] = -gy * nz
        normal[2, g] = nz
        if texture:
            ts[g], tt[g] = px, py
        mat[g] = ground_material(px, py)

    nb, nc, _ = scene.counts
    obj = np.nonzero((gid != GROUND_GID) & (gid != NO_HIT))[0]
    if len(obj):
        ids = gid[obj]
        mat[obj] = scene.material[ids]
        if texture:
            tint[obj] = scene.tint[ids]
        kind = scene.kind_of(ids)
        for k, table, first in ((0, scene.boxes, 0), (1, scene.cylinders, nb), (2, scene.ellipsoids, nb + nc)):
            sel = obj[kind == k]
            if len(sel) == 0:
                continue
            p = table[gid[sel] - first]
            # hit point relative to the object's axis (x, y) and in world z
            rx = rel[0, sel] + (o[0] - p[:, 0]).astype(np.float32)
            ry = rel[1, sel] + (o[1] - p[:, 1]).astype(np.float32)
            pz = rel[2, sel] + np.float32(o[2])
            if k == 0:
                c, sn = np.cos(p[:, 6]).astype(np.float32), np.sin(p[:, 6]).astype(np.float32)
                lx, ly = c * rx + sn * ry, c * ry - sn * rx
                z0, z1 = p[:, 2].astype(np.float32), p[:, 3].astype(np.float32)
                hx, hy = p[:, 4].astype(np.float32), p[:, 5].astype(np.float32)
                lz = pz - 0.5 * (z0 + z1)
                ax, ay, az = np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / (0.5 * (z1 - z0))
                fx = (ax >= ay) & (ax >= az)
                fy = ~fx & (ay >= az)
                fz = ~fx & ~fy
                sx, sy = np.sign(lx), np.sign(ly)
                normal[0, sel] = np.where(fx, sx * c, np.where(fy, -sy * sn, 0.0))
                normal[1, sel] = np.where(fx, sx * sn, np.where(fy, sy * c, 0.0))
                normal[2, sel] = np.where(fz, np.sign(lz), 0.0)
                if not texture:
                    continue
                off = scene.texoff[gid[sel]]
                ts[sel] = off[:, 0] + np.where(fx, ly, lx)
                tt[sel] = off[:, 1] + np.where(fz, ly, pz)
                # Roofs of buildings look like roofs; windows on their walls above the ground floor.
                building = WINDOWS[mat[sel]]
                if building.any():
                    mat[sel] = np.where(fz & building, MATERIALS['roof'][0], mat[sel])
                    h_above = pz - z0
                    wx = np.mod(np.where(fx, ly + hy, lx + hx), 3.1) * (1 / 3.1)
                    wz = np.mod(h_above, 3.2) * (1 / 3.2)
                    window[sel] = (building & ~fz & (h_above > 2.0) & (pz < z1 - 0.6) & (wx > 0.25) & (wx < 0.75)
                                   & (wz > 0.3) & (wz < 0.78))
            elif k == 1:
                r = p[:, 4].astype(np.float32)
                cap = pz > (p[:, 3] - 1e-3).astype(np.float32)
                normal[0, sel] = np.where(cap, 0.0, rx / r)
                normal[1, sel] = np.where(cap, 0.0, ry / r)
                normal[2, sel] = cap
                if not texture:
                    continue
                off = scene.texoff[gid[sel]]
                ts[sel] = off[:, 0] + np.where(cap, rx, np.arctan2(ry, rx) * r)
                tt[sel] = off[:, 1] + np.where(cap, ry, pz)
            else:
                r2 = (1.0 / p[:, 3] ** 2).astype(np.float32)
                nv = np.stack([rx * r2, ry * r2, (pz - p[:, 2].astype(np.float32)) / (p[:, 4] ** 2).astype(np.float32)])
                normal[:, sel] = nv / np.sqrt((nv * nv).sum(axis=0))
                if not texture:
                    continue
                off = scene.texoff[gid[sel]]
                ts[sel] = off[:, 0] + np.arctan2(ry, rx) * p[:, 3].astype(np.float32)
                tt[sel] = off[:, 1] + pz
    return normal, ts, tt, mat, tint, window


def render_camera(
    scene: Scene, textures: Textures, ground_material, grid: PinholeGrid, tmax: float = 250.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera.

    Returns:
        (uint8 [H, W, 3] RGB image, float32 [H, W] depth along the optical axis, 0 = sky).
    """
    h, w = grid.shape
    t, gid = cast(scene, grid, tmax)
    hit = np.nonzero(np.isfinite(t))[0]
    dirs = grid.dirs[:, hit]
    th = t[hit]
    normal, s, tt, mat, tint, window = surface_frames(scene, ground_material, grid.origin, dirs, th, gid[hit])
    length = np.sqrt(dirs[0] * dirs[0] + dirs[1] * dirs[1] + dirs[2] * dirs[2])
    rng_m = th * length
    cos_in = np.abs(normal[0] * dirs[0] + normal[1] * dirs[1] + normal[2] * dirs[2]) / length
    inv_texel = (1.0 / (_TEXEL * SCALE))[mat]
    # Footprint of a pixel on the surface in texels: range / f, stretched by the slant (geometric
    # mean of the two axes, between blurring across and aliasing along a grazing surface).
    footprint = rng_m * (inv_texel / np.float32(grid.K[0, 0])) / np.sqrt(np.maximum(cos_in, 0.05))
    noise = textures.sample(s * inv_texel, tt * inv_texel, footprint)
    sun = SUN.astype(np.float32)
    lambert = np.maximum(sun[0] * normal[0] + sun[1] * normal[1] + sun[2] * normal[2], 0.0)
    fog = np.exp(rng_m * np.float32(-1.0 / HAZE))
    contrast = np.where(window, np.float32(0.35), CONTRAST[mat])
    gain = (1.0 + contrast * noise) * (AMBIENT + (1.0 - AMBIENT) * lambert) * fog
    # Channel planes (contiguous 1-D work), merged to HxWx3 at the end.
    elev = grid.dirs[2] / np.sqrt(grid.dirs[0] ** 2 + grid.dirs[1] ** 2 + grid.dirs[2] ** 2)
    sky_t = np.clip(elev * 3.0, 0.0, 1.0)
    planes = []
    for c in range(3):
        albedo = np.where(window, _GLASS[c], ALBEDO[mat, c] * tint[:, c])
        plane = _HAZE_RGB[c] + (_SKY_RGB[c] - _HAZE_RGB[c]) * sky_t
        plane[hit] = albedo * gain + _HAZE_RGB[c] * (1.0 - fog)
        planes.append(np.clip(plane * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(h, w))
    rgb = cv2.merge(planes)
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(h, w)
    return rgb, depth
