"""The world of a synthetic town and the one ray caster every sensor uses.

A scene is a ground heightfield plus three kinds of primitives, enough for a town seen in plan
view: yaw-rotated boxes (buildings, walls, hedges, car bodies), vertical cylinders (trunks,
poles) and vertical ellipsoids (tree crowns). Every primitive has a global id ``gid`` (boxes
first, then cylinders, then ellipsoids) that indexes its appearance arrays.

Casting is vectorised per sensor: a sensor is a regular grid of rays from one origin (a pinhole
camera's pixels, a spinning LiDAR's beams x azimuths). Each primitive's bounding box is mapped to
the rectangle of ray-grid cells it can cover (perspective projection for a camera, azimuth and
elevation bounds for a LiDAR), and all (ray, primitive) pairs of those rectangles are intersected
in large numpy batches. The nearest hit per ray is kept with one ``np.minimum.at`` on a packed
int64 key (float32 distance bits << 32 | gid): order independent, so the result is deterministic.
This screen-space culling plays the role a 2-D grid plays in a classic ray tracer: work is
proportional to the area each object covers, not to rays x objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

__all__ = [
    'GROUND_GID',
    'NO_HIT',
    'Ground',
    'RayGrid',
    'Scene',
    'cast',
]

#: gid written where a ray hits the ground
GROUND_GID = 2**31 - 2
#: gid written where a ray hits nothing
NO_HIT = -1
_EMPTY_KEY = np.iinfo(np.int64).max
# Pairs intersected per batch: large enough to amortise numpy's call overhead, small enough for
# the temporaries (a few dozen float32 arrays of 256 KB) to stay in the CPU's caches (measured
# ~10 % faster than batches of 1M).
_CHUNK = 1 << 16
# Occlusion culling: tile size in ray-grid cells, and the nearest-distance bounds between passes.
_TILE = 8
_PASSES = (12.0, 30.0, 70.0)


@dataclass(frozen=True)
class Ground:
    """A gently curved ground: ``z = base + a x + b y + (c x^2 + 2 d x y + e y^2) / 2``.

    A quadratic surface is gentle slope plus gentle hill, hollow or saddle across a town, and a
    ray meets it where a quadratic in t vanishes: an exact, closed-form intersection for every
    ray at the cost of a square root.

    Attributes:
        base: height at the origin, metres.
        slope: (a, b), the gradient at the origin.
        curvature: (c, d, e), the (constant) Hessian entries, 1/m.
    """

    base: float
    slope: tuple[float, float]
    curvature: tuple[float, float, float]

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """float64 heights at world (x, y)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        c, d, e = self.curvature
        return self.base + self.slope[0] * x + self.slope[1] * y + 0.5 * (c * x * x + 2 * d * x * y + e * y * y)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) at world (x, y), float64."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        c, d, e = self.curvature
        return self.slope[0] + c * x + d * y, self.slope[1] + d * x + e * y

    def intersect(self, origin: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray,
                  tmax: float) -> np.ndarray:
        """float32 [N] ray parameter of the first ground hit of rays ``origin + t d`` (inf: none within tmax).

        ``f(t) = z_ray(t) - ground(t) = A t^2 + B t + C`` with C > 0 above the ground; the first
        positive root is taken with the numerically stable form of the quadratic formula.
        """
        o = np.asarray(origin, dtype=np.float64)
        c, d, e = self.curvature
        gx, gy = (float(v) for v in self.gradient(o[0], o[1]))
        # float32 is plenty relative to the origin (the coefficients are O(1) and O(1e-5)).
        C = np.float32(o[2] - float(self.height(o[0], o[1])))
        B = dz - np.float32(gx) * dx - np.float32(gy) * dy
        A = np.float32(-0.5 * c) * dx * dx - np.float32(d) * dx * dy - np.float32(0.5 * e) * dy * dy
        disc = B * B - 4 * A * C
        with np.errstate(divide='ignore', invalid='ignore'):
            q = -0.5 * (B + np.copysign(np.sqrt(np.maximum(disc, 0.0)), B))
            r1 = q / A
            r2 = C / q
        r1 = np.where(r1 > 0, r1, np.float32(np.inf))
        r2 = np.where(r2 > 0, r2, np.float32(np.inf))
        t = np.where((disc >= 0) & (np.minimum(r1, r2) <= tmax) & (C > 0), np.minimum(r1, r2), np.float32(np.inf))
        return t.astype(np.float32, copy=False)


@dataclass(frozen=True)
class Scene:
    """Ground plus primitives and their appearance.

    Attributes:
        ground: the heightfield.
        boxes: float64 [Nb, 7] (cx, cy, z0, z1, hx, hy, yaw): a box of half extents hx, hy about
            (cx, cy), turned by yaw about z, from height z0 to z1.
        cylinders: float64 [Nc, 5] (cx, cy, z0, z1, r): vertical, with a top cap.
        ellipsoids: float64 [Ne, 5] (cx, cy, cz, rxy, rz): axis-aligned with a vertical axis.
        material: int16 [N] material index per gid (see :mod:`.render`).
        tint: float32 [N, 3] colour multiplier per gid.
        texoff: float32 [N, 2] texture offset per gid (metres), so equal objects do not look alike.
    """

    ground: Ground
    boxes: np.ndarray
    cylinders: np.ndarray
    ellipsoids: np.ndarray
    material: np.ndarray
    tint: np.ndarray
    texoff: np.ndarray

    @property
    def counts(self) -> tuple[int, int, int]:
        return len(self.boxes), len(self.cylinders), len(self.ellipsoids)

    def __len__(self) -> int:
        return sum(self.counts)

    def kind_of(self, gid: np.ndarray) -> np.ndarray:
        """int8 [N]: 0 box, 1 cylinder, 2 ellipsoid for valid gids."""
        nb, nc, _ = self.counts
        return (gid >= nb).astype(np.int8) + (gid >= nb + nc).astype(np.int8)

    def merged(self, other: Scene) -> Scene:
        """This scene's primitives plus ``other``'s (same ground); gids are renumbered kind by kind."""
        def cat(parts: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(parts, axis=0)
        nb, nc, _ = self.counts
        ob, oc, _ = other.counts

        def split(a: np.ndarray, n_b: int, n_c: int) -> list[np.ndarray]:
            return [a[:n_b], a[n_b:n_b + n_c], a[n_b + n_c:]]
        parts = {}
        for name in ('material', 'tint', 'texoff'):
            mine, theirs = split(getattr(self, name), nb, nc), split(getattr(other, name), ob, oc)
            parts[name] = cat([mine[0], theirs[0], mine[1], theirs[1], mine[2], theirs[2]])
        return Scene(
            self.ground, cat([self.boxes, other.boxes]), cat([self.cylinders, other.cylinders]),
            cat([self.ellipsoids, other.ellipsoids]), **parts,
        )

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(corners float64 [N, 8, 3], centres [N, 3], radii [N]) of the bounding boxes, computed once."""
        corners = self.corners()
        centre = corners.mean(axis=1)
        radius = np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)
        return corners, centre, radius

    def corners(self) -> np.ndarray:
        """float64 [N, 8, 3] bounding-box corners per gid (exact for boxes, the AABB otherwise).

        Corner i has bit 0 -> +x side, bit 1 -> +y side, bit 2 -> top.
        """
        out = []
        bit = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)
        sx, sy, top = bit[:, 0] * 2 - 1, bit[:, 1] * 2 - 1, bit[:, 2]
        b = self.boxes
        if len(b):
            c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
            lx, ly = b[:, 4:5] * sx, b[:, 5:6] * sy
            out.append(np.stack([b[:, 0:1] + c * lx - s * ly, b[:, 1:2] + s * lx + c * ly,
                                 b[:, 2:3] + (b[:, 3:4] - b[:, 2:3]) * top], axis=-1))
        cy = self.cylinders
        if len(cy):
            r = cy[:, 4:5]
            out.append(np.stack([cy[:, 0:1] + r * sx, cy[:, 1:2] + r * sy,
                                 cy[:, 2:3] + (cy[:, 3:4] - cy[:, 2:3]) * top], axis=-1))
        e = self.ellipsoids
        if len(e):
            r, rz = e[:, 3:4], e[:, 4:5]
            out.append(np.stack([e[:, 0:1] + r * sx, e[:, 1:2] + r * sy, e[:, 2:3] + rz * (2 * top - 1)], axis=-1))
        if not out:
            return np.zeros((0, 8, 3))
        return np.concatenate(out, axis=0)


class RayGrid(Protocol):
    """A sensor: rows x cols rays from one world origin.

    ``dirs`` are float32 [3, rows * cols] world directions (row-major cells); a hit's ``t`` is in
    units of the direction's length (a camera uses z_optical = 1, so t is depth; a LiDAR uses
    unit vectors, so t is range).
    """

    shape: tuple[int, int]
    origin: np.ndarray
    dirs: np.ndarray
    wrap_cols: bool

    def rects(self, corners: np.ndarray, tmax: float) -> tuple[np.ndarray, ...]:
        """int64 (r0, r1, c0, c1) [M]: the cell rectangle each bounding box can cover (empty if r0 >= r1),
        and float64 tmin [M]: a lower bound of the distance t of any hit on the box."""
        ...


def _pairs(r0, r1, c0, c1, cols: int, wrap: bool) -> np.ndarray:
    """int32 [P] ray indices of all cells of the rectangles, rectangle after rectangle, row-major."""
    # int32 throughout: a grid has far fewer than 2**31 cells, and 32-bit division is much faster.
    w = (c1 - c0).astype(np.int32)
    n = (r1 - r0).astype(np.int32) * w
    k = np.arange(int(n.sum()), dtype=np.int32) - np.repeat((np.cumsum(n) - n).astype(np.int32), n)
    q, rem = np.divmod(k, np.repeat(w, n))
    row = np.repeat(r0.astype(np.int32), n) + q
    col = np.repeat(c0.astype(np.int32), n) + rem
    if wrap:
        col %= cols
    row *= cols
    row += col
    return row


def _prep_boxes(p: np.ndarray, o: np.ndarray) -> list[np.ndarray]:
    """Per-box float32 terms of the slab test, relative to the ray origin o: (c, s, ox, oy, oz, hx, hy, hz)."""
    c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
    rx, ry = o[0] - p[:, 0], o[1] - p[:, 1]
    return [a.astype(np.float32) for a in (
        c, s, c * rx + s * ry, -s * rx + c * ry, o[2] - 0.5 * (p[:, 2] + p[:, 3]),
        p[:, 4], p[:, 5], 0.5 * (p[:, 3] - p[:, 2]))]


def _hit_boxes(q: list[np.ndarray], dx, dy, dz) -> np.ndarray:
    """float32 [P] entry distance of rays into boxes (inf: miss, or the origin is inside)."""
    c, s, ox, oy, oz, hx, hy, hz = q
    lx = c * dx + s * dy
    ly = c * dy - s * dx
    with np.errstate(divide='ignore', invalid='ignore'):
        tn = tf = None
        for oa, la, ha in ((ox, lx, hx), (oy, ly, hy), (oz, dz, hz)):
            inv = 1.0 / la
            t1 = (-ha - oa) * inv
            t2 = (ha - oa) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tn = lo if tn is None else np.maximum(tn, lo)
            tf = hi if tf is None else np.minimum(tf, hi)
    return np.where((tn <= tf) & (tn > 0), tn, np.float32(np.inf))


def _prep_cylinders(p: np.ndarray, o: np.ndarray) -> list[np.ndarray]:
    """Per-cylinder float32 terms: (ox, oy, r^2, z0 - oz, z1 - oz)."""
    return [a.astype(np.float32) for a in (o[0] - p[:, 0], o[1] - p[:, 1], p[:, 4] ** 2, p[:, 2] - o[2],
                                           p[:, 3] - o[2])]


def _hit_cylinders(q: list[np.ndarray], dx, dy, dz) -> np.ndarray:
    """float32 [P] first hit of rays with vertical cylinders with a top cap."""
    ox, oy, r2, z0, z1 = q
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    cc = ox * ox + oy * oy - r2
    disc = b * b - a * cc
    with np.errstate(divide='ignore', invalid='ignore'):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
        zs = ts * dz
        side = (disc >= 0) & (ts > 0) & (zs >= z0) & (zs <= z1) & (cc > 0)
        tc = z1 / dz
        cx = ox + tc * dx
        cy = oy + tc * dy
        cap = (z1 < 0) & (dz < 0) & (cx * cx + cy * cy <= r2)
    t = np.where(side, ts, np.float32(np.inf))
    return np.where(cap, np.minimum(t, tc), t)


def _prep_ellipsoids(p: np.ndarray, o: np.ndarray) -> list[np.ndarray]:
    """Per-ellipsoid float32 terms in the unit-sphere space: (1/r, 1/rz, ox, oy, oz)."""
    ir, irz = 1.0 / p[:, 3], 1.0 / p[:, 4]
    return [a.astype(np.float32) for a in (ir, irz, (o[0] - p[:, 0]) * ir, (o[1] - p[:, 1]) * ir,
                                           (o[2] - p[:, 2]) * irz)]


def _hit_ellipsoids(q: list[np.ndarray], dx, dy, dz) -> np.ndarray:
    """float32 [P] entry distance of rays into ellipsoids."""
    ir, irz, ox, oy, oz = q
    ex, ey, ez = dx * ir, dy * ir, dz * irz
    a = ex * ex + ey * ey + ez * ez
    b = ox * ex + oy * ey + oz * ez
    cc = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * cc
    with np.errstate(invalid='ignore'):
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where((disc >= 0) & (t > 0) & (cc > 0), t, np.float32(np.inf))


_KINDS = ((_prep_boxes, _hit_boxes), (_prep_cylinders, _hit_cylinders), (_prep_ellipsoids, _hit_ellipsoids))


def _depth(zkey: np.ndarray, t_ground: np.ndarray) -> np.ndarray:
    """float32 [R*C] current nearest distance per ray (objects so far and ground; inf: nothing)."""
    t = (zkey >> 32).astype(np.int32).view(np.float32)
    t = np.where(zkey == _EMPTY_KEY, np.float32(np.inf), t)
    return np.minimum(t, t_ground)


class _TileMax:
    """The farthest hit in any rectangle of 8x8-cell tiles: a 2-D sparse table of maxima.

    ``covered(r0, r1, c0, c1)`` (cell ranges, columns possibly past the wrap) is that maximum; an
    object whose nearest possible hit is farther than it is hidden on every ray it could reach.
    Padding tiles and rays with no hit yet count as infinitely far, which never hides anything.
    """

    def __init__(self, depth: np.ndarray, rows: int, cols: int, wrap: bool) -> None:
        tr, tc = -(-rows // _TILE), -(-cols // _TILE)
        pad = np.full((tr * _TILE, tc * _TILE), np.inf, dtype=np.float32)
        pad[:rows, :cols] = depth.reshape(rows, cols)
        base = pad.reshape(tr, _TILE, tc, _TILE).max(axis=(1, 3))
        kr, kc = tr.bit_length(), tc.bit_length()
        table = np.full((kr, kc, tr, tc), np.inf, dtype=np.float32)
        table[0, 0] = base
        for j in range(1, kc):
            h, n = 1 << (j - 1), tc - (1 << j) + 1
            table[0, j, :, :n] = np.maximum(table[0, j - 1, :, :n], table[0, j - 1, :, h:h + n])
        for i in range(1, kr):
            h, n = 1 << (i - 1), tr - (1 << i) + 1
            table[i, :, :n] = np.maximum(table[i - 1, :, :n], table[i - 1, :, h:h + n])
        self.table, self.shape, self.cols, self.wrap = table, (tr, tc), cols, wrap

    def _query(self, a0, a1, b0, b1) -> np.ndarray:
        """Max over tiles [a0, a1) x [b0, b1) (non-empty)."""
        i = np.floor(np.log2(a1 - a0)).astype(np.int64)
        j = np.floor(np.log2(b1 - b0)).astype(np.int64)
        a2, b2 = a1 - (1 << i), b1 - (1 << j)
        t = self.table
        return np.maximum(np.maximum(t[i, j, a0, b0], t[i, j, a2, b0]), np.maximum(t[i, j, a0, b2], t[i, j, a2, b2]))

    def covered(self, r0, r1, c0, c1) -> np.ndarray:
        tc = self.shape[1]
        a0, a1 = r0 // _TILE, -(-r1 // _TILE)
        past = c1 > self.cols  # wrapped rectangles: [c0, cols) and [0, c1 - cols)
        e1 = np.where(past, self.cols, c1)
        out = self._query(a0, a1, c0 // _TILE, np.minimum(-(-e1 // _TILE), tc))
        if past.any():
            w = np.nonzero(past)[0]
            second = self._query(a0[w], a1[w], np.zeros(len(w), np.int64),
                                 np.minimum(-(-(c1[w] - self.cols) // _TILE), tc))
            out[w] = np.maximum(out[w], second)
        return out


def cast(scene: Scene, grid: RayGrid, tmax: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray of a sensor.

    Primitives go nearest first in a few passes; before each later pass, those hidden behind what
    is already hit (:class:`_TileMax`) are dropped: in a street, the buildings along it hide most
    of the town behind them, about a third of all ray-primitive pairs.

    Returns:
        t: float32 [rows * cols] hit distance in the grid's direction units (inf: none within tmax).
        gid: int32 [rows * cols] primitive hit, GROUND_GID for the ground, NO_HIT for none.
    """
    rows, cols = grid.shape
    o = np.asarray(grid.origin, dtype=np.float64)
    dx, dy, dz = grid.dirs
    t_ground = scene.ground.intersect(o, dx, dy, dz, tmax)
    zkey = np.full(rows * cols, _EMPTY_KEY, dtype=np.int64)
    corners, centre, radius = scene.bounds
    if len(corners):
        # Distance culling on the bounding sphere.
        idx = np.nonzero(np.linalg.norm(centre - o, axis=1) - radius < tmax)[0]
        r0, r1, c0, c1, tmin = grid.rects(corners[idx], tmax)
        keep = np.nonzero((r1 > r0) & (c1 > c0) & (tmin <= tmax))[0]
        order = keep[np.argsort(tmin[keep], kind='stable')]
        idx, r0, r1, c0, c1, tmin = idx[order], r0[order], r1[order], c0[order], c1[order], tmin[order]
        bounds = [0, *np.searchsorted(tmin, _PASSES), len(idx)]
        for p in range(len(bounds) - 1):
            sel = np.arange(bounds[p], bounds[p + 1])
            if len(sel) == 0:
                continue
            if p > 0:
                tiles = _TileMax(_depth(zkey, t_ground), rows, cols, grid.wrap_cols)
                sel = sel[tiles.covered(r0[sel], r1[sel], c0[sel], c1[sel]) >= tmin[sel]]
            _intersect(scene, sel, idx, r0, r1, c0, c1, o, grid, zkey, tmax)
    t_obj = np.full(rows * cols, np.inf, dtype=np.float32)
    gid = np.full(rows * cols, NO_HIT, dtype=np.int32)
    hit = zkey != _EMPTY_KEY
    t_obj[hit] = (zkey[hit] >> 32).astype(np.int32).view(np.float32)
    gid[hit] = (zkey[hit] & 0xFFFFFFFF).astype(np.int32)
    ground = t_ground < t_obj
    gid[ground] = GROUND_GID
    return np.minimum(t_obj, t_ground), gid


def _intersect(scene: Scene, sel, idx, r0, r1, c0, c1, o, grid: RayGrid, zkey: np.ndarray, tmax: float) -> None:
    """Intersect the rays of the rectangles ``sel`` with their primitives ``idx[sel]``; keep nearest in zkey."""
    cols = grid.shape[1]
    dx, dy, dz = grid.dirs
    kinds = scene.kind_of(idx[sel])
    nb, nc, _ = scene.counts
    tables = (scene.boxes, scene.cylinders, scene.ellipsoids)
    firsts = (0, nb, nb + nc)
    for kind in range(3):
        ks = sel[kinds == kind]
        if len(ks) == 0:
            continue
        n = (r1[ks] - r0[ks]) * (c1[ks] - c0[ks])
        # Batches of whole rectangles of about _CHUNK pairs.
        batch = (np.cumsum(n) - n) // _CHUNK
        prep, hitter = _KINDS[kind]
        terms = prep(tables[kind][idx[ks] - firsts[kind]], o)
        for part in np.split(np.arange(len(ks)), np.nonzero(np.diff(batch))[0] + 1):
            q = ks[part]
            counts = n[part]
            ray = _pairs(r0[q], r1[q], c0[q], c1[q], cols, grid.wrap_cols)
            t = hitter([np.repeat(a[part], counts) for a in terms], dx[ray], dy[ray], dz[ray])
            ok = np.nonzero(t <= tmax)[0]
            gids = np.repeat(idx[q].astype(np.int64), counts)[ok]
            key = (t[ok].view(np.int32).astype(np.int64) << 32) | gids
            np.minimum.at(zkey, ray[ok], key)
