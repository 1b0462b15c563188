"""Large maps: the persisted FAISS index, memory-mapped rows with a cheap load check, map-verify, map-merge."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from i2p_rec_core import map as map_module
from i2p_rec_core.errors import ConfigError, DatabaseError
from i2p_rec_core.geometry import quaternion_to_matrix
from i2p_rec_core.jobs.cli import main as cli_main
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.map import MapDatabase, add_index, merge_maps, remove_index, verify_map, write_map
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeConfig, TrainingFreeDescriptor
from i2p_rec_core.retrieval.search import fit_pca, search

IDENTITY = TrainingFreeDescriptor().identity()


def _rows(n: int, dim: int, seed: int = 0):
    """Clustered unit rows (places seen several times, as a drive's scans are) and their poses."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(max(1, n // 20), dim))
    desc = centres[rng.integers(0, len(centres), n)] + 0.3 * rng.normal(size=(n, dim))
    desc = (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(rng.normal(size=(n, 4)))
    poses[:, :3, 3] = rng.uniform(-500, 500, (n, 3))
    return desc, poses, np.arange(n) * 0.1, np.arange(n)


@pytest.fixture
def big_map(tmp_path):
    return write_map(tmp_path / 'big', *_rows(3000, 32), IDENTITY, source={'dataset': 'random', 'part': 'a'})


def _queries(n: int = 40, dim: int = 32, seed: int = 5) -> np.ndarray:
    q = _rows(3000, dim)[0][np.random.default_rng(seed).choice(3000, n, replace=False)]
    q = q + 0.05 * np.random.default_rng(seed + 1).normal(size=q.shape)
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


# ------------------------------------------------------------------------------------------ the persisted index


def test_persisted_index_searches_as_the_exact_one(big_map):
    q = _queries()
    exact = MapDatabase.load(big_map).search(q, 10)
    index = add_index(big_map, 'ivfsq', nlist=16, nprobe=4, rerank=100)
    schema = json.loads((big_map / 'schema.json').read_text())
    meta = schema['index']
    assert meta['backend'] == 'faiss' and meta['kind'] == 'ivfsq' and meta['rerank'] == 100
    assert meta['params']['nlist'] == 16 and meta['params']['nprobe'] == 4
    assert (big_map / meta['file']).is_file() and meta['file'] in schema['files']
    db = MapDatabase.load(big_map)
    assert db.index is not None and db.index.kind == 'ivfsq' and db.index.count == 3000
    assert isinstance(db.descriptors, np.memmap)  # float32 rows stay on disk until a search reads them
    got = db.search(q, 10, db.index)
    top1 = np.mean(got[0][:, 0] == exact[0][:, 0])
    assert top1 >= 0.95, top1  # 8-bit codes, 4 of 16 cells, re-ranked exactly: the exact top-1 almost always
    same = got[0][:, 0] == exact[0][:, 0]
    assert np.allclose(got[1][same, 0], exact[1][same, 0], atol=1e-3)  # re-ranked: exact distances
    # Every cell visited: the same top-10 as the exact search, the order included.
    db.index.index.nprobe = 16
    assert np.array_equal(db.search(q, 10, db.index)[0], exact[0])
    assert index.memory_bytes() < 3000 * 32 * 4  # codes of 1 byte a dimension (plus the cell centres)

    # Rebuilt: a new file, the old one gone; dropped: exact again, nothing left behind.
    add_index(big_map, 'hnsw')
    files = sorted(p.name for p in big_map.iterdir() if p.suffix == '.faiss')
    assert files == [json.loads((big_map / 'schema.json').read_text())['index']['file']]
    assert MapDatabase.load(big_map).index.kind == 'hnsw'
    assert remove_index(big_map) and not remove_index(big_map)
    assert MapDatabase.load(big_map).index is None
    assert not [p for p in big_map.iterdir() if p.suffix in ('.faiss', '.tmp')]


def test_auto_kind_and_the_localizer_takes_the_map_index(kitti_seq, tmp_path):
    from i2p_rec_core.cloud import lidar_points

    out = build_map(kitti_map_scans(kitti_seq), TrainingFreeDescriptor(), tmp_path / 'map04')
    calib = kitti_seq.calib
    assert add_index(out) is None and MapDatabase.load(out).index is None  # 51 rows: auto keeps the exact search
    add_index(out, 'ivf', nlist=2, nprobe=2)
    loc = Localizer.from_paths(out, top_k=5)  # index None = the map's
    assert loc.index is not None and loc.index.kind == 'ivf'
    assert Localizer.from_paths(out, top_k=5, index='exact').index is None
    assert Localizer.from_paths(out, top_k=5, index='faiss').index.kind == 'ivf'
    for f in (5, 30):
        pts = lidar_points(kitti_seq.frames[f].read_scan(), calib.T_bev_velo, loc.bev_config, calib.camera)
        a = loc.localize(Query.from_cloud(pts))
        b = Localizer.from_paths(out, top_k=5, index='exact').localize(Query.from_cloud(pts))
        assert [c.index for c in a.candidates] == [c.index for c in b.candidates]  # every cell visited
    remove_index(out)
    with pytest.raises(ConfigError, match='has no persisted faiss index .*map-index'):
        Localizer.from_paths(out, index='faiss')


def test_a_bad_index_file_is_named(big_map):
    add_index(big_map, 'ivf', nlist=8)
    meta = json.loads((big_map / 'schema.json').read_text())['index']
    f = big_map / meta['file']
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(DatabaseError, match=rf'{meta["file"]}: sha256 does not match'):
        MapDatabase.load(big_map)
    # A file that is no index, its checksum regenerated by someone: the reader names it.
    f.write_bytes(b'not a faiss index')
    schema = json.loads((big_map / 'schema.json').read_text())
    schema['files'][meta['file']] = map_module._file_meta(b'not a faiss index')
    (big_map / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match=rf'{meta["file"]}: not a readable FAISS index'):
        MapDatabase.load(big_map)
    schema['index']['file'] = '../elsewhere.faiss'
    (big_map / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match="schema field 'index' must be"):
        MapDatabase.load(big_map)


# ------------------------------------------------------------------------------------ load check and map-verify


def test_quick_load_samples_large_files_and_map_verify_reads_every_byte(tmp_path, monkeypatch):
    # Small thresholds stand in for a city map's sizes, so this map's descriptors count as large.
    monkeypatch.setattr(map_module, '_FULL_HASH_BYTES', 1 << 16)
    monkeypatch.setattr(map_module, '_FULL_ROWS_BYTES', 1 << 16)
    monkeypatch.setattr(map_module, '_SAMPLE_ROWS', 64)
    monkeypatch.setattr(map_module, '_SAMPLE_BLOCK', 4096)
    desc, poses, stamps, frames = _rows(20_000, 32)
    out = write_map(tmp_path / 'm', desc, poses, stamps, frames, IDENTITY)
    meta = json.loads((out / 'schema.json').read_text())['files']['descriptors.npy']
    assert meta['bytes'] > 1 << 16 and 'sample_sha256' in meta
    assert len(MapDatabase.load(out)) == 20_000
    f = out / 'descriptors.npy'
    raw = bytearray(f.read_bytes())
    # A byte no sampled block covers: the quick load does not read it, map-verify does.
    block, size = 4096, len(raw)
    starts = np.linspace(0, size - block, 16).astype(np.int64)
    hole = next(o for o in range(128, size) if not np.any((starts <= o) & (o < starts + block)))
    raw[hole] ^= 0x01
    f.write_bytes(bytes(raw))
    MapDatabase.load(out)
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: sha256 does not match the schema \(corrupted\)'):
        verify_map(out)
    raw[hole] ^= 0x01
    raw[200] ^= 0x01  # the first block is always sampled
    f.write_bytes(bytes(raw))
    with pytest.raises(DatabaseError, match=r'descriptors\.npy: sampled checksum does not match'):
        MapDatabase.load(out)
    with pytest.raises(ConfigError, match='verify mode'):
        MapDatabase.load(out, verify='some')


def test_map_verify_summary(big_map):
    add_index(big_map, 'flat')
    s = verify_map(big_map)
    assert s['ok'] and s['rows'] == 3000 and s['dim'] == 32 and s['index'] == 'flat' and s['files'] == 5


# -------------------------------------------------------------------------------------------------- map-merge


def test_merge_keeps_every_row_and_its_source(tmp_path, big_map):
    other = write_map(tmp_path / 'b', *_rows(500, 32, seed=1), IDENTITY, source={'dataset': 'random', 'part': 'b'})
    out = merge_maps([big_map, other], tmp_path / 'ab')
    a, b, m = MapDatabase.load(big_map), MapDatabase.load(other), MapDatabase.load(out)
    assert len(m) == 3500 and m.index is None
    assert np.array_equal(m.descriptors, np.concatenate([a.descriptors, b.descriptors]))  # no re-encoding
    assert np.array_equal(m.positions, np.concatenate([a.positions, b.positions]))
    assert m.sources.tolist() == [0] * 3000 + [1] * 500
    assert [s['part'] for s in m.schema['sources']] == ['a', 'b']
    # A merged map merges again: its sources carry over.
    c = write_map(tmp_path / 'c', *_rows(50, 32, seed=2), IDENTITY, source={'part': 'c'})
    abc = MapDatabase.load(merge_maps([out, c], tmp_path / 'abc'))
    assert [s['part'] for s in abc.schema['sources']] == ['a', 'b', 'c']
    assert np.bincount(abc.sources).tolist() == [3000, 500, 50]
    # The same search answers as over the two maps' rows together.
    q = _queries()
    assert np.array_equal(m.search(q, 5)[0], search(q, np.concatenate([a.descriptors, b.descriptors]), 5)[0])


def test_merge_brings_the_drives_of_a_town_into_one_frame(tmp_path):
    from i2p_rec_core.datasets.kitti import CommonFrame

    desc, poses, stamps, frames = _rows(40, 32)
    T_a, T_b = np.eye(4), np.eye(4)
    T_a[:3, 3] = [10.0, 0.0, 0.0]
    T_b[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # drive b starts turned 90 deg, 50 m north
    T_b[:3, 3] = [0.0, 50.0, 0.0]

    def drive(name, T, rows):
        src = {'common_frame': CommonFrame('town 77', T).to_dict()}
        return write_map(tmp_path / name, desc[rows], np.linalg.inv(T) @ poses[rows], stamps[rows], frames[rows],
                         IDENTITY, source=src)

    a, b = drive('a', T_a, slice(0, 20)), drive('b', T_b, slice(20, 40))
    m = MapDatabase.load(merge_maps([a, b], tmp_path / 'ab'))
    # Poses in drive a's frame: the town poses seen from a's start.
    want = np.linalg.inv(T_a) @ poses
    assert np.allclose(m.poses, want, atol=1e-9)
    assert m.schema['source']['common_frame'] == json.loads((a / 'schema.json').read_text())['source']['common_frame']
    other = write_map(tmp_path / 'c', desc[:5], poses[:5], stamps[:5], frames[:5], IDENTITY,
                      source={'common_frame': CommonFrame('town 12', T_a).to_dict()})
    with pytest.raises(DatabaseError, match='c: cannot merge .*is of "town 12"'):
        merge_maps([a, other], tmp_path / 'ac')
    plain = write_map(tmp_path / 'p', desc[:5], poses[:5], stamps[:5], frames[:5], IDENTITY)
    with pytest.raises(DatabaseError, match='declares no common frame'):
        merge_maps([a, plain], tmp_path / 'ap')


def test_merge_refuses_other_describers_and_pcas(tmp_path, big_map):
    grid16 = TrainingFreeDescriptor(TrainingFreeConfig(size=16)).identity()
    other = write_map(tmp_path / 'g', *_rows(100, 32, seed=1), grid16)
    with pytest.raises(DatabaseError, match=r"g: cannot merge into .*big: another describer"):
        merge_maps([big_map, other], tmp_path / 'out')
    desc, poses, stamps, frames = _rows(300, 32)
    p1, p2 = fit_pca(desc[:150], 8), fit_pca(desc[150:], 8)
    m1 = write_map(tmp_path / 'p1', p1.apply(desc[:150]), poses[:150], stamps[:150], frames[:150], IDENTITY, pca=p1)
    m2 = write_map(tmp_path / 'p2', p2.apply(desc[150:]), poses[150:], stamps[150:], frames[150:], IDENTITY, pca=p2)
    m3 = write_map(tmp_path / 'p3', p1.apply(desc[150:]), poses[150:], stamps[150:], frames[150:], IDENTITY, pca=p1)
    with pytest.raises(DatabaseError, match='another PCA-whitening'):
        merge_maps([m1, m2], tmp_path / 'out')
    assert len(MapDatabase.load(merge_maps([m1, m3], tmp_path / 'p13'))) == 300
    with pytest.raises(DatabaseError, match='the output is one of the inputs'):
        merge_maps([m1, m3], m1, overwrite=True)
    with pytest.raises(ConfigError, match='at least two maps'):
        merge_maps([m1], tmp_path / 'one')
    assert not (tmp_path / 'out').exists()


# -------------------------------------------------------------------------------------------------------- CLI


def _cli(*args, own_process: bool = False) -> subprocess.CompletedProcess:
    """``i2p-rec ARGS``: its exit code and what it printed. In this process (the imports are paid once, the output
    captured), or with ``own_process`` in a process of its own (Ray: started and stopped there)."""
    argv = [str(a) for a in args]
    if own_process:
        return subprocess.run([sys.executable, '-m', 'i2p_rec_core.jobs.cli', *argv], capture_output=True,
                              text=True, timeout=300)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli_main(argv)
        except SystemExit as exit_:  # argparse's usage errors
            code = exit_.code
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def test_cli_map_index_verify_merge(tmp_path, big_map):
    r = _cli('map-index', '--map', big_map, '--kind', 'ivfsq', '--nlist', '16')
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out['kind'] == 'ivfsq' and out['rows'] == 3000 and out['rerank'] == 100 and out['index_bytes'] > 0
    r = _cli('map-verify', '--map', big_map)
    assert r.returncode == 0 and json.loads(r.stdout)['index'] == 'ivfsq'
    other = write_map(tmp_path / 'b', *_rows(10, 32, seed=1), IDENTITY)
    r = _cli('map-merge', big_map, other, '--out', tmp_path / 'm')
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['rows'] == 3010
    r = _cli('map-merge', big_map, tmp_path / 'nowhere', '--out', tmp_path / 'm2')
    assert r.returncode == 2 and r.stderr.count('\n') == 1 and 'nowhere: no such map directory' in r.stderr
    r = _cli('map-index', '--map', big_map, '--backend', 'none')
    assert r.returncode == 0 and json.loads(r.stdout)['dropped'] is True
    (big_map / 'poses.npy').write_bytes(b'broken')
    r = _cli('map-verify', '--map', big_map)
    assert r.returncode == 2 and 'poses.npy' in r.stderr and r.stderr.count('\n') == 1


def _small_map(kitti_dir, out, *extra):
    """build-map of every 5th KITTI sample frame (11 scans, one view, training-free)."""
    return _cli('build-map', '--kitti-root', kitti_dir, '--sequence', '04', '--frames', '0:51:5', '--descriptor',
                'training-free', '--views', '1', '--out', out, *extra)


def _localize(kitti_dir, m, frame: int, k: int, how: str, js):
    """``localize --index how`` of one frame: the completed process, and the candidates' map rows (or None)."""
    r = _cli('localize', '--map', m, '--kitti-root', kitti_dir, '--sequence', '04', '--frame', frame, '--top-k', k,
             '--index', how, '--json', js)
    rows = [c['index'] for c in json.loads(js.read_text())['candidates']] if r.returncode == 0 else None
    return r, rows


def test_cli_localize_index_flag(kitti_dir, tmp_path):
    m = tmp_path / 'map'
    assert _small_map(kitti_dir, m).returncode == 0
    r, _ = _localize(kitti_dir, m, 10, 3, 'faiss', tmp_path / 'a.json')
    assert r.returncode == 2 and 'no persisted faiss index' in r.stderr and r.stderr.count('\n') == 1
    r = _small_map(kitti_dir, m, '--overwrite', '--index', 'flat')
    assert r.returncode == 0 and 'flat index' in r.stdout, r.stderr
    assert MapDatabase.load(m).index.kind == 'flat'
    results = []
    for how in ('faiss', 'exact'):
        r, rows = _localize(kitti_dir, m, 10, 3, how, tmp_path / f'{how}.json')
        assert r.returncode == 0, r.stderr
        results.append(rows)
    assert results[0] == results[1]


# ------------------------------------------------------------------------------------- Milvus (a fleet's server)


def test_milvus_lite_serves_the_map_with_the_exact_top5(kitti_seq, tmp_path):
    """The descriptors in a Milvus collection (Milvus Lite: a file URI, embedded; a server URI is the same code);
    the robots keep the map directory and ask the collection for the top rows."""
    from i2p_rec_core.cloud import lidar_points

    out = build_map(kitti_map_scans(kitti_seq), TrainingFreeDescriptor(), tmp_path / 'map04')
    uri = str(tmp_path / 'fleet.db')
    index = add_index(out, backend='milvus', uri=uri)
    meta = json.loads((out / 'schema.json').read_text())['index']
    assert meta['backend'] == 'milvus' and meta['uri'] == uri and meta['collection'].startswith('i2p_rec_')
    assert index.count == len(MapDatabase.load(out, verify='sizes'))
    robot = Localizer.from_paths(out, top_k=5)  # index None: the map's, i.e. the Milvus collection
    assert robot.index.kind == 'milvus'
    exact = Localizer.from_paths(out, top_k=5, index='exact')
    calib = kitti_seq.calib
    for f in kitti_seq.frames:
        pts = lidar_points(f.read_scan(), calib.T_bev_velo, robot.bev_config, calib.camera)
        a, b = robot.localize(Query.from_cloud(pts)), exact.localize(Query.from_cloud(pts))
        assert [c.index for c in a.candidates] == [c.index for c in b.candidates], f.index
        assert np.allclose([c.distance for c in a.candidates], [c.distance for c in b.candidates], atol=2e-3)
    # The collection is this map's: a second put without overwrite is refused; a map it does not hold is named.
    with pytest.raises(DatabaseError, match='exists'):
        add_index(out, backend='milvus', uri=uri)
    with pytest.raises(ConfigError, match='has no persisted faiss index'):
        Localizer.from_paths(out, index='faiss')
    schema = json.loads((out / 'schema.json').read_text())
    schema['index']['collection'] = 'someone_else'
    (out / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match="no collection 'someone_else'"):
        MapDatabase.load(out)
    assert remove_index(out) and MapDatabase.load(out).index is None


def test_cli_milvus_index(kitti_dir, tmp_path):
    m = tmp_path / 'map'
    assert _small_map(kitti_dir, m).returncode == 0
    r = _cli('map-index', '--map', m, '--backend', 'milvus')
    assert r.returncode == 2 and '--uri' in r.stderr
    r = _cli('map-index', '--map', m, '--backend', 'milvus', '--uri', tmp_path / 'fleet.db')
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['kind'] == 'milvus' and json.loads(r.stdout)['rows'] == 11
    got = []
    for how in ('milvus', 'exact'):
        r, rows = _localize(kitti_dir, m, 20, 5, how, tmp_path / f'{how}.json')
        assert r.returncode == 0, r.stderr
        got.append(rows)
    assert got[0] == got[1]


# ---------------------------------------------------------------------------------------------- Ray map build


def test_ray_build_writes_the_serial_map(kitti_dir, tmp_path):
    """build-map --engine ray (Ray started here on the loopback address, 2 workers, stopped after) writes the
    map the serial build writes: the same rows in the same order, descriptors equal to 1e-5, local features to
    one int8 step."""
    common = ['build-map', '--kitti-root', kitti_dir, '--sequence', '04', '--frames', '0:51:2', '--local-features']
    r = _cli(*common, '--out', tmp_path / 'serial')
    assert r.returncode == 0, r.stderr
    r = _cli(*common, '--out', tmp_path / 'ray', '--engine', 'ray', '--shards', '5', own_process=True)
    assert r.returncode == 0, r.stderr
    assert '(ray)' in r.stdout
    a, b = MapDatabase.load(tmp_path / 'serial'), MapDatabase.load(tmp_path / 'ray')
    assert len(a) == len(b) == 52  # 26 scans, 2 views each
    assert np.abs(np.asarray(a.descriptors) - np.asarray(b.descriptors)).max() <= 1e-5
    assert np.array_equal(a.frame_ids, b.frame_ids) and np.array_equal(a.poses, b.poses)
    assert np.array_equal(a.view_yaw, b.view_yaw) and np.array_equal(a.bevs, b.bevs)
    assert a.local.shape == b.local.shape == (52, 16, 16, 128)
    assert np.abs(a.local.astype(np.int16) - b.local.astype(np.int16)).max() <= 1
    assert a.describer_identity == b.describer_identity and a.schema['views'] == b.schema['views']
    r = _cli(*common, '--out', tmp_path / 'bad', '--engine', 'ray', '--shards', '0')
    assert r.returncode == 2 and '--shards must be >= 1' in r.stderr


def test_shards_are_contiguous_and_cover_the_frames():
    from i2p_rec_core.jobs.ray_build import shard_frames

    pieces = shard_frames(list(range(10, 33)), 4)
    assert [len(p) for p in pieces] == [6, 6, 6, 5] and [f for p in pieces for f in p] == list(range(10, 33))
    assert shard_frames([3, 4], 8) == [[3], [4]]
    with pytest.raises(ConfigError, match='shards'):
        shard_frames([1], 0)


def test_default_shards_keep_every_actor_busy_and_stay_small():
    from i2p_rec_core.jobs.ray_build import MAX_SHARD, default_shards

    assert default_shards(204, 2) == 8  # 4 a CPU
    assert default_shards(3, 2) == 3  # never more shards than frames
    assert default_shards(1_000_000, 16) * MAX_SHARD >= 1_000_000  # none over MAX_SHARD frames
    assert default_shards(1_000_000, 16) == -(-1_000_000 // MAX_SHARD)
