"""ResNet-34 (torchvision names), NetVLAD, DescriptorNet, checkpoints, the training-free describer."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.errors import ConfigError, DatabaseError, ModelError
from i2p_rec_core.localizer import FrameGate, Localizer, Query
from i2p_rec_core.map import MapDatabase, write_map
from i2p_rec_core.mapping import build_map
from i2p_rec_core.model import (
    CHECKPOINT_VERSION,
    DescriptorNet,
    ModelConfig,
    NetVLAD,
    TrainingFreeConfig,
    TrainingFreeDescriptor,
    load_checkpoint,
    load_describer,
    resnet34,
    save_checkpoint,
)
from i2p_rec_core.model.checkpoint import describer_for_map
from i2p_rec_core.model.descriptor import weights_hash

torch.set_num_threads(2)


def torchvision_resnet34_state_dict() -> dict[str, torch.Tensor]:
    """Keys and shapes of torchvision's ``resnet34().state_dict()``, written out from its architecture.

    BasicBlock stages of (3, 4, 6, 3) blocks with (64, 128, 256, 512) planes; the first block of
    layer2..4 has ``downsample.0`` (1x1 conv) + ``downsample.1`` (BN); every BN has weight, bias,
    running_mean, running_var and num_batches_tracked; ``fc`` is 512 -> 1000.
    """
    g = torch.Generator().manual_seed(0)
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int) -> None:
        sd[f'{prefix}.weight'] = torch.rand(c, generator=g) + 0.5
        sd[f'{prefix}.bias'] = torch.randn(c, generator=g) * 0.1
        sd[f'{prefix}.running_mean'] = torch.randn(c, generator=g) * 0.1
        sd[f'{prefix}.running_var'] = torch.rand(c, generator=g) + 0.5
        sd[f'{prefix}.num_batches_tracked'] = torch.tensor(1000)

    sd['conv1.weight'] = torch.randn(64, 3, 7, 7, generator=g) * 0.05
    bn('bn1', 64)
    in_planes = 64
    for stage, (planes, blocks) in enumerate(zip((64, 128, 256, 512), (3, 4, 6, 3)), 1):
        for b in range(blocks):
            p = f'layer{stage}.{b}'
            sd[f'{p}.conv1.weight'] = torch.randn(planes, in_planes if b == 0 else planes, 3, 3, generator=g) * 0.05
            bn(f'{p}.bn1', planes)
            sd[f'{p}.conv2.weight'] = torch.randn(planes, planes, 3, 3, generator=g) * 0.05
            bn(f'{p}.bn2', planes)
            if b == 0 and stage > 1:
                sd[f'{p}.downsample.0.weight'] = torch.randn(planes, in_planes, 1, 1, generator=g) * 0.05
                bn(f'{p}.downsample.1', planes)
        in_planes = planes
    sd['fc.weight'] = torch.randn(1000, 512, generator=g) * 0.01
    sd['fc.bias'] = torch.zeros(1000)
    return sd


@pytest.fixture(scope='module')
def tv_state_dict():
    return torchvision_resnet34_state_dict()


def test_resnet_loads_torchvision_state_dict_strict(tv_state_dict):
    full = resnet34(in_channels=3, truncate=None)
    full.load_state_dict(tv_state_dict, strict=True)
    own = full.state_dict()
    assert list(own) == list(tv_state_dict)  # same names, same order
    # torchvision documents 21,797,672 parameters for resnet34.
    assert sum(p.numel() for p in full.parameters()) == 21_797_672
    full.eval()
    assert full(torch.rand(1, 3, 64, 64)).shape == (1, 1000)


def test_resnet_truncated_and_one_channel(tv_state_dict):
    x = torch.rand(2, 1, 125, 125)
    for stage, (c, side) in {'layer1': (64, 32), 'layer2': (128, 16), 'layer3': (256, 8), 'layer4': (512, 4)}.items():
        net = resnet34(in_channels=1, truncate=stage).eval()
        assert net.out_channels == c and net(x).shape == (2, c, side, side)
    net = resnet34(in_channels=1, truncate='layer2')
    assert not hasattr(net, 'layer3') and not hasattr(net, 'fc')
    net.load_torchvision(tv_state_dict)
    sd = net.state_dict()
    assert torch.equal(sd['layer2.3.bn2.running_var'], tv_state_dict['layer2.3.bn2.running_var'])
    # 1-channel conv1 = sum of the RGB filters: a grey image responds as the same RGB-equal image would.
    assert torch.allclose(sd['conv1.weight'], tv_state_dict['conv1.weight'].sum(1, keepdim=True))
    full = resnet34(in_channels=3, truncate='layer2')
    full.load_torchvision(tv_state_dict)
    net.eval()
    full.eval()
    grey = torch.rand(1, 1, 96, 96)
    assert torch.allclose(net(grey), full(grey.expand(-1, 3, -1, -1)), rtol=1e-4, atol=1e-4)
    bad = dict(tv_state_dict)
    bad['layer1.0.conv1.weight'] = torch.zeros(64, 64, 5, 5)
    with pytest.raises(ModelError, match='does not fit'):
        net.load_torchvision(bad)
    with pytest.raises(ModelError, match='lacks'):
        net.load_torchvision({k: v for k, v in tv_state_dict.items() if not k.startswith('layer2.3')})
    with pytest.raises(ModelError, match='truncation must be one of'):
        resnet34(truncate='layer5')


def test_netvlad_normalised_shape_and_permutation_invariant():
    torch.manual_seed(0)
    vlad = NetVLAD(num_clusters=8, dim=16).eval()
    x = torch.randn(3, 16, 5, 7)
    out = vlad(x)
    assert out.shape == (3, 8 * 16) and vlad.out_dim == 128
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-6)
    # Shuffle the 35 positions of every feature map: the descriptor does not change.
    perm = torch.randperm(35)
    shuffled = x.flatten(2)[:, :, perm].reshape(3, 16, 5, 7)
    assert torch.allclose(vlad(shuffled), out, atol=1e-6)
    # ... nor does a reshape of the grid (5x7 -> 7x5): only the set of features counts.
    assert torch.allclose(vlad(x.flatten(2).reshape(3, 16, 7, 5)), out, atol=1e-6)
    with pytest.raises(ModelError, match='expects 16 feature channels'):
        vlad(torch.randn(1, 8, 2, 2))


def test_netvlad_kmeans_init_sets_centres():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(4, 8)) * 4
    feats = np.concatenate([c + 0.05 * rng.normal(size=(200, 8)) for c in true]).astype(np.float32)
    vlad = NetVLAD(num_clusters=4, dim=8)
    before = vlad.centroids.detach().clone()
    vlad.init_centroids(feats)
    c = vlad.centroids.detach().numpy()
    assert not torch.equal(vlad.centroids.detach(), before)
    # Each centre sits on one of the (normalised) true clusters.
    unit = true / np.linalg.norm(true, axis=1, keepdims=True)
    d = np.linalg.norm(c[:, None] - unit[None], axis=2)
    assert sorted(np.argmin(d, axis=1).tolist()) == [0, 1, 2, 3] and d.min(axis=1).max() < 0.05
    # Assignment conv follows the centres: weight 2 alpha c, bias -alpha |c|^2.
    w = vlad.conv.weight.detach()[:, :, 0, 0]
    alpha = float(w[0, 0] / (2 * c[0, 0]))
    assert torch.allclose(vlad.conv.bias.detach(), torch.from_numpy(-alpha * (c * c).sum(1)), rtol=1e-4)
    # Features of one cluster are assigned (almost only) to its centre.
    x = torch.from_numpy(feats[:200].T.copy()).reshape(1, 8, 200, 1)
    with torch.no_grad():
        a = torch.softmax(vlad.conv(torch.nn.functional.normalize(x, dim=1)), dim=1)
    assert float(a.max(dim=1).values.mean()) > 0.9
    with pytest.raises(ModelError, match='at least 4 local features'):
        vlad.init_centroids(feats[:3])


@pytest.fixture(scope='module')
def bevs():
    rng = np.random.default_rng(3)
    b = np.zeros((12, 125, 125), np.float32)
    for img in b:
        img[rng.integers(0, 125, 400), rng.integers(0, 125, 400)] = rng.uniform(0.2, 1, 400)
    return b


@pytest.fixture(scope='module')
def net(bevs):
    torch.manual_seed(0)
    model = DescriptorNet()
    model.init_netvlad(bevs[:6], per_image=40)
    return model


def test_descriptor_net_shapes(net, bevs):
    assert net.dim == 64 * 128 == ModelConfig().dim
    out = net(torch.from_numpy(bevs[:2, None]))
    assert out.shape == (2, 8192) and torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    net.train()
    d = net.describe(bevs)
    assert net.training  # describe restores the mode
    net.eval()
    assert d.dtype == np.float32 and d.shape == (12, 8192)
    assert np.allclose(d, net.describe(bevs, batch_size=5), atol=1e-6)
    with pytest.raises(ConfigError, match=r'BEV images must be \[B, 125, 125\]'):
        net.describe(np.zeros((1, 100, 100), np.float32))
    three = DescriptorNet(ModelConfig(in_channels=3, truncate='layer3', num_clusters=16))
    assert three.dim == 16 * 256 and three.describe(bevs[:1]).shape == (1, 4096)
    ident = net.identity()
    assert ident['kind'] == 'netvlad' and ident['config'] == ModelConfig().to_dict()
    assert ident['bev'] == BevConfig().to_dict() and len(ident['model_hash']) == 64


def test_coordconv_option_fine_tunes_from_the_plain_net(net, bevs, tmp_path):
    from i2p_rec_core.model.descriptor import coordinate_planes

    # Off (the default): the original architecture, config dict and weights hash.
    assert 'coords' not in ModelConfig().to_dict() and ModelConfig.from_dict(ModelConfig().to_dict()) == ModelConfig()
    on = ModelConfig(coords=True)
    assert on.to_dict()['coords'] is True and ModelConfig.from_dict(on.to_dict()) == on and on.dim == 8192
    planes = coordinate_planes(2, 3, 5)
    assert planes.shape == (2, 2, 3, 5)
    assert planes[0, 0, :, 0].tolist() == [-1.0, 0.0, 1.0] and planes[1, 1, 0].tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    coord = DescriptorNet(on)
    assert coord.backbone.conv1.weight.shape[1] == 3
    coord.load_from(net)
    # zero weights on the coordinate planes: the same descriptors as the network it started from
    np.testing.assert_allclose(coord.describe(bevs[:3]), net.describe(bevs[:3]), atol=1e-5)
    assert weights_hash(coord) != weights_hash(net) and coord.identity()['config'] == on.to_dict()
    with torch.no_grad():
        coord.backbone.conv1.weight[:, 1:] = 0.1  # now position matters
    assert not np.allclose(coord.describe(bevs[:1]), net.describe(bevs[:1]), atol=1e-3)
    path = save_checkpoint(tmp_path / 'c.pt', coord)
    back, _ = load_checkpoint(path)
    assert back.config == on and np.array_equal(back.describe(bevs[:2]), coord.describe(bevs[:2]))
    with pytest.raises(ModelError, match='cannot start'):
        DescriptorNet(ModelConfig(num_clusters=16)).load_from(net)
    with pytest.raises(ModelError, match='coords must be true or false'):
        ModelConfig(coords=1)


def test_area_matrix_is_cv2_inter_area():
    import cv2

    from i2p_rec_core.model.descriptor import area_matrix

    rng = np.random.default_rng(4)
    for rows, cols, out in ((125, 125, 32), (125, 125, 16), (10, 6, 5), (8, 8, 8)):
        img = rng.random((rows, cols)).astype(np.float32)
        want = cv2.resize(img, (out, out), interpolation=cv2.INTER_AREA)
        got = area_matrix(rows, out) @ img.astype(np.float64) @ area_matrix(cols, out).T
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f'{rows}x{cols} -> {out}')
    np.testing.assert_allclose(area_matrix(125, 32).sum(1), 1.0)  # each output a mean
    with pytest.raises(ModelError, match='finer'):
        area_matrix(8, 9)


def test_grid_fusion_option(net, bevs, tmp_path):
    """The fused descriptor: the training-free grid and NetVLAD, cosine = w cos(grid) + (1-w) cos(NetVLAD)."""
    assert 'grid' not in ModelConfig().to_dict() and 'grid_weight' not in ModelConfig().to_dict()
    on = ModelConfig(grid=32, grid_weight=0.8)
    assert on.dim == 8192 + 1024 and on.to_dict()['grid'] == 32 and ModelConfig.from_dict(on.to_dict()) == on
    fused = DescriptorNet(on)
    fused.load_from(net)
    assert fused.state_dict().keys() == net.state_dict().keys()  # the grid holds no weights
    d = fused.describe(bevs)
    g, v = TrainingFreeDescriptor().describe(bevs), net.describe(bevs)
    assert d.shape == (len(bevs), 9216)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(d[:, :1024] / np.sqrt(0.8), g, atol=1e-5)
    np.testing.assert_allclose(d @ d.T, 0.8 * (g @ g.T) + 0.2 * (v @ v.T), atol=1e-5)
    # an empty BEV: a zero grid part, the network part as usual
    empty = fused.describe(np.zeros((1, 125, 125), np.float32))
    assert not empty[0, :1024].any() and np.isfinite(empty).all()
    # its own hash (the weights are the plain net's), kept through a checkpoint
    assert weights_hash(fused) != weights_hash(net)
    assert weights_hash(DescriptorNet(ModelConfig(grid=32, grid_weight=0.7))) != weights_hash(
        DescriptorNet(ModelConfig(grid=32, grid_weight=0.8)))
    back, _ = load_checkpoint(save_checkpoint(tmp_path / 'f.pt', fused))
    assert back.config == on and weights_hash(back) == weights_hash(fused)
    assert np.array_equal(back.describe(bevs[:2]), d[:2])
    bad_configs = (({'grid': 1, 'grid_weight': 0.5}, 'grid must be 0'), ({'grid': 32, 'grid_weight': 1.0}, r'\(0, 1\)'),
                   ({'grid_weight': 0.5}, 'needs a grid'), ({'grid': 32, 'grid_weight': float('nan')}, 'number'),
                   ({'grid': True, 'grid_weight': 0.5}, 'grid must be 0'))
    for bad, match in bad_configs:
        with pytest.raises(ModelError, match=match):
            ModelConfig(**bad)
    with pytest.raises(ModelError, match='finer'):
        DescriptorNet(ModelConfig(grid=200, grid_weight=0.5))


def test_checkpoint_roundtrip(net, bevs, tmp_path):
    path = save_checkpoint(tmp_path / 'm.pt', net, extra={'epoch': 3, 'recall': [0.5, 0.75], 'note': 'x'})
    model, extra = load_checkpoint(path)
    assert extra == {'epoch': 3, 'recall': [0.5, 0.75], 'note': 'x'}
    assert not model.training and weights_hash(model) == weights_hash(net)
    assert np.array_equal(model.describe(bevs), net.describe(bevs))
    assert load_describer(path).identity() == net.identity()
    assert [p.name for p in tmp_path.iterdir()] == ['m.pt']  # atomic: no temporary left
    with pytest.raises(ModelError, match='extra must hold plain values'):
        save_checkpoint(tmp_path / 'bad.pt', net, extra={'obj': object()})
    assert not (tmp_path / 'bad.pt').exists()


def _payload(path):
    return torch.load(path, weights_only=True)


def _resave(payload, path):
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())


def test_checkpoint_mismatches(net, tmp_path):
    path = save_checkpoint(tmp_path / 'm.pt', net)
    p = _payload(path)
    p['version'] = CHECKPOINT_VERSION + 1
    _resave(p, tmp_path / 'v.pt')
    with pytest.raises(ModelError, match=f'version {CHECKPOINT_VERSION + 1}, this code reads {CHECKPOINT_VERSION}'):
        load_checkpoint(tmp_path / 'v.pt')
    with pytest.raises(ModelError, match=r"architecture ModelConfig\(.*truncate='layer2'.*\) does not match "
                                         r"the expected ModelConfig\(.*truncate='layer3'"):
        load_checkpoint(path, expect_arch=ModelConfig(truncate='layer3'))
    with pytest.raises(ModelError, match=r'BEV config BevConfig\(.*cell=0.4.*\) does not match .*cell=0.5'):
        load_checkpoint(path, expect_bev=BevConfig(cell=0.5))
    p = _payload(path)
    p['config']['truncate'] = 'layer3'  # weights of layer2, architecture of layer3
    _resave(p, tmp_path / 'a.pt')
    with pytest.raises(ModelError, match='weights do not fit architecture'):
        load_checkpoint(tmp_path / 'a.pt')
    (tmp_path / 't.pt').write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ModelError, match='t.pt: not a readable descriptor checkpoint'):
        load_checkpoint(tmp_path / 't.pt')
    _resave({'state_dict': {}}, tmp_path / 'f.pt')
    with pytest.raises(ModelError, match='not an i2p_rec descriptor checkpoint'):
        load_checkpoint(tmp_path / 'f.pt')
    p = _payload(path)
    p['state_dict']['netvlad.centroids'][0, 0] = float('nan')
    _resave(p, tmp_path / 'n.pt')
    with pytest.raises(ModelError, match='netvlad.centroids holds NaN'):
        load_checkpoint(tmp_path / 'n.pt')


def test_map_of_a_network_and_its_refusals(net, bevs, tmp_path):
    from i2p_rec_core.mapping import MapScan

    ckpt = save_checkpoint(tmp_path / 'm.pt', net)
    scans = [MapScan(b, np.eye(4), float(i), i) for i, b in enumerate(bevs)]
    out = build_map(scans, load_describer(ckpt), tmp_path / 'map', batch_size=5)
    db = MapDatabase.load(out)
    assert db.kind == 'netvlad' and db.dim == 8192
    # hand-made BEVs of 400 scattered cells: no refusal of sparse BEVs here
    loc = Localizer.from_paths(out, ckpt, top_k=3, gate=FrameGate(min_bev_cells=0))
    r = loc.localize(Query.from_bev(bevs[4]))
    assert r.candidates[0].index == 4 and r.candidates[0].distance < 1e-3
    # Another network (other weights) is refused, naming the two hashes.
    torch.manual_seed(1)
    other = save_checkpoint(tmp_path / 'o.pt', DescriptorNet())
    with pytest.raises(DatabaseError, match=r'another describer than the query model \(model_hash: \w{12} vs \w{12}'):
        Localizer.from_paths(out, other)
    with pytest.raises(DatabaseError, match='kind: netvlad vs training-free'):
        Localizer.from_paths(out, 'training-free')
    # With no model named, a NetVLAD map whose weights are not a shipped model asks for its checkpoint.
    with pytest.raises(ModelError, match='not one of the shipped models.*pass its checkpoint'):
        describer_for_map(db.describer_identity)


def test_training_free_describer(bevs, tmp_path):
    tf = TrainingFreeDescriptor()
    d = tf.describe(bevs)
    assert d.shape == (12, 1024) and d.dtype == np.float32 and tf.dim == 1024
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5) and np.allclose(d.mean(axis=1), 0.0, atol=1e-6)
    assert np.array_equal(d, tf.describe(bevs))  # deterministic
    assert np.array_equal(tf.describe(np.zeros((125, 125), np.float32)), np.zeros((1, 1024), np.float32))
    # Scaling a BEV changes nothing: only where the structure is counts.
    assert np.allclose(tf.describe(bevs[:2] * 0.5), d[:2], atol=1e-6)
    assert TrainingFreeDescriptor.from_identity(tf.identity()).identity() == tf.identity()
    assert TrainingFreeDescriptor(TrainingFreeConfig(16)).describe(bevs).shape == (12, 256)
    with pytest.raises(ConfigError, match='integer >= 2'):
        TrainingFreeConfig(size=1)
    bad = tf.identity()
    bad['config']['version'] = 99
    with pytest.raises(ConfigError, match='version 99'):
        TrainingFreeDescriptor.from_identity(bad)
    assert load_describer('training-free').identity() == tf.identity()
    # The map's recorded training-free describer is what from_paths rebuilds.
    out = write_map(tmp_path / 'm', d, np.tile(np.eye(4), (12, 1, 1)), np.arange(12.0), np.arange(12), tf.identity())
    loc = Localizer.from_paths(out)
    assert loc.describer.identity() == tf.identity()
