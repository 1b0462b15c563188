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
from i2p_rec_core.retrieval.sequence import LINES, SequenceConfig, SequenceMatcher, lane_rates, sequence_distances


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


def test_lines_in_seconds_follow_the_stamps_not_the_frames():
    # A map of 10 rows a second; the stream processed every 3rd frame of a 10 Hz camera at the map's speed, so
    # each query sits 3 rows after the one before: its diagonal is rows 0, 3, 6 (oldest first) and ends at 6.
    m = 10
    h = np.full((3, m), 9.0)
    h[0, 0] = h[1, 3] = h[2, 6] = 0.0
    frames = sequence_distances(h, (1.0, 2.0))
    assert frames[6] > 0  # a line of 1-2 rows a frame misses the 3-row steps
    ages = np.array([0.6, 0.3, 0.0])  # seconds to the newest, oldest first
    seconds = sequence_distances(h, (1.0, 2.0), ages=ages, rates=[10.0])
    assert seconds[6] == 0.0 and np.argmin(seconds) == 6
    # at half the map drive's speed (v = 0.5) the same stamps put the queries round(1.5) = 2 and 3 rows back
    h2 = np.full((3, m), 9.0)
    h2[0, 3] = h2[1, 4] = h2[2, 6] = 0.0
    assert sequence_distances(h2, (0.5,), ages=ages, rates=[10.0])[6] == 0.0
    # a lane without a rate, or no ages, keeps the frame lines
    assert np.array_equal(sequence_distances(h, (1.0, 2.0), ages=ages, rates=[None]), frames)
    assert np.array_equal(sequence_distances(h, (1.0, 2.0), rates=[10.0]), frames)
    # per lane: a forward lane of rows 0-4 and a lane of rows 9..5 met backwards, each with its own rate
    lanes = [np.arange(5), np.arange(9, 4, -1)]
    two = sequence_distances(np.zeros((2, m)), (1.0,), lanes=lanes, ages=np.array([0.1, 0.0]), rates=[10.0, 20.0])
    assert two.shape == (m,) and np.all(two == 0)
    with pytest.raises(ConfigError, match='ages'):
        sequence_distances(h, (1.0,), ages=np.zeros(2), rates=[10.0])
    with pytest.raises(ConfigError, match='rates'):
        sequence_distances(h, (1.0,), lanes=lanes, ages=ages, rates=[10.0])
    with pytest.raises(ConfigError, match='lines'):
        SequenceConfig(lines='metres')
    # the CLI's and the node's choices are the config's, the default first
    import argparse

    from i2p_rec_core.jobs.commands.common import add_sequence_lines_argument
    from i2p_rec_ros.params import PARAMETERS

    parser = argparse.ArgumentParser()
    add_sequence_lines_argument(parser)
    action = next(a for a in parser._actions if a.dest == 'sequence_lines')
    assert tuple(action.choices) == LINES == PARAMETERS['sequence_lines'].choices
    assert action.default == PARAMETERS['sequence_lines'].default == SequenceConfig().lines == LINES[0]


def test_lane_rates_from_the_map_stamps():
    stamps = np.repeat(np.arange(6) * 0.2, 2)  # 6 scans at 5 Hz, two views a scan (rows scan-major)
    lanes = [np.arange(0, 12, 2), np.arange(11, 0, -2)]  # the front view in drive order, the rear one reversed
    assert lane_rates(stamps, lanes) == pytest.approx([5.0, 5.0])
    assert lane_rates(stamps) == pytest.approx([5.0])  # one lane: the zero gaps between a scan's views left out
    assert lane_rates(np.zeros(4)) == [None] and lane_rates(np.zeros(1)) == [None]


def test_matcher_with_seconds_lines_uses_the_stream_stamps():
    h = np.full((3, 10), 9.0)
    h[0, 0] = h[1, 3] = h[2, 6] = 0.0
    seconds = SequenceMatcher(SequenceConfig(length=3, velocities=(1.0,), lines='seconds'), rates=[10.0])
    frames = SequenceMatcher(SequenceConfig(length=3, velocities=(1.0,), lines='frames'), rates=[10.0])
    for row, stamp in zip(h, (0.0, 0.3, 0.6)):
        got_s, got_f = seconds.push(row, stamp), frames.push(row, stamp)
    assert got_s[6] == 0.0 and got_f[6] > 0  # rates are used only with lines='seconds'
    unstamped = SequenceMatcher(SequenceConfig(length=3, velocities=(1.0,), lines='seconds'), rates=[10.0])
    for row in h:
        got_u = unstamped.push(row, None)
    assert np.array_equal(got_u, got_f)  # a stream without stamps keeps the frame lines


@pytest.fixture(scope='module')
def kitti_loc_setup(kitti_seq, tmp_path_factory):
    path = build_map(kitti_map_scans(kitti_seq), TrainingFreeDescriptor(), tmp_path_factory.mktemp('seq') / 'map')
    cam, config = kitti_seq.calib.camera, TrainingFreeDescriptor().bev_config
    bevs = {i: stereo_bev(*kitti_seq.read_pair(kitti_seq.frames[i]), cam, SgbmDepth(), config)
            for i in {*range(12), *range(0, 51, 4), 40}}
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


def test_a_stream_of_every_4th_frame_is_followed_in_seconds(kitti_seq, kitti_loc_setup):
    # A node that processes every 4th frame of the camera (5.5 m apart here) against a map of every frame: the
    # queries sit 4 map rows apart, beyond the frame lines' 0.5-2 rows a frame; the lines in seconds follow them.
    path, bevs = kitti_loc_setup
    times, gt = kitti_seq.times, kitti_seq.poses[:, :3, 3]
    loc = {lines: Localizer.from_paths(path, top_k=5, sequence=SequenceConfig(length=10, lines=lines))
           for lines in ('seconds', 'frames')}
    rate = 1.0 / np.median(np.diff(times))
    assert loc['seconds'].sequence_rates == pytest.approx([rate])  # the map's rows a second, from its stamps
    assert loc['frames'].sequence_rates is None
    assert Localizer.from_paths(path, top_k=5).sequence_rates is None  # sequence matching off
    for i in range(8, 48, 4):
        for lines, one in loc.items():
            got = one.localize(Query.from_bev(bevs[i]), stamp=float(times[i])).candidates[0]
            if lines == 'seconds':
                assert np.linalg.norm(gt[got.frame] - gt[i]) < 5, i
    # At frame 48's stamp the image of frame 0 (66 m back): alone it is answered there; the stream keeps frame 48's
    # place with the lines in seconds, and the frame lines, lagging the stream, follow the wrong image.
    alone = Localizer.from_paths(path, top_k=5).localize(Query.from_bev(bevs[0])).candidates[0]
    assert np.linalg.norm(gt[alone.frame] - gt[48]) > 40
    glitch = {lines: one.localize(Query.from_bev(bevs[0]), stamp=float(times[48])).candidates[0]
              for lines, one in loc.items()}
    assert np.linalg.norm(gt[glitch['seconds'].frame] - gt[48]) < 5
    assert np.linalg.norm(gt[glitch['frames'].frame] - gt[48]) > 40
