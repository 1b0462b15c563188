"""Re-ranking by local-feature matches (i2p_rec_core.retrieval.rerank): the score, the map's local features
(written, loaded, merged, refused when bad) and the Localizer's use of them, with the shipped network on the
real KITTI sample."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from i2p_rec_core.errors import ConfigError, DatabaseError
from i2p_rec_core.map import MapDatabase, merge_maps, write_map
from i2p_rec_core.retrieval.check import VerifyConfig
from i2p_rec_core.retrieval.rerank import MIN_LEAD, mutual_matches, rerank_by_matches

pytestmark = pytest.mark.usefixtures('one_torch_thread')


def _cells(n: int, side: int = 8, c: int = 64, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, side, side, c)).astype(np.float32)
    return np.round(127 * x / np.linalg.norm(x, axis=3, keepdims=True)).astype(np.int8)


def test_mutual_matches_count_cells_that_are_each_others_nearest_and_agree_on_a_shift():
    q = _cells(1, seed=1)[0]
    other = _cells(1, seed=2)[0]
    shifted = other.copy()
    shifted[:, 2:] = q[:, :-2]  # the query seen 2 cells to the side: 48 of 64 cells agree on one shift
    scrambled = q.reshape(64, -1)[np.random.default_rng(3).permutation(64)].reshape(q.shape)
    half = other.copy()
    half[:4] = q[:4]  # the query's near half, unshifted
    cands = np.stack([other, q, shifted, scrambled, half])
    plain = mutual_matches(q, cands, tolerance=None)
    assert plain[1] == plain[3] == 64  # every cell finds itself, wherever it lies
    agreed = mutual_matches(q, cands)
    assert agreed[1] == 64 and agreed[2] >= 48 and agreed[4] >= 32
    # The scrambled copy matches everywhere but on no common shift: it scores far below the shifted view.
    assert agreed[3] < agreed[4] < agreed[2] and agreed[0] < 10
    assert np.all(mutual_matches(q, cands, tolerance=0) <= agreed)
    assert mutual_matches(q, np.zeros((0, 8, 8, 64), np.int8)).shape == (0,)
    with pytest.raises(ConfigError, match='do not fit'):
        mutual_matches(q, cands[:, :, :, :4])


def test_rerank_moves_the_best_matched_to_the_front_and_keeps_the_rest_in_order():
    local = _cells(6, seed=4)
    q = local[4].copy()
    out, scores = rerank_by_matches(np.array([0, 1, 4, 2, -1]), q, local, k=4)
    assert out.tolist() == [4, 0, 1, 2, -1] and scores.argmax() == 2 and len(scores) == 4
    # Beyond k a row cannot compete; k < 2 changes nothing.
    beyond = rerank_by_matches(np.array([0, 1, 2, 4]), q, local, k=3)[0]
    assert beyond[3] == 4 and sorted(beyond[:3]) == [0, 1, 2]
    assert rerank_by_matches(np.array([0, 4]), q, local, k=1)[0].tolist() == [0, 4]
    # Ties go to the descriptor's order: two copies of the query's features, the earlier one wins.
    twin = np.concatenate([local, local[4:5]])
    assert rerank_by_matches(np.array([6, 4, 0]), q, twin, k=3)[0].tolist() == [6, 4, 0]
    with pytest.raises(ConfigError, match='one row'):
        rerank_by_matches(np.zeros((2, 3), int), q, local, k=3)


def test_rerank_moves_only_on_a_clear_lead():
    local = _cells(3, seed=6)
    q = local[2].copy()
    near = q.copy()
    near[:, :2] = local[0][:, :2]  # the query but for 2 of 8 columns: 48 of 64 cells match
    local[0] = near
    ranked = np.array([0, 1, 2])
    _, scores = rerank_by_matches(ranked, q, local, k=3, min_lead=0)
    lead = int(scores[2] - scores[0])
    assert 0 < lead < MIN_LEAD  # the query's own copy leads the near copy by about 16 matches
    assert rerank_by_matches(ranked, q, local, k=3)[0].tolist() == [0, 1, 2]  # the default lead is not met
    assert rerank_by_matches(ranked, q, local, k=3, min_lead=lead)[0].tolist() == [2, 0, 1]
    assert rerank_by_matches(ranked, q, local, k=3, min_lead=lead + 1)[0].tolist() == [0, 1, 2]
    with pytest.raises(ConfigError, match='lead must be >= 0'):
        rerank_by_matches(ranked, q, local, k=3, min_lead=-1)


def test_rerank_weighs_the_matches_against_the_descriptor_distance():
    local = _cells(3, seed=6)
    q = local[2].copy()
    near = q.copy()
    near[:, :2] = local[0][:, :2]
    local[0] = near
    ranked = np.array([0, 1, 2])
    _, matches = rerank_by_matches(ranked, q, local, k=3, min_lead=0)
    lead = int(matches[2] - matches[0])
    dist = np.array([0.8, 0.85, 0.9], np.float32)  # the query's own copy is ranked 0.1 behind
    # A match is worth 1 / weight of distance: the own copy moves while its lead outweighs the 0.1 gap.
    below = (lead - 1) / 0.1
    above = (lead + 1) / 0.1
    assert rerank_by_matches(ranked, q, local, k=3, min_lead=0, distances=dist, weight=below)[0].tolist() == [2, 0, 1]
    out, counts = rerank_by_matches(ranked, q, local, k=3, min_lead=0, distances=dist, weight=above)
    assert out.tolist() == [0, 1, 2] and np.array_equal(counts, matches)  # the counts, not the weighed scores
    # Weight 0 is the matches alone, whatever the distances; -1 pads beyond the valid rows are skipped.
    assert rerank_by_matches(ranked, q, local, k=3, min_lead=0, distances=dist)[0].tolist() == [2, 0, 1]
    padded = np.array([0, 2, -1])
    assert rerank_by_matches(padded, q, local, k=3, min_lead=0, distances=np.array([0.8, 0.9, np.inf]),
                             weight=below)[0].tolist() == [2, 0, -1]
    with pytest.raises(ConfigError, match='one descriptor distance per ranked row'):
        rerank_by_matches(ranked, q, local, k=3, weight=1.0)
    with pytest.raises(ConfigError, match='one descriptor distance per ranked row'):
        rerank_by_matches(ranked, q, local, k=3, distances=dist[:2], weight=1.0)
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(ConfigError, match='weight must be a number >= 0'):
            rerank_by_matches(ranked, q, local, k=3, distances=dist, weight=bad)


def test_config_validates_rerank_k_and_lead():
    default = VerifyConfig()
    assert default.rerank_k == 10 and default.rerank_lead == MIN_LEAD == 25
    assert VerifyConfig(rerank_k=20, rerank_lead=0).rerank_lead == 0
    for bad in (-1, 2.5, True, 101):
        with pytest.raises(ConfigError, match='re-ranking k'):
            VerifyConfig(rerank_k=bad)
    for bad in (-1, 2.5, True):
        with pytest.raises(ConfigError, match='re-ranking lead'):
            VerifyConfig(rerank_lead=bad)
    assert default.rerank_weight == 0.0 and VerifyConfig(rerank_weight=443.0).rerank_weight == 443.0
    for bad in (-1.0, np.nan, np.inf, True):
        with pytest.raises(ConfigError, match='re-ranking weight'):
            VerifyConfig(rerank_weight=bad)


@pytest.fixture(scope='module')
def network():
    from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, load_checkpoint

    fused = DEFAULT_MODEL_PATH.parent / 'i2p_fused_bev.pt'  # v7: the default ensemble's primary member
    if not fused.is_file():
        pytest.skip('the shipped describer is not installed')
    return load_checkpoint(fused)[0]


@pytest.fixture(scope='module')
def local_maps(kitti_seq, network, tmp_path_factory):
    """Maps of the real sample's first 12 and last 12 frames, with local features (a network's map has them by
    default), and one without."""
    from i2p_rec_core.mapping import build_map, kitti_map_scans

    root = tmp_path_factory.mktemp('local_maps')
    n = len(kitti_seq)
    a = build_map(kitti_map_scans(kitti_seq, range(12), network.bev_config), network, root / 'a', store_local=True)
    b = build_map(kitti_map_scans(kitti_seq, range(n - 12, n), network.bev_config), network, root / 'b')
    plain = build_map(kitti_map_scans(kitti_seq, range(n - 12, n), network.bev_config), network, root / 'plain',
                      store_local=False)
    return a, b, plain


def test_describe_local_is_the_descriptors_pass(network):
    bevs = (np.random.default_rng(5).random((3, 125, 125)) ** 6).astype(np.float32)
    desc, local = network.describe_local(bevs)
    assert np.array_equal(desc, network.describe(bevs))
    assert local.dtype == np.int8 and local.shape == (3, 16, 16, 128)
    norms = np.linalg.norm(local.astype(np.float32), axis=3)
    assert np.allclose(norms, 127, atol=6)


def test_map_keeps_merges_and_checks_local_features(local_maps, network, tmp_path):
    a, b, plain = local_maps
    da, db = MapDatabase.load(a), MapDatabase.load(b)
    assert da.schema['local'] == [16, 16, 128] and da.local.dtype == np.int8
    assert da.local.shape == (len(da), 16, 16, 128)
    # The stored features are those of the stored BEVs (the same pass as the descriptors).
    _, again = network.describe_local(np.asarray(da.bevs[:4], np.float32) / 255)
    assert np.mean(np.abs(again.astype(int) - da.local[:4].astype(int)) <= 1) > 0.99
    merged = MapDatabase.load(merge_maps([a, b], tmp_path / 'ab'))
    assert np.array_equal(merged.local, np.concatenate([da.local, db.local]))
    assert MapDatabase.load(plain).local is None and 'local.npy' not in MapDatabase.load(plain).schema['files']
    with pytest.raises(DatabaseError, match='another local features'):
        merge_maps([a, plain], tmp_path / 'a_plain')
    with pytest.raises(DatabaseError, match=r'local features must be int8 \[2, h, w, channels\]'):
        write_map(tmp_path / 'bad', da.descriptors[:2], da.poses[:2], da.stamps[:2], da.frame_ids[:2],
                  da.describer_identity, local=np.zeros((2, 16, 16, 128), np.float32))


def test_bad_local_file_is_named(local_maps, tmp_path):
    import shutil

    out = tmp_path / 'm'
    shutil.copytree(local_maps[0], out)
    n = json.loads((out / 'schema.json').read_text())['count']
    # A float file with a matching checksum still is not the int8 array the schema promises.
    np.save(out / 'local.npy', np.zeros((n, 16, 16, 128), np.float16))
    schema = json.loads((out / 'schema.json').read_text())
    raw = (out / 'local.npy').read_bytes()
    schema['files']['local.npy'] = {'bytes': len(raw), 'sha256': hashlib.sha256(raw).hexdigest()}
    (out / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match=rf'local\.npy: expected int8 \[{n}, 16, 16, 128\], got float16'):
        MapDatabase.load(out)
    schema['local'] = [16, 16]
    (out / 'schema.json').write_text(json.dumps(schema))
    with pytest.raises(DatabaseError, match="schema field 'local'"):
        MapDatabase.load(out)


def test_local_features_need_a_network_and_bevs(kitti_seq, network, tmp_path):
    from i2p_rec_core.mapping import build_map, kitti_map_scans
    from i2p_rec_core.model import TrainingFreeDescriptor

    scans = list(kitti_map_scans(kitti_seq, range(3), network.bev_config))
    with pytest.raises(ConfigError, match="need a network describer.*'training-free'"):
        build_map(scans, TrainingFreeDescriptor(), tmp_path / 'tf', store_local=True)
    with pytest.raises(ConfigError, match='BEVs not stored'):
        build_map(scans, network, tmp_path / 'nobev', store_local=True, store_bevs=False)
    assert not (tmp_path / 'tf').exists() and not (tmp_path / 'nobev').exists()
    # By default they are stored only where they can be: no error, and no local features.
    for name, describer, bevs in (('tf_auto', TrainingFreeDescriptor(), True), ('nobev_auto', network, False)):
        assert MapDatabase.load(build_map(scans, describer, tmp_path / name, store_bevs=bevs)).local is None


def test_localizer_reranks_real_queries(kitti_seq, network, local_maps):
    from i2p_rec_core.localizer import Localizer, Query

    db = MapDatabase.load(local_maps[0])
    on = Localizer(db, network)  # the default: the first 10, a lead of 25
    off = Localizer(db, network, verify=VerifyConfig(rerank_k=0))
    assert on.reranks and not off.reranks
    assert not Localizer(MapDatabase.load(local_maps[2]), network).reranks  # a map without local features
    cam = kitti_seq.calib.camera
    for i in (2, 7):
        frame = kitti_seq.frames[i]
        query = Query.stereo(*kitti_seq.read_pair(frame), cam)
        r_on, r_off = on.localize(query), off.localize(query, top_k=10)
        # The re-ranked answer is one of the descriptor's first 10, and the real frame's own place.
        assert r_on.candidates[0].index in {c.index for c in r_off.candidates}
        assert abs(r_on.candidates[0].frame - frame.index) <= 2 and abs(r_off.candidates[0].frame - frame.index) <= 2
        assert set(r_on.timing_ms) == set(r_off.timing_ms) and r_on.confidence is not None
    # With the BEV check off, the answer is exactly the re-ranking of the descriptor's first 10, at the default
    # lead and at none (on any lead, which moves some answers here, so the comparison is not vacuous).
    # With a weight (docs/design.md, "F"), the distances the search gave are the ones weighed.
    bare_off = Localizer(db, network, verify=VerifyConfig(k=0, rerank_k=0))
    moved = {(0, 0.0): 0, (MIN_LEAD, 0.0): 0, (0, 443.0): 0}
    for lead, weight in moved:
        bare_on = Localizer(db, network, verify=VerifyConfig(k=0, rerank_lead=lead, rerank_weight=weight))
        for frame in kitti_seq.frames[:12]:
            query = Query.stereo(*kitti_seq.read_pair(frame), cam)
            r_on, r_off = bare_on.localize(query), bare_off.localize(query, top_k=10)
            ranked = np.array([c.index for c in r_off.candidates])
            dist = np.array([c.distance for c in r_off.candidates])
            want, _ = rerank_by_matches(ranked, network.describe_local(r_off.bev[None])[1][0], db.local, 10,
                                        min_lead=lead, distances=dist, weight=weight)
            assert [c.index for c in r_on.candidates] == want.tolist()
            moved[lead, weight] += int(want[0] != ranked[0])
    assert moved[0, 0.0] > 0 and moved[MIN_LEAD, 0.0] <= moved[0, 0.0] and moved[0, 443.0] <= moved[0, 0.0]


def test_build_map_cli_stores_local_features_by_default(kitti_dir, network, tmp_path):
    from i2p_rec_core.jobs.cli import main

    common = ['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '0:4']
    assert main([*common, '--out', str(tmp_path / 'default')]) == 0
    assert MapDatabase.load(tmp_path / 'default').local.shape[1:] == (16, 16, 128)
    assert main([*common, '--no-local-features', '--out', str(tmp_path / 'without')]) == 0
    without = MapDatabase.load(tmp_path / 'without')
    assert without.local is None and 'local.npy' not in without.schema['files']
    # Asked for explicitly where they cannot be: a clear error, and no map.
    assert main([*common, '--local-features', '--descriptor', 'training-free', '--out', str(tmp_path / 'tf')]) == 2
    assert not (tmp_path / 'tf').exists()
    # The training-free describer's map, by default: no local features, no error.
    assert main([*common, '--descriptor', 'training-free', '--out', str(tmp_path / 'tf')]) == 0
    assert MapDatabase.load(tmp_path / 'tf').local is None


def test_paper_table_weighs_the_distances_the_search_gives():
    from i2p_rec_core.jobs.commands.paper_table import _ranked_distances
    from i2p_rec_core.retrieval.search import search

    rng = np.random.default_rng(3)
    m, q = rng.normal(size=(20, 8)).astype(np.float32), rng.normal(size=(4, 8)).astype(np.float32)
    idx, dist = search(q, m, 5)
    ranked = idx.copy()
    ranked[0, 4] = -1
    got = _ranked_distances(q, m, ranked)
    assert np.allclose(got[ranked >= 0], dist[ranked >= 0], atol=1e-5) and np.isinf(got[0, 4])


def test_lateral_shifts_and_their_average():
    from i2p_rec_core.localizer import lateral_average, lateral_shifts

    bev = np.arange(12, dtype=np.float32).reshape(3, 4)
    s = lateral_shifts(bev, 1)
    assert s.shape == (3, 3, 4) and np.array_equal(s[0], bev)
    assert np.array_equal(s[1], [[0, 0, 1, 2], [0, 4, 5, 6], [0, 8, 9, 10]])  # moved one column on, the edge empty
    assert np.array_equal(s[2], [[1, 2, 3, 0], [5, 6, 7, 0], [9, 10, 11, 0]])
    windows = np.stack([bev, bev + 1])  # an ensemble's windows shift alike
    assert np.array_equal(lateral_shifts(windows, 2)[1][:, :, 2:], windows[:, :, :2])
    d = np.array([[3.0, 4.0], [0.0, 5.0], [5.0, 0.0]], np.float32)
    avg = lateral_average(d)
    assert avg.shape == (1, 2) and np.isclose(np.linalg.norm(avg), 5.0) and np.allclose(avg[0] / avg[0, 0], [1, 1.125])


def test_localizer_describes_the_query_also_shifted_sideways(kitti_seq, network, local_maps):
    from i2p_rec_core.localizer import Localizer, Query, lateral_average, lateral_shifts

    db = MapDatabase.load(local_maps[0])
    plain = Localizer(db, network, verify=VerifyConfig(k=0, rerank_k=0))
    shifted = Localizer(db, network, verify=VerifyConfig(k=0, rerank_k=0), lateral_cells=1)
    both = Localizer(db, network, lateral_cells=1)  # with the re-ranking and the check: they run as ever
    cam = kitti_seq.calib.camera
    frame = kitti_seq.frames[5]
    query = Query.stereo(*kitti_seq.read_pair(frame), cam)
    r0, r1 = plain.localize(query, top_k=10), shifted.localize(query, top_k=10)
    assert np.array_equal(r0.bev, r1.bev)  # the result's BEV is the unshifted one
    want = db.project_queries(lateral_average(network.describe(lateral_shifts(r0.bev, 1))))[0]
    got = [c.distance for c in r1.candidates]
    assert np.allclose(got, np.linalg.norm(db.descriptors[[c.index for c in r1.candidates]] - want, axis=1),
                       atol=1e-4)
    assert not np.allclose(got, [c.distance for c in r0.candidates[:len(got)]], atol=1e-4)  # it is not a no-op
    assert abs(both.localize(query).candidates[0].frame - frame.index) <= 2
    for bad in (-1, 6, 1.0, True):
        with pytest.raises(ConfigError, match='lateral_cells'):
            Localizer(db, network, lateral_cells=bad)
