"""Drives through a town: routes that revisit places, and the rig's poses frame by frame.

A route is a chain of legs along the street graph, each the shortest path to a target junction;
about half the targets are junctions driven through long before, so a drive comes back to places
(often from another direction or the opposite one), and any two drives of a town share its streets.
No leg starts by turning round. The centre line through the junctions is smoothed into turns,
offset to the right-hand lane with a slowly wandering lane position, and sampled at the KITTI-like
~1 m per frame (10 Hz at ~36 km/h, slower in turns). The rig follows the ground: its pitch and roll
come from the terrain under it, plus small heading and attitude noise.

Frames (all 4x4, ``T_a_b`` maps b coordinates into a):

* base: forward-left-up at cam0 (as the KITTI reader's ``base_link``).
* cam0 optical frame: 1.65 m above the ground, KITTI's poses are of this frame.
* Velodyne: 0.27 m behind and 0.08 m above cam0, axes forward-left-up (KITTI's mount).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from ...datasets.kitti import OPTICAL_TO_FLU
from ...errors import DataError
from .town import Town, shortest_path

__all__ = ['CAMERA_HEIGHT', 'T_CAM0_VELO', 'Drive', 'plan_drive']

#: cam0 height above the ground (KITTI)
CAMERA_HEIGHT = 1.65
#: Velodyne -> cam0 optical frame, KITTI's ``Tr``: velodyne 0.27 m behind cam0 and 0.08 m above it.
T_CAM0_VELO = np.array([
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, -0.08],
    [1.0, 0.0, 0.0, -0.27],
    [0.0, 0.0, 0.0, 1.0],
])
_FRAME_DT = 0.1036  # KITTI's mean frame interval, seconds


@dataclass(frozen=True)
class Drive:
    """One drive.

    Attributes:
        T_world_cam0: float64 [N, 4, 4] cam0 optical frame -> world per frame.
        times: float64 [N] seconds from the start.
        nodes: the junctions the route passes, in order.
    """

    T_world_cam0: np.ndarray
    times: np.ndarray
    nodes: list[int]

    def __len__(self) -> int:
        return len(self.times)

    @property
    def positions(self) -> np.ndarray:
        """float64 [N, 3] cam0 positions in the world."""
        return self.T_world_cam0[:, :3, 3]

    def kitti_poses(self) -> np.ndarray:
        """float64 [N, 4, 4] cam0 poses in the first frame's cam0 frame (KITTI's poses/XX.txt)."""
        return np.linalg.inv(self.T_world_cam0[0]) @ self.T_world_cam0


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding (sigma in samples)."""
    if sigma <= 0:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, axis=0), x, np.repeat(x[-1:], r, axis=0)])
    if x.ndim == 1:
        return np.convolve(pad, k, mode='valid')
    return np.stack([np.convolve(pad[:, i], k, mode='valid') for i in range(x.shape[1])], axis=1)


def _noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """float64 [n] smooth noise of unit standard deviation, correlated over ~sigma samples."""
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= np.sqrt((k * k).sum())
    return np.convolve(rng.normal(0.0, 1.0, n + 2 * r), k, mode='valid')


def _without_edge(roads, a: int, b: int):
    """The street network without the street a-b (both directions)."""
    e = roads.edges
    keep = ~(((e[:, 0] == a) & (e[:, 1] == b)) | ((e[:, 0] == b) & (e[:, 1] == a)))
    return type(roads)(roads.nodes, roads.edges[keep], roads.width[keep], roads.sidewalk[keep], roads.parking[keep])


def _central_loop(roads) -> list[int]:
    """Junctions of the shortest cycle through the town's most central junction, closed ([a, ..., a])."""
    centre = int(np.argmin(np.linalg.norm(roads.nodes - roads.nodes.mean(axis=0), axis=1)))
    best: list[int] = []
    for m, _ in sorted(roads.neighbours()[centre]):
        path = shortest_path(_without_edge(roads, centre, m), m, centre)
        if path and (not best or len(path) < len(best) or (len(path) == len(best) and _length(roads, path) <
                                                             _length(roads, best))):
            best = path
    return [centre, *best]


def _length(roads, nodes: list[int]) -> float:
    return float(np.linalg.norm(np.diff(roads.nodes[nodes], axis=0), axis=1).sum())


def _route(town: Town, rng: np.random.Generator, length: float) -> list[int]:
    """Junctions of a route of at least ``length`` metres with revisits.

    The first leg is the town's central loop and down its first street again. Then legs go to
    a random junction two to four streets away or, often, back to one of the nearest junctions
    passed more than 150 m before and on along one to three of the streets driven from there
    then, mostly the opposite way. New junctions are preferred as random goals, so drives
    explore the town between their revisits.
    """
    roads = town.roads
    adj = roads.neighbours()
    # Every drive starts on the town's central loop (the shortest cycle through its most central
    # junction: a block or a few), at a random junction of it and in a random direction, drives
    # round it and down its first street again. So every drive comes back to a place within a
    # few hundred metres, and all drives of a town share those streets.
    loop = _central_loop(roads)
    k = int(rng.integers(len(loop) - 1))
    loop = loop[k:-1] + loop[:k + 1]
    if rng.random() < 0.5:
        loop = loop[::-1]
    route = [*loop, loop[1]]
    dist = [0.0]
    for a, b in pairwise(route):
        dist.append(dist[-1] + float(np.linalg.norm(roads.nodes[b] - roads.nodes[a])))

    def extend(nodes: list[int]) -> None:
        for node in nodes:
            dist.append(dist[-1] + float(np.linalg.norm(roads.nodes[node] - roads.nodes[route[-1]])))
            route.append(node)

    def hops(start: int) -> dict[int, int]:
        seen = {start: 0}
        frontier = [start]
        while frontier:
            nxt = []
            for a in frontier:
                for b, _ in adj[a]:
                    if b not in seen:
                        seen[b] = seen[a] + 1
                        nxt.append(b)
            frontier = nxt
        return seen

    first_leg = True  # the leg after the central loop always revisits
    while dist[-1] < length:
        cur, prev = route[-1], route[-2]
        old = [i for i in range(1, len(route) - 1) if dist[-1] - dist[i] > 150.0 and route[i] != cur]
        revisit = bool(old) and (first_leg or rng.random() < 0.4)
        first_leg = False
        if revisit:
            # One of the three nearest old junctions: loops of a few blocks, not trips across town.
            near = sorted(old, key=lambda i: float(np.linalg.norm(roads.nodes[route[i]] - roads.nodes[cur])))
            near = [i for k, i in enumerate(near) if route[i] not in {route[j] for j in near[:k]}][:3]
            i = near[int(rng.integers(len(near)))]
            k = int(rng.integers(1, 4))
            # Then on along the streets driven from there before, mostly the opposite way (the
            # harder revisit for place recognition): arrive by another street, so no U-turn.
            if rng.random() < 0.7:
                way, avoid = route[max(i - k, 0):i][::-1], route[i - 1]
            else:
                way, avoid = route[i + 1:i + 1 + k], route[i + 1] if i + 1 < len(route) else -1
            net = _without_edge(roads, route[i], avoid)
            path = shortest_path(net, cur, route[i], banned_first=prev)
            if not path:
                path, way = shortest_path(roads, cur, route[i]), []
            extend(path[1:])
            if way and way[0] != route[-2]:
                extend(way)
        else:
            # A junction two to four streets away, one not driven through yet if there is one.
            h = hops(cur)
            seen = set(route)
            goals = sorted(m for m, k in h.items() if 2 <= k <= 4)
            goals = [m for m in goals if m not in seen] or goals or sorted(m for m in h if m != cur)
            goal = goals[int(rng.integers(len(goals)))]
            path = shortest_path(roads, cur, goal, banned_first=prev) or shortest_path(roads, cur, goal)
            extend(path[1:])
    return route


def _frame_from_ground(town: Town, xy: np.ndarray, yaw: np.ndarray, pitch_noise, roll_noise) -> np.ndarray:
    """float64 [N, 4, 4] base frames (forward-left-up at cam0) following the terrain."""
    ground = town.scene.ground
    gx, gy = ground.gradient(xy[:, 0], xy[:, 1])
    z = ground.height(xy[:, 0], xy[:, 1])
    up = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), gx * np.cos(yaw) + gy * np.sin(yaw)], axis=1)
    fwd -= (fwd * up).sum(axis=1, keepdims=True) * up
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(up, fwd)
    R = np.stack([fwd, left, up], axis=2)
    # Small pitch (about left) and roll (about forward) of the body on its suspension.
    cp, sp = np.cos(pitch_noise), np.sin(pitch_noise)
    cr, sr = np.cos(roll_noise), np.sin(roll_noise)
    Ry = np.zeros((len(yaw), 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, 1, -sp, cp
    Rx = np.zeros((len(yaw), 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, cr, -sr, sr, cr
    R = R @ Ry @ Rx
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.column_stack([xy, z]) + R[:, :, 2] * CAMERA_HEIGHT
    return T


def plan_drive(town: Town, seed: int, frames: int, route_seed: int | None = None, reverse: bool = False) -> Drive:
    """The drive of a seed through a town: ``frames`` poses about 1 m apart (deterministic).

    Args:
        route_seed: drive the route of that drive seed instead of this seed's own (the same streets in the
            same order: a second drive of one route, on another day), with this seed's lane, speed and
            attitude noise. None: this seed's route (and, as before, one random stream for all).
        reverse: drive the route backwards, in the other lane as traffic does: from a little past where the
            forward drive of as many frames ends back to its start, and on round the town's central loop
            (where every route begins) as far as the frames go.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(town.seed), int(seed), 0xD21E]))
    length = frames * 1.4 + 100.0
    if (route_seed is None or int(route_seed) == int(seed)) and not reverse:
        return _drive(town, _route(town, rng, length), rng, frames)[0]
    own = int(seed) if route_seed is None else int(route_seed)
    route_rng = np.random.default_rng(np.random.SeedSequence([int(town.seed), own, 0xD21E]))
    route = _route(town, route_rng, length)
    if reverse:
        route = _reversed_route(town, route, _drive(town, route, route_rng, frames)[1])
    rng = np.random.default_rng(np.random.SeedSequence([int(town.seed), int(seed), 0xD21E, 1]))
    return _drive(town, route, rng, frames)[0]


def _reversed_route(town: Town, route: list[int], covered: float) -> list[int]:
    """The junctions of ``route`` driven backwards from just past ``covered`` metres along it (where its forward
    drive ended), then round the central loop the route began with, the other way."""
    roads = town.roads
    pts = roads.nodes[route]
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    last = int(np.searchsorted(along, covered + 30.0))  # a junction a little past the end
    back = route[:min(last, len(route) - 1) + 1][::-1]
    n_loop = len(_central_loop(roads))  # the route opens with that closed loop: route[0] == route[n_loop - 1]
    loop = route[:n_loop]
    if loop[0] != loop[-1]:
        msg = 'synthetic route does not open with the central loop; cannot reverse it'
        raise DataError(msg)
    return back + loop[::-1][1:] * 2  # on round the loop the other way (twice: room for any frame count)


def _drive(town: Town, route: list[int], rng: np.random.Generator, frames: int) -> tuple[Drive, float]:
    """The rig's poses along a route of junctions: the centre line smoothed into turns, the right-hand lane with
    a wandering lane position, frames ~1 m apart (slower in turns), attitude from the terrain plus noise; and how
    far along the route (metres) the last frame is."""
    roads = town.roads
    pts = roads.nodes[route]
    # Dense centre line, 0.5 m samples.
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_nodes = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, s_nodes[-1], 0.5)
    centre = np.column_stack([np.interp(s, s_nodes, pts[:, 0]), np.interp(s, s_nodes, pts[:, 1])])
    centre = _smooth(centre, 8.0)  # ~4 m: turns of a few metres' radius through the junctions
    tan = np.gradient(centre, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    right = np.column_stack([tan[:, 1], -tan[:, 0]])
    lane = _LANE_OFFSET + 0.2 * _noise(rng, len(s), 60.0)
    path = _smooth(centre + right * lane[:, None], 2.0)
    # Frame spacing: ~1 m, varying with speed, slower in turns.
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0])))
    curvature = np.abs(np.gradient(heading) / np.maximum(np.gradient(arc), 1e-6))
    speed = 1.12 + 0.1 * _noise(rng, len(s), 100.0)
    spacing = np.clip(speed - 3.0 * _smooth(curvature, 6.0), 0.45, 1.35)
    count = np.concatenate([[0.0], np.cumsum(np.diff(arc) / spacing[1:])])
    if count[-1] < frames:
        msg = f'synthetic route of {arc[-1]:.0f} m is too short for {frames} frames'
        raise DataError(msg)
    fs = np.interp(np.arange(frames, dtype=np.float64), count, arc)
    xy = np.column_stack([np.interp(fs, arc, path[:, 0]), np.interp(fs, arc, path[:, 1])])
    yaw = np.interp(fs, arc, heading) + np.deg2rad(0.4) * _noise(rng, frames, 5.0)
    pitch = np.deg2rad(0.2) * _noise(rng, frames, 4.0)
    roll = np.deg2rad(0.2) * _noise(rng, frames, 4.0)
    T_world_base = _frame_from_ground(town, xy, yaw, pitch, roll)
    T_world_cam0 = T_world_base @ OPTICAL_TO_FLU
    times = np.arange(frames) * _FRAME_DT
    return Drive(T_world_cam0, times, route), float(fs[-1])


_LANE_OFFSET = 1.7  # right-hand traffic: the lane centre, metres right of the street's centre line
