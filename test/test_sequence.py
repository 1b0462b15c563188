"""Sequence matching: the line scores by hand, the history's restarts, and the Localizer on the KITTI sample."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.depth import SgbmDepth
from i2p_rec_core.errors import ConfigError
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeDescriptor
from i2p_rec_core.pipeline import stereo_bev
from i2p_rec_core.retrieval.sequence import SequenceConfig, SequenceMatcher, sequence_distances


def test_line_scores_by_hand():
    # 3 queries (oldest first) x 5 map rows. At v = 1 the line ending at row j reads h[2, j], h[1, j-1], h[0, j-2].
    h = np.array([[0.0, 9, 9, 9, 9],
                  [1.0, 0, 9, 9, 9],
                  [9, 9, 0.0, 9, 3]])
    d = sequence_distances(h, (1.0,))
    assert d[2] == 0.0  # the diagonal
    assert d[4] == pytest.approx((3 + 9 + 9) / 3)
    assert d[0] == 9.0  # runs off the start of the map: only the newest query's term exists
    assert d[1] == pytest.approx((9 + 1) / 2)  # two of its three terms exist
    # v = 0 (standing still) reads one column; the best of several velocities is kept
    assert sequence_distances(h, (0.0,))[4] == pytest.approx((3 + 9 + 9) / 3)
    assert sequence_distances(h, (0.0, 1.0))[2] == 0.0
    # v = 0.5 steps back round(0.5 t) = 0, 0, 1 rows (numpy rounds half to even)
    assert sequence_distances(h, (0.5,))[2] == pytest.approx((0 + 9 + 9) / 3)
    with pytest.raises(ConfigError, match='history'):
        sequence_distances(np.zeros(5), (1.0,))


def test_history_restarts():
    m = SequenceMatcher(SequenceConfig(length=3, max_gap_s=1.0))
    d = np.ones(4)
    for t in (0.0, 0.1, 0.2, 0.3):
        m.push(d, t)
    assert len(m) == 3  # the oldest fell out
    m.push(d, 2.0)
    assert len(m) == 1  # a 1.7 s gap
    m.push(d, 2.1)
    m.push(d, 2.05)
    assert len(m) == 1  # a stamp going backwards
    m.push(np.ones(7), 2.2)
    assert len(m) == 1  # another map
    m.push(np.ones(7), None)
    m.push(np.ones(7), None)
    assert len(m) == 3  # no stamps: never restarted by time
    for bad in ({'length': 0}, {'velocities': ()}, {'velocities': (-1.0,)}, {'max_gap_s': 0.0}):
        with pytest.raises(ConfigError, match='sequence'):
            SequenceConfig(**bad)
    assert not SequenceConfig().enabled and SequenceConfig(length=2).enabled


@pytest.fixture(scope='module')
def kitti_loc_setup(kitti_seq, tmp_path_factory):
    path = build_map(kitti_map_scans(kitti_seq), TrainingFreeDescriptor(), tmp_path_factory.mktemp('seq') / 'map')
    cam, config = kitti_seq.calib.camera, TrainingFreeDescriptor().bev_config
    bevs = {i: stereo_bev(*kitti_seq.read_pair(kitti_seq.frames[i]), cam, SgbmDepth(), config)
            for i in (*range(12), 40)}
    return path, bevs


def test_a_glitch_in_the_stream_is_outvoted(kitti_seq, kitti_loc_setup):
    path, bevs = kitti_loc_setup
    times = kitti_seq.times
    gt = kitti_seq.poses[:, :3, 3]
    single = Localizer.from_paths(path, top_k=5)
    seq = Localizer.from_paths(path, top_k=5, sequence=SequenceConfig(length=10))
    # Frames 0..10 in order, but frame 10's image is replaced by frame 40's (55 m further on).
    stream = [*range(10), 40]
    for i in stream[:-1]:
        got = seq.localize(Query.from_bev(bevs[i]), stamp=float(times[i])).candidates[0]
        assert np.linalg.norm(gt[got.frame] - gt[i]) < 5, i
    glitch = float(times[10])
    alone = single.localize(Query.from_bev(bevs[40])).candidates[0]
    voted = seq.localize(Query.from_bev(bevs[40]), stamp=glitch).candidates[0]
    assert np.linalg.norm(gt[alone.frame] - gt[10]) > 40  # one frame alone follows the wrong image
    assert np.linalg.norm(gt[voted.frame] - gt[10]) < 10  # the stream keeps the right place
    # After a gap longer than max_gap_s the history restarts: the same image alone decides again.
    again = seq.localize(Query.from_bev(bevs[40]), stamp=glitch + 10.0).candidates[0]
    assert again.frame == alone.frame
    seq.reset_sequence()
    assert seq.localize(Query.from_bev(bevs[11]), stamp=float(times[11])).candidates[0].frame == \
        single.localize(Query.from_bev(bevs[11])).candidates[0].frame
