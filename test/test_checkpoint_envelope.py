"""One checkpoint envelope (i2p_rec_core.io) for descriptor, mono depth and PointNetVLAD files; version-1 files load."""

from __future__ import annotations

import pytest
import torch

from i2p_rec_core.depth.learned import (
    DEFAULT_DEPTH_MODEL,
    MonoDepthConfig,
    MonoDepthNet,
    load_mono_depth,
    mono_weights_hash,
    save_mono_depth,
)
from i2p_rec_core.errors import ModelError
from i2p_rec_core.io import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint
from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, load_checkpoint, save_checkpoint
from i2p_rec_core.model.descriptor import DescriptorNet, ModelConfig, weights_hash
from i2p_rec_core.model.pointnetvlad import PointNetVLAD, PointNetVLADConfig, load_pointnetvlad, save_pointnetvlad

SMALL_DEPTH = {'width': 8, 'decoder': (4, 8, 8, 16, 16), 'height': 64}
DATA = DEFAULT_MODEL_PATH.parent


def _models():
    torch.manual_seed(0)
    return {'descriptor': DescriptorNet(ModelConfig(truncate='layer2', num_clusters=8)),
            'mono_depth': MonoDepthNet(MonoDepthConfig(**SMALL_DEPTH)),
            'pointnetvlad': PointNetVLAD(PointNetVLADConfig(mlp=(8, 16), num_clusters=4, num_points=64))}


SAVE = {'descriptor': save_checkpoint, 'mono_depth': save_mono_depth, 'pointnetvlad': save_pointnetvlad}
LOAD = {'descriptor': lambda p: load_checkpoint(p), 'mono_depth': load_mono_depth, 'pointnetvlad': load_pointnetvlad}


def _state_equal(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize('kind', ['descriptor', 'mono_depth', 'pointnetvlad'])
def test_every_model_file_is_the_envelope(kind, tmp_path):
    model = _models()[kind]
    path = tmp_path / f'{kind}.pt'
    SAVE[kind](path, model, {'epoch': 2})
    payload = torch.load(path, weights_only=True)
    assert (payload['format'], payload['version'], payload['kind']) == (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, kind)
    assert set(payload) == {'format', 'version', 'kind', 'config', 'bev', 'state_dict', 'extra'}
    assert (payload['bev'] is None) == (kind == 'mono_depth')
    loaded, extra = LOAD[kind](path)
    assert extra == {'epoch': 2} and _state_equal(loaded, model) and not loaded.training
    # another kind's file is refused by name, whatever loader reads it
    for other in {'descriptor', 'mono_depth', 'pointnetvlad'} - {kind}:
        with pytest.raises(ModelError, match=f"it holds a '{kind}' model"):
            LOAD[other](path)


def _legacy(kind: str, model) -> dict:
    """The version-1 layout of each kind, as the files of that version were written."""
    state = model.state_dict()
    if kind == 'descriptor':
        return {'format': 'i2p_rec_descriptor', 'version': 1, 'arch': model.config.to_dict(),
                'bev': model.bev_config.to_dict(), 'state_dict': state, 'extra': {'old': True}}
    if kind == 'mono_depth':
        return {'format': 'i2p_rec.mono_depth', 'version': 1, 'config': model.config.to_dict(), 'state_dict': state,
                'extra': {'old': True}}
    from dataclasses import asdict

    return {'format': 1, 'kind': 'pointnetvlad', 'config': asdict(model.config), 'bev': model.bev_config.to_dict(),
            'state_dict': state, 'extra': {'old': True}}


@pytest.mark.parametrize('kind', ['descriptor', 'mono_depth', 'pointnetvlad'])
def test_version_1_files_still_load(kind, tmp_path):
    model = _models()[kind]
    path = tmp_path / 'v1.pt'
    torch.save(_legacy(kind, model), path)
    loaded, extra = LOAD[kind](path)
    assert extra == {'old': True} and _state_equal(loaded, model)
    bad = _legacy(kind, model)
    if kind != 'pointnetvlad':
        bad['version'] = 7
        torch.save(bad, path)
        with pytest.raises(ModelError, match='checkpoint format version 7'):
            LOAD[kind](path)


def test_shipped_files_load_and_keep_their_weights_hashes(tmp_path):
    """The shipped files are version-1 files; saved again in the envelope their weights hash is unchanged."""
    shipped = {'i2p_fused_bev.pt': 'descriptor', 'i2p_synth_bev.pt': 'descriptor', 'i2p_mono_bev.pt': 'descriptor',
               'i2p_mono_fused_bev.pt': 'descriptor', 'pointnetvlad_synth.pt': 'pointnetvlad',
               'default_depth.pt': 'mono_depth', 'i2p_ground_bev.pt': 'descriptor', 'i2p_ensemble_bev.pt': 'ensemble'}
    assert {p.name for p in DATA.glob('*.pt')} == set(shipped)
    for name, kind in shipped.items():
        ck = read_checkpoint(DATA / name, kind)
        assert ck.kind == kind and (ck.state_dict or kind == 'ensemble')  # an ensemble names its members' files
    model, extra = load_checkpoint(DATA / 'i2p_fused_bev.pt')
    save_checkpoint(tmp_path / 'again.pt', model, extra)
    again, _ = load_checkpoint(tmp_path / 'again.pt')
    assert weights_hash(again) == weights_hash(model) and weights_hash(model).startswith('751dff4035f2')
    depth, extra = load_mono_depth(DEFAULT_DEPTH_MODEL)
    save_mono_depth(tmp_path / 'depth.pt', depth, extra)
    assert mono_weights_hash(load_mono_depth(tmp_path / 'depth.pt')[0]) == mono_weights_hash(depth)
    assert mono_weights_hash(depth).startswith('555a410a9bb9')
    points, _ = load_pointnetvlad(DATA / 'pointnetvlad_synth.pt')
    assert weights_hash(points).startswith('1405530da243')


def test_bad_envelopes_are_refused_with_the_file_named(tmp_path):
    model = _models()['descriptor']
    path = save_checkpoint(tmp_path / 'm.pt', model)
    payload = torch.load(path, weights_only=True)
    for field, value, match in [('state_dict', {'w': 1.0}, r'state_dict holds non-tensor values \(w\)'),
                                ('extra', [1], "checkpoint field 'extra' missing or of the wrong type"),
                                ('bev', None, "checkpoint field 'bev' missing"),
                                ('kind', 'other', "it holds a 'other' model")]:
        torch.save({**payload, field: value}, tmp_path / 'bad.pt')
        with pytest.raises(ModelError, match=f'bad.pt: .*{match}'):
            load_checkpoint(tmp_path / 'bad.pt')
    with pytest.raises(ModelError, match='no such descriptor model file'):
        read_checkpoint(tmp_path / 'missing.pt', 'descriptor')
