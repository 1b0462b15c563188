"""The ground cut relative to a fitted plane, and ensembles of describers of different windows."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig, bev_from_xy, bev_image
from i2p_rec_core.cloud import (
    DEPTH_GROUND,
    LIDAR_GROUND,
    crop_window,
    cut_lidar_ground,
    depth_to_points,
    depth_window_xy,
    ground_plane,
    lidar_view_points,
)
from i2p_rec_core.errors import ConfigError, ModelError
from i2p_rec_core.model.ensemble import EnsembleDescriber, describer_windows
from i2p_rec_core.model.training_free import TrainingFreeDescriptor

CUT = BevConfig(ground_cut=0.45)


def heights(pts, quantile):
    """The points' heights above the plane fitted to them, or None."""
    plane = ground_plane(pts[:, 0], pts[:, 1], pts[:, 2], quantile)
    return None if plane is None else pts[:, 2] - (plane[0] + plane[1] * pts[:, 0] + plane[2] * pts[:, 1])


def tilted_street(rng, n_ground=20000, slope=0.015):
    """Ground rising ``slope`` per metre ahead, 1.65 m below the camera, with two walls and a box."""
    x = rng.uniform(-25, 25, n_ground)
    y = rng.uniform(0, 50, n_ground)
    ground = np.stack([x, y, -1.65 + slope * y + rng.normal(0, 0.02, n_ground)], 1)
    wy = rng.uniform(0, 50, 4000)
    wz = rng.uniform(0.0, 4.0, 4000)
    walls = np.stack([np.where(np.arange(4000) % 2, -8.0, 8.0), wy, -1.65 + slope * wy + wz], 1)
    box = np.stack([rng.uniform(2, 4, 500), rng.uniform(10, 14, 500), -1.65 + 0.15 + rng.uniform(0.6, 1.5, 500)], 1)
    return ground, walls, box


def test_the_ground_plane_follows_a_rising_road_and_the_cut_keeps_what_stands_on_it():
    rng = np.random.default_rng(0)
    ground, walls, box = tilted_street(rng)
    pts = np.concatenate([ground, walls, box])
    h = heights(pts, 0.0)
    assert h is not None
    hg = h[:len(ground)]
    assert np.abs(np.median(hg)) < 0.05 and np.percentile(np.abs(hg), 99) < 0.15  # the slope is fitted
    kept = crop_window(pts, CUT, LIDAR_GROUND)
    assert len(kept) < len(walls) + len(box) + 50  # the ground is gone, the far ground too
    assert len(kept) > 0.85 * (len(walls) + len(box))  # what stands on it stays (the walls' lowest 0.45 m go)
    assert (kept[:, 1] > 40).sum() > 0 and np.all(np.isin(kept[:, 0].round(6), pts[len(ground):, 0].round(6)))
    # a flat cut at the same height keeps the far ground, which rises above it
    assert np.sum(ground[:, 2] > -1.65 + 0.45) > 1000
    assert len(pts[pts[:, 2] > -1.65 + 0.45]) > len(kept) + 1000


def test_too_little_ground_to_fit_cuts_nothing():
    pts = np.array([[0.0, 5.0, 1.0]] * 40 + [[1.0, 6.0, -1.6]] * 30)
    assert heights(pts, 0.0) is None
    assert len(crop_window(pts, CUT)) == len(pts)


def test_a_window_records_its_cut_only_when_it_has_one():
    assert 'ground_cut' not in BevConfig().to_dict()  # every map and model from before the cut
    d = CUT.to_dict()
    assert d['ground_cut'] == 0.45 and BevConfig.from_dict(d) == CUT
    for bad in (-0.1, float('nan'), True, '0.4'):
        with pytest.raises(ConfigError, match='ground_cut'):
            BevConfig(ground_cut=bad)


def test_every_path_cuts_the_ground_alike(kitti_seq, stereo_window):
    """The query's fast path equals the cloud path, and a map view's cut is the cut of its uncut points."""
    f, cam, depth, x, y, pts = stereo_window(0, CUT)
    full = crop_window(depth_to_points(depth, cam), BevConfig())
    assert 0.2 * len(full) < len(pts) < 0.8 * len(full)  # the real ground is most of a stereo cloud
    h = heights(full, DEPTH_GROUND.quantile)
    assert np.median(h[h < 0.3]) == pytest.approx(0.0, abs=0.15)
    scan, T = f.read_scan(), kitti_seq.calib.T_bev_velo
    for yaw, left in ((0.0, 0.0), (np.pi, 3.5)):
        cut = lidar_view_points(scan, T, CUT, cam, 'frustum', yaw, left)
        uncut = lidar_view_points(scan, T, BevConfig(), cam, 'frustum', yaw, left)
        np.testing.assert_array_equal(cut, cut_lidar_ground(uncut, CUT))
        assert 0.1 * len(uncut) < len(cut) < 0.7 * len(uncut)
    np.testing.assert_array_equal(bev_from_xy(x, y, CUT), bev_image(pts, CUT))


def two_windows():
    return EnsembleDescriber([TrainingFreeDescriptor(), TrainingFreeDescriptor(bev_config=CUT)], [0.6, 0.4])


def test_an_ensemble_distance_is_the_share_weighted_sum_of_its_members():
    rng = np.random.default_rng(1)
    e = two_windows()
    assert describer_windows(e) == (BevConfig(), CUT) and describer_windows(TrainingFreeDescriptor()) == (
        BevConfig(),)
    a, b = rng.random((2, 2, 125, 125)).astype(np.float32)
    da, db = e.describe(a[None])[0], e.describe(b[None])[0]
    assert da.shape == (e.dim,) and np.linalg.norm(da) == pytest.approx(1.0, abs=1e-5)
    m0, m1 = e.members
    d0 = np.sum((m0.describe(a[:1]) - m0.describe(b[:1])) ** 2)
    d1 = np.sum((m1.describe(a[1:]) - m1.describe(b[1:])) ** 2)
    assert np.sum((da - db) ** 2) == pytest.approx(0.6 * d0 + 0.4 * d1, rel=1e-5)
    with pytest.raises(ConfigError, match=r'\[B, 2, rows, cols\]'):
        e.describe(a)
    ident = e.identity()
    assert ident['kind'] == 'ensemble' and ident['bev'] == BevConfig().to_dict()
    assert ident['model_hash'] != EnsembleDescriber(e.members, [0.5, 0.5]).identity()['model_hash']
    for members, shares, match in (([m0], [1.0], 'two or more'), ([m0, m1], [0.7, 0.7], 'sum to 1'),
                                   ([m0, e], [0.5, 0.5], 'cannot be an ensemble'),
                                   ([m0, TrainingFreeDescriptor(bev_config=BevConfig(cell=0.5))], [0.5, 0.5],
                                    'image size')):
        with pytest.raises(ConfigError, match=match):
            EnsembleDescriber(members, shares)


def test_a_map_and_its_queries_through_an_ensemble_of_two_windows(kitti_seq, tmp_path):
    from i2p_rec_core.localizer import Localizer, Query
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.mapping import build_map, kitti_map_scans

    e = two_windows()
    frames = range(0, 12)
    scans = list(kitti_map_scans(kitti_seq, frames, describer_windows(e), views='0,180:3.5'))
    assert scans[0].bev.shape == (2, 125, 125) and len(scans) == 24
    own = next(iter(kitti_map_scans(kitti_seq, [0])))
    np.testing.assert_array_equal(scans[0].bev[0], own.bev)  # the first window's is the plain window's
    path = build_map(scans, e, tmp_path / 'map')
    db = MapDatabase.load(path)
    assert db.bevs.shape == (24, 125, 125) and db.describer_identity['kind'] == 'ensemble'
    loc = Localizer(db, e)
    f = kitti_seq.frames[5]
    r = loc.localize(Query.stereo(*kitti_seq.read_pair(f), kitti_seq.calib.camera), 3)
    assert db.frame_ids[r.candidates[0].index] == 5
    assert r.bev.shape == (125, 125)
    # A depth query is projected into each window as that window alone would project it (the windows share the
    # projection before their ground cuts).
    from i2p_rec_core.depth.sgbm import SgbmDepth

    cam = kitti_seq.calib.camera
    depth = SgbmDepth().estimate(*kitti_seq.read_pair(f), cam)
    asked = []
    used = loc.describer  # the Localizer's (its networks run by onnxruntime)
    describe = used.describe
    used.describe = lambda bevs: asked.append(np.array(bevs)) or describe(bevs)
    loc.localize(Query.from_depth(depth, cam), 3)
    want = np.stack([bev_from_xy(*depth_window_xy(depth, cam, w), w) for w in describer_windows(e)])
    assert asked[-1].shape == (1, 2, 125, 125) and not np.array_equal(want[0], want[1])
    np.testing.assert_array_equal(asked[-1][0], want)
    del used.describe
    with pytest.raises(ConfigError, match='ensemble of 2 windows'):
        loc.localize(Query.from_bev(r.bev))
    with pytest.raises(Exception, match='another describer'):
        Localizer(db, TrainingFreeDescriptor())


def test_an_ensemble_file_names_its_members_and_refuses_a_changed_one(tmp_path):
    import shutil

    import torch

    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.model.checkpoint import describer_for_map, load_describer, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet, ModelConfig

    torch.manual_seed(0)
    small = ModelConfig(num_clusters=8)
    save_checkpoint(tmp_path / 'm' / 'a.pt', DescriptorNet(small))
    save_checkpoint(tmp_path / 'm' / 'b.pt', DescriptorNet(small, CUT))
    out = tmp_path / 'm' / 'e.pt'
    assert main(['ensemble', '--member', f'{tmp_path}/m/a.pt:0.5', '--member', f'{tmp_path}/m/b.pt:0.5',
                 '--out', str(out)]) == 0
    e = load_describer(out)
    assert e.kind == 'ensemble' and e.windows == (BevConfig(), CUT) and callable(e.describe_local)
    shutil.copytree(tmp_path / 'm', tmp_path / 'moved')  # the files travel together
    assert load_describer(tmp_path / 'moved' / 'e.pt').identity() == e.identity()
    with pytest.raises(ModelError, match='not one of the shipped'):
        describer_for_map(e.identity())
    torch.manual_seed(1)
    save_checkpoint(tmp_path / 'moved' / 'b.pt', DescriptorNet(small, CUT))
    with pytest.raises(ModelError, match='b.pt is not the file the ensemble was made of'):
        load_describer(tmp_path / 'moved' / 'e.pt')
    (tmp_path / 'moved' / 'a.pt').unlink()
    with pytest.raises(ModelError, match=r'e.pt: member a.pt: .*no such descriptor model file'):
        load_describer(tmp_path / 'moved' / 'e.pt')
    assert main(['ensemble', '--member', f'{tmp_path}/m/a.pt', '--out', str(tmp_path / 'x.pt')]) == 2
    assert main(['ensemble', '--member', f'{tmp_path}/m/a.pt:0.7', '--member', f'{tmp_path}/m/b.pt:0.7',
                 '--out', str(tmp_path / 'x.pt')]) == 2
    assert not (tmp_path / 'x.pt').exists()
