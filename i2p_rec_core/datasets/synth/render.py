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
        lvl = np.clip(np.log2(np.maximum(footprint, 1e-6)) + 0.5, 0.0, len(self.levels) - 1.001)
        lo = lvl.astype(np.int32)
        w = (lvl - lo).astype(np.float32)
        width = 1024
        for k, tile in enumerate(self.levels):
            sel = np.nonzero((lo == k) | (lo + 1 == k))[0]
            if len(sel) == 0:
                continue
            m = len(sel)
            pad = (-m) % width
            size = tile.shape[0]
            inv = 1.0 / (1 << k)
            mx = np.mod(s[sel] * inv, size).astype(np.float32)
            my = np.mod(t[sel] * inv, size).astype(np.float32)
            if pad:
                mx = np.concatenate([mx, np.zeros(pad, np.float32)])
                my = np.concatenate([my, np.zeros(pad, np.float32)])
            val = cv2.remap(tile, mx.reshape(-1, width), my.reshape(-1, width), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP).reshape(-1)[:m]
            weight = np.where(lo[sel] == k, 1.0 - w[sel], w[sel])
            out[sel] += weight * val
        return out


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
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        cam = np.stack([((u - cx) / fx).ravel(), ((v - cy) / fy).ravel(), np.ones(u.size)])
        self.dirs = (self.R @ cam).astype(np.float32)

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
                    s = (near - za) / (zb - za)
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
        return r0, r1, c0, c1


def surface_frames(scene: Scene, ground_material, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                   gid: np.ndarray):
    """Per-hit surface data for shading.

    Args:
        ground_material: callable (x, y) -> int material index of the ground.
        dirs: float32 [3, N] ray directions of the hits, t: float32 [N] their distances, gid: int32 [N].

    Returns:
        (normal float32 [3, N], s, t texture coordinates float32 [N] in metres, material int [N],
         tint float32 [N, 3], window mask bool [N]).
    """
    n = len(t)
    o = np.asarray(origin, dtype=np.float64)
    # Points relative to the sensor (float32 is plenty there), world = origin + rel.
    rel = dirs * t
    px = o[0] + rel[0].astype(np.float64)
    py = o[1] + rel[1].astype(np.float64)
    pz = o[2] + rel[2].astype(np.float64)
    normal = np.zeros((3, n), dtype=np.float32)
    ts = np.zeros(n, dtype=np.float64)
    tt = np.zeros(n, dtype=np.float64)
    mat = np.zeros(n, dtype=np.int64)
    tint = np.ones((n, 3), dtype=np.float32)
    window = np.zeros(n, dtype=bool)

    g = np.nonzero(gid == GROUND_GID)[0]
    if len(g):
        gx, gy = scene.ground.gradient(px[g], py[g])
        nz = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
        normal[:, g] = np.stack([-gx * nz, -gy * nz, nz])
        ts[g], tt[g] = px[g], py[g]
        mat[g] = ground_material(px[g], py[g])

    nb, nc, _ = scene.counts
    obj = np.nonzero((gid != GROUND_GID) & (gid != NO_HIT))[0]
    if len(obj):
        ids = gid[obj]
        mat[obj] = scene.material[ids]
        tint[obj] = scene.tint[ids]
        off = scene.texoff[ids].astype(np.float64)
        ts[obj], tt[obj] = off[:, 0], off[:, 1]
        kind = scene.kind_of(ids)

        b = obj[kind == 0]
        if len(b):
            p = scene.boxes[gid[b]]
            c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
            rx, ry = px[b] - p[:, 0], py[b] - p[:, 1]
            lx, ly, lz = c * rx + s * ry, -s * rx + c * ry, pz[b] - 0.5 * (p[:, 2] + p[:, 3])
            ax = np.abs(lx) / p[:, 4]
            ay = np.abs(ly) / p[:, 5]
            az = np.abs(lz) / (0.5 * (p[:, 3] - p[:, 2]))
            fx = (ax >= ay) & (ax >= az)
            fy = ~fx & (ay >= az)
            fz = ~fx & ~fy
            sx, sy = np.sign(lx), np.sign(ly)
            normal[0, b] = np.where(fx, sx * c, np.where(fy, -sy * s, 0.0))
            normal[1, b] = np.where(fx, sx * s, np.where(fy, sy * c, 0.0))
            normal[2, b] = np.where(fz, np.sign(lz), 0.0)
            ts[b] += np.where(fx, ly, lx)
            tt[b] += np.where(fz, ly, pz[b])
            # Roofs of buildings look like roofs; windows on their walls above the ground floor.
            is_building = WINDOWS[mat[b]]
            mat[b] = np.where(fz & is_building, MATERIALS['roof'][0], mat[b])
            h_above = pz[b] - p[:, 2]
            fs = np.where(fx, ly + p[:, 5], lx + p[:, 4])
            wx = np.mod(fs, 3.1) / 3.1
            wz = np.mod(h_above, 3.2) / 3.2
            window[b] = is_building & ~fz & (h_above > 2.0) & (pz[b] < p[:, 3] - 0.6) & (wx > 0.25) & (wx < 0.75) \
                & (wz > 0.3) & (wz < 0.78)

        cy = obj[kind == 1]
        if len(cy):
            p = scene.cylinders[gid[cy] - nb]
            rx, ry = px[cy] - p[:, 0], py[cy] - p[:, 1]
            cap = pz[cy] > p[:, 3] - 1e-3
            r = p[:, 4]
            normal[0, cy] = np.where(cap, 0.0, rx / r)
            normal[1, cy] = np.where(cap, 0.0, ry / r)
            normal[2, cy] = np.where(cap, 1.0, 0.0)
            ts[cy] += np.where(cap, rx, np.arctan2(ry, rx) * r)
            tt[cy] += np.where(cap, ry, pz[cy])

        e = obj[kind == 2]
        if len(e):
            p = scene.ellipsoids[gid[e] - nb - nc]
            rx, ry, rz = px[e] - p[:, 0], py[e] - p[:, 1], pz[e] - p[:, 2]
            nv = np.stack([rx / p[:, 3] ** 2, ry / p[:, 3] ** 2, rz / p[:, 4] ** 2])
            normal[:, e] = nv / np.linalg.norm(nv, axis=0)
            ts[e] += np.arctan2(ry, rx) * p[:, 3]
            tt[e] += pz[e]
    return normal, ts.astype(np.float32), tt.astype(np.float32), mat, tint, window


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
    length = np.sqrt((dirs * dirs).sum(axis=0))
    rng_m = th * length
    cos_in = np.abs((normal * dirs).sum(axis=0)) / length
    texel = (_TEXEL * SCALE[mat]).astype(np.float32)
    # Footprint of a pixel on the surface in texels: range / f, stretched by the slant (geometric
    # mean of the two axes, between blurring across and aliasing along a grazing surface).
    footprint = rng_m / grid.K[0, 0] / np.sqrt(np.maximum(cos_in, 0.05)) / texel
    noise = textures.sample(s / texel, tt / texel, footprint)
    albedo = ALBEDO[mat] * tint
    albedo = np.where(window[:, None], np.array([0.16, 0.19, 0.24], np.float32), albedo)
    contrast = np.where(window, 0.35, CONTRAST[mat])
    lambert = np.maximum(SUN.astype(np.float32) @ normal, 0.0)
    shade = AMBIENT + (1.0 - AMBIENT) * lambert
    colour = albedo * ((1.0 + contrast * noise) * shade)[:, None]
    fog = np.exp(-rng_m / HAZE)[:, None]
    haze = np.array([0.72, 0.78, 0.86], np.float32)
    colour = colour * fog + haze * (1.0 - fog)
    # Sky: a vertical gradient by ray elevation.
    elev = grid.dirs[2] / np.sqrt((grid.dirs * grid.dirs).sum(axis=0))
    sky_t = np.clip(elev * 3.0, 0.0, 1.0)[:, None]
    img = haze * (1.0 - sky_t) + np.array([0.42, 0.58, 0.85], np.float32) * sky_t
    img[hit] = colour
    rgb = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3)
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(h, w)
    return rgb, depth
