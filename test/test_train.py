"""Training: loss by hand, a few real steps on the tiny synthetic town, exact resume, CLI, evaluation CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from i2p_rec_core.errors import ConfigError, DataError, ModelError
from i2p_rec_core.jobs.train import (
    DataSpec,
    TrainConfig,
    lazy_triplet_loss,
    load_frame_set,
    sample_points,
    train,
    validate,
)

# Small radii: the tiny town's drive is only a few tens of metres long.
TINY = dict(epochs=2, batch_size=4, triplets_per_epoch=4, hard_after=1, pos_radius=2.0, neg_radius=6.0,
            negatives=4, num_points=256)


def test_lazy_triplet_loss_by_hand():
    a = torch.tensor([[1.0, 0.0]])
    pos = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]])  # closest positive: distance 0
    neg = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]])  # squared distances 2 and 4
    # max_j [0.5 + 0 - d_j]_+ = max(0, 0) = 0; with margin 3: max(1, 0) -> 1
    assert float(lazy_triplet_loss(a, pos, neg, 0.5)) == pytest.approx(0.0)
    assert float(lazy_triplet_loss(a, pos, neg, 3.0)) == pytest.approx(1.0)
    pos2 = torch.tensor([[[0.0, 1.0], [0.0, -1.0]]])  # best positive at squared distance 2
    assert float(lazy_triplet_loss(a, pos2, neg, 0.5)) == pytest.approx(0.5)


def test_specs_and_config_checks():
    s = DataSpec.parse('data/towns:00:0:3000:2')
    assert (str(s.root), s.sequence, s.frames) == ('data/towns', '00', '0:3000:2')
    assert DataSpec.parse('r:04').frames is None
    with pytest.raises(ConfigError, match='bad data spec'):
        DataSpec.parse('nosequence')
    with pytest.raises(ConfigError, match='pos_radius < neg_radius'):
        TrainConfig(pos_radius=30.0)
    with pytest.raises(ConfigError, match='representation'):
        TrainConfig(representation='voxels')


def test_sample_points_thins_and_fills():
    rng = np.random.default_rng(0)
    dense = np.repeat(np.array([[0.05, 0.05, 0.05], [5.0, 5.0, 0.0]], np.float32), 500, axis=0)
    out = sample_points(dense, 8, rng)
    assert out.shape == (8, 3) and out.dtype == np.float32
    # two voxels only: both appear, whatever the density of each
    np.testing.assert_allclose(np.unique(out, axis=0), [[0.05, 0.05, 0.05], [5.0, 5.0, 0.0]], rtol=1e-6)
    assert not sample_points(np.zeros((0, 3)), 4, rng).any()


@pytest.fixture(scope='module')
def tiny_sets(tiny_town, tmp_path_factory):
    cache = tmp_path_factory.mktemp('cache')
    spec = DataSpec(tiny_town, '00')
    fs = load_frame_set(spec, 'sgbm', num_points=TINY['num_points'], cache_dir=cache, progress=False)
    again = load_frame_set(spec, 'sgbm', num_points=TINY['num_points'], cache_dir=cache, progress=False)
    return fs, again, cache


def test_frame_set_cached(tiny_sets):
    fs, again, cache = tiny_sets
    assert len(list(cache.glob('frames_00_*.npz'))) == 1
    assert fs.anchor_bev.shape == fs.lidar_bev.shape == (len(fs), 125, 125)
    assert fs.anchor_points.shape == (len(fs), TINY['num_points'], 3)
    assert fs.anchor_bev.max() > 0 and fs.lidar_bev.max() > 0  # real clouds, not empty images
    np.testing.assert_array_equal(fs.anchor_bev, again.anchor_bev)
    np.testing.assert_array_equal(fs.poses, again.poses)


def test_frame_set_check_bevs_leave_out_the_band(tiny_sets, tiny_town):
    """A frame set keeps the BEVs the Localizer's BEV check scores: with `sgbm` the query's BEV without the band of
    its ``pad_left`` (cached like the rest); a back-end with no band scores the anchor BEV itself."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.depth import SgbmDepth
    from i2p_rec_core.pipeline import depth_bev

    fs, again, _ = tiny_sets
    assert fs.check_bev is not None and fs.checked_bev is fs.check_bev
    np.testing.assert_array_equal(fs.check_bev, again.check_bev)
    seq = KittiOdometry(tiny_town, '00')
    cam, i = seq.calib.camera, len(fs) // 2
    estimator = SgbmDepth()
    depth = estimator.estimate(*seq.read_pair(seq.frames[int(fs.frames[i])]), cam)
    blank = depth.copy()
    blank[:, :estimator.band_columns] = 0
    np.testing.assert_allclose(fs.anchor_bev[i], depth_bev(depth, cam, BevConfig()), atol=1e-6)
    np.testing.assert_allclose(fs.check_bev[i], depth_bev(blank, cam, BevConfig()), atol=1e-6)
    assert not np.allclose(fs.check_bev[i], fs.anchor_bev[i])
    fast = load_frame_set(DataSpec(tiny_town, '00', '0:2'), 'sgbm-fast', progress=False)
    assert fast.check_bev is None and fast.checked_bev is fast.anchor_bev


def test_paper_table_checks_the_bevs_the_localizer_checks(tiny_town, tmp_path, monkeypatch):
    """paper-table's BEV check scores each query by the BEV the Localizer's check would (with `sgbm`, the band left
    out), for every method, so its default row is `evaluate`'s."""
    import i2p_rec_core.retrieval.check as check_module
    from i2p_rec_core.jobs.cli import main

    scored = []
    verify = check_module.verify_ranking

    def spy(ranked, query_bevs, *args, **kwargs):
        scored.append(np.array(query_bevs))
        return verify(ranked, query_bevs, *args, **kwargs)

    monkeypatch.setattr(check_module, 'verify_ranking', spy)
    spec, cache = f'{tiny_town}:00:0:30:3', tmp_path / 'cache'
    assert main(['paper-table', '--same-time', spec, '--depth', 'sgbm', '--cache-dir', str(cache),
                 '--out', str(tmp_path / 't.md')]) == 0
    fs = load_frame_set(DataSpec.parse(spec), 'sgbm', cache_dir=cache, progress=False)
    assert fs.check_bev is not None and len(scored) >= 3  # every method's "+ BEV check" row
    for q in scored:
        np.testing.assert_array_equal(q, fs.check_bev)


def test_train_checkpoints_and_resumes_exactly(tiny_sets, tmp_path):
    from i2p_rec_core.model.checkpoint import load_checkpoint

    fs = tiny_sets[0]
    torch.set_num_threads(2)
    config = TrainConfig(**TINY)
    logs: list[str] = []
    straight = train([fs], [fs], tmp_path / 'straight', config, log=logs.append, progress=False)
    lines = (tmp_path / 'straight' / 'metrics.jsonl').read_text().splitlines()
    assert len(lines) == 2
    rec = [json.loads(x) for x in lines]
    assert [r['epoch'] for r in rec] == [1, 2]
    assert rec[0]['hard_negatives'] is False and rec[1]['hard_negatives'] is True
    assert all(np.isfinite(r['loss']) and r['triplets_per_s'] > 0 and 0 <= r['val_recall@1'] <= 1 for r in rec)
    _, extra = load_checkpoint(straight)
    assert extra['training']['epoch'] == 2
    # Interrupted (Ctrl-C) right after epoch 1, resumed to two: the same weights as the straight run.
    # (no validation here: it reads the weights, never changes them or the RNG)
    def stop_after_first_epoch(line: str) -> None:
        logs.append(line)
        if line.startswith('{'):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train([fs], [], tmp_path / 'split', config, log=stop_after_first_epoch, progress=False)
    assert 'holds epoch 1' in logs[-1]
    assert len((tmp_path / 'split' / 'metrics.jsonl').read_text().splitlines()) == 1
    resumed = train([fs], [], tmp_path / 'split', config, resume=True, log=logs.append, progress=False)
    a, b = load_checkpoint(straight)[0].state_dict(), load_checkpoint(resumed)[0].state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ConfigError, match='other settings'):
        train([fs], [], tmp_path / 'split', TrainConfig(**{**TINY, 'lr': 1e-3}), resume=True, progress=False)
    with pytest.raises(ModelError, match='nothing to resume'):
        train([fs], [], tmp_path / 'none', config, resume=True, progress=False)


def test_fine_tune_with_coords_from_a_checkpoint(tiny_sets, tmp_path):
    from i2p_rec_core.model.checkpoint import load_checkpoint, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet, weights_hash

    fs = tiny_sets[0]
    torch.set_num_threads(2)
    one = {**TINY, 'epochs': 1}
    torch.manual_seed(3)
    start = save_checkpoint(tmp_path / 'start.pt', DescriptorNet())  # the plain architecture, as shipped
    config = TrainConfig(**{**one, 'init': str(start), 'hard_after': 0})
    logs: list[str] = []
    tuned = train([fs], [], tmp_path / 'tuned', config, model_config={'coords': True}, log=logs.append,
                  progress=False)
    model, extra = load_checkpoint(tuned)
    first, _ = load_checkpoint(start)
    assert model.config.coords and extra['training']['init_hash'] == weights_hash(first)
    assert extra['training']['config']['init'] == str(start)
    assert json.loads(logs[-1])['hard_negatives'] is True
    # resuming needs the state only, not the start checkpoint
    start.unlink()
    again = train([fs], [], tmp_path / 'tuned', TrainConfig(**{**config.__dict__, 'epochs': 2}),
                  model_config={'coords': True}, resume=True, log=logs.append, progress=False)
    assert load_checkpoint(again)[1]['training']['init_hash'] == extra['training']['init_hash']
    # trained on: the coordinate planes' weights moved off zero, the rest off the start
    assert float(model.backbone.conv1.weight.detach()[:, 1:].abs().max()) > 0
    assert not torch.equal(model.netvlad.centroids, first.netvlad.centroids)
    with pytest.raises(ConfigError, match='BEV model'):
        train([fs], [], tmp_path / 'p', TrainConfig(**{**one, 'representation': 'points', 'init': str(start)}),
              progress=False)


def test_train_refuses_too_short_data(tiny_sets, tmp_path):
    with pytest.raises(DataError, match='too short'):
        train([tiny_sets[0]], [], tmp_path, TrainConfig(**{**TINY, 'neg_radius': 10_000.0}), progress=False)


def test_points_baseline_trains_and_roundtrips(tiny_sets, tmp_path):
    from i2p_rec_core.model.pointnetvlad import load_pointnetvlad

    fs = tiny_sets[0]
    path = train([fs], [fs], tmp_path, TrainConfig(**{**TINY, 'representation': 'points', 'epochs': 1}),
                 log=lambda s: None, progress=False)
    model, _ = load_pointnetvlad(path)
    d = model.describe_points(fs.lidar_points[:3])
    assert d.shape == (3, model.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    (tmp_path / 'bad.pt').write_bytes(b'not a model')
    with pytest.raises(ModelError, match='not a readable'):
        load_pointnetvlad(tmp_path / 'bad.pt')


def test_train_and_evaluate_cli(tiny_town, tmp_path, capsys):
    from i2p_rec_core.jobs.cli import main

    out = tmp_path / 'run'
    args = ['train', '--train', f'{tiny_town}:00', '--out', str(out), '--epochs', '1', '--batch-size', '4',
            '--triplets-per-epoch', '4', '--pos-radius', '2', '--neg-radius', '6', '--threads', '2']
    assert main(args) == 0
    assert (out / 'model.pt').is_file() and (out / 'train_state.pt').is_file()
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--model', str(out / 'model.pt'),
                 '--out', str(tmp_path / 'map')]) == 0
    report = tmp_path / 'eval.json'
    evaluate = ['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                '--model', str(out / 'model.pt')]
    assert main([*evaluate, '--json', str(report), '--plot', str(tmp_path / 'eval.png')]) == 0
    r = json.loads(report.read_text())
    for key in ('recall@1', 'recall@1%', 'recall_at_n', 'threshold_sweep', 'random_recall@1', 'top1_error_m',
                'timing_ms', 'exact@1'):
        assert key in r
    assert r['describer'] == 'netvlad' and 2 * r['queries'] == r['map_size']  # 2 views a scan
    by_heading = r['recall@1_by_heading']
    assert list(by_heading) == ['0-30', '30-60', '60-90', '90-180']
    answerable = r['queries'] - r['queries_without_positive']
    assert sum(b['queries'] for b in by_heading.values()) == answerable
    # same-time: every query's own scan is a positive facing its way
    assert by_heading['0-30']['queries'] == answerable
    assert set(r['confidence']) == {'auc', 'average_precision', 'recall_at_precision'}
    assert set(r['confidence']['recall_at_precision']) == {'0.95', '0.99'}
    assert (tmp_path / 'eval.png').read_bytes()[:4] == b'\x89PNG'
    # revisit on the map's own sequence: every query's own pass is excluded
    assert main([*evaluate, '--frames', '0:30:3', '--protocol', 'revisit', '--exclude-seconds', '0.5',
                 '--json', str(report)]) == 0
    r = json.loads(report.read_text())
    assert r['exclude_seconds'] == 0.5 and r['protocol'] == 'revisit' and 'exact@1' not in r
    # the map of a network describer stores its local features, so the default re-ranking runs too
    assert r['check'] == {'applied': True, 'k': 10, 'radius_m': 5.0, 'shift_m': 0.0, 'rerank_k': 10,
                          'rerank_lead': 25, 'rerank_weight': 0.0, 'reranked': True} and r['timing_ms']['check'] > 0
    # the descriptor ranking alone: no check, no re-ranking, and no time spent on them
    assert main([*evaluate, '--frames', '0:30:3', '--check-k', '0', '--rerank-k', '0', '--json', str(report)]) == 0
    r = json.loads(report.read_text())
    assert not r['check']['applied'] and not r['check']['reranked'] and r['timing_ms']['check'] == 0.0
    assert main([*evaluate, '--check-radius', '-1', '--json', str(report)]) == 2


def test_paper_table_check_rows(tiny_town, tmp_path):
    """paper-table: each method with and without the BEV check, and the network with the re-ranking before it
    (the default query); --check-k 0 / --rerank-k 0 leave those rows out."""
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.model.checkpoint import save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet

    torch.manual_seed(7)
    model = save_checkpoint(tmp_path / 'm.pt', DescriptorNet())
    table = ['paper-table', '--same-time', f'{tiny_town}:00:0:30:3', '--revisit', f'{tiny_town}:00',
             '--exclude-seconds', '0.5', '--depth', 'oracle', '--model', str(model),
             '--cache-dir', str(tmp_path / 'cache'), '--out', str(tmp_path / 't.md')]
    assert main([*table, '--json', str(tmp_path / 't.json')]) == 0
    rows = json.loads((tmp_path / 't.json').read_text())
    costs = rows.pop('map_costs')
    assert costs['1'][next(iter(costs['1']))]['rows_per_scan'] == 1
    assert set(rows) == {'I2P (netvlad) | oracle', 'I2P (netvlad) + BEV check | oracle',
                         'I2P (netvlad) + re-ranking + BEV check | oracle',
                         'training-free | oracle', 'training-free + BEV check | oracle'}
    assert costs['1'][next(iter(costs['1']))]['rerank_ms_per_query'] > 0
    for cells in rows.values():
        same = next(v for k, v in cells.items() if k.endswith('same-time'))
        assert 0.0 <= same['exact@1'] <= 1.0
    assert '| training-free + BEV check | oracle |' in (tmp_path / 't.md').read_text()
    assert main([*table, '--check-k', '0', '--rerank-k', '0', '--json', str(tmp_path / 't0.json')]) == 0
    assert set(json.loads((tmp_path / 't0.json').read_text())) == {'I2P (netvlad) | oracle', 'training-free | oracle',
                                                                   'map_costs'}
    # The re-ranking without the check: its own row; at lead 0 it is the argmax of the matches.
    assert main([*table, '--check-k', '0', '--rerank-lead', '0', '--json', str(tmp_path / 't1.json')]) == 0
    assert 'I2P (netvlad) + re-ranking | oracle' in json.loads((tmp_path / 't1.json').read_text())


def test_train_cli_fuses_the_grid_and_the_map_uses_it(tiny_town, tmp_path):
    """`train --grid --init`: a fused model fine-tuned from a plain one, through build-map and evaluate."""
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.model.checkpoint import load_checkpoint, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet, ModelConfig, weights_hash

    torch.manual_seed(5)
    start = save_checkpoint(tmp_path / 'start.pt', DescriptorNet())
    out = tmp_path / 'run'
    args = ['train', '--train', f'{tiny_town}:00', '--out', str(out), '--epochs', '1', '--batch-size', '4',
            '--triplets-per-epoch', '4', '--pos-radius', '2', '--neg-radius', '6', '--threads', '2',
            '--init', str(start), '--hard-after', '0', '--grid', '16', '--grid-weight', '0.7']
    assert main(args) == 0
    model, _ = load_checkpoint(out / 'model.pt')
    assert model.config == ModelConfig(grid=16, grid_weight=0.7) and model.dim == 8192 + 256
    plain, _ = load_checkpoint(start)
    assert not torch.equal(model.netvlad.centroids, plain.netvlad.centroids)  # the network part was trained
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--model', str(out / 'model.pt'),
                 '--out', str(tmp_path / 'map')]) == 0
    identity = MapDatabase.load(tmp_path / 'map').describer_identity
    assert identity['model_hash'] == weights_hash(model) and identity['config']['grid'] == 16
    report = tmp_path / 'eval.json'
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--model', str(out / 'model.pt'), '--json', str(report)]) == 0
    assert json.loads(report.read_text())['describer'] == 'netvlad'
    for bad in (['--representation', 'points', '--grid', '16'], ['--grid', '16', '--grid-weight', '1.5']):
        assert main(['train', '--train', f'{tiny_town}:00', '--out', str(tmp_path / 'p'), *bad]) == 2


def test_train_cli_z_min_fine_tunes_into_a_window_without_the_ground(tiny_town, tmp_path, capsys):
    """`train --z-min`: a network of the paper's window fine-tuned into one that starts 1.2 m below the camera; the
    model records the window, its anchors and LiDAR views leave the ground out, and its map and queries use it."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.model.checkpoint import load_checkpoint, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet

    torch.manual_seed(6)
    start = save_checkpoint(tmp_path / 'start.pt', DescriptorNet())
    out = tmp_path / 'run'
    base = ['train', '--train', f'{tiny_town}:00', '--epochs', '1', '--batch-size', '4', '--triplets-per-epoch', '4',
            '--pos-radius', '2', '--neg-radius', '6', '--threads', '2', '--hard-after', '0']
    assert main([*base, '--out', str(out), '--init', str(start), '--z-min', '-1.2']) == 0
    model, extra = load_checkpoint(out / 'model.pt')
    assert model.bev_config == BevConfig(z_min=-1.2) and extra['training']['config']['z_min'] == -1.2
    plain, _ = load_checkpoint(start)
    assert not torch.equal(model.netvlad.centroids, plain.netvlad.centroids)
    # the cached anchors of the two windows differ: the ground is gone from the cut ones
    full = load_frame_set(DataSpec(tiny_town, '00'), 'sgbm', cache_dir=tmp_path / 'c', progress=False)
    cut = load_frame_set(DataSpec(tiny_town, '00'), 'sgbm', BevConfig(z_min=-1.2), cache_dir=tmp_path / 'c',
                         progress=False)
    assert 0 < cut.anchor_bev.sum() < full.anchor_bev.sum() and 0 < cut.lidar_bev.sum() < full.lidar_bev.sum()
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--model', str(out / 'model.pt'),
                 '--out', str(tmp_path / 'map')]) == 0
    db = MapDatabase.load(tmp_path / 'map')
    assert db.describer_identity['bev'] == BevConfig(z_min=-1.2).to_dict()
    report = tmp_path / 'eval.json'
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--model', str(out / 'model.pt'), '--json', str(report)]) == 0
    assert json.loads(report.read_text())['exact@1'] >= 0
    from i2p_rec_core.localizer import Localizer  # queries are projected into the model's window, not the paper's

    assert Localizer.from_paths(tmp_path / 'map', out / 'model.pt').bev_config == BevConfig(z_min=-1.2)
    # a run resumes only in its own window; an empty window and the points baseline are refused
    capsys.readouterr()
    assert main([*base, '--out', str(out), '--init', str(start), '--epochs', '2', '--resume']) == 2
    assert 'z_min' in capsys.readouterr().err
    for bad in (['--z-min', '6'], ['--representation', 'points', '--z-min', '-1.2']):
        assert main([*base, '--out', str(tmp_path / 'p'), *bad]) == 2
    # a start of another window than heights alone is refused, with the file named
    odd = save_checkpoint(tmp_path / 'odd.pt', DescriptorNet(bev_config=BevConfig(cell=0.5)))
    with pytest.raises(ConfigError, match='odd.pt'):
        train([full], [], tmp_path / 'o', TrainConfig(**{**TINY, 'epochs': 1, 'init': str(odd), 'z_min': -1.2}),
              progress=False)


def test_fuse_grid_choice_rule():
    from i2p_rec_core.jobs.commands.fuse_grid import choose

    def s(w, score, exact):
        return {'grid_weight': w, 'score': score, 'exact@1': exact}

    # the score first; equal scores go to the higher exact-scan recall, then to the smaller weight
    assert choose([s(0.3, 0.90, 0.99), s(0.5, 0.91, 0.5)])['grid_weight'] == 0.5
    assert choose([s(0.7, 0.943, 0.930), s(0.8, 0.943, 0.933)])['grid_weight'] == 0.8
    assert choose([s(0.7, 0.943, 0.93), s(0.8, 0.943, 0.93), s(0.2, 0.5, 1.0)])['grid_weight'] == 0.7
    assert choose([s(0.4, 0.9, float('nan')), s(0.6, 0.9, 0.1)])['grid_weight'] == 0.6
    assert choose([s(0.4, 0.9, None), s(0.6, 0.9, None)])['grid_weight'] == 0.4


def test_fuse_grid_cli_chooses_the_weight_on_validation(tiny_town, tmp_path, capsys):
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.jobs.commands import fuse_grid
    from i2p_rec_core.model.checkpoint import load_checkpoint, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet, weights_hash

    torch.manual_seed(6)
    plain = DescriptorNet()
    start = save_checkpoint(tmp_path / 'plain.pt', plain, extra={'note': 'kept'})
    out = tmp_path / 'fused.pt'
    val = f'{tiny_town}:00'
    assert main(['fuse-grid', '--model', str(start), '--val', val, '--weights', '0.7,0.3', '--grid', '16',
                 '--val-exclude-seconds', '0.5', '--out', str(out), '--cache-dir', str(tmp_path / 'c')]) == 0
    lines = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith('{')]
    assert [ln['grid_weight'] for ln in lines] == [0.3, 0.7]
    model, extra = load_checkpoint(out)
    fuse = extra['fuse']
    best = fuse_grid.choose(fuse['scores'])
    assert model.config.grid == 16 and model.config.grid_weight == fuse['chosen'] == best['grid_weight']
    assert extra['note'] == 'kept' and fuse['from_hash'] == weights_hash(plain) and fuse['val'] == [val]
    for k, v in plain.state_dict().items():  # the network is unchanged
        assert torch.equal(model.state_dict()[k], v), k
    # the recorded score is what the training loop's validation gives the written model
    fs = load_frame_set(DataSpec(tiny_town, '00'), 'sgbm', cache_dir=tmp_path / 'c', progress=False)
    v = validate(model, [fs], TrainConfig(val_exclude_s=0.5))
    assert v['revisit_recall@1'] == pytest.approx(best['revisit_recall@1'], nan_ok=True)
    assert v['recall@1'] == pytest.approx(best['recall@1'])
    assert 0.0 <= best['exact@1'] == pytest.approx(v['sets'][val]['exact@1'])  # the tie-break figure (one --val set)
    for bad in (['--model', str(out), '--weights', '0.5'], ['--model', str(start), '--weights', '1.5'],
                ['--model', str(start), '--weights', 'x'], ['--model', str(tmp_path / 'none.pt')]):
        assert main(['fuse-grid', '--val', val, '--out', str(tmp_path / 'bad.pt'), *bad]) == 2
    assert not (tmp_path / 'bad.pt').exists()


def test_fuse_grid_ground_cut_and_an_ensemble_through_build_map_and_evaluate(tiny_town, tmp_path):
    """`fuse-grid --z-min --ground-cut` declares a network in a window that cuts the ground relative to a fitted
    plane; `ensemble` joins it with a network of the paper's window; build-map and evaluate use both windows."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.model.checkpoint import load_checkpoint, load_describer, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet, weights_hash

    torch.manual_seed(7)
    low = save_checkpoint(tmp_path / 'low.pt', DescriptorNet(bev_config=BevConfig(z_min=-1.2)))
    torch.manual_seed(8)
    paper = save_checkpoint(tmp_path / 'paper.pt', DescriptorNet())
    val = f'{tiny_town}:00'
    cut = tmp_path / 'cut.pt'
    assert main(['fuse-grid', '--model', str(low), '--val', val, '--weights', '0.3', '--grid', '16',
                 '--val-exclude-seconds', '0.5', '--z-min', '-5', '--ground-cut', '0.45', '--out', str(cut),
                 '--cache-dir', str(tmp_path / 'c')]) == 0
    fused, extra = load_checkpoint(cut)
    assert fused.bev_config == BevConfig(ground_cut=0.45) and extra['fuse']['bev']['ground_cut'] == 0.45
    ens = tmp_path / 'ens.pt'
    assert main(['ensemble', '--member', f'{paper}:0.5', '--member', f'{cut}:0.5', '--out', str(ens)]) == 0
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--model', str(ens),
                 '--out', str(tmp_path / 'map')]) == 0
    db = MapDatabase.load(tmp_path / 'map')
    identity = db.describer_identity
    assert identity['kind'] == 'ensemble' and identity == load_describer(ens).identity()
    assert [m['model_hash'] for m in identity['config']['members']] == [
        weights_hash(load_checkpoint(paper)[0]), weights_hash(fused)]
    assert db.bev_config == BevConfig() and db.descriptors.shape[1] == 8192 + 8192 + 256
    report = tmp_path / 'eval.json'
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--model', str(ens), '--json', str(report)]) == 0
    r = json.loads(report.read_text())
    assert r['describer'] == 'ensemble' and r['queries'] > 0
    # a map of the ensemble refuses one of its members alone
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--model', str(paper)]) == 2


def test_train_and_fuse_grid_ceiling_cut_the_anchors_only(tiny_town, tmp_path):
    """`train --ceiling-deg`: a network of the paper's window fine-tuned on anchors cut to what the map's LiDAR
    could see; the LiDAR side is as before; the model records the window, and `fuse-grid` keeps it (or declares
    another with --ceiling-deg)."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.jobs.cli import main
    from i2p_rec_core.model.checkpoint import load_checkpoint, save_checkpoint
    from i2p_rec_core.model.descriptor import DescriptorNet

    ceil = BevConfig(ceiling_deg=2.5)
    assert TrainConfig(ceiling_deg=2.5).bev_config == ceil and TrainConfig().bev_config == BevConfig()
    with pytest.raises(ConfigError, match='ceiling_deg'):
        TrainConfig(representation='points', ceiling_deg=2.5)
    full = load_frame_set(DataSpec(tiny_town, '00'), 'sgbm', cache_dir=tmp_path / 'c', progress=False)
    cut = load_frame_set(DataSpec(tiny_town, '00'), 'sgbm', ceil, cache_dir=tmp_path / 'c', progress=False)
    np.testing.assert_array_equal(cut.lidar_bev, full.lidar_bev)
    assert not np.array_equal(cut.anchor_bev, full.anchor_bev)
    torch.manual_seed(9)
    start = save_checkpoint(tmp_path / 'start.pt', DescriptorNet())
    out = tmp_path / 'run'
    assert main(['train', '--train', f'{tiny_town}:00', '--epochs', '1', '--batch-size', '4', '--triplets-per-epoch',
                 '4', '--pos-radius', '2', '--neg-radius', '6', '--threads', '2', '--hard-after', '0',
                 '--cache-dir', str(tmp_path / 'c'), '--init', str(start), '--ceiling-deg', '2.5',
                 '--out', str(out)]) == 0
    model, extra = load_checkpoint(out / 'model.pt')
    assert model.bev_config == ceil and extra['training']['config']['ceiling_deg'] == 2.5
    for more, window in (([], ceil), (['--ceiling-deg', '3.0'], BevConfig(ceiling_deg=3.0))):
        fused = tmp_path / f'fused{len(more)}.pt'
        assert main(['fuse-grid', '--model', str(out / 'model.pt'), '--val', f'{tiny_town}:00', '--weights', '0.7',
                     '--grid', '16', '--val-exclude-seconds', '0.5', '--out', str(fused),
                     '--cache-dir', str(tmp_path / 'c'), *more]) == 0
        assert load_checkpoint(fused)[0].bev_config == window
