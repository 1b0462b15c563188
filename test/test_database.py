"""Map database (write / load / validate / atomic) and top-K search (numpy exact vs FAISS)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.errors import ConfigError, DatabaseError
from i2p_rec_core.geometry import quaternion_to_matrix
from i2p_rec_core.map import MAP_VERSION, MapDatabase, write_map
from i2p_rec_core.mapping import MapScan, build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeConfig, TrainingFreeDescriptor
from i2p_rec_core.retrieval.search import build_index, fit_pca, search, squared_norms


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _random_map(n: int = 20, dim: int = 16, seed: int = 0):
    rng = np.random.default_rng(seed)
    desc = _unit(rng.normal(size=(n, dim)))
    q = rng.normal(size=(n, 4))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(q)
    poses[:, :3, 3] = rng.uniform(-100, 100, (n, 3))
    return desc, poses, np.arange(n) * 0.1, np.arange(n) * 3


def _synthetic_scans(n: int, seed: int = 0, fail_at: int | None = None):
    """BEVs of random blobs with poses along a line; raises at ``fail_at`` (an interrupted build)."""
    rng = np.random.default_rng(seed)
    rows, cols = BevConfig().shape
    for i in range(n):
        if i == fail_at:
            msg = 'scan reader died'
            raise RuntimeError(msg)
        bev = np.zeros((rows, cols), np.float32)
        bev[rng.integers(0, rows, 300), rng.integers(0, cols, 300)] = rng.uniform(0.2, 1.0, 300)
        pose = np.eye(4)
        pose[0, 3] = 1.5 * i
        yield MapScan(bev, pose, 0.1 * i, i)


IDENTITY = TrainingFreeDescriptor().identity()


def test_roundtrip_identical(tmp_path):
    desc, poses, stamps, frames = _random_map()
    out = write_map(tmp_path / 'map', desc, poses, stamps, frames, IDENTITY, source={'dataset': 'random'})
    db = MapDatabase.load(out)
    assert np.array_equal(db.descriptors, desc) and db.descriptors.dtype == np.float32
    assert np.array_equal(db.stamps, stamps) and np.array_equal(db.frame_ids, frames)
    assert db.frame_ids.dtype == np.int64 and db.poses.dtype == np.float64
    assert np.allclose(db.poses, poses, atol=1e-12)
    on_disk = np.load(out / 'poses.npy')
    assert np.array_equal(on_disk[:, :3], poses[:, :3, 3]) and np.array_equal(db.positions, on_disk[:, :3])
    assert np.array_equal(db.orientations, on_disk[:, 3:]) and np.all(db.orientations[:, 3] >= 0)
    schema = json.loads((out / 'schema.json').read_text())
    assert schema['version'] == MAP_VERSION and schema['dim'] == 16 and schema['metric'] == 'l2'
    assert schema['descriptor']['kind'] == 'training-free' and schema['bev'] == BevConfig().to_dict()
    assert schema['crop'] == 'frustum' and schema['source'] == {'dataset': 'random'}
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']  # no temporary left behind
    with pytest.raises(DatabaseError, match='already exists'):
        write_map(out, desc, poses, stamps, frames, IDENTITY)
    write_map(out, desc[:5], poses[:5], stamps[:5], frames[:5], IDENTITY, overwrite=True)
    assert len(MapDatabase.load(out)) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']


def test_float16_option(tmp_path):
    desc, poses, stamps, frames = _random_map(dim=64)
    out = write_map(tmp_path / 'm16', desc, poses, stamps, frames, IDENTITY, dtype='float16')
    assert np.load(out / 'descriptors.npy').dtype == np.float16
    db = MapDatabase.load(out)
    assert db.descriptors.dtype == np.float32 and np.allclose(db.descriptors, desc, atol=1e-3)


@pytest.fixture
def good_map(tmp_path) -> Path:
    return write_map(tmp_path / 'map', *_random_map(), IDENTITY)


def _rewrite_schema(path: Path, **changes) -> None:
    schema = json.loads((path / 'schema.json').read_text())
    schema.update(changes)
    (path / 'schema.json').write_text(json.dumps(schema))


def test_truncated_descriptors(good_map):
    f = good_map / 'descriptors.npy'
    f.write_bytes(f.read_bytes()[:-40])
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: .* bytes, the schema says .*truncated'):
        MapDatabase.load(good_map)


def test_corrupted_descriptors(good_map):
    f = good_map / 'descriptors.npy'
    raw = bytearray(f.read_bytes())
    raw[-7] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: sha256 does not match the schema \(corrupted\)'):
        MapDatabase.load(good_map)


def test_garbage_descriptor_file_with_matching_schema(good_map):
    # Someone regenerates the checksum of a non-npy file: the array reader still names the file.
    import hashlib

    f = good_map / 'descriptors.npy'
    data = b'not an npy file at all'
    f.write_bytes(data)
    schema = json.loads((good_map / 'schema.json').read_text())
    schema['files']['descriptors.npy'] = {'bytes': len(data), 'sha256': hashlib.sha256(data).hexdigest()}
    (good_map / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: not a readable \.npy array'):
        MapDatabase.load(good_map)


def test_other_schema_version(good_map):
    _rewrite_schema(good_map, version=MAP_VERSION + 1)
    with pytest.raises(DatabaseError, match=f'map format version {MAP_VERSION + 1}, this code reads version 1'):
        MapDatabase.load(good_map)
    (good_map / 'schema.json').write_text('{broken')
    with pytest.raises(DatabaseError, match='cannot read the map schema'):
        MapDatabase.load(good_map)


def test_nan_map(tmp_path):
    desc, poses, stamps, frames = _random_map()
    desc[3, 2] = np.nan
    with pytest.raises(DatabaseError, match='NaN'):
        write_map(tmp_path / 'nan', desc, poses, stamps, frames, IDENTITY)
    assert not (tmp_path / 'nan').exists()
    # A NaN that reaches the disk anyway (an outside writer, consistent checksums) is caught on load.
    out = write_map(tmp_path / 'ok', *_random_map(), IDENTITY)
    import hashlib
    import io

    bad = np.load(out / 'descriptors.npy')
    bad[3, 2] = np.nan
    buf = io.BytesIO()
    np.save(buf, bad)
    (out / 'descriptors.npy').write_bytes(buf.getvalue())
    schema = json.loads((out / 'schema.json').read_text())
    schema['files']['descriptors.npy'] = {'bytes': len(buf.getvalue()),
                                          'sha256': hashlib.sha256(buf.getvalue()).hexdigest()}
    (out / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: 1 of 20 rows hold NaN or inf'):
        MapDatabase.load(out)


def test_missing_map_and_schema(tmp_path):
    with pytest.raises(DatabaseError, match='no such map directory'):
        MapDatabase.load(tmp_path / 'nowhere')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatabaseError, match='schema.json: missing'):
        MapDatabase.load(tmp_path / 'empty')


def test_interrupted_build_leaves_no_map(tmp_path):
    out = tmp_path / 'map'
    with pytest.raises(RuntimeError, match='scan reader died'):
        build_map(_synthetic_scans(40, fail_at=33), TrainingFreeDescriptor(), out, batch_size=8)
    assert list(tmp_path.iterdir()) == []
    # An interruption while replacing an existing map keeps the old one loadable.
    build_map(_synthetic_scans(10), TrainingFreeDescriptor(), out)
    with pytest.raises(RuntimeError):
        build_map(_synthetic_scans(40, fail_at=20), TrainingFreeDescriptor(), out, overwrite=True)
    assert len(MapDatabase.load(out)) == 10
    assert [p.name for p in tmp_path.iterdir()] == ['map']


def test_build_map_batched_equals_single(tmp_path):
    tf = TrainingFreeDescriptor()
    a = MapDatabase.load(build_map(_synthetic_scans(25), tf, tmp_path / 'a', batch_size=7))
    b = MapDatabase.load(build_map(_synthetic_scans(25), tf, tmp_path / 'b', batch_size=1))
    assert np.array_equal(a.descriptors, b.descriptors)
    assert np.array_equal(a.frame_ids, np.arange(25)) and np.allclose(a.positions[:, 0], 1.5 * np.arange(25))
    with pytest.raises(DatabaseError, match='no map scans'):
        build_map(iter(()), tf, tmp_path / 'c')


def test_describer_mismatch_refused(tmp_path):
    db = MapDatabase.load(build_map(_synthetic_scans(5), TrainingFreeDescriptor(), tmp_path / 'm'))
    db.check_describer(TrainingFreeDescriptor())
    with pytest.raises(DatabaseError, match=r'config: .*size.: 32.* vs .*size.: 16'):
        db.check_describer(TrainingFreeDescriptor(TrainingFreeConfig(size=16)))
    with pytest.raises(DatabaseError, match='bev: .*map vs query'):
        db.check_describer(TrainingFreeDescriptor(bev_config=BevConfig(y_max=40.0, x_min=-20.0, x_max=20.0)))


def test_pca_map(tmp_path):
    out = build_map(_synthetic_scans(40), TrainingFreeDescriptor(), tmp_path / 'pca', pca_dim=8)
    db = MapDatabase.load(out)
    assert db.dim == 8 and db.pca is not None and db.pca.dim_in == 32 * 32
    assert np.allclose(np.linalg.norm(db.descriptors, axis=1), 1.0, atol=1e-5)
    # A query through the stored PCA lands on the map's own descriptor.
    bevs = np.stack([s.bev for s in _synthetic_scans(40)])
    q = db.project_queries(TrainingFreeDescriptor().describe(bevs[[5, 17]]))
    idx, dist = db.search(q, 1)
    assert idx[:, 0].tolist() == [5, 17] and np.all(dist < 1e-3)
    schema = json.loads((out / 'schema.json').read_text())
    assert schema['pca'] == {'dim_in': 1024, 'dim_out': 8, 'whiten': True, 'power': 0.5}
    assert db.pca.power == 0.5
    # A schema's whitening power outside 0..0.5 is named; a map written before the power was recorded loads as full.
    bad = dict(schema, pca={'dim_in': 1024, 'dim_out': 8, 'whiten': True, 'power': 0.7})
    (out / 'schema.json').write_text(json.dumps(bad))
    with pytest.raises(DatabaseError, match="schema field 'pca'"):
        MapDatabase.load(out, verify=False)
    (out / 'schema.json').write_text(json.dumps(dict(schema, pca={'dim_in': 1024, 'dim_out': 8, 'whiten': True})))
    assert MapDatabase.load(out, verify=False).pca.power == 0.5


def test_whiten_map_rewrites_a_plain_map(tmp_path):
    """whiten_map: the same map with its rows through a PCA fitted on them (partly whitened, var^-1/4), every other
    array kept; a whitened map is not whitened again."""
    from i2p_rec_core.map import whiten_map

    scans = list(_synthetic_scans(40))
    out = build_map(scans, TrainingFreeDescriptor(), tmp_path / 'm')
    plain = MapDatabase.load(out)
    desc = np.array(plain.descriptors)
    before = {k: np.array(getattr(plain, k)) for k in ('poses', 'stamps', 'frame_ids', 'bevs')}
    whiten_map(out, 8, 0.25)
    db = MapDatabase.load(out)
    assert db.dim == 8 and db.pca.dim_in == 32 * 32 and db.pca.power == 0.25 and db.schema['pca']['power'] == 0.25
    assert np.allclose(db.descriptors, fit_pca(desc, 8, power=0.25).apply(desc), atol=1e-5)
    assert all(np.array_equal(np.asarray(getattr(db, k)), v) for k, v in before.items())
    q = db.project_queries(TrainingFreeDescriptor().describe(np.stack([s.bev for s in scans])[[3, 30]]))
    assert db.search(q, 1)[0][:, 0].tolist() == [3, 30]
    with pytest.raises(DatabaseError, match='already whitened'):
        whiten_map(out, 8)


def test_auto_whitening_from_1792_rows():
    from i2p_rec_core.mapping import AUTO_WHITEN_POWER, auto_whitening

    assert auto_whitening(1791, 18432) is None and auto_whitening(1792, 18432) == 256
    assert auto_whitening(10**6, 256) is None  # a describer no wider than the whitening keeps its rows
    assert AUTO_WHITEN_POWER == 0.25


def test_auto_whitened_is_what_build_map_does():
    """auto_whitened (paper-table's map in memory): rows and queries through the PCA build-map's default fits on a
    map of 1,792 rows or more, and left as they are below."""
    from i2p_rec_core.mapping import AUTO_WHITEN_POWER, auto_whitened

    rng = np.random.default_rng(4)
    rows, queries = _unit(rng.normal(size=(1792, 300))), _unit(rng.normal(size=(5, 300)))
    m, q = auto_whitened(rows, queries)
    pca = fit_pca(rows, 256, power=AUTO_WHITEN_POWER)
    assert m.shape == (1792, 256) and np.allclose(m, pca.apply(rows), atol=1e-5)
    assert np.allclose(q, pca.apply(queries), atol=1e-5)
    m, q = auto_whitened(rows[:1791], queries)
    assert np.array_equal(m, rows[:1791]) and q is queries


def test_kitti_map_scans(kitti_seq, tmp_path):
    out = build_map(kitti_map_scans(kitti_seq, range(0, 51, 10)), TrainingFreeDescriptor(), tmp_path / 'k',
                    source={'dataset': 'kitti_odometry', 'sequence': '04'})
    db = MapDatabase.load(out)
    assert db.frame_ids.tolist() == [0, 10, 20, 30, 40, 50]
    assert np.allclose(db.poses, kitti_seq.poses[::10], atol=1e-6)
    assert np.allclose(db.stamps, kitti_seq.times[::10])


# Search ---------------------------------------------------------------------------------------------------

def test_search_hand_computed():
    db = np.array([[1, 0], [0, 1], [-1, 0], [0.6, 0.8]], np.float32)
    idx, dist = search(np.array([[1, 0]], np.float32), db, 3)
    assert idx.tolist() == [[0, 3, 1]]
    assert np.allclose(dist, [[0.0, np.sqrt(0.4**2 + 0.8**2), np.sqrt(2)]], atol=1e-6)
    # k > N clamps; ties go to the lower index (rows 0 and 2 are both sqrt(2) from (0, 1)).
    idx, dist = search(np.array([[0, 1]], np.float32), db, 10)
    assert idx.shape == (1, 4) and idx[0].tolist() == [1, 3, 0, 2]
    assert dist[0, 2] == pytest.approx(dist[0, 3])
    # Exact ties at the k-th place: the lower indices win, whatever argpartition picked.
    tied = np.tile(np.array([[0.0, 1.0]], np.float32), (9, 1))
    idx, _ = search(np.array([[1.0, 0.0]], np.float32), tied, 4)
    assert idx.tolist() == [[0, 1, 2, 3]]
    with pytest.raises(ConfigError, match='k must be >= 1'):
        search(db, db, 0)
    with pytest.raises(ConfigError, match=r'queries must be \[n, 2\]'):
        search(np.ones((1, 3), np.float32), db, 1)
    # Norms kept by the caller give the same answer; wrong-sized ones are refused.
    q = np.array([[0.3, 0.9], [1.0, 0.0]], np.float32)
    kept = search(q, db, 4, database_sq=squared_norms(db))
    assert np.array_equal(kept[0], search(q, db, 4)[0]) and np.array_equal(kept[1], search(q, db, 4)[1])
    assert squared_norms(db).tolist() == pytest.approx([1, 1, 1, 1])
    with pytest.raises(ConfigError, match='database_sq'):
        search(q, db, 1, database_sq=np.ones(3, np.float32))


@pytest.mark.parametrize('kind', ['flat', 'ivf', 'hnsw'])
def test_search_faiss_agrees_with_numpy(kind):
    rng = np.random.default_rng(1)
    db = _unit(rng.normal(size=(3000, 32)))
    q = _unit(db[rng.integers(0, 3000, 50)] + 0.05 * rng.normal(size=(50, 32)))
    ei, ed = search(q, db, 10)
    index = build_index(db, kind, nlist=32, nprobe=32)  # IVF probing every cell is exact
    fi, fd = search(q, None, 10, index=index)
    assert fi.dtype == np.int64 and fd.dtype == np.float32 and fi.shape == (50, 10)
    if kind == 'hnsw':
        assert np.mean([len(set(a) & set(b)) / 10 for a, b in zip(ei, fi)]) > 0.95
    else:
        assert np.array_equal(ei, fi)
        assert np.allclose(ed, fd, atol=1e-4)


def test_pca_fit_properties():
    rng = np.random.default_rng(2)
    x = _unit(rng.normal(size=(500, 24)) * np.linspace(3, 0.1, 24))
    pca = fit_pca(x, 6)
    y = (x - pca.mean) @ pca.projection
    cov = np.cov(y.T)
    assert np.allclose(cov, np.eye(6), atol=1e-3)  # whitened: unit variance, uncorrelated
    assert np.allclose(np.linalg.norm(pca.apply(x), axis=1), 1.0, atol=1e-5)
    plain = fit_pca(x, 6, whiten=False)
    var = np.var((x - plain.mean) @ plain.projection, axis=0, ddof=1)
    part = fit_pca(x, 6, power=0.25)  # partial: each axis scaled by var^-1/4, so its variance becomes var^(1/2)
    assert np.allclose(np.cov(((x - part.mean) @ part.projection).T), np.diag(np.sqrt(var)), atol=1e-3)
    assert part.power == 0.25 and plain.power == 0.0 and pca.power == 0.5
    with pytest.raises(ConfigError, match='whitening power'):
        fit_pca(x, 6, power=0.75)
    small = fit_pca(x[:10], 6, whiten=False)  # SVD branch (N <= D)
    assert small.dim_out == 6 and not small.whiten
    with pytest.raises(ConfigError, match='PCA to 30 dimensions'):
        fit_pca(x, 30)
