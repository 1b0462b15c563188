"""The shipped checkpoints load safely, and a map built with one finds it again without --model."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.errors import ModelError
from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, describer_for_map, load_describer

SHIPPED = DEFAULT_MODEL_PATH.parent / 'i2p_synth_bev.pt'


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f'{SHIPPED} is not shipped in this checkout')
def test_map_of_a_shipped_model_resolves_by_weights_hash():
    model = load_describer(SHIPPED)
    identity = model.identity()
    again = describer_for_map(identity)
    assert again.identity() == identity
    with pytest.raises(ModelError, match='not one of the shipped models.*--model'):
        describer_for_map({**identity, 'model_hash': '0' * 64})


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f'{SHIPPED} is not shipped in this checkout')
def test_shipped_bev_model_is_the_fine_tuned_plain_network():
    from i2p_rec_core.model import ModelConfig, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    assert SHIPPED.stat().st_size <= 10 * 2**20  # the issue's size limit for a shipped model
    model, extra = load_checkpoint(SHIPPED)
    assert model.config == ModelConfig()  # the original architecture (no CoordConv planes)
    # The weights MODEL_CARD.md describes (v4): fine-tuned (epoch 12) from v3 e396d71e9604, itself from v2 and v1.
    assert weights_hash(model).startswith('e6b457a0dc5e')
    training = extra['training']
    assert training['epoch'] == 12 and training['init_hash'].startswith('e396d71e9604')
    assert training['config']['margin'] == 0.5 and training['config']['negatives'] == 10


MONO = DEFAULT_MODEL_PATH.parent / 'i2p_mono_bev.pt'


@pytest.mark.skipif(not MONO.is_file(), reason=f'{MONO} is not shipped in this checkout')
def test_shipped_mono_descriptor_is_the_mono_anchor_fine_tune():
    """The mono-I2P describer (DEPTH_MODEL_CARD.md): anchors through the shipped mono network, selected on
    the validation town, and a map built with it finds it again by weights hash."""
    from i2p_rec_core.model import ModelConfig, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    assert MONO.stat().st_size <= 10 * 2**20
    model, extra = load_checkpoint(MONO)
    assert model.config == ModelConfig()
    training = extra['training']
    assert training['config']['depth'] == 'mono' and training['config']['margin'] == 0.5
    # Stage 2, epoch 7, fine-tuned from stage 1 (bce8ba4d5fc8), itself from the first BEV model (9fbf09b086cc).
    assert weights_hash(model).startswith('4e8a4b048fc1')
    assert training['epoch'] == 7 and training['init_hash'].startswith('bce8ba4d5fc8')
    assert weights_hash(model) != weights_hash(load_checkpoint(SHIPPED)[0])
    identity = load_describer(MONO).identity()
    assert describer_for_map(identity).identity() == identity


FUSED = DEFAULT_MODEL_PATH.parent / 'i2p_fused_bev.pt'
MONO_FUSED = DEFAULT_MODEL_PATH.parent / 'i2p_mono_fused_bev.pt'


# The stereo default v7 and the mono describer v4 (trained on motion-stereo BEVs) were fused at the weight their
# rules fixed beforehand (0.7); their networks are not shipped alone (i2p_synth_bev.pt stays the v4 network both
# were fine-tuned from).
@pytest.mark.parametrize(('path', 'network', 'weight', 'depth', 'hashes', 'tried'), [
    (FUSED, None, 0.7, 'sgbm', ('751dff4035f2', '731946a5f84d'), [0.7]),
    (MONO_FUSED, None, 0.7, 'mono', ('d8ebe9bdb179', '5d6b820449e5'), [0.7]),
])
def test_shipped_fused_models_are_their_networks_with_the_validated_grid(path, network, weight, depth, hashes,
                                                                        tried):
    """The fused describers (MODEL_CARD.md, DEPTH_MODEL_CARD.md): a trained network and the training-free grid,
    the weight chosen by fuse-grid on the validation town; maps built with them find them by weights hash."""
    import numpy as np

    from i2p_rec_core.model import ModelConfig, TrainingFreeDescriptor, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    if not path.is_file():
        pytest.skip(f'{path} is not shipped in this checkout')
    assert path.stat().st_size <= 10 * 2**20
    model, extra = load_checkpoint(path)
    assert model.config == ModelConfig(grid=32, grid_weight=weight)
    fuse = extra['fuse']
    assert weights_hash(model).startswith(hashes[0]) and fuse['from_hash'].startswith(hashes[1])
    assert fuse['chosen'] == weight == max(fuse['scores'], key=lambda s: (s['score'], -s['grid_weight']))['grid_weight']
    assert fuse['depth'] == depth == extra['training']['config']['depth'] and fuse['val_exclude_s'] == 10
    assert [s['grid_weight'] for s in fuse['scores']] == tried
    if network is not None and network.is_file():  # the stereo one holds exactly the shipped plain network
        plain, _ = load_checkpoint(network)
        assert fuse['from_hash'] == weights_hash(plain)
        rng = np.random.default_rng(0)
        bevs = np.where(rng.random((3, 125, 125)) < 0.05, rng.random((3, 125, 125)), 0).astype(np.float32)
        d = model.describe(bevs)
        np.testing.assert_allclose(d[:, 1024:] / np.sqrt(1 - weight), plain.describe(bevs), atol=1e-5)
        np.testing.assert_allclose(d[:, :1024] / np.sqrt(weight), TrainingFreeDescriptor().describe(bevs), atol=1e-5)
    identity = load_describer(path).identity()
    assert describer_for_map(identity).identity() == identity
    assert weights_hash(model) not in {weights_hash(load_checkpoint(p)[0]) for p in (SHIPPED, MONO) if p.is_file()}


DEPTH = DEFAULT_MODEL_PATH.parent / 'default_depth.pt'


@pytest.mark.skipif(not DEPTH.is_file(), reason=f'{DEPTH} is not shipped in this checkout')
def test_shipped_depth_model_is_the_v2_fine_tune():
    """The mono depth network DEPTH_MODEL_CARD.md describes: v2 (weights 555a410a9bb9...), the first shipped
    network (efd0adfc50fc...) fine-tuned 36 epochs on 18 synthetic depth towns, none a descriptor or test town."""
    from i2p_rec_core.depth.learned import load_mono_depth, mono_weights_hash

    assert DEPTH.stat().st_size <= 20 * 2**20  # the issue's size limit for the shipped depth model
    model, extra = load_mono_depth(DEPTH)
    assert mono_weights_hash(model).startswith('555a410a9bb9')
    training = extra['training']
    assert training['epoch'] == 36 and training['init_hash'].startswith('efd0adfc50fc')
    assert len(training['data']) == 18 and training['config']['seed'] == 2
    assert training['val']['absrel'] < 0.16  # town 02; the first network's last epoch had 0.185
    assert model.config.height == 96 and model.config.flip_average and model.config.edge_filter == 0.1


GROUND = DEFAULT_MODEL_PATH.parent / 'i2p_ground_bev.pt'
ENSEMBLE = DEFAULT_MODEL_PATH.parent / 'i2p_ensemble_bev.pt'


@pytest.mark.skipif(not GROUND.is_file(), reason=f'{GROUND} is not shipped in this checkout')
def test_shipped_ground_model_is_g_fused_and_declared_with_the_plane_cut():
    """The ground-cut network (MODEL_CARD.md): v7's network fine-tuned with the ground cut (train --z-min -1.2,
    candidate G), fused with the grid at 0.3, declared in the window that cuts 0.45 m above a fitted plane."""
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.model import ModelConfig, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    assert GROUND.stat().st_size <= 10 * 2**20
    model, extra = load_checkpoint(GROUND)
    assert model.config == ModelConfig(grid=32, grid_weight=0.3) and model.bev_config == BevConfig(ground_cut=0.45)
    assert weights_hash(model).startswith('3b8cf2178d0d')
    training, fuse = extra['training'], extra['fuse']
    assert training['init_hash'].startswith('731946a5f84d') and training['epoch'] == 6
    assert training['config']['z_min'] == -1.2 and training['config']['lr'] == 1e-4
    assert fuse['chosen'] == 0.3 and fuse['bev'] == BevConfig(ground_cut=0.45).to_dict()


@pytest.mark.skipif(not ENSEMBLE.is_file(), reason=f'{ENSEMBLE} is not shipped in this checkout')
def test_the_default_describer_is_the_ensemble_of_v7_and_the_ground_model():
    from i2p_rec_core.bev import BevConfig
    from i2p_rec_core.model.checkpoint import default_describer_name
    from i2p_rec_core.model.descriptor import weights_hash

    assert DEFAULT_MODEL_PATH == ENSEMBLE and default_describer_name() == str(ENSEMBLE)
    model = load_describer('default')
    assert model.kind == 'ensemble' and model.shares == [0.5, 0.5] and model.dim == 2 * 9216
    assert [weights_hash(m)[:12] for m in model.members] == ['751dff4035f2', '3b8cf2178d0d']
    assert model.windows == (BevConfig(), BevConfig(ground_cut=0.45)) and callable(model.describe_local)
    identity = model.identity()
    assert identity['model_hash'].startswith('f7e30eedba57') and describer_for_map(identity).identity() == identity
    fused = load_describer(FUSED)  # maps of the default before 2026-12-22 still find theirs
    assert describer_for_map(fused.identity()).identity() == fused.identity()


@pytest.mark.skipif(not ENSEMBLE.is_file(), reason=f'{ENSEMBLE} is not shipped in this checkout')
def test_the_default_model_meets_issue_6_kitti_targets(kitti_dir, default_kitti_map, tmp_path):
    """Issue 6's KITTI targets for the shipped default, through build-map + evaluate (SGBM, frustum crop):
    same-time recall@1 at 3 m >= 0.98 and exact same-time scan >= 0.9 (the BEV check on, as by default)."""
    import json

    from i2p_rec_core.jobs.cli import main

    assert main(['evaluate', '--map', str(default_kitti_map), '--kitti-root', str(kitti_dir), '--sequence', '04',
                 '--json', str(tmp_path / 'ev.json'), '--per-query', str(tmp_path / 'q.csv')]) == 0
    r = json.loads((tmp_path / 'ev.json').read_text())
    import csv

    rows = list(csv.DictReader((tmp_path / 'q.csv').open()))  # the same answers, query by query
    assert [int(q['frame']) for q in rows] == list(range(51)) and all(q['refused'] == '' for q in rows)
    assert np.mean([q['correct'] == '1' for q in rows]) == r['recall@1']
    assert np.mean([q['own_scan_rank'] == '1' for q in rows]) == r['exact@1']
    assert np.median([float(q['top1_error_m']) for q in rows]) == pytest.approx(r['top1_error_m']['median'], abs=1e-3)
    print(f"\ndefault model on KITTI 04 (51 frames): recall@1 {r['recall@1']:.3f}, at 3 m {r['recall@1_at_3m']:.3f}, "
          f"exact {r['exact@1']:.3f}, check {r['check']}")
    assert r['describer'] == 'ensemble' and r['check']['applied']
    assert r['recall@1_at_3m'] >= 0.98 and r['exact@1'] >= 0.9
