from __future__ import annotations

import json
import math

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig, bev_image
from i2p_rec_core.calib import CameraModel
from i2p_rec_core.cloud import (
    backproject,
    crop_frustum,
    crop_window,
    depth_to_points,
    depth_window_xy,
    lidar_points,
    project,
    transform,
)
from i2p_rec_core.depth import SgbmConfig, SgbmDepth, build_depth, depth_fingerprint, project_points
from i2p_rec_core.depth.factory import default_backend
from i2p_rec_core.errors import ConfigError, DepthError
from i2p_rec_core.jobs.depth_eval import depth_errors, summarise
from i2p_rec_core.pipeline import depth_bev, lidar_bev, stereo_bev

CAM = CameraModel(np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]]), 1200, 360, 0.54)


def test_backprojection_roundtrip():
    rng = np.random.default_rng(0)
    u = rng.uniform(0, CAM.width, 1000)
    v = rng.uniform(0, CAM.height, 1000)
    d = rng.uniform(2, 60, 1000)
    uu, vv, dd = project(backproject(u, v, d, CAM), CAM)
    assert np.allclose(uu, u, rtol=0, atol=1e-6) and np.allclose(vv, v, rtol=0, atol=1e-6)
    assert np.allclose(dd, d, rtol=1e-6, atol=0)
    # The depth-map path gives the same points as backproject() of its valid pixels (float32 precision).
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    depth[v.astype(int), u.astype(int)] = d
    vi, ui = np.nonzero(depth)
    pts = depth_to_points(depth, CAM)
    assert pts.dtype == np.float32 and len(pts) == len(vi)
    assert np.allclose(pts, backproject(ui, vi, depth[vi, ui], CAM), rtol=0, atol=1e-4)
    assert len(depth_to_points(depth, CAM, stride=2)) == np.count_nonzero(depth[::2, ::2])
    # BEV frame: forward is +y, up is +z, right is +x.
    p = transform(CAM.T_bev_cam, np.array([[1.0, -2.0, 10.0]]))
    assert np.allclose(p, [[1.0, 10.0, 2.0]])


def test_bev_counts_and_orientation():
    cfg = BevConfig()
    assert cfg.shape == (125, 125)
    pts = np.array([[-24.9, 49.9, 0.0], [-24.9, 49.9, 0.0], [0.1, 0.1, 0.0], [30.0, 10.0, 0.0], [0, 10, 6.0]])
    img = bev_image(pts, cfg)
    assert img.dtype == np.float32 and img.shape == (125, 125)
    assert img[0, 0] == pytest.approx(1.0)  # two points, the peak, far left
    assert img[124, 62] == pytest.approx(np.log(2) / np.log(3))  # one point, near centre
    assert np.count_nonzero(img) == 2  # out-of-window points dropped
    assert bev_image(np.zeros((0, 3)), cfg).max() == 0
    with pytest.raises(ConfigError):
        BevConfig(norm='sqrt')
    with pytest.raises(ConfigError):
        BevConfig(cell=0)


def test_frustum_crop_keeps_only_visible():
    pts = np.array([[0.0, 10.0, 0.0], [0.0, -10.0, 0.0], [40.0, 10.0, 0.0]], np.float32)
    kept = crop_frustum(pts, CAM)
    assert kept.tolist() == [[0.0, 10.0, 0.0]]


def test_depth_errors_band_metrics():
    est = np.array([[5.0, 0.0], [20.0, 33.0]], np.float32)
    u = np.array([0, 1, 0, 1])
    v = np.array([0, 0, 1, 1])
    truth = np.array([5.0, 7.0, 19.0, 30.0])
    e, g, n = depth_errors(est, u, v, truth)
    s = summarise(e, g, n)
    assert s['valid_fraction'] == 0.75
    assert s['bands']['0-10'] == {'n': 1, 'median_absrel': 0.0, 'absrel': 0.0, 'rmse': 0.0, 'delta1': 1.0}
    assert s['bands']['10-25']['median_absrel'] == pytest.approx(1 / 19)
    assert s['bands']['25-50']['median_absrel'] == pytest.approx(0.1)


def test_sgbm_rejects_bad_pairs(kitti_seq):
    left, right = kitti_seq.read_pair(kitti_seq.frames[0])
    cam = kitti_seq.calib.camera
    with pytest.raises(DepthError, match='size mismatch'):
        SgbmDepth().estimate(left, right[:-2], cam)
    with pytest.raises(DepthError, match='calibration is'):
        SgbmDepth().estimate(left[:-2], right[:-2], cam)


@pytest.fixture(scope='module')
def sample_bevs(kitti_seq):
    """Stereo and LiDAR BEVs of every 5th frame of the sample."""
    cfg = BevConfig()
    est = SgbmDepth()
    frames = kitti_seq.select('0:51:5')
    stereo, lidar = [], []
    for f in frames:
        left, right = kitti_seq.read_pair(f)
        stereo.append(stereo_bev(left, right, kitti_seq.calib.camera, est, cfg))
        lidar.append(lidar_bev(f.read_scan(), kitti_seq.calib, cfg))
    return frames, stereo, lidar


def _corr(a, b):
    a = a.ravel() - a.mean()
    b = b.ravel() - b.mean()
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_stereo_bev_matches_own_lidar_bev(sample_bevs):
    frames, stereo, lidar = sample_bevs
    pos = np.array([f.pose[:3, 3] for f in frames])
    checked = 0
    for i in range(len(frames)):
        own = _corr(stereo[i], lidar[i])
        assert own > 0.3, f'frame {frames[i].index}: stereo/LiDAR BEV correlation only {own:.2f}'
        for j in range(len(frames)):
            if np.linalg.norm(pos[i] - pos[j]) >= 20:
                assert own > _corr(stereo[i], lidar[j]), (frames[i].index, frames[j].index)
                checked += 1
    assert checked >= 50


def test_fused_depth_bev_equals_points_path(kitti_seq):
    """The per-component query path (depth_window_xy + bev_from_xy) is bit-identical to points -> crop -> BEV."""
    cfg = BevConfig()
    cam = kitti_seq.calib.camera
    left, right = kitti_seq.read_pair(kitti_seq.frames[7])
    rng = np.random.default_rng(3)
    noise = rng.uniform(-80, 90, (cam.height, cam.width)).astype(np.float32)  # negatives, zeros and far points
    for depth in (SgbmDepth().estimate(left, right, cam), noise):
        pts = crop_window(depth_to_points(depth, cam), cfg)
        x, y = depth_window_xy(depth, cam, cfg)
        assert np.array_equal(x, pts[:, 0]) and np.array_equal(y, pts[:, 1])
        assert np.array_equal(depth_bev(depth, cam, cfg), bev_image(pts, cfg))


def test_sgbm_fast_backend():
    est = build_depth('sgbm-fast')
    assert isinstance(est, SgbmDepth) and est.config == SgbmConfig.fast() and est.config.downscale == 2
    assert depth_fingerprint('sgbm-fast') != depth_fingerprint('sgbm')
    with pytest.raises(ConfigError, match='takes no path'):
        build_depth('sgbm-fast:x.pt')
    with pytest.raises(ConfigError, match='downscale'):
        SgbmConfig(downscale=0.5)
    # The node's and replay's default in stereo mode (10 Hz cameras on 2 cores), the shipped network in mono.
    assert (default_backend('stereo'), default_backend('mono')) == ('sgbm-fast', 'mono')
    with pytest.raises(ConfigError, match='mode'):
        default_backend('rgbd')
    # Odd image sizes come back at full size, the unsearched left border masked.
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (121, 301), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    cam = CameraModel(np.array([[300.0, 0, 150], [0, 300, 60], [0, 0, 1]]), 301, 121, 0.54)
    depth = est.estimate(left, right, cam)
    assert depth.shape == (121, 301) and not depth[:, :96].any()
    assert np.median(depth[depth > 0]) == pytest.approx(300 * 0.54 / 8, rel=0.05)


def test_sgbm_three_quarter_backend():
    est = build_depth('sgbm-3q')
    assert isinstance(est, SgbmDepth) and est.config == SgbmConfig.three_quarter()
    assert est.config.downscale == pytest.approx(4 / 3) and est.config.num_disparities == 80
    assert len({depth_fingerprint(b) for b in ('sgbm', 'sgbm-fast', 'sgbm-3q')}) == 3
    with pytest.raises(ConfigError, match='takes no path'):
        build_depth('sgbm-3q:x.pt')
    for bad in (0.5, 5, True, '2'):
        with pytest.raises(ConfigError, match='downscale'):
            SgbmConfig(downscale=bad)
    with pytest.raises(ConfigError, match='multiple of 16'):
        SgbmConfig(num_disparities=72)
    # Full size back, the unsearched left border (80 px at 3/4 = 107 full-resolution px) masked, the depth right.
    rng = np.random.default_rng(2)
    left = rng.integers(0, 255, (121, 401), dtype=np.uint8)
    right = np.roll(left, -12, axis=1)
    cam = CameraModel(np.array([[300.0, 0, 200], [0, 300, 60], [0, 0, 1]]), 401, 121, 0.54)
    depth = est.estimate(left, right, cam)
    assert depth.shape == (121, 401) and not depth[:, :107].any() and depth[:, 107:].any()
    assert np.median(depth[depth > 0]) == pytest.approx(300 * 0.54 / 12, rel=0.05)


def test_drop_depth_edges_keeps_the_road_and_drops_an_edge():
    """A level road (0.33 px of disparity a row for a 0.54 m baseline 1.65 m up) stays; the pixels where a wall
    at 10 m meets a background at 40 m go, on both sides of the edge; invalid pixels neither count nor come back."""
    from i2p_rec_core.depth.sgbm import drop_depth_edges

    fb = 700.0 * 0.54
    h, w = 60, 80
    rows = np.arange(h, dtype=np.float32)[:, None] + 5.0  # rows below the horizon
    road = np.repeat(fb / (0.54 / 1.65 * rows), w, axis=1).astype(np.float32)
    kept = drop_depth_edges(road, fb, 1.0)
    assert np.array_equal(kept, road)
    assert not drop_depth_edges(road, fb, 0.5)[1:-1].any()  # 0.65 px over three rows: gone at 0.5 px
    scene = np.full((h, w), 40.0, np.float32)
    scene[:, :30] = 10.0  # a wall: 37.8 px of disparity against 9.45 px behind it
    scene[:5] = 0.0  # no match
    out = drop_depth_edges(scene, fb, 1.0)
    assert not out[5:, 29:31].any() and (out[5:, :29] == 10.0).all() and (out[5:, 31:] == 40.0).all()
    assert not out[:5].any()


def test_drop_depth_edges_is_the_span_of_the_disparities():
    """The filter works on depths (one erosion, one dilation) and gives exactly what its definition on
    disparities gives: each valid pixel kept iff the max minus the min of its 3 x 3 neighbourhood's valid
    disparities is at most the range; on scattered depths with holes, at three ranges."""
    from i2p_rec_core.depth.sgbm import drop_depth_edges

    rng = np.random.default_rng(7)
    fb = np.float32(718.856 * 0.54)
    depth = (2.0 + 78.0 * rng.random((47, 63)) ** 2).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    depth[:, :4] = 0.0
    pad = np.pad(depth, 1)
    disp = np.where(pad > 0, fb / np.where(pad > 0, pad, 1), np.nan).astype(np.float32)
    windows = np.lib.stride_tricks.sliding_window_view(disp, (3, 3)).reshape(*depth.shape, 9)
    hi = np.max(np.where(np.isnan(windows), -np.inf, windows), axis=-1)
    lo = np.min(np.where(np.isnan(windows), np.inf, windows), axis=-1)
    with np.errstate(invalid='ignore'):  # a pixel with no valid neighbour: inf - inf, and it is not kept
        span = hi - lo
    for max_range in (0.5, 1.0, 4.0):
        want = np.where((depth > 0) & (span <= max_range), depth, 0).astype(np.float32)
        got = drop_depth_edges(depth, float(fb), max_range)
        assert got.dtype == np.float32 and np.array_equal(got, want), max_range
    assert 0 < (drop_depth_edges(depth, float(fb), 1.0) > 0).sum() < (depth > 0).sum()
    odd = depth.copy()
    odd[10, 10], odd[20, 30] = np.nan, -2.0  # not depths: never kept, and never counted as neighbours
    out = drop_depth_edges(odd, float(fb), 4.0)
    assert out[10, 10] == 0 and out[20, 30] == 0 and np.isfinite(out).all()


def test_sgbm_edge_filter_option(kitti_seq):
    """Off by default on every back-end; on, the estimate is the matcher's depth less its edges (a real frame has
    them: a clean synthetic pair gives the matcher none to keep)."""
    from i2p_rec_core.depth.sgbm import drop_depth_edges

    assert SgbmConfig().edge_range_px == SgbmConfig.fast().edge_range_px == SgbmConfig.three_quarter().edge_range_px
    assert SgbmConfig().edge_range_px == 0
    for bad in (-1.0, float('nan'), float('inf'), '1', True):
        with pytest.raises(ConfigError, match='edge range'):
            SgbmConfig(edge_range_px=bad)
    cam = kitti_seq.calib.camera
    left, right = kitti_seq.read_pair(kitti_seq.frames[0])
    plain = SgbmDepth(SgbmConfig()).estimate(left, right, cam)
    filtered = SgbmDepth(SgbmConfig(edge_range_px=1.0)).estimate(left, right, cam)
    np.testing.assert_array_equal(filtered, drop_depth_edges(plain, cam.fx * cam.baseline, 1.0))
    assert 0.5 * (plain > 0).sum() < (filtered > 0).sum() < 0.99 * (plain > 0).sum()


def test_sgbm_pad_left_gives_the_band_a_depth(tiny_town):
    """With the pair padded on the left, the num_disparities columns the matcher once had no full search range for
    get depths that agree with the rendered ones, none of them matched into the padding; the rest of the image
    keeps (nearly) the depths it had."""
    import dataclasses

    from i2p_rec_core.datasets.kitti import KittiOdometry, read_depth_png

    for bad in (1, 'yes', None):
        with pytest.raises(ConfigError, match='pad_left'):
            SgbmConfig(pad_left=bad)
    # on for `sgbm` only; the band it gives a depth is what the Localizer's BEV check leaves out
    assert SgbmConfig().pad_left and not SgbmConfig.fast().pad_left and not SgbmConfig.three_quarter().pad_left
    assert SgbmDepth().band_columns == 96
    assert SgbmDepth(SgbmConfig.fast()).band_columns == SgbmDepth(SgbmConfig.three_quarter()).band_columns == 0
    seq = KittiOdometry(tiny_town, '00')
    cam, frame = seq.calib.camera, seq.frames[10]
    left, right = seq.read_pair(frame)
    truth = read_depth_png(frame.depth)
    for cfg in (SgbmConfig(), SgbmConfig.fast()):
        band = math.ceil(cfg.num_disparities * cfg.downscale)
        plain = SgbmDepth(dataclasses.replace(cfg, pad_left=False)).estimate(left, right, cam)
        padded = SgbmDepth(dataclasses.replace(cfg, pad_left=True)).estimate(left, right, cam)
        assert not plain[:, :band].any()
        got = (padded[:, :band] > 0) & (truth[:, :band] > 0)
        assert got.mean() > 0.5
        assert np.median(np.abs(padded[:, :band][got] / truth[:, :band][got] - 1)) < 0.05
        # no band depth comes from a match in the padding: its disparity never exceeds its column
        v, u = np.nonzero(padded[:, :band] > 0)
        assert (cam.fx * cam.baseline / padded[v, u] <= u + 1e-3).all()
        a, b = plain[:, band:], padded[:, band:]
        both = (a > 0) & (b > 0)
        assert ((a > 0) == (b > 0)).mean() > 0.99 and (a[both] == b[both]).mean() > 0.95


@pytest.mark.parametrize('backend', ['sgbm', 'sgbm-fast'])
def test_sgbm_accuracy_on_sample(kitti_seq, backend):
    calib = kitti_seq.calib
    est = build_depth(backend)
    es, gs, total = [], [], 0
    for f in kitti_seq.select('0:51:10'):
        left, right = kitti_seq.read_pair(f)
        depth = est.estimate(left, right, calib.camera)
        pc = transform(calib.T_cam_velo, f.read_scan()[:, :3].astype(np.float64))
        e, g, n = depth_errors(depth, *project_points(pc, calib.camera))
        es.append(e)
        gs.append(g)
        total += n
    s = summarise(np.concatenate(es), np.concatenate(gs), total)
    assert s['bands']['10-25']['median_absrel'] <= 0.02
    assert s['bands']['25-50']['median_absrel'] <= 0.07
    assert s['valid_fraction'] > 0.7


def test_lidar_points_frustum_inside_image(kitti_seq):
    calib = kitti_seq.calib
    scan = kitti_seq.frames[0].read_scan()
    cfg = BevConfig()
    window = lidar_points(scan, calib.T_bev_velo, cfg, crop='window')
    frustum = lidar_points(scan, calib.T_bev_velo, cfg, calib.camera, crop='frustum')
    assert 0 < len(frustum) < len(window)
    with pytest.raises(ConfigError, match='frustum'):
        lidar_points(scan, calib.T_bev_velo, cfg, None, crop='frustum')


def test_lidar_points_are_the_crops_of_the_transformed_scan(kitti_seq):
    """lidar_points computes only the coordinates its crops need; the result is the plain formula's, bit for bit:
    every scan point transformed, then the window crop, then the frustum crop (a view turned round included)."""
    from i2p_rec_core.cloud import bev_view_transform, crop_frustum, crop_window, transform

    calib, cfg = kitti_seq.calib, BevConfig()
    for frame in (0, 30):
        scan = kitti_seq.frames[frame].read_scan()
        for T in (calib.T_bev_velo, bev_view_transform(np.pi, 3.5) @ calib.T_bev_velo):
            R, t = T[:3, :3], T[:3, 3]
            p = scan[:, :3].astype(np.float64)
            full = p[:, 0:1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2] + t
            assert np.array_equal(transform(T, scan[:, :3]), full)
            window = crop_window(full, cfg)
            assert np.array_equal(lidar_points(scan, T, cfg, crop='window'), window.astype(np.float32))
            cam = transform(np.linalg.inv(calib.camera.T_bev_cam), window)
            z = cam[:, 2]
            with np.errstate(divide='ignore', invalid='ignore'):
                u = calib.camera.fx * cam[:, 0] / z + calib.camera.cx
                v = calib.camera.fy * cam[:, 1] / z + calib.camera.cy
            inside = (z > 0.1) & (u >= 0) & (u < calib.camera.width) & (v >= 0) & (v < calib.camera.height)
            frustum = lidar_points(scan, T, cfg, calib.camera)
            assert len(frustum) > 1000 and np.array_equal(frustum, window[inside].astype(np.float32))
            assert np.array_equal(crop_frustum(window, calib.camera), window[inside])


def test_cli_depth_eval_and_bev(tmp_path, kitti_dir):
    from i2p_rec_core.jobs.cli import main

    out = tmp_path / 'd.json'
    assert main(['depth-eval', '--kitti-root', str(kitti_dir), '--frames', '0:51:25', '--json', str(out)]) == 0
    res = json.loads(out.read_text())
    assert res['frames'] == 3 and set(res['bands']) == {'0-10', '10-25', '25-50'}
    assert res['bands']['10-25']['median_absrel'] < 0.03
    png = tmp_path / 'bev.png'
    assert main(['bev', '--kitti-root', str(kitti_dir), '--frame', '3', '--out', str(png)]) == 0
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert main(['depth-eval', '--kitti-root', str(tmp_path), '--json', '-']) == 2
