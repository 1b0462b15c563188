"""The node's pure-Python parts: stereo synchronizer, latest-frame worker, diagnostics counters."""

from __future__ import annotations

import threading
import time

import pytest

from i2p_rec_core.errors import ConfigError
from i2p_rec_ros.diagnostics import NodeStats, RateMeter, SequenceGaps
from i2p_rec_ros.worker import LatestFrameWorker
from msg_tools.sync import StereoSynchronizer

MS = 1_000_000  # ns


def test_exact_stamps_pair_in_either_order():
    sync = StereoSynchronizer(slop_s=0.0)
    assert sync.add_left(100 * MS, 'L0') is None
    pair = sync.add_right(100 * MS, 'R0')
    assert (pair.stamp_ns, pair.left, pair.right, pair.skew_ns) == (100 * MS, 'L0', 'R0', 0)
    assert sync.add_right(200 * MS, 'R1') is None
    pair = sync.add_left(200 * MS, 'L1')
    assert (pair.left, pair.right) == ('L1', 'R1')
    assert (sync.matched, sync.dropped, sync.pending()) == (2, 0, (0, 0))


def test_slop_accepts_near_and_refuses_far():
    sync = StereoSynchronizer(slop_s=0.005)
    sync.add_left(1000 * MS, 'L')
    pair = sync.add_right(1004 * MS, 'R')
    assert pair is not None and pair.stamp_ns == 1000 * MS and pair.skew_ns == 4 * MS
    sync.add_left(2000 * MS, 'L2')
    assert sync.add_right(2006 * MS, 'R2') is None
    assert sync.pending() == (1, 1)


def test_nearest_partner_wins_and_older_ones_are_dropped():
    sync = StereoSynchronizer(slop_s=0.02, queue_size=5)
    for t in (100, 133, 166):
        assert sync.add_left(t * MS, f'L{t}') is None
    pair = sync.add_right(160 * MS, 'R160')
    assert pair.left == 'L166' and pair.skew_ns == -6 * MS
    # L100 and L133 can never pair any more: counted, with the reason.
    assert sync.dropped == 2 and sync.pending() == (0, 0)
    assert sync.last_drop.reason == 'superseded' and sync.last_drop.side == 'left'


def test_late_message_is_dropped_at_once():
    sync = StereoSynchronizer(slop_s=0.0)
    sync.add_left(500 * MS, 'L')
    sync.add_right(500 * MS, 'R')
    assert sync.add_right(400 * MS, 'old') is None
    assert sync.pending() == (0, 0) and sync.dropped == 1 and sync.last_drop.reason == 'late'


def test_never_matching_stamps_overflow_and_explain():
    sync = StereoSynchronizer(slop_s=0.001, queue_size=3)
    for i in range(10):
        assert sync.add_left(i * 100 * MS, i) is None
        assert sync.add_right(i * 100 * MS + 50 * MS, i) is None
    assert sync.matched == 0
    assert sync.pending() == (3, 3)
    assert sync.dropped == 14
    text = sync.last_drop.describe(sync.slop_ns)
    assert 'overflow' in text and '50.0 ms away' in text and 'sync_slop is 1.0 ms' in text


def test_drop_without_any_partner_says_so():
    sync = StereoSynchronizer(slop_s=0.0, queue_size=1)
    sync.add_left(1 * MS, 'a')
    sync.add_left(2 * MS, 'b')
    assert 'no right image seen yet' in sync.last_drop.describe(sync.slop_ns)


def test_clear_forgets_queues_and_allows_time_jump_back():
    sync = StereoSynchronizer(slop_s=0.0)
    sync.add_left(9 * MS, 'L')
    sync.add_right(9 * MS, 'R')
    sync.add_left(10 * MS, 'x')
    sync.clear()
    assert sync.pending() == (0, 0)
    sync.add_left(1 * MS, 'L')  # a bag restarted: earlier stamps pair again
    assert sync.add_right(1 * MS, 'R') is not None


@pytest.mark.parametrize(('slop', 'queue'), [(-0.1, 5), (0.01, 0), (float('nan'), 5)])
def test_bad_settings_are_config_errors(slop, queue):
    with pytest.raises(ConfigError, match='sync'):
        StereoSynchronizer(slop_s=slop, queue_size=queue)


def test_worker_takes_latest_and_counts_drops():
    seen: list[int] = []
    gate = threading.Event()

    def handle(i: int) -> None:
        gate.wait(5)
        seen.append(i)

    worker = LatestFrameWorker(handle).start()
    try:
        assert worker.submit(0)
        deadline = time.monotonic() + 5
        while not worker.busy and time.monotonic() < deadline:
            time.sleep(0.001)
        # Frame 0 is being handled: 1..9 come in while it runs, only 9 may survive.
        for i in range(1, 10):
            worker.submit(i)
        assert worker.pending == 1
        gate.set()
        assert worker.wait_idle(5)
    finally:
        assert worker.stop()
    assert seen == [0, 9]
    assert (worker.submitted, worker.processed, worker.dropped) == (10, 2, 8)


def test_worker_backlog_answers_a_burst_in_order_and_stays_bounded():
    """backlog=4: a burst of 4 while one frame runs is handled in full, in order; a flood keeps the newest 4."""
    seen: list[int] = []
    gate = threading.Event()

    def handle(i: int) -> None:
        gate.wait(5)
        seen.append(i)

    worker = LatestFrameWorker(handle, backlog=4).start()
    try:
        worker.submit(0)
        deadline = time.monotonic() + 5
        while not worker.busy and time.monotonic() < deadline:
            time.sleep(0.001)
        assert all(worker.submit(i) for i in range(1, 5)) and worker.pending == 4
        gate.set()
        assert worker.wait_idle(5)
        assert seen == [0, 1, 2, 3, 4] and worker.dropped == 0
        gate.clear()
        worker.submit(10)
        deadline = time.monotonic() + 5
        while not worker.busy and time.monotonic() < deadline:
            time.sleep(0.001)
        results = [worker.submit(i) for i in range(11, 21)]  # 10 while 10 runs: 11..16 pushed out
        assert results == [True] * 4 + [False] * 6 and worker.pending == 4
        gate.set()
        assert worker.wait_idle(5)
    finally:
        assert worker.stop()
    assert seen[5:] == [10, 17, 18, 19, 20] and worker.dropped == 6
    with pytest.raises(ConfigError, match='backlog must be >= 1'):
        LatestFrameWorker(handle, backlog=0)


def test_worker_rate_limit_takes_the_newest_of_a_backlog():
    starts: list[int] = []
    worker = LatestFrameWorker(starts.append, min_interval_s=0.3, backlog=4).start()
    try:
        worker.submit(0)
        assert worker.wait_idle(2)
        for i in range(1, 4):  # within the pause: the newest is taken, the others dropped
            worker.submit(i)
        assert worker.wait_idle(2)
    finally:
        worker.stop()
    assert starts == [0, 3] and worker.dropped == 2


def test_worker_survives_errors_and_reports_them():
    errors: list[BaseException] = []

    def handle(i: int) -> None:
        if i == 1:
            msg = 'bad frame'
            raise ValueError(msg)

    worker = LatestFrameWorker(handle, on_error=errors.append).start()
    try:
        for i in range(3):
            worker.submit(i)
            assert worker.wait_idle(5)
    finally:
        worker.stop()
    assert worker.processed == 3 and worker.errors == 1
    assert [str(e) for e in errors] == ['bad frame']


def test_worker_rate_limit_keeps_newest():
    starts: list[tuple[float, int]] = []
    worker = LatestFrameWorker(lambda i: starts.append((time.monotonic(), i)), min_interval_s=0.2).start()
    try:
        worker.submit(0)
        assert worker.wait_idle(2)
        for i in range(1, 6):  # all within the 0.2 s pause: only the last is handled
            worker.submit(i)
            time.sleep(0.01)
        assert worker.wait_idle(2)
    finally:
        worker.stop()
    assert [i for _, i in starts] == [0, 5]
    assert starts[1][0] - starts[0][0] >= 0.19
    assert worker.dropped == 4


def test_worker_stop_is_prompt_and_refuses_more():
    worker = LatestFrameWorker(lambda i: None).start()
    assert worker.stop(1.0)
    assert not worker.submit(1)


def test_rate_meter():
    m = RateMeter(window_s=1.0)
    for i in range(11):
        m.tick(100.0 + i * 0.1)
    assert m.rate(now=101.0) == pytest.approx(10.0)
    assert m.rate(now=103.0) == 0.0


def test_sequence_gaps_count_what_one_publisher_sent_and_nobody_took():
    g = SequenceGaps()
    assert [g.add(n, 1) for n in (7, 8, 11, 12)] == [0, 0, 2, 0]  # the first sets the count going; 9, 10 missed
    assert g.missed == 2
    assert g.add(3, 1) == 0 and g.add(5, 1) == 1  # a restarted publisher starts over, then counts again
    assert g.add(9, 2) == 0 and g.add(20, 2) == 0 and g.add(30, 1) == 0  # two publishers: their numbers mix
    assert g.add(None, 1) == 0 and g.add(0, 1) == 0 and g.add(32, 1) == 0  # no numbers from the middleware
    assert g.add(34, 1) == 1 and g.missed == 4


def test_node_stats_snapshot_levels_and_values():
    stats = NodeStats(error_hold_s=60)
    snap = stats.snapshot(dropped=0, unmatched=0)
    assert snap.level == 0 and snap.message == 'waiting for images'
    stats.frame_in()
    stats.frame_skipped('left image encoding mono16 not supported')
    snap = stats.snapshot(dropped=0, unmatched=0)
    assert snap.level == 2 and 'mono16' in snap.message
    stats.frame_in()
    snap = stats.snapshot(dropped=0, unmatched=0)
    assert snap.value('confidence p50') == snap.value('confidence last') == 'n/a'
    stats.frame_out(120.0, 0.5, 1.5, {'depth': 90.0, 'total': 110.0}, confidence=0.3)
    stats.frame_out(80.0, 1.0, 3.0, {'depth': 70.0, 'total': 75.0}, confidence=0.1, handed_off=True)
    stats.frame_refused('empty BEV')
    stats.frame_refused('empty BEV')
    stats.stamp_jump()
    snap = stats.snapshot(dropped=3, unmatched=1, pending=1, handoff='handed off', extra=[('publishers x', '1')])
    assert snap.value('confidence p50') == '0.200' and snap.value('confidence last') == '0.100'
    assert snap.value('initialposes published') == '1' and snap.value('initialpose') == 'handed off'
    assert snap.value('frames refused (empty BEV)') == '2' and snap.value('stamp jumps') == '1'
    assert snap.value('publishers x') == '1'
    assert snap.level == 1  # the error is recent
    assert snap.value('frames dropped') == '3' and snap.value('frames unmatched') == '1'
    assert snap.value('frames answered') == '2' and snap.value('frames skipped') == '1'
    assert snap.value('latency p50 (ms)') == '100.0' and snap.value('latency last (ms)') == '80.0'
    assert snap.value('depth mean (ms)') == '80.0' and snap.value('search mean (ms)') == 'n/a'
    assert snap.value('node overhead p50 (ms)') == '3.0' and snap.value('conversion p50 (ms)') == '0.8'
    assert snap.value('last error') == 'frame refused: empty BEV'
    # an input problem (publishers, but no complete frame) turns the status WARN with its message
    warned = NodeStats().snapshot(0, 0, warning='no image arrived')
    assert warned.level == 1 and warned.message == 'no image arrived'


def test_superseded_drop_reports_its_nearest_chance():
    sync = StereoSynchronizer(slop_s=0.01)
    sync.add_left(400 * MS, 'L4')
    sync.add_right(450 * MS, 'R45')
    sync.add_left(500 * MS, 'L5')
    assert sync.add_right(500 * MS, 'R5').left == 'L5'
    assert sync.dropped == 2
    # Both stale images were 50 ms from their closest partner, whichever was discarded last.
    assert '50.0 ms away' in sync.last_drop.describe(sync.slop_ns)


def test_stamp_watch_notices_jumps_not_jitter():
    from msg_tools import StampWatch

    w = StampWatch(backward_s=1.0, forward_s=5.0)
    s = 1_000 * 10**9
    assert w.check(s) is None and w.check(s + 100 * MS) is None
    assert w.check(s + 50 * MS) is None  # the other camera's image, a little older: no jump
    assert w.check(s - 100 * 10**9) == 'backward' and w.last_jump_s == pytest.approx(-100.1)
    assert w.check(s - 100 * 10**9 + 100 * MS) is None  # the new stream goes on from there
    assert w.check(s + 10**10) == 'forward' and w.jumps == 2


def test_worker_discards_the_waiting_frame():
    import threading

    gate = threading.Event()
    seen = []
    worker = LatestFrameWorker(lambda f: (gate.wait(5), seen.append(f))).start()
    try:
        worker.submit('a')
        assert worker.wait_idle(0.0) is False
        time.sleep(0.05)  # 'a' is being handled
        worker.submit('b')
        assert worker.discard_pending() == 1 and worker.pending == 0 and worker.dropped == 0
        gate.set()
        assert worker.wait_idle(5)
    finally:
        worker.stop()
    assert seen == ['a']


def _wait_for(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.001)
    return predicate()


def test_worker_two_stages_overlap_keep_order_and_hold_two_frames_at_most():
    """With ``finish``, the first stage works on frame n+1 while the second runs frame n; frames finish in order;
    the first stage takes no new frame while its last one waits for the second; None ends a frame in stage one."""
    events: list[tuple[str, int]] = []
    lock = threading.Lock()
    gate = threading.Event()

    def handle(i: int) -> int | None:
        with lock:
            events.append(('handle', i))
        return None if i == 3 else i

    def finish(i: int) -> None:
        gate.wait(5)
        with lock:
            events.append(('finish', i))

    worker = LatestFrameWorker(handle, backlog=4, finish=finish).start()
    try:
        assert worker.stages == 2
        worker.submit(0)
        worker.submit(1)
        # frame 0 waits in finish (the gate), frame 1's first stage runs meanwhile
        assert _wait_for(lambda: ('handle', 1) in events)
        assert ('finish', 0) not in events and worker.busy
        worker.submit(2)
        time.sleep(0.1)  # frame 1 waits for the second stage: frame 2 is not taken yet
        assert ('handle', 2) not in events and worker.pending == 1
        gate.set()
        assert worker.wait_idle(5)
        worker.submit(3)  # ends in the first stage
        worker.submit(4)
        assert worker.wait_idle(5)
    finally:
        assert worker.stop()
    assert [i for s, i in events if s == 'handle'] == [0, 1, 2, 3, 4]
    assert [i for s, i in events if s == 'finish'] == [0, 1, 2, 4]
    assert (worker.submitted, worker.processed, worker.dropped, worker.errors) == (5, 5, 0, 0)


def test_worker_two_stages_survive_errors_in_either_stage():
    errors: list[str] = []
    finished: list[int] = []

    def handle(i: int) -> int:
        if i == 1:
            msg = 'bad depth'
            raise ValueError(msg)
        return i

    def finish(i: int) -> None:
        if i == 2:
            msg = 'bad search'
            raise RuntimeError(msg)
        finished.append(i)

    worker = LatestFrameWorker(handle, on_error=lambda e: errors.append(str(e)), finish=finish).start()
    try:
        for i in range(4):
            worker.submit(i)
            assert worker.wait_idle(5)
    finally:
        assert worker.stop()
    assert finished == [0, 3] and errors == ['bad depth', 'bad search']
    assert (worker.processed, worker.errors) == (4, 2)
