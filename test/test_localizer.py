"""Rotation helpers, the Localizer, and the whole retrieval path on the real KITTI sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.cloud import lidar_points, transform
from i2p_rec_core.depth import OracleDepth, SgbmDepth
from i2p_rec_core.errors import ConfigError, DatabaseError, DepthError, FrameRefused, ModelError
from i2p_rec_core.geometry import (
    matrix_to_quaternion,
    pose_from_position_quaternion,
    pose_to_position_quaternion,
    quaternion_to_matrix,
    rotation_angle,
    yaw,
)
from i2p_rec_core.jobs.cli import main as cli_main
from i2p_rec_core.localizer import Candidate, Localizer, LocalizeResult, Query
from i2p_rec_core.map import MapDatabase, write_map
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeConfig, TrainingFreeDescriptor
from i2p_rec_core.pipeline import depth_bev, stereo_bev
from i2p_rec_core.retrieval.sequence import SequenceConfig

# Geometry ------------------------------------------------------------------------------------------------


def test_quaternion_known_values():
    # 90 degrees about z: x -> y.
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    R = quaternion_to_matrix(q)
    assert np.allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    assert np.allclose(matrix_to_quaternion(R), q)
    assert np.allclose(matrix_to_quaternion(np.eye(3)), [0, 0, 0, 1])
    # 180 degrees about x (trace -1: the pivot branch, not the trace one).
    assert np.allclose(matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])), [1, 0, 0, 0])
    assert np.allclose(matrix_to_quaternion(np.diag([-1.0, 1.0, -1.0])), [0, 1, 0, 0])
    assert np.allclose(matrix_to_quaternion(np.diag([-1.0, -1.0, 1.0])), [0, 0, 1, 0])
    # heading: 90 degrees about z faces +y; a 4x4 pose and a stack work alike
    T = np.eye(4)
    T[:3, :3] = R
    assert np.isclose(yaw(T), np.pi / 2) and np.isclose(yaw(np.eye(3)), 0.0)
    assert np.allclose(yaw(np.stack([T, np.eye(4)])), [np.pi / 2, 0.0])


def test_quaternion_roundtrip_random():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    R = quaternion_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(matrix_to_quaternion(R), q, atol=1e-12)
    assert np.allclose(rotation_angle(R, R), 0.0, atol=1e-6)
    T = pose_from_position_quaternion(rng.normal(size=(2000, 3)), q)
    p, q2 = pose_to_position_quaternion(T)
    assert np.allclose(T[:, :3, 3], p) and np.allclose(q2, q, atol=1e-12)
    assert matrix_to_quaternion(R.reshape(40, 50, 3, 3)).shape == (40, 50, 4)
    with pytest.raises(ConfigError):
        quaternion_to_matrix(np.zeros(4))


def test_kitti_poses_as_quaternions(kitti_seq):
    p, q = pose_to_position_quaternion(kitti_seq.poses)
    back = pose_from_position_quaternion(p, q)
    # KITTI's rotations are orthonormal to ~1e-6; the quaternion gives the nearest rotation.
    assert np.allclose(back, kitti_seq.poses, atol=1e-5)
    # REP-103 map frame: the car drives along +x, z up, and its yaw stays near 0 on this straight road.
    assert p[-1, 0] > 60 and abs(p[-1, 2]) < 5
    assert np.all(rotation_angle(back[:, :3, :3], np.eye(3)) < np.deg2rad(10))


# Localizer on real KITTI ---------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def kitti_map(kitti_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp('kitti_map') / 'map04'
    return build_map(kitti_map_scans(kitti_seq), TrainingFreeDescriptor(), out,
                     source={'dataset': 'kitti_odometry', 'sequence': '04'})


@pytest.fixture(scope='module')
def localizer(kitti_map):
    return Localizer.from_paths(kitti_map, top_k=5)


@pytest.fixture(scope='module')
def stereo_results(kitti_seq, localizer) -> list[LocalizeResult]:
    """Every frame's stereo pair localized once (the SGBM-heavy part, shared by the tests below)."""
    cam = kitti_seq.calib.camera
    return [localizer.localize(Query.stereo(*kitti_seq.read_pair(f), cam)) for f in kitti_seq.frames]


def test_kitti_recall_training_free(kitti_seq, stereo_results):
    top1 = np.array([r.candidates[0].frame for r in stereo_results])
    frames = np.arange(len(kitti_seq))
    gt = kitti_seq.poses[:, :3, 3]
    err = np.linalg.norm(gt[top1] - gt, axis=1)
    exact = float(np.mean(top1 == frames))
    recall_3m = float(np.mean(err <= 3.0))
    print(f'\ntraining-free, 51 stereo queries vs 51 LiDAR scans: recall@1 (3 m) {recall_3m:.3f}, exact {exact:.3f}')
    assert recall_3m >= 0.95
    assert exact >= 0.8


def test_result_records(kitti_seq, stereo_results, localizer):
    r = stereo_results[7]
    assert len(r.candidates) == 5 and [c.rank for c in r.candidates] == [1, 2, 3, 4, 5]
    assert all(isinstance(c, Candidate) for c in r.candidates)
    # The BEV check re-orders the checked candidates by its cosine; the others keep the descriptor order.
    checked = [c.check for c in r.candidates if c.check is not None]
    unchecked = [c.distance for c in r.candidates if c.check is None]
    assert localizer.checks and len(checked) >= 1 and r.candidates[0].check is not None
    assert checked == sorted(checked, reverse=True) and unchecked == sorted(unchecked)
    c = r.candidates[0]
    db = localizer.database
    assert c.frame == int(db.frame_ids[c.index]) and np.allclose(c.pose, kitti_seq.poses[c.frame], atol=1e-5)
    assert np.allclose(c.position, c.pose[:3, 3]) and np.allclose(quaternion_to_matrix(c.orientation), c.pose[:3, :3])
    assert set(r.timing_ms) == {'depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total'}
    assert r.timing_ms['total'] >= r.timing_ms['depth'] > 0
    assert r.bev.shape == (125, 125) and r.bev.dtype == np.float32
    assert json.loads(json.dumps(r.to_dict()))['confidence'] == r.confidence
    # The confidence against a brute-force search: the 51-scan map is searched whole (< CONFIDENCE_ROWS).
    dist = np.linalg.norm(db.descriptors - localizer.describer.describe(r.bev[None]), axis=1)
    far = np.linalg.norm(db.positions - c.position, axis=1) > 20.0
    assert r.confidence == pytest.approx(1 - dist[c.index] / dist[far].min(), abs=1e-5)
    # The query BEV is exactly the pipeline's.
    left, right = kitti_seq.read_pair(kitti_seq.frames[7])
    assert np.array_equal(r.bev, stereo_bev(left, right, kitti_seq.calib.camera, SgbmDepth(), localizer.bev_config))


def test_confidence_is_low_off_the_map(kitti_seq, stereo_results, tmp_path):
    # A map of the first 25 scans (0-33 m of the drive); queries 40-50 (55-69 m) have no place in it.
    half = Localizer.from_paths(build_map(kitti_map_scans(kitti_seq, frames=range(25)), TrainingFreeDescriptor(),
                                          tmp_path / 'half'), top_k=5)
    conf = np.array([half.localize(Query.from_bev(r.bev)).confidence for r in stereo_results])
    on, off = conf[:25], conf[40:]
    print(f'\nconfidence on the map: median {np.median(on):.3f}, min {on.min():.3f}; '
          f'off it: median {np.median(off):.3f}, max {off.max():.3f}')
    assert np.all((conf >= 0) & (conf <= 1))
    assert off.max() < np.median(on) and np.median(off) < 0.6 * np.median(on)


def test_localize_depth_and_cloud(kitti_seq, localizer):
    calib = kitti_seq.calib
    frame = kitti_seq.frames[20]
    scan = frame.read_scan()
    # The LiDAR oracle depth of a frame retrieves that frame.
    oracle = OracleDepth(transform(calib.T_cam_velo, scan[:, :3].astype(np.float64)))
    left = frame.read_left()
    depth = oracle.estimate(left, None, calib.camera)
    r = localizer.localize(Query.from_depth(depth, calib.camera), top_k=3)
    assert r.candidates[0].frame == 20 and len(r.candidates) == 3
    assert np.array_equal(r.bev, depth_bev(depth, calib.camera, localizer.bev_config))
    # A LiDAR cloud in the BEV frame (frustum-cropped, like the map) finds its own scan at distance ~0.
    pts = lidar_points(scan, calib.T_bev_velo, localizer.bev_config, calib.camera)
    r = localizer.localize(Query.from_cloud(pts))
    assert r.candidates[0].frame == 20 and r.candidates[0].distance < 1e-3
    assert r.timing_ms['depth'] == 0.0
    with pytest.raises(ConfigError, match=r'points must be \[N, >=3\]'):
        localizer.localize(Query.from_cloud(np.zeros((10, 2))))
    with pytest.raises(DepthError, match='depth has shape'):
        localizer.localize(Query.from_depth(np.zeros((10, 10), np.float32), calib.camera))


def test_estimate_depth_then_localize_answers_as_localize(kitti_seq, localizer, stereo_results):
    """The depth stage alone (place_node's first stage) and localize of its depth give localize's answer; the
    depth's time is reported as the depth stage and counted in the total."""
    cam = kitti_seq.calib.camera
    blank = np.zeros((cam.height, cam.width), np.uint8)
    for f in (5, 33):
        query = localizer.estimate_depth(Query.stereo(*kitti_seq.read_pair(kitti_seq.frames[f]), cam))
        assert query.kind == 'depth' and query.depth.shape == (cam.height, cam.width) and query.depth_ms > 0
        r = localizer.localize(query)
        expected = stereo_results[f]
        assert [c.index for c in r.candidates] == [c.index for c in expected.candidates]
        assert np.array_equal(r.bev, expected.bev) and r.confidence == expected.confidence
        assert r.timing_ms['depth'] == query.depth_ms and r.timing_ms['total'] >= query.depth_ms
    bev = Query.from_bev(stereo_results[0].bev)
    assert localizer.estimate_depth(bev) is bev  # nothing to estimate
    with pytest.raises(FrameRefused):
        localizer.estimate_depth(Query.stereo(blank, blank, cam))
    with pytest.raises(DepthError, match='no mono depth backend configured'):
        localizer.estimate_depth(Query.mono(kitti_seq.frames[0].read_left(), cam))


def test_bev_check_leaves_out_the_band(kitti_seq, localizer):
    """`sgbm` gives the band of ``pad_left`` depths, which the descriptor sees; the BEV check scores the query's BEV
    without them (the band's depths are a real image's least accurate): each checked candidate's score is the cosine
    with the BEV of the depth whose band is blanked, and a depth handed in with no band is scored whole."""
    from i2p_rec_core.retrieval.check import bev_features

    cam = kitti_seq.calib.camera
    band = localizer.depth.band_columns
    assert band == 96 and localizer.checks
    query = localizer.estimate_depth(Query.stereo(*kitti_seq.read_pair(kitti_seq.frames[27]), cam))
    assert query.band_columns == band and (query.depth[:, :band] > 0).mean() > 0.3
    blank = query.depth.copy()
    blank[:, :band] = 0
    bevs = {'band left out': depth_bev(blank, cam, localizer.bev_config),
            'whole': depth_bev(query.depth, cam, localizer.bev_config)}
    assert not np.array_equal(*bevs.values())
    for name, q in (('band left out', query), ('whole', Query.from_depth(query.depth, cam))):
        r = localizer.localize(q)
        assert np.array_equal(r.bev, bevs['whole'])  # the descriptor's BEV holds the band either way
        checked = [c for c in r.candidates if c.check is not None]
        assert len(checked) >= 2
        feats = bev_features(np.asarray(localizer.database.bevs)[[c.index for c in checked]])
        expected = feats @ bev_features(bevs[name][None])[0]
        np.testing.assert_allclose([c.check for c in checked], expected, atol=1e-5, err_msg=name)
    with pytest.raises(ConfigError, match='band_columns'):
        Query.from_depth(query.depth, cam, band_columns=-1)


def test_check_bev_is_the_depth_with_its_band_blanked(kitti_seq, localizer):
    """The check's query BEV, from the band's counts subtracted (a window with no ground cut) or from the depth
    projected again (a window with a cut, whose ground plane the band's points helped fit), is the BEV of the
    depth with its band blanked, exactly."""
    from types import SimpleNamespace

    from i2p_rec_core.bev import bev_counts
    from i2p_rec_core.cloud import depth_window_xy

    cam = kitti_seq.calib.camera
    depth = localizer.depth.estimate(*kitti_seq.read_pair(kitti_seq.frames[5]), cam)
    band = localizer.depth.band_columns
    blank = depth.copy()
    blank[:, :band] = 0
    for cfg in (BevConfig(), BevConfig(ground_cut=0.3)):
        counts = bev_counts(*depth_window_xy(depth, cam, cfg), cfg)
        got = Localizer._check_bev(SimpleNamespace(bev_config=cfg), depth, cam, band, counts)
        np.testing.assert_array_equal(got, depth_bev(blank, cam, cfg), err_msg=str(cfg))
        assert not np.array_equal(got, depth_bev(depth, cam, cfg))


def test_allowed_rows_answer_as_a_map_of_only_those_rows(kitti_map, stereo_results, tmp_path):
    """An evaluation protocol's exclusions (``allowed``) give exactly what a map holding only the allowed
    rows gives: the same ranking, BEV check and confidence (evaluate relies on this)."""
    db = MapDatabase.load(kitti_map)
    allowed = np.random.default_rng(0).random(len(db)) < 0.6
    rows = np.flatnonzero(allowed)
    sub = write_map(tmp_path / 'sub', db.descriptors[rows], db.poses[rows], db.stamps[rows], db.frame_ids[rows],
                    db.describer_identity, crop=db.schema['crop'], bevs=np.asarray(db.bevs)[rows])
    full, part = Localizer.from_paths(kitti_map, top_k=8), Localizer.from_paths(sub, top_k=8)
    checked = 0
    for r in stereo_results[::4]:
        a = full.localize(Query.from_bev(r.bev), allowed=allowed)
        b = part.localize(Query.from_bev(r.bev))
        assert [c.index for c in a.candidates] == [int(rows[c.index]) for c in b.candidates]
        assert all(allowed[c.index] for c in a.candidates)
        assert np.allclose([c.distance for c in a.candidates], [c.distance for c in b.candidates], atol=1e-5)
        assert [c.check is None for c in a.candidates] == [c.check is None for c in b.candidates]
        checked += sum(c.check is not None for c in a.candidates)
        assert np.isclose(a.confidence, b.confidence, atol=1e-5)
    assert checked > 0  # the BEV check ran on the allowed rows
    # A protocol that allows nothing answers nothing; a mask of another map is refused.
    none = full.localize(Query.from_bev(stereo_results[0].bev), allowed=np.zeros(len(db), bool))
    assert none.candidates == [] and none.confidence is None
    with pytest.raises(ConfigError, match=f'allowed must be bool \\[{len(db)}\\]'):
        full.localize(Query.from_bev(stereo_results[0].bev), allowed=allowed[:-1])
    # Sequence matching answers from the allowed rows too.
    seq = Localizer.from_paths(kitti_map, top_k=8, sequence=SequenceConfig(length=3))
    for i, r in enumerate(stereo_results[:6]):
        got = seq.localize(Query.from_bev(r.bev), stamp=0.1 * i, allowed=allowed)
        assert got.candidates and all(allowed[c.index] for c in got.candidates)


def test_mono_without_backend(kitti_seq, localizer):
    with pytest.raises(DepthError, match='no mono depth backend configured'):
        localizer.localize(Query.mono(kitti_seq.frames[0].read_left(), kitti_seq.calib.camera))


def test_mono_backend_used(kitti_seq, kitti_map):
    # Any DepthEstimator serves as the mono backend; the LiDAR oracle stands in for Step 7's network.
    calib = kitti_seq.calib
    frame = kitti_seq.frames[30]
    oracle = OracleDepth(transform(calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64)))
    loc = Localizer.from_paths(kitti_map, mono_depth=oracle)
    r = loc.localize(Query.mono(frame.read_left(), calib.camera))
    assert r.candidates[0].frame == 30 and len(r.candidates) == 10


def test_from_paths_refuses_other_describer(kitti_map):
    db = MapDatabase.load(kitti_map)
    with pytest.raises(DatabaseError, match='built with another describer'):
        Localizer(db, TrainingFreeDescriptor(TrainingFreeConfig(size=16)))
    with pytest.raises(ConfigError, match='unknown depth back-end'):
        Localizer.from_paths(kitti_map, depth='psmnet')
    with pytest.raises(ModelError, match='no such descriptor model file'):
        Localizer.from_paths(kitti_map, model_path=kitti_map / 'nope.pt')
    with pytest.raises(ConfigError, match='differs from the describer'):
        Localizer(db, TrainingFreeDescriptor(), bev_config=BevConfig(cell=0.5))


def test_faiss_index_in_localizer(kitti_map, localizer, kitti_seq):
    calib = kitti_seq.calib
    pts = lidar_points(kitti_seq.frames[11].read_scan(), calib.T_bev_velo, localizer.bev_config, calib.camera)
    exact = localizer.localize(Query.from_cloud(pts))
    flat = Localizer.from_paths(kitti_map, top_k=5, index='flat').localize(Query.from_cloud(pts))
    assert [c.index for c in flat.candidates] == [c.index for c in exact.candidates]
    # float32 |q|^2 + |x|^2 - 2 q.x cancels near 0: sqrt turns a 1e-7 residue into ~5e-4 (either backend).
    assert np.allclose([c.distance for c in flat.candidates], [c.distance for c in exact.candidates], atol=1e-3)


# CLI -----------------------------------------------------------------------------------------------------


def test_cli_build_map_and_localize(kitti_dir, tmp_path, capsys):
    out = tmp_path / 'map'
    rc = cli_main(['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '0:51:2',
                   '--descriptor', 'training-free', '--out', str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert 'scans/s' in printed and '26 scans' in printed
    db = MapDatabase.load(out)
    assert len(db) == 2 * 26 and db.frame_ids.tolist() == [f for f in range(0, 51, 2) for _ in '01']  # 2 views
    assert db.schema['source']['sequence'] == '04' and db.schema['source']['frames'] == '0:51:2'
    # PCA-whitened float16 map: queries are projected through the stored PCA.
    small = tmp_path / 'pca'
    assert cli_main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:51:3', '--descriptor',
                     'training-free', '--pca-dim', '8', '--float16', '--out', str(small)]) == 0
    capsys.readouterr()
    pca_db = MapDatabase.load(small)
    assert pca_db.dim == 8 and pca_db.schema['dtype'] == 'float16' and pca_db.pca.dim_in == 1024
    # Building again onto an existing map needs --overwrite.
    assert cli_main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:4', '--out', str(out)]) == 2
    assert 'already exists' in capsys.readouterr().err

    js = tmp_path / 'loc.json'
    assert cli_main(['localize', '--map', str(out), '--kitti-root', str(kitti_dir), '--sequence', '04',
                     '--frame', '12', '--top-k', '3', '--json', str(js)]) == 0
    result = json.loads(js.read_text())
    assert 'best: map index' in capsys.readouterr().out
    assert [c['rank'] for c in result['candidates']] == [1, 2, 3]
    assert result['candidates'][0]['frame'] == 12
    assert set(result['candidates'][0]) == {'rank', 'index', 'frame', 'distance', 'check', 'position', 'orientation'}
    assert set(result['timing_ms']) == {'depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total'}

    seq_dir = kitti_dir / 'sequences' / '04'
    assert cli_main(['localize', '--map', str(out), '--left', str(seq_dir / 'image_2' / '000012.png'),
                     '--right', str(seq_dir / 'image_3' / '000012.png'), '--calib', str(seq_dir / 'calib.txt'),
                     '--top-k', '2', '--json', '-']) == 0
    explicit = json.loads(capsys.readouterr().out)
    assert [c['index'] for c in explicit['candidates']] == [c['index'] for c in result['candidates'][:2]]
    assert cli_main(['localize', '--map', str(tmp_path / 'missing'), '--kitti-root', str(kitti_dir),
                     '--frame', '0', '--json', '-']) == 2
    assert 'no such map directory' in capsys.readouterr().err


def test_bev_check_on_kitti(kitti_seq, kitti_map, stereo_results):
    """The check only re-orders scans near the descriptor's top-1; with k = 0 the ranking is the descriptor's."""
    from i2p_rec_core.retrieval.check import VerifyConfig

    plain = Localizer.from_paths(kitti_map, top_k=5, verify=VerifyConfig(k=0))
    assert not plain.checks and plain.database.bevs is not None
    exact = {'descriptor': 0, 'checked': 0}
    for i, r in enumerate(stereo_results):
        p = plain.localize(Query.from_bev(r.bev))
        assert all(c.check is None for c in p.candidates) and p.timing_ms['check'] >= 0
        assert [c.distance for c in p.candidates] == sorted(c.distance for c in p.candidates)
        moved = np.linalg.norm(r.candidates[0].position - p.candidates[0].position)
        assert moved <= 5.0 + 1e-9
        exact['descriptor'] += p.candidates[0].frame == i
        exact['checked'] += r.candidates[0].frame == i
    print(f'\ntraining-free on KITTI, exact same-time scan of 51: {exact}')
