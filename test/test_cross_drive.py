"""Step 10: drives of one town on other days and the other way, their common ground truth, and maps of several
views per 360 deg scan (a street driven the other way is recognised, and the answer heads the query's way)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from i2p_rec_core.cloud import bev_view_transform, transform
from i2p_rec_core.datasets.kitti import CommonFrame, KittiOdometry
from i2p_rec_core.errors import ConfigError, DatabaseError, DataError
from i2p_rec_core.geometry import yaw
from i2p_rec_core.jobs.evaluate import direction_recall, heading_errors
from i2p_rec_core.jobs.synth import generate_sequence, make_town, make_world
from i2p_rec_core.jobs.synth.drive import plan_drive
from i2p_rec_core.map import MapDatabase, write_map
from i2p_rec_core.mapping import DEFAULT_VIEWS, View, build_map, kitti_map_scans, parse_views, scan_views, view_pose
from i2p_rec_core.model import TrainingFreeDescriptor
from i2p_rec_core.retrieval.check import bev_features, shifted_cosines
from i2p_rec_core.retrieval.sequence import sequence_distances

# ---------------------------------------------------------------------------------------------- the drives


def _nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each position of a [N, 2]: the distance to the nearest of b [M, 2] and its index."""
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    return d.min(axis=1), d.argmin(axis=1)


def test_a_route_driven_again_and_backwards():
    town = make_town(0, (3, 3))
    a = plan_drive(town, 0, 300)
    again = plan_drive(town, 1, 300, route_seed=0)  # another day: same streets, same way
    back = plan_drive(town, 2, 300, route_seed=0, reverse=True)  # the other way, in the other lane
    fwd = {k: d.T_world_cam0[:, :3, 2] for k, d in (('a', a), ('again', again), ('back', back))}  # optical axes
    dist, j = _nearest(again.positions[:, :2], a.positions[:, :2])
    assert (dist < 2).mean() > 0.95  # the same lane, give or take its wander
    assert ((fwd['again'] * fwd['a'][j]).sum(1) > 0.9).mean() > 0.95
    assert not np.allclose(again.positions, a.positions)  # but not the same drive
    dist, j = _nearest(back.positions[:, :2], a.positions[:, :2])
    near = dist < 10
    assert near.mean() > 0.95
    assert ((fwd['back'][near] * fwd['a'][j[near]]).sum(1) < -0.9).mean() > 0.95
    # right-hand traffic both ways: the lanes are ~2 x 1.7 m apart
    assert 2.5 < np.median(dist) < 4.5
    for d in (again, back):
        assert np.all(town.roads.clearance(d.positions[:, :2]) < 0)
    # Its own route again is its own drive, bit for bit; the default drive is as before this option existed.
    assert np.array_equal(plan_drive(town, 0, 300, route_seed=0).T_world_cam0, a.T_world_cam0)
    short = plan_drive(town, 0, 100).T_world_cam0
    assert np.allclose(short[50, :3, 3], [-55.27006107, -22.57551526, 1.44466141], atol=1e-6)


def test_synth_json_gives_drives_one_ground_truth(tmp_path):
    """synth.json's T_town_base0 puts every drive's poses in the town frame: the common frame of the reader,
    recorded by build-map; with a camera mount too."""
    from i2p_rec_core.calib import OPTICAL_TO_FLU, CameraMount

    mount = CameraMount.parse('0 0 0.4 0 0.1 0')
    kw = dict(town_seed=3, frames=3, image_size=(160, 48), blocks=(2, 2), progress=False)
    generate_sequence(tmp_path, '01', drive_seed=0, **kw)
    generate_sequence(tmp_path, '02', drive_seed=1, route_seed=0, reverse=True, camera_mount=mount, **kw)
    meta = json.loads((tmp_path / 'sequences/02/synth.json').read_text())
    assert meta['route_seed'] == 0 and meta['reverse'] is True and len(meta['T_town_base0']) == 12
    assert 'route_seed' not in json.loads((tmp_path / 'sequences/01/synth.json').read_text())
    # the same parameters again: skipped (the town pose is a result, not a parameter)
    generate_sequence(tmp_path, '02', drive_seed=1, route_seed=0, reverse=True, camera_mount=mount, **kw)
    for seq, world in (('01', make_world(3, 0, 3, (160, 48), (2, 2))),
                       ('02', make_world(3, 1, 3, (160, 48), (2, 2), camera_mount=mount, route_seed=0,
                                         reverse=True))):
        s = KittiOdometry(tmp_path, seq)
        common = s.common_frame
        assert common.name == 'synth town 3 2x2 format 2'
        truth = world.drive.T_world_cam0 @ OPTICAL_TO_FLU.T  # base_link in the town
        assert np.allclose(common.T_common_base0 @ s.poses, truth, atol=1e-6)
        assert CommonFrame.from_dict(common.to_dict()).name == common.name
    with pytest.raises(DataError, match='T_common_base0'):
        CommonFrame.from_dict({'name': 'x', 'T_common_base0': [0.0] * 11})
    (tmp_path / 'sequences/01/synth.json').write_text(json.dumps({**meta, 'T_town_base0': [1.0] * 11}))
    with pytest.raises(DataError, match='synth.json: T_town_base0 must be 12 finite numbers'):
        _ = KittiOdometry(tmp_path, '01').common_frame


# ---------------------------------------------------------------------------------------------- the views


def test_parse_views():
    assert parse_views('1') == (View(),)
    assert [round(np.degrees(v.yaw)) for v in parse_views(4)] == [0, 90, 180, 270]
    two = parse_views(DEFAULT_VIEWS)
    assert two == (View(), View(np.pi, 3.5)) and [v.to_list() for v in two] == [[0.0, 0.0], [180.0, 3.5, 'seen']]
    assert parse_views('0, -90:-1.5')[1] == View(float(np.radians(270)), -1.5)
    # ':all' keeps every point of a view (maps before 2026-12-18); the camera's own view is never culled
    every = parse_views('0:0:all,180:3.5:all')
    assert every == (View(), View(np.pi, 3.5, seen=False)) and not any(v.culled for v in every)
    assert [v.to_list() for v in every] == [[0.0, 0.0], [180.0, 3.5]]
    assert two[1].culled and not two[0].culled and parse_views('0,180:3.5,180:3.5:all')[2] != two[1]
    # a training run started before views were culled resumes only with the spec that renders as it did
    from i2p_rec_core.jobs.train import _every_point

    assert [_every_point(s) for s in ('1', DEFAULT_VIEWS, '0,180:3.5:all', '2')] == [
        '1', '0,180:3.5:all', '0,180:3.5:all', '0,180:0:all']
    assert parse_views(_every_point(DEFAULT_VIEWS)) == every
    for bad in ('0', '37', '0,x', '0,180:y', '0,0', '180:25', '0,nan', '0,180:3.5:some', '0,180::all:x'):
        with pytest.raises(ConfigError, match='views'):
            parse_views(bad)


def test_view_pose_and_view_transform_agree():
    """A point seen from a view: through view_pose (base_link of a robot at the view, x forward, y left) and
    through bev_view_transform (BEV frame, x right, y forward), the same place."""
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]]
    pose[:3, 3] = [10.0, -4.0, 0.5]
    p_base = rng.uniform(-20, 20, (50, 3))
    for v in (View(np.pi, 3.5), View(np.pi / 2, -2.0), View(0.0, 1.0)):
        vp = view_pose(pose, v)
        in_view = transform(np.linalg.inv(vp) @ pose, p_base)  # the view robot's base_link
        bev = np.stack([-p_base[:, 1], p_base[:, 0], p_base[:, 2]], axis=1)  # base -> BEV axes
        bev_v = transform(bev_view_transform(v.yaw, v.left_m), bev)
        assert np.allclose(bev_v, np.stack([-in_view[:, 1], in_view[:, 0], in_view[:, 2]], axis=1))
        assert np.isclose(np.angle(np.exp(1j * (yaw(vp) - yaw(pose) - v.yaw))), 0)
    # 10 m behind the camera = 10 m ahead in the rear view, and 3.5 m to its left when that view sits one
    # lane to the camera's left (the point is then to the right of the view's place, seen turned round)
    assert np.allclose(transform(bev_view_transform(np.pi, 3.5), np.array([[0.0, -10.0, 0.0]])), [[-3.5, 10, 0]])
    assert view_pose(pose, View()) is not None and np.array_equal(view_pose(pose, View()), pose)


def test_scan_views_see_behind_the_camera(kitti_seq):
    """Real KITTI scans: the rear view's BEV is the scan behind the car (another image), its row heads the
    other way and sits 3.5 m to the left."""
    from i2p_rec_core.bev import BevConfig

    scans = list(kitti_map_scans(kitti_seq, [0, 10], views=DEFAULT_VIEWS))
    assert [s.frame for s in scans] == [0, 0, 10, 10] and [s.view for s in scans[:2]] == list(parse_views(
        DEFAULT_VIEWS))
    f = kitti_seq.frames[10]
    front, rear = scans[2], scans[3]
    assert np.array_equal(front.pose, f.pose) and front.bev.sum() > 100 and rear.bev.sum() > 100
    assert float(bev_features(front.bev[None])[0] @ bev_features(rear.bev[None])[0]) < 0.5
    turn = np.angle(np.exp(1j * (yaw(rear.pose) - yaw(f.pose))))
    assert abs(abs(turn) - np.pi) < 1e-9
    left = np.linalg.inv(f.pose) @ rear.pose
    assert np.allclose(left[:2, 3], [0.0, 3.5], atol=0.05)  # KITTI's camera is ~level on base_link
    # the same rear view from scan_views directly
    calib = kitti_seq.calib
    again = scan_views(f.read_scan(), calib.T_bev_velo, calib.camera, BevConfig(), 'frustum', f.pose, f.time,
                       f.index, (View(np.pi, 3.5),), kitti_seq.mount)
    assert np.array_equal(again[0].bev, rear.bev)


def test_visible_points_hides_what_is_behind_a_nearer_surface():
    """A wall 10 m ahead hides a wall 20 m behind it where they overlap in the image; the far wall's part beside
    the near one, and points behind the camera or outside its image, stay."""
    from i2p_rec_core.calib import CameraModel
    from i2p_rec_core.cloud import VISIBLE_PIXEL_DEG, visible_points

    camera = CameraModel(np.array([[360.0, 0.0, 310.0], [0.0, 360.0, 94.0], [0.0, 0.0, 1.0]]), 621, 188)
    xs, zs = np.meshgrid(np.arange(-2.0, 2.0, 0.05), np.arange(-1.0, 1.0, 0.05))
    near = np.stack([xs.ravel(), np.full(xs.size, 10.0), zs.ravel()], axis=1)  # BEV frame: x right, y forward
    xf, zf = np.meshgrid(np.arange(-8.0, 8.0, 0.1), np.arange(-1.0, 1.0, 0.1))
    far = np.stack([xf.ravel(), np.full(xf.size, 20.0), zf.ravel()], axis=1)
    behind = np.array([[0.0, -5.0, 0.0]])
    pts = np.concatenate([near, far, behind]).astype(np.float32)
    kept = visible_points(pts, camera)
    kept_far = kept[np.isclose(kept[:, 1], 20.0)]
    assert len(kept[np.isclose(kept[:, 1], 10.0)]) == len(near)  # the nearest surface is whole
    assert (kept[:, 1] == -5.0).sum() == 1  # behind the camera: left to the frustum crop
    # of the far wall only what lies beside the near one (with a pixel's margin) is left
    shadow = np.abs(far[:, 0]) < 4.0 - 0.2
    assert len(kept_far) < len(far) - 0.9 * shadow.sum() and np.all(np.abs(kept_far[:, 0]) > 3.5)
    # the tolerance: a surface a little behind the nearest one in the same pixels is one surface
    thick = np.concatenate([near, near + np.array([0.0, 0.5, 0.0])]).astype(np.float32)
    assert len(visible_points(thick, camera)) == 2 * len(near)
    with pytest.raises(ConfigError, match='pixel'):
        visible_points(pts, camera, pixel_deg=0.0)
    assert VISIBLE_PIXEL_DEG == 0.32


def test_rear_views_keep_what_a_camera_there_sees(kitti_seq):
    """Real KITTI scans: the default rear view holds fewer points than the same view of every point, every one
    of them in that view; the camera's own view is the same either way."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.mapping import view_points

    f, calib, config = kitti_seq.frames[10], kitti_seq.calib, BevConfig()
    scan = f.read_scan()
    seen = view_points(scan, calib.T_bev_velo, config, calib.camera, 'frustum', View(np.pi, 3.5))
    every = view_points(scan, calib.T_bev_velo, config, calib.camera, 'frustum', View(np.pi, 3.5, seen=False))
    assert 0.5 * len(every) < len(seen) < len(every)
    assert {tuple(p) for p in seen.tolist()} <= {tuple(p) for p in every.tolist()}
    own = view_points(scan, calib.T_bev_velo, config, calib.camera, 'frustum', View())
    assert np.array_equal(own, view_points(scan, calib.T_bev_velo, config, calib.camera, 'frustum',
                                           View(0.0, 0.0, seen=False)))
    # what build-map stores for either spec
    rows = list(kitti_map_scans(kitti_seq, [10], views='0,180:3.5,180:3.5:all'))
    assert rows[1].bev.sum() < rows[2].bev.sum() and np.array_equal(rows[0].bev, scan_views(
        scan, calib.T_bev_velo, calib.camera, config, 'frustum', f.pose, f.time, f.index, (View(),),
        kitti_seq.mount)[0].bev)


def test_map_of_views_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    bevs = (rng.random((6, 125, 125)) ** 6).astype(np.float32)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [0.0, 1.0, 2.0]
    views = parse_views(DEFAULT_VIEWS)
    from i2p_rec_core.mapping import MapScan

    scans = [MapScan(bevs[2 * i + k], view_pose(poses[i], v), float(i), i, v)
             for i in range(3) for k, v in enumerate(views)]
    out = build_map(scans, TrainingFreeDescriptor(), tmp_path / 'map')
    db = MapDatabase.load(out)
    assert db.views == 2 and db.schema['views'] == [[0.0, 0.0], [180.0, 3.5, 'seen']] and db.schema['view_yaw']
    assert np.allclose(db.view_yaw, [0, np.pi] * 3)
    assert np.allclose(np.angle(np.exp(1j * db.scan_yaw)), 0)  # every row's scan heads the mapping way
    assert np.allclose(np.angle(np.exp(1j * yaw(db.poses[1::2]))), np.pi)  # the rear rows' robots the other
    lanes = db.view_lanes()
    assert [lane.tolist() for lane in lanes] == [[0, 2, 4], [5, 3, 1]]  # rear views met in reverse order
    # a map whose rear views hold every point (as before 2026-12-18) does not merge with one of culled views
    from i2p_rec_core.map import merge_maps

    every = [MapScan(s.bev, s.pose, s.stamp, s.frame, View(s.view.yaw, s.view.left_m, seen=False)) for s in scans]
    old = MapDatabase.load(build_map(every, TrainingFreeDescriptor(), tmp_path / 'every'))
    assert old.schema['views'] == [[0.0, 0.0], [180.0, 3.5]]
    with pytest.raises(DatabaseError, match=r"another views .*'seen'.*YAW:LEFT:all"):
        merge_maps([out, old.path], tmp_path / 'merged')
    # a map of one view has no view file and zeros
    one = MapDatabase.load(build_map(scans[::2], TrainingFreeDescriptor(), tmp_path / 'one'))
    assert one.views == 1 and not one.view_yaw.any() and not (tmp_path / 'one' / 'view_yaw.npy').exists()
    # a bad view file or schema entry is named
    np.save(out / 'view_yaw.npy', np.zeros(5))
    with pytest.raises(DatabaseError, match=r'view_yaw.npy: .* bytes, the schema says'):
        MapDatabase.load(out)
    schema = json.loads((out / 'schema.json').read_text())
    for bad in ([[180.0]], [[180.0, 3.5, 'all']], [[180.0, 3.5, 'seen', 1]], [[True, 3.5]]):
        (out / 'schema.json').write_text(json.dumps({**schema, 'views': bad}))
        with pytest.raises(DatabaseError, match='views'):
            MapDatabase.load(out)
    with pytest.raises(DatabaseError, match='view_yaw must be finite'):
        write_map(tmp_path / 'bad', db.descriptors, db.poses, db.stamps, db.frame_ids,
                  TrainingFreeDescriptor().identity(),
                  view_yaw=np.zeros(5))


def test_sequence_matching_runs_along_each_view():
    """A stream driving the mapped street the other way walks the rear views in reverse drive order."""
    m = 6  # 3 scans x 2 views, stored scan by scan: rows 0, 2, 4 the camera's view, 5, 3, 1 the rear met in turn
    lanes = [np.array([0, 2, 4]), np.array([5, 3, 1])]
    history = np.ones((3, m))
    for t, row in enumerate([5, 3, 1]):  # three queries, each like the next rear row
        history[t, row] = 0.0
    d = sequence_distances(history, (1.0,), lanes)
    assert d[1] == 0.0 and np.argmin(d) == 1 and np.all(d[[0, 2, 3, 4, 5]] > 0.3)
    assert sequence_distances(history, (1.0,))[1] > 0.3  # one lane in map order: no line there


# ------------------------------------------------------------------------------------------ the metrics


def test_direction_recall_and_heading_errors_by_hand():
    map_xyz = np.array([[0, 0, 0], [100, 0, 0], [200, 0, 0]], dtype=float)
    map_yaw = np.zeros(3)
    query_xyz = np.array([[1, 0, 0], [101, 0, 0], [202, 0, 0], [500, 0, 0]], dtype=float)
    query_yaw = np.radians([10.0, 180.0, 90.0, 0.0])  # same, opposite, crossing, no positive
    pred = np.array([[0, 1], [1, 0], [0, 2], [2, 1]])  # right, right (but 1 m off), wrong, -
    d = direction_recall(pred, query_xyz, map_xyz, query_yaw, map_yaw, (10.0, 3.0))
    assert d == {'same': {'queries': 1, 'recall@1': 1.0, 'recall@1_at_3m': 1.0},
                 'crossing': {'queries': 1, 'recall@1': 0.0, 'recall@1_at_3m': 0.0},
                 'opposite': {'queries': 1, 'recall@1': 1.0, 'recall@1_at_3m': 1.0}}
    answer = np.radians([0.0, 170.0, 0.0, np.nan])
    h = heading_errors(answer, query_yaw, np.array([True, True, False, False]))
    assert np.isclose(h['median'], 10.0) and h['within_15deg'] == 1.0
    assert heading_errors(answer, query_yaw, np.zeros(4, bool))['within_15deg'] is None


def test_shifted_bev_check_finds_the_shift():
    rng = np.random.default_rng(1)
    a = np.zeros((40, 40), np.float32)
    a[5:30, 5:30] = rng.random((25, 25)) ** 3
    moved = np.roll(np.roll(a, 3, axis=0), -2, axis=1)
    s, shift = shifted_cosines(moved, np.stack([a, rng.random((40, 40)).astype(np.float32)]), 4)
    assert shift[0].tolist() == [3, -2] and s[0] > 0.95 and s[1] < 0.5  # (mean-removed: the rim misses)
    s0, _ = shifted_cosines(moved, a[None], 0)
    assert np.isclose(s0[0], bev_features(moved[None])[0] @ bev_features(a[None])[0], atol=1e-6)
    assert s0[0] < 0.5


# ------------------------------------------------------------------------- end to end, on generated drives


@pytest.fixture(scope='module')
def drives(tmp_path_factory):
    """A small town's drive (10), the start of its route driven again (11) and the route driven backwards in
    the other lane (12), 416x128 stereo: the KITTI root. Each keeps only the frames the tests read: 10 every
    2nd of its 300 (~2 m apart), 12 every 4th of its 300, 11 every 4th of its 60."""
    root = tmp_path_factory.mktemp('drives')
    kw = dict(town_seed=0, image_size=(416, 128), blocks=(3, 3), progress=False, workers=2)  # the same bytes as 1
    generate_sequence(root, '10', drive_seed=0, frames=300, every=2, **kw)
    generate_sequence(root, '11', drive_seed=1, route_seed=0, frames=60, every=4, **kw)
    generate_sequence(root, '12', drive_seed=2, route_seed=0, reverse=True, frames=300, every=4, **kw)
    return root


def _evaluate(root, map_dir, sequence, tmp_path, frames: str) -> dict:
    from i2p_rec_core.jobs.cli import main

    out = tmp_path / f'{map_dir.name}_{sequence}.json'
    assert main(['evaluate', '--map', str(map_dir), '--kitti-root', str(root), '--sequence', sequence,
                 '--protocol', 'cross-drive', '--frames', frames, '--json', str(out)]) == 0
    return json.loads(out.read_text())


def test_the_other_way_is_recognised_with_the_rear_views(drives, tmp_path, kitti_dir, capsys):
    """build-map's default views answer the drive the other way (SGBM, the shipped describer); the answers head
    the query's way. A second drive the same way stays answered. (That the camera's view alone does not answer
    the other way is the paper-table test's, below.)"""
    from i2p_rec_core.jobs.cli import main

    map_dir = tmp_path / 'map'
    assert main(['build-map', '--kitti-root', str(drives), '--sequence', '10', '--out', str(map_dir)]) == 0
    assert MapDatabase.load(map_dir).views == 2 and len(MapDatabase.load(map_dir)) == 300
    assert 'scans (300 rows: 2 views)' in capsys.readouterr().out
    two = _evaluate(drives, map_dir, '12', tmp_path, '::1')  # every 4th frame of the drive
    d = two['recall@1_by_direction']
    assert two['protocol'] == 'cross-drive' and d['same']['queries'] == 0 and d['opposite']['queries'] > 40
    print(f"\nthe other way (75 queries): recall@1 {two['recall@1']:.3f}, at 3 m {two['recall@1_at_3m']:.3f}, "
          f"heading within 15 deg {two['top1_heading_error_deg']['within_15deg']}")
    assert two['recall@1'] >= 0.45 and two['recall@1_at_3m'] >= 0.3
    assert d['opposite']['recall@1'] >= 0.4
    assert two['top1_heading_error_deg']['within_15deg'] >= 0.85  # the answer turns round with the rear view
    again = _evaluate(drives, map_dir, '11', tmp_path, '::1')  # every 4th frame of the drive
    assert again['recall@1_by_direction']['same']['queries'] == again['queries'] - again['queries_without_positive']
    assert again['recall@1'] >= 0.3 and again['top1_heading_error_deg']['within_15deg'] >= 0.85
    # the protocol's refusals: the map's own drive; a map with no common frame (a KITTI sequence)
    capsys.readouterr()
    assert main(['evaluate', '--map', str(map_dir), '--kitti-root', str(drives), '--sequence', '10',
                 '--protocol', 'cross-drive', '--frames', '0:3']) == 2
    assert 'built from this very sequence' in capsys.readouterr().err
    kitti_map = tmp_path / 'kitti_map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '0:6',
                 '--descriptor', 'training-free', '--out', str(kitti_map)]) == 0
    assert main(['evaluate', '--map', str(kitti_map), '--kitti-root', str(drives), '--sequence', '12',
                 '--protocol', 'cross-drive', '--frames', '0:3']) == 2
    assert 'declares no common frame' in capsys.readouterr().err


def test_paper_table_cross_drive_block(drives, tmp_path):
    """paper-table --cross-drive: the directions table and the cost of each view set, one row block each (on every
    4th scan and every 8th image of the drives: the rear views' recall is the test above's)."""
    from i2p_rec_core.jobs.cli import main

    table = tmp_path / 't.md'
    assert main(['paper-table', '--cross-drive', f'{drives}:10:0:150:2={drives}:12:0:75:2', '--views', '1',
                 '--views', DEFAULT_VIEWS, '--depth', 'oracle', '--cache-dir', str(tmp_path / 'cache'),
                 '--out', str(table), '--json', str(tmp_path / 't.json')]) == 0
    res = json.loads((tmp_path / 't.json').read_text())
    costs = res.pop('map_costs')
    label = next(iter(costs['1']))
    assert costs['1'][label]['map_rows'] == 75 and costs[DEFAULT_VIEWS][label]['map_rows'] == 150
    i2p = next(' '.join(k.split(' ')[:2]) for k in res if k.startswith('I2P ('))  # 'I2P (kind)', the default's
    one = res[f'{i2p} + BEV check [views 1] | oracle'][label]
    two = res[f'{i2p} + BEV check [views {DEFAULT_VIEWS}] | oracle'][label]
    # the paper's map (the camera's view alone) does not answer the other way; the rear views do
    assert one['recall@1_by_direction']['opposite']['recall@1'] <= 0.1
    assert two['recall@1_by_direction']['opposite']['recall@1'] > one['recall@1_by_direction']['opposite'][
        'recall@1'] + 0.3
    text = table.read_text()
    assert 'opposite R@1 / @3 m (n)' in text and '| Views | Set | Map rows |' in text
    assert f'| training-free [views {DEFAULT_VIEWS}] | oracle |' in text


def test_paper_table_describes_each_row_once():
    """The view sets of an evaluation set share its queries and its maps' unturned views: paper-table describes
    each distinct row once (by its bytes) and gives every call the rows' descriptors in its order."""
    from i2p_rec_core.jobs.commands.paper_table import _Described

    tf = TrainingFreeDescriptor()
    seen: list[int] = []

    class Counted:  # the training-free describer, counting the rows it is asked for
        def describe(self, bevs):
            seen.append(len(bevs))
            return tf.describe(bevs)

    rng = np.random.default_rng(0)
    a, b, c = (rng.random((2, *tf.bev_config.shape)).astype(np.float32) for _ in range(3))
    memo, model = _Described(), Counted()
    d1, none = memo(model, 'bev', np.concatenate([a, b, a]), False)
    d2, _ = memo(model, 'bev', np.concatenate([c, a]), False)
    assert seen == [4, 2] and none is None  # a's rows once, then only c's
    np.testing.assert_array_equal(d1, tf.describe(np.concatenate([a, b, a])))
    np.testing.assert_array_equal(d2, tf.describe(np.concatenate([c, a])))
    memo(Counted(), 'bev', a, False)  # another model: its own rows
    assert seen == [4, 2, 2]


# ------------------------------------------------------------------------------ training against the views


def test_a_pass_the_other_way_trains_against_the_rear_view():
    """train --views: the LiDAR side has the map's views, so a later pass the other way, one lane over, gets the
    earlier pass's rear view as a positive (and the earlier pass the later one's)."""
    from i2p_rec_core.jobs.train import FrameSet, MapViews, TrainConfig, triplet_candidates

    def pose(x, y, heading):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
        T[:2, 3] = x, y
        return T

    poses = np.stack([pose(0, 0, 0.0), pose(0, 3.5, np.pi), pose(100, 0, 0.0)])  # east; west one lane north; far
    empty = np.zeros((3, 1, 1), np.float32)
    fs = FrameSet('s', np.arange(3), np.array([0.0, 60.0, 120.0]), poses, empty, empty, empty, empty)
    views = parse_views(DEFAULT_VIEWS)
    side = MapViews(np.repeat(fs.frames, 2), np.repeat(fs.times, 2),
                    np.stack([view_pose(p, v) for p in poses for v in views]), np.tile([0.0, np.pi], 3),
                    np.zeros((6, 1, 1), np.float32), np.zeros((6, 1, 3), np.float32))
    config = TrainConfig(views=DEFAULT_VIEWS)
    pos, neg = triplet_candidates(fs, config, side)
    assert [p.tolist() for p in pos] == [[0, 3], [1, 2], [4]]  # own view + the other pass's rear view
    assert [n.tolist() for n in neg] == [[4, 5], [4, 5], [0, 1, 2, 3]]
    pos1, _ = triplet_candidates(fs, TrainConfig())
    assert [p.tolist() for p in pos1] == [[0], [1], [2]]  # one view: the passes never meet
    with pytest.raises(ConfigError, match='views'):
        TrainConfig(views='0,0')


def test_train_cli_with_views(tiny_town, tmp_path):
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.model.checkpoint import load_checkpoint

    out = tmp_path / 'run'
    assert main(['train', '--train', f'{tiny_town}:00', '--out', str(out), '--epochs', '1', '--batch-size', '4',
                 '--triplets-per-epoch', '4', '--pos-radius', '2', '--neg-radius', '6', '--threads', '2',
                 '--views', DEFAULT_VIEWS]) == 0
    _, meta = load_checkpoint(out / 'model.pt')
    assert json.dumps(meta).count(DEFAULT_VIEWS) >= 1  # the run's config is recorded with its views


def test_one_map_of_several_drives_of_a_town(drives, tmp_path):
    """build-map --sequence 10,11: one map of two drives, posed in the first's frame through the town's frame;
    each row keeps its drive; map-merge of the two maps built apart gives the same map."""
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.map import MapDatabase

    common = ['build-map', '--kitti-root', str(drives), '--descriptor', 'training-free', '--views', '1']
    assert main([*common, '--sequence', '10,11', '--out', str(tmp_path / 'both')]) == 0
    for s in ('10', '11'):
        assert main([*common, '--sequence', s, '--out', str(tmp_path / s)]) == 0
    both, a, b = (MapDatabase.load(tmp_path / n) for n in ('both', '10', '11'))
    assert len(both) == len(a) + len(b) == 165
    assert both.sources.tolist() == [0] * 150 + [1] * 15
    assert [s['sequence'] for s in both.schema['sources']] == ['10', '11']
    assert np.array_equal(both.descriptors, np.concatenate([a.descriptors, b.descriptors]))
    # Drive 11 re-drives the start of 10's route: in 10's frame its first pose lies at 10's start.
    assert np.linalg.norm(both.positions[150] - both.positions[0]) < 5.0
    assert np.linalg.norm(b.positions[0]) < 1e-9  # alone, 11 is posed from its own first frame
    merged = MapDatabase.load(merge_maps_cli(tmp_path, a, b))
    assert np.allclose(merged.poses, both.poses, atol=1e-9)
    assert main([*common, '--sequence', '10,11', '--frames', '0:10', '--out', str(tmp_path / 'x')]) == 2
    # The Ray engine writes the same map of the two drives (in a process of its own, as test_city_map runs Ray).
    r = subprocess.run([sys.executable, '-m', 'i2p_rec_core.jobs.cli', *common, '--sequence',
                        '10,11', '--engine', 'ray', '--out', str(tmp_path / 'ray')], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    ray_map = MapDatabase.load(tmp_path / 'ray')
    assert np.abs(np.asarray(ray_map.descriptors) - np.asarray(both.descriptors)).max() <= 1e-5
    assert np.array_equal(ray_map.poses, both.poses) and np.array_equal(ray_map.sources, both.sources)


def merge_maps_cli(tmp_path, a, b):
    from i2p_rec_core.jobs.cli import main

    assert main(['map-merge', str(a.path), str(b.path), '--out', str(tmp_path / 'merged')]) == 0
    return tmp_path / 'merged'


def test_cross_drive_pairs_train_the_other_way_against_the_rear_views(drives, kitti_dir, tmp_path):
    """train --cross-drive QUERIES,MAP: the reverse drive's images are anchors against drive 10's LiDAR views,
    posed through the town frame; every anchor with a positive gets its positives among the rear views of the
    map drive; a pair without a common frame is refused by name; the run records its pairs."""
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.jobs.train import (
        DataSpec,
        TrainConfig,
        _pool,
        cross_drive_set,
        load_frame_set,
        map_views,
        triplet_candidates,
    )
    from i2p_rec_core.model.checkpoint import load_checkpoint

    q_spec, m_spec = DataSpec.parse(f'{drives}:12::3'), DataSpec.parse(f'{drives}:10:0:150:2')
    cache = tmp_path / 'cache'  # train below reads these two frame sets from it
    q = load_frame_set(q_spec, 'oracle', cache_dir=cache, progress=False)
    m = load_frame_set(m_spec, 'oracle', cache_dir=cache, progress=False)
    posed = cross_drive_set(q, q_spec, m_spec)
    seqs = KittiOdometry(drives, '12'), KittiOdometry(drives, '10')
    assert np.allclose(seqs[1].common_frame.T_common_base0 @ posed.poses,
                       seqs[0].common_frame.T_common_base0 @ q.poses)  # the same places in the town
    config = TrainConfig(views=DEFAULT_VIEWS, pos_radius=4.0, neg_radius=15.0)
    side = map_views(m, m_spec, DEFAULT_VIEWS, progress=False)
    # training sees each view as build-map stores it (the rear one cut to what a camera there would see)
    built = list(kitti_map_scans(seqs[1], [int(m.frames[1])], views=DEFAULT_VIEWS))
    assert np.allclose(side.lidar_bev[2:4], [s.bev for s in built])
    every = map_views(m, m_spec, '0,180:3.5:all', progress=False)
    assert every.lidar_bev[1::2].sum() > side.lidar_bev[1::2].sum()
    pos, _ = triplet_candidates(posed, config, side)
    with_pos = [p for p in pos if len(p)]
    assert len(with_pos) >= len(pos) // 2  # the route driven back: most frames near a mapped place
    assert all(np.all(side.view_yaw[p] == np.pi) for p in with_pos)  # heading the other way: the rear views
    pool = _pool([], config, [(posed, m)])
    assert len(pool.anchors) == len(with_pos) and pool.revisit_anchors == len(with_pos)
    assert len(pool.lidar) == len(side.lidar_bev)
    # the map drive as its own training set and twice as a pair's map: one block of rows, shared by all three
    both = _pool([m], config, [(posed, m), (posed, m)])
    assert len(both.lidar) == len(side.lidar_bev) and np.array_equal(both.lidar, pool.lidar)
    pair_rows = both.positives[-2 * len(with_pos):]
    assert all(np.array_equal(a, b) for a, b in zip(pair_rows, list(pool.positives) * 2))

    with pytest.raises(ConfigError, match='no common frame'):  # a KITTI drive: its poses start at its own frame
        cross_drive_set(q, q_spec, DataSpec(kitti_dir, '04'))
    out = tmp_path / 'run'
    assert main(['train', '--train', f'{drives}:10:0:150:2', '--cross-drive', f'{q_spec},{m_spec}', '--out', str(out),
                 '--epochs', '1', '--batch-size', '4', '--triplets-per-epoch', '8', '--pos-radius', '4',
                 '--neg-radius', '15', '--threads', '2', '--views', DEFAULT_VIEWS, '--depth', 'oracle',
                 '--cache-dir', str(cache)]) == 0
    _, meta = load_checkpoint(out / 'model.pt')
    assert meta['training']['cross_drive'] == [[str(q_spec), str(m_spec)]]
    assert main(['train', '--train', f'{drives}:10', '--cross-drive', f'{q_spec}', '--out', str(tmp_path / 'bad'),
                 '--epochs', '1']) == 2


# ------------------------------------------------------------------------------- real drives, one frame


def _real_drive(root, name: str, sample: KittiOdometry, first: int, common: dict | None):
    """The sample's frames from ``first`` on as a KITTI-format drive of its own (files linked, poses from its own
    first frame, KITTI's convention), declaring ``common`` as its common_frame.json."""
    seq = root / 'sequences' / name
    for sub, ext in (('image_2', 'png'), ('image_3', 'png'), ('velodyne', 'bin')):
        (seq / sub).mkdir(parents=True)
        for j, i in enumerate(range(first, len(sample))):
            (seq / sub / f'{j:06d}.{ext}').symlink_to(sample.seq_dir / sub / f'{i:06d}.{ext}')
    (seq / 'calib.txt').symlink_to(sample.seq_dir / 'calib.txt')
    times = np.loadtxt(sample.seq_dir / 'times.txt')[first:]
    np.savetxt(seq / 'times.txt', times - times[0])
    raw = np.loadtxt(sample.root / 'poses' / f'{sample.sequence}.txt').reshape(-1, 3, 4)
    cam = np.tile(np.eye(4), (len(raw), 1, 1))
    cam[:, :3] = raw
    rel = np.linalg.inv(cam[first]) @ cam[first:]
    (root / 'poses').mkdir(exist_ok=True)
    np.savetxt(root / 'poses' / f'{name}.txt', rel[:, :3].reshape(len(rel), 12))
    if common is not None:
        (seq / 'common_frame.json').write_text(json.dumps(common))


def test_real_drives_share_a_frame_through_common_frame_json(kitti_dir, kitti_seq, tmp_path):
    """A real drive declares its common frame in common_frame.json: the sample split into two drives (frames 0-50
    and 10-50, each posed from its own first frame) gives, through `evaluate --protocol cross-drive`, exactly the
    same-time figures of those frames, so the queries' ground truth is right in the map's frame."""
    from i2p_rec_core.jobs.cli import main

    root = tmp_path / 'real'
    _real_drive(root, '40', kitti_seq, 0, {'name': 'KITTI 04 sample', 'T_common_base0': np.eye(4)[:3].ravel().tolist()})
    a = KittiOdometry(root, '40')
    pose10 = a.frames[10].pose  # drive 41's first base_link in drive 40's frame
    _real_drive(root, '41', kitti_seq, 10, CommonFrame('KITTI 04 sample', pose10).to_dict())
    b = KittiOdometry(root, '41')
    assert np.allclose(b.common_frame.T_common_base0 @ b.poses, a.poses[10:], atol=1e-6)
    assert not np.allclose(b.poses, a.poses[10:])  # each drive is posed from its own first frame
    assert main(['build-map', '--kitti-root', str(root), '--sequence', '40', '--out', str(tmp_path / 'm')]) == 0
    assert MapDatabase.load(tmp_path / 'm').schema['source']['common_frame']['name'] == 'KITTI 04 sample'
    reports = {}
    for name, seq, protocol in (('cross', '41', 'cross-drive'), ('same', '40', 'same-time')):
        out = tmp_path / f'{name}.json'
        frames = '::1' if name == 'cross' else '10:51:1'
        assert main(['evaluate', '--map', str(tmp_path / 'm'), '--kitti-root', str(root), '--sequence', seq,
                     '--frames', frames, '--protocol', protocol, '--json', str(out)]) == 0
        reports[name] = json.loads(out.read_text())
    cross, same = reports['cross'], reports['same']
    assert cross['queries'] == same['queries'] == 41 and cross['recall@1'] == same['recall@1'] > 0.9
    assert cross['top1_error_m'] == pytest.approx(same['top1_error_m'], abs=1e-6)
    assert cross['recall_at_n'] == same['recall_at_n']
    # A drive that declares no common frame cannot be scored against the map across drives.
    (root / 'sequences/41/common_frame.json').unlink()
    assert main(['evaluate', '--map', str(tmp_path / 'm'), '--kitti-root', str(root), '--sequence', '41',
                 '--protocol', 'cross-drive', '--json', str(tmp_path / 'x.json')]) == 2


@pytest.mark.parametrize(('content', 'message'), [
    ('{"name": "x", "T_common_base0": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]}', 'expected'),
    ('{"name": "x", "T_common_base0": [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}', 'is not a rotation'),
    ('{"name": " ", "T_common_base0": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}', 'non-empty'),
    ('{"name": "x", "T_common_base0": [true, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}', 'expected'),
    ('[1, 2]', 'expected a JSON object'),
    ('{"name": ', 'not a readable JSON file'),
])
def test_a_bad_common_frame_json_is_named(tmp_path, content, message):
    from i2p_rec_core.datasets.kitti import read_common_frame

    (tmp_path / 'common_frame.json').write_text(content)
    with pytest.raises(DataError, match=message) as err:
        read_common_frame(tmp_path / 'common_frame.json')
    assert 'common_frame.json' in str(err.value)


def test_two_declared_common_frames_are_an_error(tmp_path):
    seq = tmp_path / 'sequences' / '00'
    seq.mkdir(parents=True)
    (seq / 'times.txt').write_text('0.0\n')
    eye = np.eye(4)[:3].ravel().tolist()
    (seq / 'common_frame.json').write_text(json.dumps({'name': 'x', 'T_common_base0': eye}))
    (seq / 'synth.json').write_text(json.dumps({'T_town_base0': eye}))
    with pytest.raises(DataError, match='declares two common frames'):
        _ = KittiOdometry(tmp_path, '00').common_frame
    (seq / 'synth.json').write_text(json.dumps({'town_seed': 1}))  # a synth.json without a town pose: no conflict
    assert KittiOdometry(tmp_path, '00').common_frame.name == 'x'


def test_a_bag_of_another_drive_is_scored_across_drives(kitti_dir, kitti_seq, tmp_path, capsys):
    """`replay --protocol cross-drive`: kitti2bag records the drive's common frame in the bag, and the replay of
    drive 41's bag against drive 40's map (the sample split as above; built from the KITTI files or from drive 40's
    own bag) gives exactly `evaluate --protocol cross-drive`'s figures. Refused: the map's own bag, a bag that
    declares no frame (unless --common-frame names it), a frame of another place."""
    from i2p_rec_core.jobs.cli import main
    from msg_tools.bag import COMMON_FRAME_KEY, custom_data, open_reader

    root = tmp_path / 'real'
    eye = np.eye(4)[:3].ravel().tolist()
    _real_drive(root, '40', kitti_seq, 0, {'name': 'KITTI 04 sample', 'T_common_base0': eye})
    pose10 = KittiOdometry(root, '40').frames[10].pose
    _real_drive(root, '41', kitti_seq, 10, CommonFrame('KITTI 04 sample', pose10).to_dict())
    assert main(['build-map', '--kitti-root', str(root), '--sequence', '40', '--out', str(tmp_path / 'm')]) == 0
    out = tmp_path / 'e.json'
    assert main(['evaluate', '--map', str(tmp_path / 'm'), '--kitti-root', str(root), '--sequence', '41',
                 '--protocol', 'cross-drive', '--depth', 'sgbm', '--json', str(out)]) == 0
    want = json.loads(out.read_text())
    bags = {}
    for seq in ('40', '41'):
        bags[seq] = tmp_path / f'bag{seq}'
        assert main(['kitti2bag', '--kitti-root', str(root), '--sequence', seq, '--out', str(bags[seq]),
                     '--no-progress']) == 0
    reader = open_reader(bags['41'])
    try:
        recorded = json.loads(custom_data(reader)[COMMON_FRAME_KEY])
    finally:
        reader.close()
    assert recorded['name'] == 'KITTI 04 sample' and np.allclose(recorded['T_common_base0'], pose10[:3].ravel())

    def replay(name: str, *extra: str, bag: str = '41') -> dict | int:
        js = tmp_path / f'{name}.json'
        rc = main(['replay', '--bag', str(bags[bag]), '--out', str(tmp_path / f'{name}_out'), '--depth-backend',
                   'sgbm', '--no-progress', '--json', str(js), *extra])
        return json.loads(js.read_text())['metrics'] if rc == 0 else rc

    keys = ('queries', 'recall@1', 'recall_at_n', 'recall@1_at_3m', 'top1_error_m', 'recall@1_by_direction',
            'top1_heading_error_deg')

    def leaves(report: dict) -> dict:  # the figures evaluate and replay share, flat (poses pass through messages)
        out, todo = {}, [(k, report[k]) for k in keys]
        while todo:
            k, v = todo.pop()
            todo += [(f'{k}.{kk}', vv) for kk, vv in v.items()] if isinstance(v, dict) else []
            out |= {} if isinstance(v, dict) else {k: v}
        return out

    got = replay('cross', '--map', str(tmp_path / 'm'), '--protocol', 'cross-drive')
    assert want['queries'] == 41 and want['recall@1'] > 0.9 and 'exact@1' not in got
    assert leaves(got) == pytest.approx(leaves(want), abs=1e-6)
    assert 'cross-drive' in capsys.readouterr().out
    # the map built from drive 40's bag records the bag's frame and answers as well
    bag_map = tmp_path / 'bag_map'
    got = replay('from_bag', '--map', str(bag_map), '--build-map-from-bag', str(bags['40']), '--protocol',
                 'cross-drive')
    assert MapDatabase.load(bag_map).schema['source']['common_frame'] == {'name': 'KITTI 04 sample',
                                                                          'T_common_base0': eye}
    assert got['queries'] == 41 and got['recall@1'] > 0.9
    # without the frame change the ground truth is in the wrong frame: 10 scans off, the answers look wrong
    assert replay('same', '--map', str(tmp_path / 'm'))['recall@1'] < want['recall@1']
    capsys.readouterr()
    assert replay('own', '--map', str(bag_map), '--protocol', 'cross-drive', bag='40') == 2
    assert 'built from this very bag' in capsys.readouterr().err
    assert replay('own2', '--map', str(tmp_path / 'm2'), '--build-map-from-bag', '--protocol', 'cross-drive') == 2
    assert 'built from this very bag' in capsys.readouterr().err and not (tmp_path / 'm2').exists()
    # a bag recorded without the frame (a KITTI sequence) is refused, unless --common-frame names its drive's
    bags['04'] = tmp_path / 'bag04'
    assert main(['kitti2bag', '--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '10:51',
                 '--out', str(bags['04']), '--no-progress']) == 0
    assert replay('nofr', '--map', str(tmp_path / 'm'), '--protocol', 'cross-drive', bag='04') == 2
    assert 'declares no common frame' in capsys.readouterr().err
    assert replay('nofr2', '--map', str(tmp_path / 'm3'), '--build-map-from-bag', str(bags['04']), '--protocol',
                  'cross-drive') == 2
    assert 'declares no common frame' in capsys.readouterr().err and not (tmp_path / 'm3').exists()
    named = tmp_path / 'named.json'  # the sample's frames 10-50, posed from its frame 0, which is drive 40's first
    named.write_text(json.dumps({'name': 'KITTI 04 sample', 'T_common_base0': eye}))
    got = replay('named', '--map', str(tmp_path / 'm'), '--protocol', 'cross-drive', '--common-frame', str(named),
                 bag='04')
    assert leaves(got) == pytest.approx(leaves(want), abs=1e-6)
    other = tmp_path / 'other.json'
    other.write_text(json.dumps({'name': 'another town', 'T_common_base0': eye}))
    assert replay('other', '--map', str(tmp_path / 'm'), '--protocol', 'cross-drive', '--common-frame',
                  str(other)) == 2
    assert 'not the same place' in capsys.readouterr().err
    assert replay('flag', '--map', str(tmp_path / 'm'), '--common-frame', str(other)) == 2


@pytest.mark.parametrize(('value', 'message'), [
    ('{"name": ', 'not JSON'),
    ('{"name": "x", "T_common_base0": [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}', 'is not a rotation'),
    ('[1, 2]', 'expected'),
])
def test_a_bad_common_frame_in_a_bag_is_named(tmp_path, value, message):
    from msg_tools.bag import COMMON_FRAME_KEY, BagWriter
    from msg_tools.errors import BagError
    from msg_tools.replay import read_bag_common_frame

    bag = tmp_path / 'bag'
    with BagWriter(bag) as writer:
        writer.set_custom_data(COMMON_FRAME_KEY, value)
    with pytest.raises(BagError, match=message) as err:
        read_bag_common_frame(bag)
    assert f'{bag}: custom_data {COMMON_FRAME_KEY}' in str(err.value)
