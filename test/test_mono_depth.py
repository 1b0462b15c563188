"""The monocular depth network: architecture, focal-length handling, checkpoints, training on the tiny town
(a few steps, exact resume), the train-depth and depth-eval commands, and the shipped default."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.cli import main
from i2p_rec_core.depth import build_depth
from i2p_rec_core.depth.learned import (
    DEFAULT_DEPTH_MODEL,
    LearnedMonoDepth,
    MonoDepthConfig,
    MonoDepthNet,
    depth_edges,
    load_mono_depth,
    ray_planes,
    save_mono_depth,
    working_size,
)
from i2p_rec_core.errors import ConfigError, DepthError, ModelError
from i2p_rec_core.train import DataSpec
from i2p_rec_core.train_depth import DepthTrainConfig, load_depth_frames, silog_loss, train_depth


@pytest.fixture(autouse=True, scope='module')
def _one_torch_thread():
    """Tiny networks run fastest on one thread; two threads on a shared, busy machine spin at every barrier."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


#: a small network so that tests train in seconds
SMALL = {'width': 8, 'decoder': (4, 8, 8, 16, 16), 'height': 64}


def kitti_like(width=1242, height=375, f=718.0) -> CameraModel:
    return CameraModel(np.array([[f, 0, 607.0], [0, f, 185.0], [0, 0, 1]]), width, height, 0.54)


def test_network_shapes_and_working_size():
    cfg = MonoDepthConfig()
    assert working_size(cfg, 1242, 375) == (416, 128)
    assert working_size(cfg, 1226, 370) == (416, 128)
    assert working_size(cfg, 640, 480) == (160, 128)
    net = MonoDepthNet(MonoDepthConfig(**SMALL)).eval()
    with torch.no_grad():
        outs = net(torch.rand(2, 3, 64, 192), torch.zeros(2, 2, 64, 192))
    assert [tuple(o.shape) for o in outs] == [(2, 1, 64, 192), (2, 1, 32, 96), (2, 1, 16, 48), (2, 1, 8, 24),
                                              (2, 1, 64, 192)]
    d = net.to_depth(outs[0])
    assert float(d.min()) >= net.config.min_depth - 1e-4 and float(d.max()) <= net.config.max_depth + 1e-2


def test_ray_planes_are_viewing_directions():
    cam = kitti_like()
    rays = ray_planes(cam, 416, 128)
    # The pixel nearest the principal point looks (almost) straight ahead; the planes are tan(angles).
    col = round((cam.cx + 0.5) * 416 / 1242 - 0.5)
    assert abs(rays[0, 0, col]) < 1.5 / cam.fx * 1242 / 416
    np.testing.assert_allclose(rays[0, 0, -1], ((415.5) * 1242 / 416 - 0.5 - cam.cx) / cam.fx, rtol=1e-5)
    flipped = ray_planes(cam, 416, 128, flip=True)
    np.testing.assert_allclose(flipped[0], -rays[0][:, ::-1])
    np.testing.assert_allclose(flipped[1], rays[1])


def test_focal_length_is_handled_explicitly():
    """Without the ray planes, the only camera input is the canonical-focal rescaling: twice the focal
    length gives exactly twice the depth for the same image (what a 2x zoom would make the scene look like)."""
    torch.manual_seed(0)
    net = MonoDepthNet(MonoDepthConfig(**{**SMALL, 'valid_threshold': 0.0, 'out_max_depth': 1e4,
                                          'out_min_depth': 1e-3}))
    with torch.no_grad():
        net.conv1.weight[:, 3:] = 0.0
    est = LearnedMonoDepth(net)
    img = np.random.default_rng(0).integers(0, 255, (96, 320, 3), dtype=np.uint8)
    d1 = est.estimate(img, None, kitti_like(320, 96, f=180.0))
    d2 = est.estimate(img, None, kitti_like(320, 96, f=360.0))
    assert d1.shape == (96, 320) and d1.dtype == np.float32 and (d1 > 0).all()
    np.testing.assert_allclose(d2, 2 * d1, rtol=1e-4)
    with pytest.raises(DepthError, match='image is 320x96 but the camera'):
        est.estimate(img, None, kitti_like(1242, 375))


def test_edge_filter_marks_depth_jumps_only():
    d = np.full((20, 30), 10.0, np.float32)
    d[:, 15:] = 20.0  # a wall edge: 10 m in front of 20 m
    d[5:, :] *= np.linspace(1.0, 1.02, 30, dtype=np.float32)  # a gentle slope is not an edge
    edges = depth_edges(d, 0.1)
    assert edges[:, 14:16].all() and not edges[:, :14].any() and not edges[:, 16:].any()


def test_checkpoint_roundtrip_and_bad_files(tmp_path):
    net = MonoDepthNet(MonoDepthConfig(**SMALL))
    path = tmp_path / 'm.pt'
    save_mono_depth(path, net, {'note': 'x'})
    loaded, extra = load_mono_depth(path)
    assert extra == {'note': 'x'} and loaded.config == net.config and not loaded.training
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    save_mono_depth(tmp_path / 'half.pt', net, half=True)
    half, _ = load_mono_depth(tmp_path / 'half.pt')
    assert next(half.parameters()).dtype == torch.float32
    assert (tmp_path / 'half.pt').stat().st_size < 0.6 * path.stat().st_size

    (tmp_path / 'trunc.pt').write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ModelError, match='not a readable mono depth checkpoint'):
        load_mono_depth(tmp_path / 'trunc.pt')
    torch.save({'format': 'something else'}, tmp_path / 'other.pt')
    with pytest.raises(ModelError, match='not a mono depth checkpoint'):
        load_mono_depth(tmp_path / 'other.pt')
    blob = torch.load(path, weights_only=True)
    blob['state_dict']['conv1.weight'][0, 0, 0, 0] = float('nan')
    torch.save(blob, tmp_path / 'nan.pt')
    with pytest.raises(ModelError, match='conv1.weight is not a finite tensor'):
        load_mono_depth(tmp_path / 'nan.pt')
    blob = torch.load(path, weights_only=True)
    blob['config']['width'] = 16
    torch.save(blob, tmp_path / 'shape.pt')
    with pytest.raises(ModelError, match='has shape'):
        load_mono_depth(tmp_path / 'shape.pt')
    with pytest.raises(ModelError, match='mono depth model not found'):
        build_depth(f'mono:{tmp_path / "missing.pt"}')


def test_silog_loss_is_scale_aware_and_masked():
    t = torch.full((1, 1, 4, 4), 10.0)
    mask = torch.ones_like(t, dtype=torch.bool)
    assert float(silog_loss(t, t, mask, 0.85)) < 1e-3
    # A global scale error costs sqrt(1 - lambda) |log s|: small but not zero (the metric scale is learned).
    np.testing.assert_allclose(float(silog_loss(2 * t, t, mask, 0.85)), np.sqrt(0.15) * np.log(2), rtol=1e-3)
    wild = t.clone()
    wild[0, 0, 0, 0] = 1e4
    mask[0, 0, 0, 0] = False
    assert float(silog_loss(wild, t, mask, 0.85)) < 1e-3


@pytest.fixture(scope='module')
def tiny_frames(tiny_town, tmp_path_factory):
    cache = tmp_path_factory.mktemp('depth_cache')
    mc = MonoDepthConfig(**SMALL)
    dense = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'auto', mc, 1.35, cache, progress=False)
    return dense, mc


def test_tiny_town_frames_dense_and_lidar(tiny_town, tiny_frames, tmp_path):
    dense, mc = tiny_frames
    assert len(dense) == 10 and dense.dense.all()
    assert dense.images.shape[1:] == (round(64 * 1.35), round(working_size(mc, 416, 128)[0] * 1.35), 3)
    assert 0.5 < (dense.depth > 0).mean() < 1.0  # sky has no depth
    lidar = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'lidar', mc, 1.35, None, progress=False)
    assert not lidar.dense.any() and 0.005 < (lidar.depth > 0).mean() < 0.5
    # Where both have a value they agree: LiDAR and the rendered depth see the same surfaces.
    both = (lidar.depth > 0) & (dense.depth > 0)
    rel = np.abs(lidar.depth[both].astype(np.float32) - dense.depth[both]) / dense.depth[both]
    assert np.median(rel) < 0.05


def test_a_few_steps_fit_a_batch(tiny_frames):
    from i2p_rec_core.train_depth import _batch, _loss, _sample

    dense, mc = tiny_frames
    cfg = DepthTrainConfig(crop_width=96, model=SMALL)
    rng = np.random.default_rng(0)
    batch = _batch([_sample(dense, i, cfg, mc, rng) for i in (0, 5)])
    torch.manual_seed(0)
    net = MonoDepthNet(mc)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        loss, _, _ = _loss(net, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.7 * losses[0]


def test_training_resumes_exactly(tiny_frames, tmp_path):
    dense, _ = tiny_frames
    cfg = DepthTrainConfig(epochs=2, batch_size=2, crop_width=96, samples_per_epoch=4, val_frames=2,
                           model=SMALL, lr=2e-3)
    quiet = {'progress': False, 'log': lambda s: None}
    train_depth([dense], [dense], tmp_path / 'a', cfg, **quiet)
    history = [json.loads(line) for line in (tmp_path / 'a' / 'metrics.jsonl').read_text().splitlines()]
    assert [h['epoch'] for h in history] == [1, 2] and all(np.isfinite(h['loss']) for h in history)
    assert {'val_absrel', 'val_rmse', 'val_delta1', 'val_sky_rejected', 'samples_per_s'} <= set(history[0])
    train_depth([dense], [dense], tmp_path / 'b', cfg, stop_after=1, **quiet)  # as if interrupted
    assert len((tmp_path / 'b' / 'metrics.jsonl').read_text().splitlines()) == 1
    train_depth([dense], [dense], tmp_path / 'b', cfg, resume=True, **quiet)
    a, _ = load_mono_depth(tmp_path / 'a' / 'model.pt')
    b, _ = load_mono_depth(tmp_path / 'b' / 'model.pt')
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    with pytest.raises(ConfigError, match='other settings'):
        train_depth([dense], [dense], tmp_path / 'b', DepthTrainConfig(**{**cfg.__dict__, 'lr': 1e-3}),
                    resume=True, **quiet)


def test_train_depth_and_depth_eval_commands(tiny_town, tmp_path, capsys):
    out = tmp_path / 'run'
    assert main(['train-depth', '--train', f'{tiny_town}:00:0:30:5', '--val', f'{tiny_town}:00:1:30:10',
                 '--out', str(out), '--epochs', '1', '--batch-size', '2', '--crop-width', '96',
                 '--width', '8', '--height', '64', '--threads', '1']) == 0
    assert (out / 'model.pt').is_file() and (out / 'best.pt').is_file() and (out / 'train_state.pt').is_file()
    capsys.readouterr()
    assert main(['depth-eval', '--kitti-root', str(tiny_town), '--sequence', '00', '--frames', '0:30:15',
                 '--depth', f'mono:{out / "model.pt"}']) == 0
    result = json.loads(capsys.readouterr().out)
    assert result['frames'] == 2 and result['depth'].startswith('mono:') and set(result['bands']) == {
        '0-10', '10-25', '25-50'}
    assert main(['depth-eval', '--kitti-root', str(tiny_town), '--sequence', '00', '--frames', '0:2',
                 '--depth', f'onnx:{tmp_path / "none.onnx"}']) == 2
    assert 'no sidecar found' in capsys.readouterr().err

    # The mono path through the Localizer: localize --mode mono and evaluate --depth mono:PATH.
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--descriptor', 'training-free',
                 '--out', str(tmp_path / 'map')]) == 0
    capsys.readouterr()
    assert main(['localize', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frame', '3', '--mode', 'mono', '--depth', f'mono:{out / "model.pt"}', '--top-k', '3']) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result['candidates']) == 3 and result['timing_ms']['depth'] > 0
    assert main(['localize', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frame', '3', '--mode', 'mono', '--depth', 'sgbm']) == 2
    assert 'is stereo' in capsys.readouterr().err
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frames', '0:30:6', '--depth', f'mono:{out / "model.pt"}', '--json', str(tmp_path / 'ev.json')]) == 0
    report = json.loads((tmp_path / 'ev.json').read_text())
    assert report['depth'].startswith('mono:') and 0.0 <= report['recall@1'] <= 1.0
    # paper-table's mono rows: query BEVs of the mono network, cached under a key that includes the model.
    spec = f'mono:{out / "model.pt"}'
    assert main(['paper-table', '--same-time', f'{tiny_town}:00:0:30:6', '--depth', spec,
                 '--cache-dir', str(tmp_path / 'cache'), '--out', str(tmp_path / 'table.md')]) == 0
    assert f'| training-free | {spec} |' in (tmp_path / 'table.md').read_text()


@pytest.mark.skipif(not DEFAULT_DEPTH_MODEL.is_file(), reason='the shipped mono depth model is not built yet')
def test_shipped_default_loads_and_runs_on_real_kitti(kitti_seq):
    assert DEFAULT_DEPTH_MODEL.stat().st_size <= 20 * 1024 * 1024
    est = build_depth('mono', require='mono')
    assert not est.needs_right
    frame = kitti_seq.frames[0]
    depth = est.estimate(frame.read_left(), None, kitti_seq.calib.camera)
    assert depth.shape == (370, 1226) and depth.dtype == np.float32
    # The road in front of the car is there, in metres (a loose sanity bound, not the accuracy figure:
    # that is measured by depth-eval and stated in DEPTH_MODEL_CARD.md).
    bottom = depth[330:, 500:700]
    assert (bottom > 0).mean() > 0.9 and 2.0 < np.median(bottom[bottom > 0]) < 15.0
