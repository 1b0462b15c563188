"""The BEV check (i2p_rec_core.retrieval.check) on hand-made BEVs and maps."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.errors import ConfigError, DatabaseError
from i2p_rec_core.map import MapDatabase, quantize_bevs, write_map
from i2p_rec_core.mapping import build_map
from i2p_rec_core.model import TrainingFreeDescriptor
from i2p_rec_core.retrieval.check import VerifyConfig, bev_features, verify_ranking


def _bevs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((n, 125, 125)) ** 4).astype(np.float32)


def test_config_is_validated():
    assert VerifyConfig().enabled and not VerifyConfig(k=1).enabled and not VerifyConfig(k=0).enabled
    for bad in ({'k': -1}, {'k': 2.5}, {'k': True}, {'radius_m': -1.0}, {'radius_m': float('nan')}):
        with pytest.raises(ConfigError):
            VerifyConfig(**bad)


def test_features_are_scale_free_and_empty_stays_zero():
    b = _bevs(3)
    b[2] = 0
    f = bev_features(b)
    assert f.shape == (3, 125 * 125) and np.allclose(np.linalg.norm(f[:2], axis=1), 1) and not f[2].any()
    assert np.allclose(bev_features(quantize_bevs(b)) @ f[0], f @ f[0], atol=1e-3)
    q = quantize_bevs(np.array([[[-0.5, 0.0, 0.5, 1.0, 2.0]]]))
    assert q.dtype == np.uint8 and q.tolist() == [[[0, 0, 128, 255, 255]]]


def test_check_reorders_only_near_the_top1():
    m = _bevs(6)
    # Map rows 0..5 on a line, 1 m apart, except row 5 far away.
    xyz = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [100, 0, 0]], dtype=float)
    q = m[[2, 5]] + 0.05 * _bevs(2, seed=1)  # query 0 looks like row 2, query 1 like row 5
    ranked = np.array([[0, 5, 2, 1, -1], [0, 1, 5, 3, 4]])
    out, scores = verify_ranking(ranked, q, quantize_bevs(m), xyz, VerifyConfig(k=4, radius_m=2.5))
    # Query 0: rows 0, 2, 1 are within 2.5 m of row 0 and get its slots 0, 2, 3 best first; row 5 stays.
    assert out[0].tolist()[:4] == [2, 5, out[0, 2], out[0, 3]] and set(out[0, 2:4]) == {0, 1}
    assert out[0, 4] == -1 and np.isnan(scores[0, 1]) and np.isnan(scores[0, 4])
    assert scores[0, 0] > 0.9 > scores[0, 2] >= scores[0, 3]
    # Query 1: row 5 is 100 m away from the top-1, so the check cannot pick it; row 4 is beyond k.
    assert out[1, 2] == 5 and 5 not in out[1, [0, 1, 3]] and out[1, 4] == 4 and np.isnan(scores[1, 4])
    # Off: the ranking comes back unchanged.
    same, s = verify_ranking(ranked, q, m, xyz, VerifyConfig(k=0))
    assert np.array_equal(same, ranked) and np.isnan(s).all()


def test_check_rejects_misfits():
    m, xyz = _bevs(3), np.zeros((3, 3))
    with pytest.raises(ConfigError, match='does not fit'):
        verify_ranking(np.zeros((2, 3), int), m[:1], m, xyz)
    with pytest.raises(ConfigError, match='differ in shape'):
        verify_ranking(np.zeros((1, 3), int), m[:1, :10], m, xyz)


def test_map_stores_bevs(tmp_path):
    from i2p_rec_core.mapping import MapScan

    bevs = _bevs(4)
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    poses[:, 0, 3] = np.arange(4)
    scans = [MapScan(b, p, float(i), i) for i, (b, p) in enumerate(zip(bevs, poses))]
    tf = TrainingFreeDescriptor()
    db = MapDatabase.load(build_map(scans, tf, tmp_path / 'with'))
    assert db.schema['bevs'] and db.bevs.dtype == np.uint8 and np.array_equal(db.bevs, quantize_bevs(bevs))
    plain = MapDatabase.load(build_map(scans, tf, tmp_path / 'without', store_bevs=False))
    assert plain.bevs is None and not plain.schema['bevs'] and not (tmp_path / 'without' / 'bevs.npy').exists()
    with pytest.raises(DatabaseError, match=r'map BEVs are \[3, 125, 125\]'):
        write_map(tmp_path / 'bad', tf.describe(bevs), poses, np.arange(4.0), np.arange(4), tf.identity(),
                  bevs=bevs[:3])


def test_bad_bevs_file_is_named(tmp_path):
    import json

    from i2p_rec_core.mapping import MapScan

    bevs = _bevs(2)
    scans = [MapScan(b, np.eye(4), float(i), i) for i, b in enumerate(bevs)]
    out = build_map(scans, TrainingFreeDescriptor(), tmp_path / 'm')
    # A float file of the right size and checksum still is not the uint8 array the schema promises.
    data = np.zeros((2, 125, 125), np.float32)
    np.save(out / 'bevs.npy', data)
    schema = json.loads((out / 'schema.json').read_text())
    import hashlib

    raw = (out / 'bevs.npy').read_bytes()
    schema['files']['bevs.npy'] = {'bytes': len(raw), 'sha256': hashlib.sha256(raw).hexdigest()}
    (out / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match=r'bevs\.npy: expected uint8 \[2, 125, 125\], got float32'):
        MapDatabase.load(out)
    (out / 'bevs.npy').unlink()
    with pytest.raises(DatabaseError, match=r'bevs\.npy: missing'):
        MapDatabase.load(out)
