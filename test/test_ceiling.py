"""A window's ceiling: a depth cloud cut to what the map's LiDAR could see (``BevConfig.ceiling_deg``)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig, bev_from_xy, bev_image
from i2p_rec_core.cloud import (
    below_ceiling,
    crop_window,
    cut_depth,
    depth_to_points,
    depth_window_xy,
    depth_window_xyz,
    lidar_view_points,
    transform,
)
from i2p_rec_core.errors import ConfigError

CEIL = BevConfig(ceiling_deg=2.5)
CUT = BevConfig(ground_cut=0.45)


def test_a_window_records_its_ceiling_only_when_it_has_one():
    assert 'ceiling_deg' not in BevConfig().to_dict() and 'ceiling_origin' not in CUT.to_dict()
    d = CEIL.to_dict()
    assert d['ceiling_deg'] == 2.5 and d['ceiling_origin'] == [0.06, -0.27, 0.08]
    back = BevConfig.from_dict(json.loads(json.dumps(d)))  # a schema or checkpoint read back
    assert back == CEIL and hash(back) == hash(CEIL) and isinstance(back.ceiling_origin, tuple)
    for bad in (float('nan'), 90.0, True, '2.5'):
        with pytest.raises(ConfigError, match='ceiling_deg'):
            BevConfig(ceiling_deg=bad)
    for bad in ((0.0, 0.0), (0.0, float('inf'), 0.0), 'abc', (True, 0.0, 0.0)):
        with pytest.raises(ConfigError, match='ceiling_origin'):
            BevConfig(ceiling_deg=2.5, ceiling_origin=bad)


def test_the_ceiling_keeps_what_a_lidar_there_could_see():
    """A wall 20 m ahead, 6 m tall: above the line 2.5 deg up from the LiDAR's origin it is gone, below it stays."""
    z = np.linspace(-1.6, 4.4, 61)
    pts = np.stack([np.zeros_like(z), np.full_like(z, 20.0), z], 1).astype(np.float32)
    ox, oy, oz = CEIL.ceiling_origin
    top = oz + math.tan(math.radians(2.5)) * math.hypot(0.0 - ox, 20.0 - oy)  # 0.965 m above the camera
    kept = crop_window(pts, CEIL)
    assert len(kept) == int(np.sum(z <= top)) and kept[:, 2].max() <= top < kept[:, 2].max() + 0.1
    np.testing.assert_array_equal(below_ceiling(*pts.T, BevConfig()), np.ones(len(z), bool))  # no ceiling
    np.testing.assert_array_equal(crop_window(pts, BevConfig()), pts)
    x, y = cut_depth(*pts.T, CEIL)
    np.testing.assert_array_equal(np.stack([x, y], 1), kept[:, :2])
    # with a ground cut as well, a point stays only when both keep it
    both = BevConfig(ground_cut=0.45, ceiling_deg=2.5)
    rng = np.random.default_rng(0)
    ground = np.stack([rng.uniform(-25, 25, 20000), rng.uniform(0, 50, 20000), np.full(20000, -1.65)], 1)
    cloud = np.concatenate([ground, pts]).astype(np.float32)
    kept = crop_window(cloud, both)
    assert len(kept) == int(np.sum((z <= top) & (z > -1.65 + 0.45)))


def test_every_path_cuts_a_real_stereo_cloud_alike_and_the_lidar_keeps_its_points(kitti_seq, stereo_window):
    """The query's fast path equals the cloud path with a ceiling; the real LiDAR has little above it, which checks
    the origin and the angle against the HDL-64E; a LiDAR view is not cut."""
    f, cam, depth, x, y, pts = stereo_window(10, CEIL)
    np.testing.assert_array_equal(bev_from_xy(x, y, CEIL), bev_image(pts, CEIL))
    full = crop_window(depth_to_points(depth, cam), BevConfig())
    assert 0.02 * len(full) < len(full) - len(pts) < 0.5 * len(full)  # trees and upper walls go, most stays
    scan, T = f.read_scan(), kitti_seq.calib.T_bev_velo
    lidar = transform(T, scan[:, :3].astype(np.float64))
    inside = crop_window(lidar, BevConfig())
    above = ~below_ceiling(*inside.T.astype(np.float32), CEIL)
    # KITTI's HDL-64E: the upper beam is +2.0 deg on its data sheet, but in the level BEV frame each scan's highest
    # return lies at +3.2 to +5.1 deg over the sample: 1.6 % of this frame's window points lie above 2.5 deg
    assert 0.001 < above.mean() < 0.05
    for yaw, left in ((0.0, 0.0), (np.pi, 3.5)):
        np.testing.assert_array_equal(lidar_view_points(scan, T, CEIL, cam, 'frustum', yaw, left),
                                      lidar_view_points(scan, T, BevConfig(), cam, 'frustum', yaw, left))
    assert len(depth_window_xyz(depth, cam, CEIL)[0]) == len(full)  # the bounds alone, shared by every window


def test_a_localizer_projects_each_window_of_an_ensemble_with_its_own_cuts(kitti_seq, tmp_path):
    """An ensemble of a window with a ceiling and one with a ground cut: the query's BEVs are what each window
    alone would give, the check's BEV leaves the band out of the ceiling's, and the map's BEVs have no ceiling."""
    from i2p_rec_core.depth.sgbm import SgbmDepth
    from i2p_rec_core.localizer import Localizer, Query
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.mapping import build_map, kitti_map_scans
    from i2p_rec_core.model.ensemble import EnsembleDescriber, describer_windows
    from i2p_rec_core.model.training_free import TrainingFreeDescriptor
    from i2p_rec_core.pipeline import depth_bev

    e = EnsembleDescriber([TrainingFreeDescriptor(bev_config=CEIL), TrainingFreeDescriptor(bev_config=CUT)],
                          [0.5, 0.5])
    assert describer_windows(e) == (CEIL, CUT)
    scans = list(kitti_map_scans(kitti_seq, range(0, 12), describer_windows(e)))
    plain = list(kitti_map_scans(kitti_seq, range(0, 12)))
    for s, p in zip(scans, plain):
        np.testing.assert_array_equal(s.bev[0], p.bev)  # a LiDAR's BEV has no ceiling
    db = MapDatabase.load(build_map(scans, e, tmp_path / 'map'))
    loc = Localizer(db, e)
    assert loc.bev_config == CEIL
    f = kitti_seq.frames[5]
    cam = kitti_seq.calib.camera
    depth = SgbmDepth().estimate(*kitti_seq.read_pair(f), cam)
    asked = []
    describe = loc.describer.describe
    loc.describer.describe = lambda bevs: asked.append(np.array(bevs)) or describe(bevs)
    r = loc.localize(Query.from_depth(depth, cam, band_columns=96), 3)
    want = np.stack([depth_bev(depth, cam, w) for w in (CEIL, CUT)])
    np.testing.assert_array_equal(asked[-1][0], want)
    np.testing.assert_array_equal(r.bev, want[0])
    assert not np.array_equal(want[0], depth_bev(depth, cam, BevConfig()))
    assert db.frame_ids[r.candidates[0].index] == 5
    blank = depth.copy()
    blank[:, :96] = 0
    np.testing.assert_allclose(loc._check_bev(depth, cam, 96, _counts(depth, cam)), depth_bev(blank, cam, CEIL),
                               atol=1e-6)


def _counts(depth, cam):
    from i2p_rec_core.bev import bev_counts

    return bev_counts(*depth_window_xy(depth, cam, CEIL), CEIL)


def test_the_lidar_upper_edge_of_a_real_and_a_synthetic_rig(kitti_seq, tiny_town):
    """Where a scan's points end upwards: the synthetic rigs' LiDAR at its data sheet's +2.0 deg, KITTI's HDL-64E
    higher in the level BEV frame (4.28 deg, the median over the sample's 51 scans); a ceiling follows the edge."""
    from i2p_rec_core.cloud import TRAINING_LIDAR_EDGE_DEG, follow_lidar_edge, lidar_upper_edge
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.mapping import ceiling_window, kitti_lidar_edges

    real = kitti_lidar_edges(kitti_seq, range(0, 51, 10), CEIL)
    assert len(real) == 6 and all(3.0 < e < 5.0 for e in real)
    synth = kitti_lidar_edges(KittiOdometry(tiny_town, '00'), range(0, 30, 10), CEIL)
    assert len(synth) == 3 and all(abs(e - TRAINING_LIDAR_EDGE_DEG) < 0.05 for e in synth)
    assert lidar_upper_edge(np.array([[0.0, 3.0, 0.0], [0.0, 60.0, 0.0]]), CEIL) is None  # none far enough inside
    assert follow_lidar_edge(CEIL, 4.3).ceiling_deg == 4.8 and follow_lidar_edge(CEIL, None) == CEIL
    assert follow_lidar_edge(CUT, 4.3) == CUT  # no ceiling to move
    assert ceiling_window((CUT, CEIL)) == CEIL and ceiling_window(CUT) is None


def test_build_map_records_its_lidar_edge_and_the_query_cut_follows_it(kitti_dir, tmp_path):
    """`build-map` of a describer with a ceiling records the map LiDAR's edge; the Localizer moves the query's
    ceiling by it; a map of a describer without one records none; a bad edge in a schema is refused by name."""
    from i2p_rec_core.errors import DatabaseError
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.localizer import Localizer
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.model.checkpoint import load_describer, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet

    model = save_checkpoint(tmp_path / 'ceil.pt', DescriptorNet(bev_config=CEIL))
    common = ['--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '0:12', '--views', '1']
    assert main(['build-map', *common, '--model', str(model), '--out', str(tmp_path / 'm')]) == 0
    assert main(['build-map', *common, '--model', 'training-free', '--out', str(tmp_path / 'plain')]) == 0
    db = MapDatabase.load(tmp_path / 'm')
    assert 3.0 < db.lidar_edge_deg < 5.0 and round(db.lidar_edge_deg, 1) == db.lidar_edge_deg
    assert MapDatabase.load(tmp_path / 'plain').lidar_edge_deg is None
    loc = Localizer(db, load_describer(model))
    assert loc.bev_config == replace(CEIL, ceiling_deg=round(2.5 - 2.0 + db.lidar_edge_deg, 6))
    assert loc.windows == (loc.bev_config,)
    schema = tmp_path / 'm' / 'schema.json'
    d = json.loads(schema.read_text())
    d['source']['lidar_edge_deg'] = 'high'
    schema.write_text(json.dumps(d))
    with pytest.raises(DatabaseError, match=r'schema\.json: schema field source\.lidar_edge_deg must be'):
        MapDatabase.load(tmp_path / 'm')
