"""Synthetic towns: the KITTI reader opens them, geometry is consistent, drives revisit, output is deterministic."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.calib import CameraModel
from i2p_rec_core.cloud import transform
from i2p_rec_core.datasets.kitti import KittiOdometry, read_depth_png
from i2p_rec_core.depth import SgbmDepth
from i2p_rec_core.errors import ConfigError, DataError
from i2p_rec_core.jobs.cli import main as cli_main
from i2p_rec_core.jobs.synth import (
    CAMERA_HEIGHT,
    DEFAULT_FRAMES,
    generate_sequence,
    kitti_intrinsics,
    make_town,
    make_world,
    parked_cars,
    plan_drive,
    render_frame,
)
from i2p_rec_core.jobs.synth.scene import Ground
from i2p_rec_core.pipeline import depth_bev, lidar_bev


def test_reader_opens_tiny_town(tiny_town):
    seq = KittiOdometry(tiny_town, '00')
    assert len(seq) == 30
    assert seq.image_size == (416, 128)
    cam = seq.calib.camera
    assert cam.baseline == pytest.approx(0.54)
    assert np.allclose(cam.K, kitti_intrinsics(416, 128))
    # Velodyne -> cam2: cam2 is 6 cm left of cam0, the Velodyne 0.27 m behind and 0.08 m above cam0.
    assert np.allclose(seq.calib.T_cam_velo[:3, 3], [0.06, -0.08, -0.27])
    assert np.allclose(seq.calib.T_cam_velo[:3, :3] @ [1, 0, 0], [0, 0, 1])  # Velodyne forward = optical z
    left, right = seq.read_pair(seq.frames[0])
    assert left.shape == (128, 416, 3) and left.dtype == np.uint8
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 1  # two viewpoints
    depth = read_depth_png(seq.frames[0].depth)
    assert depth.shape == (128, 416)
    assert (depth > 0).mean() > 0.5 and depth.max() < 256
    scan = seq.frames[0].read_scan()
    assert scan.shape[1] == 4 and len(scan) > 50_000
    assert scan[:, 3].min() >= 0 and scan[:, 3].max() <= 1
    # Poses: first frame at the origin, the drive moves ~1 m per frame, on gentle ground.
    assert np.allclose(seq.poses[0], np.eye(4), atol=1e-9)
    step = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert 0.4 < step.min() and step.max() < 1.4 and 0.8 < step.mean() < 1.2
    assert np.abs(seq.poses[:, 2, 3]).max() < 2.0
    assert np.allclose(np.diff(seq.times), 0.1036, atol=1e-6)


def test_lidar_sees_the_ground_at_kitti_height(tiny_town):
    seq = KittiOdometry(tiny_town, '00')
    scan = seq.frames[5].read_scan()
    near = (np.hypot(scan[:, 0], scan[:, 1]) < 15) & (scan[:, 2] < -1.0)
    assert np.median(scan[near, 2]) == pytest.approx(-(CAMERA_HEIGHT + 0.08), abs=0.1)
    pts = transform(seq.calib.T_bev_velo, scan[:, :3].astype(np.float64))
    assert np.median(pts[near, 2]) == pytest.approx(-CAMERA_HEIGHT, abs=0.1)


def _project(points_cam: np.ndarray, camera: CameraModel):
    """Nearest pixel (pixel centres at integer coordinates, as K's) and depth of points in view."""
    front = points_cam[:, 2] > 0.5
    p = points_cam[front]
    u = np.round(camera.fx * p[:, 0] / p[:, 2] + camera.cx).astype(np.int64)
    v = np.round(camera.fy * p[:, 1] / p[:, 2] + camera.cy).astype(np.int64)
    ok = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    return u[ok], v[ok], p[ok, 2]


def test_lidar_agrees_with_rendered_depth(tiny_town):
    seq = KittiOdometry(tiny_town, '00')
    rel = []
    for frame in seq.frames[::6]:
        pts = transform(seq.calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64))
        u, v, z = _project(pts, seq.calib.camera)
        d = read_depth_png(frame.depth)[v, u]
        ok = d > 0
        rel.append(np.abs(d[ok] - z[ok]) / z[ok])
    rel = np.concatenate(rel)
    assert len(rel) > 10_000
    assert np.median(rel) <= 0.01


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Share of a's occupied BEV cells that have an occupied cell of b within one cell."""
    import cv2

    grown = cv2.dilate((b > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    occ = a > 0
    return float((occ & grown).sum() / max(occ.sum(), 1))


@pytest.fixture(scope='module')
def full_frames():
    """Two full-size KITTI-like frames (1242x375) of town 0, drive 0, rendered in memory."""
    world = make_world(0, 0, 200)
    return world, [render_frame(world, i) for i in (40, 150)]


def test_sgbm_matches_the_rendered_pair(full_frames):
    """The texture lets SGBM match: median AbsRel <= 0.05 at 10-25 m against the rendered depth."""
    world, frames = full_frames
    camera = CameraModel(world.K, *world.image_size, 0.54)
    sgbm = SgbmDepth()
    rel = []
    for f in frames:
        est = sgbm.estimate(f.left, f.right, camera)
        band = (est > 0) & (f.depth >= 10) & (f.depth < 25)
        rel.append(np.abs(est[band] - f.depth[band]) / f.depth[band])
        assert (est > 0).sum() / (f.depth > 0).sum() > 0.5
    rel = np.concatenate(rel)
    assert len(rel) > 20_000
    assert np.median(rel) <= 0.05


def test_stereo_and_lidar_clouds_overlap_in_bev(full_frames, tmp_path):
    world, frames = full_frames
    root = generate_sequence(tmp_path, '00', frames=1, image_size=(208, 64), blocks=(2, 2), progress=False)
    calib = KittiOdometry(root, '00').calib  # the calibration as written and read back
    camera = CameraModel(world.K, *world.image_size, 0.54)
    config = BevConfig()
    sgbm = SgbmDepth()
    calib = replace(calib, camera=camera)  # K of the full-size images, extrinsics as read
    for f in frames:
        stereo = depth_bev(sgbm.estimate(f.left, f.right, camera), camera, config)
        lidar = lidar_bev(f.scan, calib, config)
        assert (stereo > 0).sum() > 300 and (lidar > 0).sum() > 300
        assert _overlap(stereo, lidar) > 0.6
        assert _overlap(lidar, stereo) > 0.6


def _revisits(positions: np.ndarray, gap: int = 100, radius: float = 5.0) -> np.ndarray:
    """(i, j) frame pairs at least ``gap`` frames apart within ``radius`` m in plan view."""
    p = positions[:, :2]
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    idx = np.arange(len(p))
    i, j = np.nonzero((d < radius) & (idx[None] - idx[:, None] >= gap))
    return np.column_stack([i, j])


def test_drives_revisit_places_and_share_streets():
    town = make_town(0)
    drives = [plan_drive(town, s, DEFAULT_FRAMES) for s in range(4)]
    opposite = 0
    for d in drives:
        pairs = _revisits(d.positions)
        assert len(pairs) > 0, 'a default-length drive must come back to a place'
        fwd = d.T_world_cam0[:, :3, 2]  # optical axis = driving direction
        opposite += int(np.any((fwd[pairs[:, 0]] * fwd[pairs[:, 1]]).sum(axis=1) < -0.9))
        # on the roads: the camera stays on asphalt, away from buildings
        assert np.all(town.roads.clearance(d.positions[:, :2]) < 0)
    assert opposite >= 1, 'some revisit must be from the opposite direction'
    a, b = drives[0].positions[:, :2], drives[1].positions[:, :2]
    shared = (np.linalg.norm(b[:, None] - a[None], axis=2).min(axis=1) < 5).mean()
    assert shared > 0.05


def test_parked_cars_change_between_drives_static_town_does_not():
    town = make_town(0)
    cars = [parked_cars(town, np.random.default_rng(s)) for s in (0, 1)]
    spots = [{(round(x), round(y)) for x, y in c.boxes[:, :2]} for c in cars]
    assert len(spots[0]) > 20 and len(spots[1]) > 20
    assert spots[0] != spots[1] and spots[0] & spots[1]  # some cars moved, some stayed
    w0, w1 = make_world(0, 0, 20, town=town), make_world(0, 1, 20, town=town)
    nb = len(town.scene.boxes)
    assert np.array_equal(w0.scene.boxes[:nb], w1.scene.boxes[:nb])
    assert not np.array_equal(w0.scene.boxes[nb:nb + 20], w1.scene.boxes[nb:nb + 20])


def test_town_seeds_differ_and_towns_are_varied():
    a, b = make_town(0, (3, 3)), make_town(1, (3, 3))
    assert not np.array_equal(a.roads.nodes, b.roads.nodes)
    assert a.scene.counts != b.scene.counts or not np.allclose(a.scene.boxes, b.scene.boxes)
    for town in (a, b):
        heights = town.scene.boxes[:, 3] - town.scene.boxes[:, 2]
        assert heights.min() < 1.5 and heights.max() > 15  # walls/hedges and tall buildings
        assert len(town.scene.cylinders) > 30 and len(town.scene.ellipsoids) > 20  # poles, trees
    assert make_town(0, (3, 3)).scene.boxes.tobytes() == a.scene.boxes.tobytes()


def _digest(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob('*')) if p.is_file()}


def test_same_seeds_give_byte_identical_output(tmp_path):
    kw = dict(town_seed=3, drive_seed=5, frames=3, image_size=(208, 64), blocks=(2, 2), progress=False)
    a = generate_sequence(tmp_path / 'a', '07', **kw)
    b = generate_sequence(tmp_path / 'b', '07', workers=2, **kw)  # frames rendered in parallel: the same bytes
    da, db = _digest(a), _digest(b)
    assert len(da) == 3 * 4 + 4  # 3 frames x 4 files + calib, times, synth.json, poses
    assert da == db
    c = generate_sequence(tmp_path / 'c', '07', **{**kw, 'town_seed': 4})
    dc = _digest(c)
    assert dc['sequences/07/image_2/000000.png'] != da['sequences/07/image_2/000000.png']
    # Same parameters again: skipped; other parameters: refused without overwrite.
    assert generate_sequence(tmp_path / 'a', '07', **kw) == a
    with pytest.raises(DataError, match='other parameters'):
        generate_sequence(tmp_path / 'a', '07', **{**kw, 'frames': 2})


def test_every_nth_frame_is_the_drives_frame_byte_for_byte(tmp_path):
    """every=2 writes the drive's frames 0, 2, 4 as 0, 1, 2: the same bytes, poses and times (the drive is the
    one of all the frames); the parameter is recorded, and a sequence of every frame is not taken for it."""
    kw = dict(town_seed=3, drive_seed=5, frames=5, image_size=(208, 64), blocks=(2, 2), progress=False)
    full = KittiOdometry(generate_sequence(tmp_path / 'full', '07', **kw), '07')
    half = KittiOdometry(generate_sequence(tmp_path / 'half', '07', every=2, workers=2, **kw), '07')
    assert len(full) == 5 and len(half) == 3
    d_full, d_half = _digest(tmp_path / 'full'), _digest(tmp_path / 'half')
    for out, src in ((0, 0), (1, 2), (2, 4)):
        for sub, ext in (('image_2', 'png'), ('image_3', 'png'), ('depth_2', 'png'), ('velodyne', 'bin')):
            assert d_half[f'sequences/07/{sub}/{out:06d}.{ext}'] == d_full[f'sequences/07/{sub}/{src:06d}.{ext}']
    assert np.array_equal(half.poses, full.poses[::2]) and np.allclose(half.times, full.times[::2])
    meta = json.loads((tmp_path / 'half/sequences/07/synth.json').read_text())
    assert meta['every'] == 2 and 'every' not in json.loads((tmp_path / 'full/sequences/07/synth.json').read_text())
    with pytest.raises(DataError, match='other parameters'):
        generate_sequence(tmp_path / 'full', '07', every=2, **kw)
    with pytest.raises(ConfigError, match='every must be >= 1'):
        generate_sequence(tmp_path / 'x', '07', every=0, **kw)


def test_cli_writes_a_sequence(tmp_path, capsys):
    rc = cli_main(['synth', '--out', str(tmp_path), '--sequence', '03', '--frames', '2', '--image-size', '160x48',
                   '--blocks', '2x2', '--town-seed', '2'])
    assert rc == 0
    seq = KittiOdometry(tmp_path, '03')
    assert len(seq) == 2 and seq.image_size == (160, 48)
    assert 'frames/s' in capsys.readouterr().out
    assert cli_main(['synth', '--out', str(tmp_path), '--sequence', '03', '--frames', '3', '--image-size', '160x48',
                     '--blocks', '2x2', '--town-seed', '2']) == 2
    assert cli_main(['synth', '--out', str(tmp_path), '--frames', '0']) == 2
    assert cli_main(['synth', '--out', str(tmp_path), '--every', '0']) == 2


def test_ground_intersection_is_exact():
    g = Ground(0.3, (0.01, -0.005), (4e-5, 1e-5, -3e-5))
    rng = np.random.default_rng(0)
    o = np.array([20.0, -35.0, float(g.height(20.0, -35.0)) + 1.73])
    d = rng.normal(size=(3, 5000)).astype(np.float32)
    d[2] = -np.abs(d[2]) * 0.2
    d /= np.linalg.norm(d, axis=0)
    t = g.intersect(o, *d, 500.0)
    hit = np.isfinite(t)
    assert hit.mean() > 0.9
    p = o[:, None] + d[:, hit] * t[hit]
    assert np.abs(p[2] - g.height(p[0], p[1])).max() < 1e-3


def _random_scene(rng: np.random.Generator):
    from i2p_rec_core.jobs.synth.scene import Scene

    ground = Ground(0.0, (0.01, 0.0), (2e-5, 0.0, -2e-5))
    n = 60
    xy = rng.uniform(-40, 40, (3, n, 2))
    boxes = np.column_stack([xy[0], rng.uniform(-1, 0, n), rng.uniform(1, 15, n), rng.uniform(0.1, 8, (n, 2)),
                             rng.uniform(-np.pi, np.pi, n)])
    cyl = np.column_stack([xy[1], np.full(n, -0.5), rng.uniform(0.5, 8, n), rng.uniform(0.05, 0.6, n)])
    ell = np.column_stack([xy[2], rng.uniform(1, 8, n), rng.uniform(0.5, 4, n), rng.uniform(0.5, 4, n)])
    m = 3 * n
    return Scene(ground, boxes, cyl, ell, np.zeros(m, np.int16), np.ones((m, 3), np.float32),
                 np.zeros((m, 2), np.float32))


def test_culled_casting_equals_brute_force(monkeypatch):
    """Rectangles, wrap-around and occlusion culling drop no hit: same result as every ray against every primitive."""
    from i2p_rec_core.jobs.synth import scene as sc
    from i2p_rec_core.jobs.synth.lidar import SphericalGrid
    from i2p_rec_core.jobs.synth.render import PinholeGrid

    rng = np.random.default_rng(7)
    scene = _random_scene(rng)
    # A sensor inside the scene, slightly tilted, some boxes across its image plane and azimuth 0.
    yaw = 0.3
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, np.cos(0.02), -np.sin(0.02)], [0, np.sin(0.02), np.cos(0.02)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [1.0, -2.0, 1.7]
    cam = np.eye(4)
    cam[:3, :3] = R @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical axes, looking along x
    cam[:3, 3] = T[:3, 3]
    grids = [PinholeGrid(kitti_intrinsics(96, 40), 96, 40, cam), SphericalGrid(np.deg2rad(np.linspace(10, -25, 24)),
                                                                                 180, T)]
    nb, nc, _ = scene.counts
    tables = (scene.boxes, scene.cylinders, scene.ellipsoids)
    for grid in grids:
        t, gid = sc.cast(scene, grid, 60.0)
        best = np.full(grid.dirs.shape[1], np.inf, np.float32)
        best_gid = np.full(grid.dirs.shape[1], sc.NO_HIT)
        for kind, (prep, hitter) in enumerate(sc._KINDS):
            terms = prep(tables[kind], grid.origin)
            for j in range(len(tables[kind])):
                tj = hitter([a[j:j + 1] for a in terms], *grid.dirs)
                g = j + (0, nb, nb + nc)[kind]
                closer = (tj < best) & (tj <= 60.0)
                best[closer], best_gid[closer] = tj[closer], g
        tg = scene.ground.intersect(grid.origin, *grid.dirs, 60.0)
        best_gid[tg < best] = sc.GROUND_GID
        best = np.minimum(best, tg)
        assert (best_gid != sc.NO_HIT).mean() > 0.5
        assert np.array_equal(gid, best_gid)
        assert np.allclose(t, best, rtol=1e-6, atol=1e-6)
        monkeypatch.setattr(sc, '_PASSES', ())
        t2, gid2 = sc.cast(scene, grid, 60.0)
        monkeypatch.undo()
        assert np.array_equal(gid, gid2) and np.array_equal(t, t2)
