"""A procedural town from one seed: streets with blocks and loops, buildings, trees, poles, walls.

Layout: a jittered grid of junctions with irregular block sizes; some streets are removed (every
junction keeps two, the network stays connected), which merges blocks into larger, irregular ones.
Each side of each street gets a district character (urban, residential, park, industrial) and is
filled lot by lot: buildings of varied footprint, height and set-back, houses with hedges and
fences, halls behind walls, open lawns with scattered trees; along the kerb street lights and
rows of trees. Anything that would stand in a street (at a junction, where another street
passes) is dropped. Parking slots along wide streets and in yards are kept as *slots*: which are
occupied is up to each drive (see :mod:`.drive`), so a map goes stale the way a real one does.

The ground is a gentle heightfield; its surface materials (asphalt, markings, sidewalk, grass,
paving) live in a 0.1 m raster drawn with OpenCV.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np

from .render import MATERIALS, Textures
from .scene import Ground, Scene

__all__ = ['Roads', 'Town', 'make_town', 'parked_cars']

_RASTER_RES = 0.1  # metres per cell of the ground-material raster
_LANE = 3.2  # driving lane width
_PARK = 2.2  # parking lane width


def _m(name: str) -> int:
    return MATERIALS[name][0]


@dataclass(frozen=True)
class Roads:
    """The street network.

    Attributes:
        nodes: float64 [N, 2] junction positions (world x, y).
        edges: int64 [E, 2] node pairs.
        width: float64 [E] kerb-to-kerb width.
        sidewalk: float64 [E] sidewalk width on each side.
        parking: bool [E] whether the street has a parking lane on both sides.
    """

    nodes: np.ndarray
    edges: np.ndarray
    width: np.ndarray
    sidewalk: np.ndarray
    parking: np.ndarray

    def neighbours(self) -> list[list[tuple[int, int]]]:
        """Per node: (neighbour node, edge index)."""
        adj: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        for e, (a, b) in enumerate(self.edges):
            adj[a].append((int(b), e))
            adj[b].append((int(a), e))
        return adj

    def length(self, e: int) -> float:
        a, b = self.edges[e]
        return float(np.linalg.norm(self.nodes[b] - self.nodes[a]))

    def clearance(self, points: np.ndarray, lot: bool = False) -> np.ndarray:
        """float64 [...] distance of points [..., 2] from the nearest kerb (negative: on a road), or with
        ``lot`` from the nearest sidewalk's outer edge (negative: on a road or a sidewalk)."""
        p = points[..., None, :]
        a = self.nodes[self.edges[:, 0]]
        b = self.nodes[self.edges[:, 1]]
        ab = b - a
        s = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
        d = np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)
        return (d - self.width / 2 - (self.sidewalk if lot else 0.0)).min(axis=-1)


@dataclass(frozen=True)
class Town:
    """A generated town.

    Attributes:
        seed: the town seed.
        roads: street network.
        scene: static primitives (no parked cars) over the ground.
        slots: float64 [K, 4] parking slots (x, y, yaw, kind: 0 kerb, 1 yard).
        raster: uint8 [H, W] ground material per 0.1 m cell, origin ``raster_origin``.
        textures: the town's texture pyramid.
    """

    seed: int
    roads: Roads
    scene: Scene
    slots: np.ndarray
    raster: np.ndarray
    raster_origin: tuple[float, float]
    textures: Textures

    def ground_material(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """int material index of the ground at world (x, y) (grass outside the raster)."""
        h, w = self.raster.shape
        c = np.floor((x - self.raster_origin[0]) / _RASTER_RES).astype(np.int64)
        r = np.floor((y - self.raster_origin[1]) / _RASTER_RES).astype(np.int64)
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        out = np.full(len(c), _m('grass'), dtype=np.int64)
        out[inside] = self.raster[r[inside], c[inside]]
        return out


class _Builder:
    """Accumulates primitives (rows of Scene's tables) with their appearance."""

    def __init__(self, ground: Ground, rng: np.random.Generator) -> None:
        self.ground = ground
        self.rng = rng
        self.boxes: list[tuple] = []
        self.cyl: list[tuple] = []
        self.ell: list[tuple] = []
        self.look: dict[str, list] = {'box': [], 'cyl': [], 'ell': []}
        self.yard_slots: list[tuple] = []

    def _look(self, kind: str, material: str, tint=None) -> None:
        tint = (1.0, 1.0, 1.0) if tint is None else tint
        self.look[kind].append((_m(material), *tint, *self.rng.uniform(0, 50, 2)))

    def box(self, cx, cy, yaw, hx, hy, height, material, tint=None, lift=0.0) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        corners_x = cx + np.array([1, 1, -1, -1]) * hx * c - np.array([1, -1, 1, -1]) * hy * s
        corners_y = cy + np.array([1, 1, -1, -1]) * hx * s + np.array([1, -1, 1, -1]) * hy * c
        zg = self.ground.height(corners_x, corners_y)
        z0 = (zg.min() - 0.4) if lift <= 0 else float(self.ground.height(cx, cy)) + lift
        z1 = float(self.ground.height(cx, cy)) + lift + height if lift > 0 else zg.max() + height
        self.boxes.append((cx, cy, z0, z1, hx, hy, yaw))
        self._look('box', material, tint)

    def cylinder(self, cx, cy, r, height, material, tint=None, base=0.0) -> None:
        zg = float(self.ground.height(cx, cy))
        self.cyl.append((cx, cy, zg - 0.3 + base, zg + base + height, r))
        self._look('cyl', material, tint)

    def ellipsoid(self, cx, cy, z_above, r, rz, material, tint=None) -> None:
        zg = float(self.ground.height(cx, cy))
        self.ell.append((cx, cy, zg + z_above, r, rz))
        self._look('ell', material, tint)

    def tree(self, x, y) -> None:
        rng = self.rng
        trunk_h = rng.uniform(1.8, 3.5)
        self.cylinder(x, y, rng.uniform(0.15, 0.35), trunk_h + 0.5, 'bark')
        r = rng.uniform(1.5, 3.8)
        rz = r * rng.uniform(0.8, 1.5)
        green = rng.uniform(0.75, 1.2, 3) * np.array([1.0, 1.0, 0.9])
        self.ellipsoid(x, y, trunk_h + 0.8 * rz, r, rz, 'foliage', tuple(green))

    def scene(self) -> Scene:
        looks = [np.array(self.look[k], dtype=np.float64).reshape(-1, 6) for k in ('box', 'cyl', 'ell')]
        look = np.concatenate(looks)
        return Scene(
            ground=self.ground,
            boxes=np.array(self.boxes, dtype=np.float64).reshape(-1, 7),
            cylinders=np.array(self.cyl, dtype=np.float64).reshape(-1, 5),
            ellipsoids=np.array(self.ell, dtype=np.float64).reshape(-1, 5),
            material=look[:, 0].astype(np.int16),
            tint=look[:, 1:4].astype(np.float32),
            texoff=look[:, 4:6].astype(np.float32),
        )


def _make_ground(rng: np.random.Generator) -> Ground:
    # Slope under 0.8 % at the centre and curvature radii of 12-50 km: across a 500 m town that
    # is a few metres of hill, hollow or saddle and at most ~3 % slope, gentle like KITTI's towns.
    slope = tuple(float(v) for v in np.clip(rng.normal(0, 0.004, 2), -0.008, 0.008))
    k1, k2 = rng.uniform(2e-5, 8e-5, 2) * rng.choice([-1.0, 1.0], 2)
    ang = rng.uniform(0, np.pi)
    c, s = np.cos(ang), np.sin(ang)
    hess = np.array([[c, -s], [s, c]]) @ np.diag([k1, k2]) @ np.array([[c, s], [-s, c]])
    return Ground(0.0, slope, (float(hess[0, 0]), float(hess[0, 1]), float(hess[1, 1])))


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adj = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    stack = [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


def _make_roads(rng: np.random.Generator, blocks: tuple[int, int]) -> Roads:
    nx, ny = blocks[0] + 1, blocks[1] + 1
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(60, 115, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(60, 115, ny - 1))])
    gx, gy = np.meshgrid(xs - xs[-1] / 2, ys - ys[-1] / 2, indexing='ij')
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1) + np.clip(rng.normal(0, 5, (nx * ny, 2)), -10, 10)
    edges = []
    for i in range(nx):
        for j in range(ny):
            k = i * ny + j
            if i + 1 < nx:
                edges.append((k, k + ny))
            if j + 1 < ny:
                edges.append((k, k + 1))
    # Remove some streets: irregular blocks, but every junction keeps two streets (no dead ends,
    # so a drive never has to turn round) and the network stays connected.
    order = rng.permutation(len(edges))
    target = int(0.15 * len(edges))
    removed = 0
    for e in order:
        if removed >= target:
            break
        trial = [edges[i] for i in range(len(edges)) if i != e and edges[i] is not None]
        a, b = edges[e]
        deg_a = sum(1 for x in trial if a in x)
        deg_b = sum(1 for x in trial if b in x)
        if deg_a >= 2 and deg_b >= 2 and _connected(len(nodes), trial):
            edges[e] = None
            removed += 1
    edges = np.array([e for e in edges if e is not None], dtype=np.int64)
    parking = rng.random(len(edges)) < 0.45
    width = 2 * _LANE + parking * 2 * _PARK + rng.uniform(0.0, 1.0, len(edges))
    sidewalk = rng.uniform(2.0, 4.0, len(edges))
    return Roads(nodes, edges, width, sidewalk, parking)


def _draw_raster(roads: Roads, lots: list[np.ndarray], rng: np.random.Generator):
    lo = roads.nodes.min(axis=0) - 90.0
    hi = roads.nodes.max(axis=0) + 90.0
    w, h = (np.ceil((hi - lo) / _RASTER_RES)).astype(int)
    raster = np.full((h, w), _m('grass'), dtype=np.uint8)
    shift = 3  # sub-pixel precision of cv2 drawing: 1/8 cell

    def px(p: np.ndarray) -> tuple[int, int]:
        q = np.round((np.asarray(p) - lo) / _RASTER_RES * (1 << shift)).astype(np.int64)
        return int(q[0]), int(q[1])

    def cells(metres: float) -> int:
        return max(1, round(metres / _RASTER_RES))

    # Dirt patches on the lawns, then paved yards, then sidewalks, roads and markings on top.
    for _ in range(int(w * h * _RASTER_RES**2 / 4000)):
        c = lo + rng.uniform(0, 1, 2) * (hi - lo)
        cv2.circle(raster, px(c), cells(rng.uniform(3, 12)) << shift, _m('dirt'), -1, cv2.LINE_8, shift)
    for poly in lots:
        pts = np.round((poly - lo) / _RASTER_RES * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(raster, pts, _m('paving'), cv2.LINE_8, shift)
    for e, (a, b) in enumerate(roads.edges):
        pa, pb = roads.nodes[a], roads.nodes[b]
        cv2.line(raster, px(pa), px(pb), _m('sidewalk'), cells(roads.width[e] + 2 * roads.sidewalk[e]),
                 cv2.LINE_8, shift)
    for n in range(len(roads.nodes)):
        wmax = max(roads.width[e] + 2 * roads.sidewalk[e] for e in range(len(roads.edges)) if n in roads.edges[e])
        cv2.circle(raster, px(roads.nodes[n]), cells(wmax / 2) << shift, _m('sidewalk'), -1, cv2.LINE_8, shift)
    for e, (a, b) in enumerate(roads.edges):
        cv2.line(raster, px(roads.nodes[a]), px(roads.nodes[b]), _m('asphalt'), cells(roads.width[e]),
                 cv2.LINE_8, shift)
    for n in range(len(roads.nodes)):
        wmax = max(roads.width[e] for e in range(len(roads.edges)) if n in roads.edges[e])
        cv2.circle(raster, px(roads.nodes[n]), cells(wmax / 2 + 1.0) << shift, _m('asphalt'), -1, cv2.LINE_8, shift)
    # Dashed centre lines and solid edge lines, kept out of the junctions.
    for e, (a, b) in enumerate(roads.edges):
        pa, pb = roads.nodes[a], roads.nodes[b]
        length = np.linalg.norm(pb - pa)
        u = (pb - pa) / length
        nrm = np.array([-u[1], u[0]])
        start, stop = 14.0, length - 14.0
        s = start
        while s + 3.0 < stop:
            cv2.line(raster, px(pa + u * s), px(pa + u * (s + 3.0)), _m('marking'), cells(0.2), cv2.LINE_8, shift)
            s += 9.0
        if stop > start:
            for side in (-1, 1):
                off = nrm * side * (roads.width[e] / 2 - 0.3 - (_PARK if roads.parking[e] else 0.0))
                cv2.line(raster, px(pa + u * start + off), px(pa + u * stop + off), _m('marking'), cells(0.2),
                         cv2.LINE_8, shift)
    return raster, (float(lo[0]), float(lo[1]))


def _fill(roads: Roads, b: _Builder, rng: np.random.Generator):
    """Buildings, vegetation, walls and street furniture along every street; returns (slots, yard polygons)."""
    slots: list[tuple[float, float, float, float]] = []
    yards: list[np.ndarray] = []
    # Objects are first collected with a footprint (centre, half sizes, yaw) and the clearance
    # they need from any kerb, then kept only if clear of every street.
    pending: list[tuple] = []  # (footprint (cx, cy, hx, hy, yaw), clearance, lot, callable)

    def add(cx, cy, hx, hy, yaw, clearance, make):
        """Street furniture: ``clearance`` from any kerb (it may stand on a sidewalk)."""
        pending.append(((cx, cy, hx, hy, yaw), clearance, False, make))

    def add_lot(cx, cy, hx, hy, yaw, clearance, make):
        """Lot objects: ``clearance`` from any sidewalk (they stay off every street and sidewalk)."""
        pending.append(((cx, cy, hx, hy, yaw), clearance, True, make))

    node_width = np.zeros(len(roads.nodes))
    for e, (a, c) in enumerate(roads.edges):
        for n in (a, c):
            node_width[n] = max(node_width[n], roads.width[e] / 2 + roads.sidewalk[e])

    for e, (na, nb) in enumerate(roads.edges):
        pa, pb = roads.nodes[na], roads.nodes[nb]
        length = np.linalg.norm(pb - pa)
        u = (pb - pa) / length
        yaw = float(np.arctan2(u[1], u[0]))
        half = roads.width[e] / 2
        kerb = half + roads.sidewalk[e]
        for side in (1, -1):
            nrm = np.array([-u[1], u[0]]) * side
            district = rng.choice(['urban', 'residential', 'park', 'industrial'], p=[0.35, 0.35, 0.12, 0.18])
            s = node_width[na] + rng.uniform(0, 4)
            stop = length - node_width[nb]
            while s < stop - 6:
                lot = rng.uniform(8, 28) if district != 'urban' else rng.uniform(10, 30)
                lot = min(lot, stop - s)
                mid = s + lot / 2
                _lot(b, rng, district, pa + u * mid, u, nrm, yaw, lot, kerb, add_lot, yards)
                s += lot + (rng.uniform(0, 6) if district in ('residential', 'industrial') else rng.uniform(0, 1.5))
            # Street lights at the kerb, trees along some sidewalks.
            s = node_width[na] + rng.uniform(2, 10)
            while s < stop - 2:
                p = pa + u * s + nrm * (half + 0.5)
                height = rng.uniform(5.5, 8.5)

                def light(p=p, height=height, nrm=nrm, yaw=yaw):
                    b.cylinder(p[0], p[1], 0.1, height, 'metal')
                    q = p - nrm * 0.9
                    b.box(q[0], q[1], yaw + np.pi / 2, 1.0, 0.18, 0.2, 'metal', lift=height - 0.2)
                add(p[0], p[1], 0.15, 0.15, 0.0, 0.2, light)
                s += rng.uniform(25, 40)
            if rng.random() < 0.55:
                s = node_width[na] + rng.uniform(3, 8)
                step = rng.uniform(7, 14)
                while s < stop - 3:
                    p = pa + u * s + nrm * (half + roads.sidewalk[e] * rng.uniform(0.45, 0.7))
                    add(p[0], p[1], 0.4, 0.4, 0.0, 0.3, lambda p=p: b.tree(p[0], p[1]))
                    s += step * rng.uniform(0.8, 1.2)
            elif rng.random() < 0.4:
                # Signs and bollards: small poles.
                s = node_width[na] + rng.uniform(3, 15)
                while s < stop - 3:
                    p = pa + u * s + nrm * (half + 0.35)

                    def sign(p=p, yaw=yaw):
                        b.cylinder(p[0], p[1], 0.05, 2.6, 'metal')
                        b.box(p[0], p[1], yaw, 0.04, 0.35, 0.6, 'paint', (0.4, 0.6, 1.4), lift=2.0)
                    add(p[0], p[1], 0.35, 0.35, 0.0, 0.2, sign)
                    s += rng.uniform(15, 45)
            if roads.parking[e]:
                s = node_width[na] + 4.0
                while s < stop - 6.0:
                    p = pa + u * s + nrm * (half - _PARK / 2)
                    # right-hand traffic: cars on the left of u face the other way
                    slots.append((p[0], p[1], yaw + np.pi if side > 0 else yaw, 0.0))
                    s += rng.uniform(5.6, 7.0)

    # Keep what is clear of every street (junction corners, streets passing behind lots).
    for (cx, cy, hx, hy, yaw), clearance, lot, make in pending:
        c, s = np.cos(yaw), np.sin(yaw)
        # Sample points at most ~3 m apart: narrower than any street with its sidewalks.
        gu, gv = np.meshgrid(np.linspace(-1, 1, max(4, int(np.ceil(2 * hx / 3)) + 1)),
                             np.linspace(-1, 1, max(4, int(np.ceil(2 * hy / 3)) + 1)))
        pts = np.stack([cx + gu * hx * c - gv * hy * s, cy + gu * hx * s + gv * hy * c], axis=-1).reshape(-1, 2)
        if roads.clearance(pts, lot).min() >= clearance:
            make()
    slots_arr = np.array(slots, dtype=np.float64).reshape(-1, 4)
    # Kerb slots must not block a junction or a crossing street.
    if len(slots_arr):
        ok = []
        for x, y, _, kind in slots_arr:
            if kind == 0:
                p = np.array([x, y])
                d = np.linalg.norm(roads.nodes - p, axis=1) - node_width
                ok.append(d.min() > 3.0)
            else:
                ok.append(roads.clearance(np.array([[x, y]]), lot=True)[0] > 2.6)
        slots_arr = slots_arr[np.array(ok, dtype=bool)]
    return slots_arr, yards


def _lot(b: _Builder, rng, district: str, front: np.ndarray, u, nrm, yaw, lot, kerb, add, yards) -> None:
    """One lot facing a street at ``front`` (a point on the street's centre line); ``nrm`` points away."""
    tints_wall = [(1.0, 1.0, 1.0), (1.05, 0.95, 0.85), (0.9, 0.95, 1.05), (1.1, 1.0, 0.8), (0.85, 0.85, 0.85)]

    def at(setback, depth_half):
        return front + nrm * (kerb + setback + depth_half)

    if district == 'urban':
        setback = rng.uniform(0.3, 3.0)
        depth = rng.uniform(10, 24)
        width = lot - rng.uniform(0.0, 1.0)
        height = rng.uniform(8, 30) if rng.random() < 0.7 else rng.uniform(4, 8)
        c = at(setback, depth / 2)
        mat = 'plaster' if rng.random() < 0.6 else 'brick'
        tint = tints_wall[rng.integers(len(tints_wall))]
        add(c[0], c[1], width / 2, depth / 2, yaw, 0.2, lambda: b.box(c[0], c[1], yaw, width / 2, depth / 2, height,
                                                                       mat, tint))
        if rng.random() < 0.3:
            # A set-back upper part or a lower wing behind: varied silhouettes and footprints.
            w2 = width * rng.uniform(0.4, 0.8)
            d2 = rng.uniform(6, 14)
            c2 = at(setback + depth, d2 / 2) + u * rng.uniform(-1, 1) * (width - w2) / 2
            h2 = height * rng.uniform(0.3, 0.7)
            add(c2[0], c2[1], w2 / 2, d2 / 2, yaw, 0.2, lambda: b.box(c2[0], c2[1], yaw, w2 / 2, d2 / 2, h2, mat, tint))
    elif district == 'residential':
        setback = rng.uniform(3, 9)
        w = min(lot - 2, rng.uniform(7, 14))
        d = rng.uniform(7, 12)
        h = rng.uniform(3.5, 9)
        c = at(setback, d / 2) + u * rng.uniform(-1, 1) * max(lot - 2 - w, 0) / 2
        mat = 'plaster' if rng.random() < 0.5 else 'brick'
        tint = tints_wall[rng.integers(len(tints_wall))]
        if w > 4:
            add(c[0], c[1], w / 2, d / 2, yaw, 0.2, lambda: b.box(c[0], c[1], yaw, w / 2, d / 2, h, mat, tint))
            if rng.random() < 0.4:
                gw, gd = rng.uniform(3, 4), rng.uniform(5, 7)
                g = at(setback + rng.uniform(-1, 2), gd / 2) + u * (w / 2 + gw / 2) * rng.choice([-1, 1])
                add(g[0], g[1], gw / 2, gd / 2, yaw, 0.2, lambda: b.box(g[0], g[1], yaw, gw / 2, gd / 2, 2.6,
                                                                         'concrete'))
        fence = rng.random()
        if fence < 0.35:
            f = at(0.4, 0.0)
            hh = rng.uniform(0.8, 1.8)
            add(f[0], f[1], lot / 2 - 0.3, 0.35, yaw, 0.0, lambda: b.box(f[0], f[1], yaw, lot / 2 - 0.3, 0.35, hh,
                                                                          'hedge'))
        elif fence < 0.6:
            f = at(0.2, 0.0)
            hh = rng.uniform(0.9, 2.0)
            add(f[0], f[1], lot / 2 - 0.3, 0.1, yaw, 0.0, lambda: b.box(f[0], f[1], yaw, lot / 2 - 0.3, 0.1, hh,
                                                                         'concrete'))
        for _ in range(rng.integers(0, 3)):
            t = at(rng.uniform(1, setback + d + 6), 0) + u * rng.uniform(-0.45, 0.45) * lot
            add(t[0], t[1], 0.4, 0.4, 0.0, 1.0, lambda t=t: b.tree(t[0], t[1]))
    elif district == 'park':
        depth = rng.uniform(20, 45)
        for _ in range(rng.poisson(lot * depth / 120)):
            t = at(rng.uniform(1.5, depth), 0) + u * rng.uniform(-0.5, 0.5) * lot
            add(t[0], t[1], 0.4, 0.4, 0.0, 1.5, lambda t=t: b.tree(t[0], t[1]))
        if rng.random() < 0.3:
            c = at(rng.uniform(3, 10), 0.5)
            bw, bh = rng.uniform(2, 6), rng.uniform(0.6, 1.3)
            add(c[0], c[1], bw, 0.6, yaw, 0.5, lambda: b.box(c[0], c[1], yaw, bw, 0.6, bh, 'hedge'))
    else:  # industrial
        setback = rng.uniform(6, 16)
        depth = rng.uniform(18, 40)
        width = lot - rng.uniform(0, 3)
        h = rng.uniform(5, 11)
        c = at(setback, depth / 2)
        if rng.random() < 0.75:
            add(c[0], c[1], width / 2, depth / 2, yaw, 0.2, lambda: b.box(c[0], c[1], yaw, width / 2, depth / 2, h,
                                                                           'concrete', (0.9, 0.92, 0.95)))
        if rng.random() < 0.6:
            f = at(0.3, 0.0)
            hh = rng.uniform(1.8, 3.0)
            add(f[0], f[1], lot / 2 - 0.5, 0.15, yaw, 0.0, lambda: b.box(f[0], f[1], yaw, lot / 2 - 0.5, 0.15, hh,
                                                                          'concrete'))
        # A paved yard in front of the hall with room for a few cars.
        y0, y1 = kerb + 1.2, kerb + setback - 0.8
        if y1 - y0 > 5.5:
            corners = np.array([front + u * sx * (lot / 2 - 0.5) + nrm * sy for sx, sy in
                                ((-1, y0), (1, y0), (1, y1), (-1, y1))])
            yards.append(corners)
            n_slots = int((lot - 2) // 2.8)
            for k in range(n_slots):
                p = front + u * (-(lot - 2) / 2 + 1.4 + 2.8 * k) + nrm * (y0 + 2.6)
                b.yard_slots.append((p[0], p[1], yaw + np.pi / 2, 1.0))


def make_town(seed: int, blocks: tuple[int, int] = (5, 5)) -> Town:
    """Generate the town of a seed (deterministic).

    Args:
        seed: town seed.
        blocks: blocks along x and y (junctions are one more each way); 5 x 5 is about 450 m square.
    """
    ss = np.random.SeedSequence([int(seed), 0x70C0])
    r_ground, r_roads, r_fill, r_raster = (np.random.default_rng(s) for s in ss.spawn(4))
    ground = _make_ground(r_ground)
    roads = _make_roads(r_roads, blocks)
    b = _Builder(ground, r_fill)
    slots, yards = _fill(roads, b, r_fill)
    yard_slots = np.array(b.yard_slots, dtype=np.float64).reshape(-1, 4)
    if len(yard_slots):
        ok = roads.clearance(yard_slots[:, :2], lot=True) > 2.6  # a car's half length off any sidewalk
        slots = np.concatenate([slots, yard_slots[ok]])
    raster, origin = _draw_raster(roads, yards, r_raster)
    return Town(int(seed), roads, b.scene(), slots, raster, origin, Textures(seed))


def parked_cars(town: Town, rng: np.random.Generator, occupancy: float = 0.55) -> Scene:
    """The cars parked in a town on one drive's day: a random share of its slots, random models and colours."""
    b = _Builder(town.scene.ground, rng)
    colours = [(1.4, 0.3, 0.25), (0.25, 0.35, 1.2), (1.3, 1.3, 1.3), (0.2, 0.2, 0.22), (0.9, 0.9, 0.95),
               (0.3, 0.8, 0.4), (1.3, 1.1, 0.3), (0.7, 0.55, 0.45)]
    for x, y, yaw, _ in town.slots:
        if rng.random() >= occupancy:
            continue
        van = rng.random() < 0.15
        length = rng.uniform(4.8, 5.6) if van else rng.uniform(3.8, 4.8)
        width = rng.uniform(1.9, 2.1) if van else rng.uniform(1.65, 1.85)
        yaw_c = yaw + rng.normal(0, 0.03)
        x_c = x + rng.normal(0, 0.15) * np.cos(yaw)
        y_c = y + rng.normal(0, 0.15) * np.sin(yaw)
        tint = colours[rng.integers(len(colours))]
        if van:
            b.box(x_c, y_c, yaw_c, length / 2, width / 2, rng.uniform(1.7, 2.1), 'paint', tint, lift=0.3)
        else:
            b.box(x_c, y_c, yaw_c, length / 2, width / 2, 0.7, 'paint', tint, lift=0.3)
            off = rng.uniform(-0.4, 0.1) * length
            b.box(x_c + off * np.cos(yaw_c), y_c + off * np.sin(yaw_c), yaw_c, length * 0.27, width / 2 - 0.08,
                  rng.uniform(0.45, 0.6), 'paint', (0.25, 0.27, 0.3), lift=1.0)
    return b.scene()


def shortest_path(roads: Roads, start: int, goal: int, banned_first: int | None = None) -> list[int]:
    """Nodes of the shortest street path start -> goal (Dijkstra), not leaving start towards banned_first."""
    adj = roads.neighbours()
    dist = {start: 0.0}
    prev: dict[int, int] = {}
    heap = [(0.0, start)]
    while heap:
        d, n = heapq.heappop(heap)
        if n == goal:
            break
        if d > dist.get(n, np.inf):
            continue
        for m, e in adj[n]:
            if n == start and m == banned_first:
                continue
            nd = d + roads.length(e)
            if nd < dist.get(m, np.inf):
                dist[m] = nd
                prev[m] = n
                heapq.heappush(heap, (nd, m))
    if goal not in dist:
        return []
    path = [goal]
    while path[-1] != start:
        path.append(prev[path[-1]])
    return path[::-1]
