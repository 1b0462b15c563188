"""Evaluation metrics on tiny arrays whose answers are worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from i2p_rec_core.errors import ConfigError
from i2p_rec_core.jobs.evaluate import (
    confidence_metrics,
    distance_matrix,
    error_stats,
    evaluate_retrieval,
    exclude_by_time,
    heading_recall,
    one_percent_n,
    positives_mask,
    precision_curve,
    random_recall_at_1,
    rank_with_mask,
    recall_at_n,
    save_evaluation_plot,
    threshold_sweep,
    top1_errors,
)
from i2p_rec_core.retrieval.confidence import confident_enough, place_confidence

# Map: 5 places on a line, 10 m apart. Queries sit near places 0, 2 and 4, and one far away.
MAP = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [40, 0, 0]])
QUERIES = np.array([[1.0, 0, 0], [21, 0, 0], [39, 0, 0], [500, 0, 0]])


def test_recall_at_n_by_hand():
    positives = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=bool)
    # q0 right at rank 1; q1's positive (row 1) at rank 3; q2's (row 2) never retrieved; q3 has none.
    predictions = np.array([[0, 1, 2], [0, 2, 1], [0, 1, 0], [2, 1, 0]])
    r = recall_at_n(predictions, positives, (1, 2, 3, 10))
    # answerable = 3 queries
    assert r == {1: pytest.approx(1 / 3), 2: pytest.approx(1 / 3), 3: pytest.approx(2 / 3), 10: pytest.approx(2 / 3)}


def test_recall_ignores_padding_and_checks_shapes():
    positives = np.array([[True, False]])
    assert recall_at_n(np.array([[-1, 0]]), positives, (1, 2)) == {1: 0.0, 2: 1.0}
    assert math.isnan(recall_at_n(np.array([[0]]), np.array([[False]]), (1,))[1])
    with pytest.raises(ConfigError, match='share Q'):
        recall_at_n(np.zeros((2, 1), int), np.zeros((3, 4), bool))
    with pytest.raises(ConfigError, match='N >= 1'):
        recall_at_n(np.zeros((1, 1), int), np.ones((1, 1), bool), (0,))


def test_distances_positives_and_one_percent():
    d = distance_matrix(QUERIES, MAP)
    assert d.shape == (4, 5)
    assert d[0].tolist() == pytest.approx([1, 9, 19, 29, 39])
    pos = positives_mask(d, 10.0)
    assert pos.tolist() == [[True, True, False, False, False], [False, False, True, True, False],
                            [False, False, False, True, True], [False] * 5]
    assert [one_percent_n(n) for n in (1, 49, 50, 151, 250, 4541)] == [1, 1, 1, 2, 2, 45]


def test_random_recall_exact():
    pos = positives_mask(distance_matrix(QUERIES, MAP), 10.0)
    # 2/5, 2/5, 2/5 over the three answerable queries
    assert random_recall_at_1(pos) == pytest.approx((2 + 2 + 2) / 15)
    cand = np.ones((4, 5), bool)
    cand[:, 0] = False
    pos_c = pos & cand
    # q0: 1 of 4; q1: 2 of 4; q2: 2 of 4
    assert random_recall_at_1(pos_c, cand) == pytest.approx((1 + 2 + 2) / 12)


def test_errors_and_sweep():
    pred = np.array([[0, 1], [4, 2], [3, 4], [0, 1]])
    err = top1_errors(pred, QUERIES, MAP)
    assert err.tolist() == pytest.approx([1, 19, 9, 500])
    stats = error_stats(err)
    assert stats['median'] == pytest.approx(14.0)
    assert stats['p90'] == pytest.approx(np.percentile([1, 19, 9, 500], 90))
    assert math.isnan(error_stats(np.array([np.nan]))['median'])
    sweep = threshold_sweep(pred, distance_matrix(QUERIES, MAP), (5, 10, 20))
    # 5 m: answerable q0, q1, q2; q0 right (1 m), q1 wrong (19 m), q2 wrong (9 m) -> 1/3
    # 10 m: q2 right -> 2/3; 20 m: q1 right too -> 3/3 (q3 still has none)
    assert sweep == {5.0: pytest.approx(1 / 3), 10.0: pytest.approx(2 / 3), 20.0: pytest.approx(1.0)}


def test_time_exclusion_and_masked_ranking():
    cand = exclude_by_time(np.array([0.0, 5.0]), np.array([0.0, 1.0, 3.0, 10.0]), 2.0)
    assert cand.tolist() == [[False, False, True, True], [True, True, False, True]]
    order = np.array([[0, 1, 2, 3], [2, 3, 1, 0]])
    assert rank_with_mask(order, cand, 3).tolist() == [[2, 3, -1], [3, 1, 0]]
    assert rank_with_mask(order, None, 2).tolist() == [[0, 1], [2, 3]]


def test_evaluate_retrieval_report_and_plot(tmp_path):
    pred = np.array([[0, 1, 2], [2, 1, 0], [4, 3, 2], [0, 1, 2]])
    ev = evaluate_retrieval(pred, QUERIES, MAP, threshold=10.0, query_frames=np.array([0, 2, 4, 9]),
                            map_frames=np.arange(5), extra_thresholds=(3,))
    r = ev.report
    assert r['recall@1'] == 1.0 and r['recall@1%'] == 1.0 and r['recall@1%_n'] == 1
    assert r['queries_without_positive'] == 1
    assert r['recall@1_at_3m'] == pytest.approx(1.0)
    assert r['exact@1'] == pytest.approx(1.0)  # query frame 9 is not in the map: left out
    assert set(r) >= {'recall@1', 'recall@1%', 'recall_at_n', 'threshold_sweep', 'random_recall@1', 'top1_error_m'}
    assert len(r['recall_at_n']) == 25 and len(r['threshold_sweep']) == 10
    assert ev.correct.tolist() == [True, True, True, False]
    out = tmp_path / 'eval.png'
    save_evaluation_plot(ev, out, title='tiny')
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_recall_by_heading_by_hand():
    # Map headings: places 0, 1 face +x; place 2 is turned 90 deg; place 3 faces -3 rad; place 4 faces +x.
    map_yaw = np.array([0.0, 0.0, math.pi / 2, -3.0, 0.0])
    # Query 2 faces 3 rad: place 3 is only 2*pi - 6 rad = 16.2 deg away across the +-pi wrap.
    query_yaw = np.array([0.0, 0.0, 3.0, 0.0])
    pos = positives_mask(distance_matrix(QUERIES, MAP), 10.0)
    # positives: q0 {0, 1}: best turn 0; q1 {2, 3}: 90 and 171.9 deg -> 90; q2 {3, 4}: 16.2 and 171.9 -> 16.2
    pred = np.array([[0], [1], [4], [0]])  # q1's top-1 (place 1, 11 m away) is wrong
    out = heading_recall(pred, pos, query_yaw, map_yaw)
    assert list(out) == ['0-30', '30-60', '60-90', '90-180']
    assert out['0-30'] == {'queries': 2, 'recall@1': 1.0}
    assert out['30-60'] == out['60-90'] == {'queries': 0, 'recall@1': None}
    assert out['90-180'] == {'queries': 1, 'recall@1': 0.0}  # exactly 90 deg falls in [90, 180]
    ev = evaluate_retrieval(pred, QUERIES, MAP, 10.0, query_yaw=query_yaw, map_yaw=map_yaw)
    assert ev.report['recall@1_by_heading'] == out
    assert 'recall@1_by_heading' not in evaluate_retrieval(pred, QUERIES, MAP, 10.0).report
    with pytest.raises(ConfigError, match='do not fit'):
        heading_recall(pred, pos, query_yaw[:3], map_yaw)
    with pytest.raises(ConfigError, match='from 0 to 180'):
        heading_recall(pred, pos, query_yaw, map_yaw, edges_deg=(0, 90))


def test_confidence_metrics_by_hand():
    # sorted by confidence: 0.9 R, 0.8 R, 0.7 W, 0.6 R, 0.5 W (R = right top-1, W = wrong)
    conf = np.array([0.6, 0.9, 0.5, 0.7, 0.8])
    right = np.array([True, True, False, False, True])
    m = confidence_metrics(conf, right)
    # right vs wrong pairs: (0.9, 0.8, 0.6) x (0.7, 0.5): 5 of 6 ordered right
    assert m['auc'] == pytest.approx(5 / 6)
    # precision at each right answer: 1/1, 2/2, 3/4
    assert m['average_precision'] == pytest.approx((1 + 1 + 0.75) / 3)
    # keeping >= 0.8 gives precision 1.0 and recall 2/5; no threshold keeps 3 right at >= 0.95
    assert m['recall_at_precision']['0.95'] == {'recall': pytest.approx(0.4), 'min_confidence': 0.8}
    assert m['recall_at_precision']['0.99'] == m['recall_at_precision']['0.95']
    low = confidence_metrics(conf, right, precisions=(0.6,))['recall_at_precision']['0.6']
    # >= 0.6 keeps 3 right of 4 (precision 0.75), keeping all adds only a wrong one: the same recall 3/5, and
    # of equal recalls the higher threshold (the better precision) is reported
    assert low == {'recall': pytest.approx(0.6), 'min_confidence': 0.6}
    # ties are kept or dropped together: two answers at 0.5, one right, one wrong
    tie = confidence_metrics(np.array([0.5, 0.5]), np.array([True, False]))
    assert tie['auc'] == 0.5 and tie['recall_at_precision']['0.95'] == {'recall': 0.0, 'min_confidence': None}
    assert confidence_metrics(np.array([0.2]), np.array([True]))['auc'] is None
    with pytest.raises(ConfigError, match='same length'):
        confidence_metrics(conf, right[:4])
    # through evaluate_retrieval: only the answerable queries count (the 4th query has no positive)
    pred = np.array([[0], [1], [4], [0]])  # q1's top-1 is wrong
    ev = evaluate_retrieval(pred, QUERIES, MAP, 10.0, confidence=np.array([0.9, 0.1, 0.8, 0.99]))
    assert ev.report['confidence']['auc'] == 1.0
    assert ev.report['confidence']['recall_at_precision']['0.99'] == {'recall': pytest.approx(2 / 3),
                                                                       'min_confidence': 0.8}


def test_place_confidence_by_hand():
    xyz = np.array([[0.0, 0, 0], [5, 0, 0], [30, 0, 0], [60, 0, 0]])
    rows = np.array([0, 1, 2, 3])
    dist = np.array([0.4, 0.5, 0.8, 1.0])
    # the best other place is row 2 (30 m away; row 1 is the same place, 5 m away): 1 - 0.4 / 0.8
    assert place_confidence(0, rows, dist, xyz) == pytest.approx(0.5)
    # order and pads do not matter
    assert place_confidence(0, np.array([2, -1, 0, 1]), np.array([0.8, 9.0, 0.4, 0.5]), xyz) == pytest.approx(0.5)
    # the BEV check may answer with a row that is not the nearest descriptor: it is its own distance that counts
    assert place_confidence(1, rows, dist, xyz) == pytest.approx(1 - 0.5 / 0.8)
    # nothing beyond the radius in the list: the last distance, a lower bound of d2 (never overstated)
    assert place_confidence(0, rows[:2], dist[:2], xyz) == pytest.approx(1 - 0.4 / 0.5)
    assert place_confidence(0, rows[:1], dist[:1], xyz) is None
    # a better-matching other place clips to 0
    assert place_confidence(0, rows, np.array([0.9, 0.5, 0.8, 1.0]), xyz) == 0.0
    with pytest.raises(ConfigError, match='not in the ranking'):
        place_confidence(3, rows[:2], dist[:2], xyz)
    with pytest.raises(ConfigError, match='same length'):
        place_confidence(0, rows, dist[:2], xyz)


def test_confidence_gate():
    assert confident_enough(None, 0.0) and confident_enough(0.0, 0.0)  # a zero gate passes everything
    assert confident_enough(0.3, 0.3) and not confident_enough(0.29, 0.3)
    assert not confident_enough(None, 0.1)  # a confidence that cannot be told passes no real gate


def test_precision_curve_and_the_gating_panel(tmp_path):
    conf = np.array([0.6, 0.9, 0.5, 0.7, 0.8])
    right = np.array([True, True, False, False, True])
    t, precision, recall = precision_curve(conf, right)
    assert t.tolist() == [0.9, 0.8, 0.7, 0.6, 0.5]
    assert precision.tolist() == pytest.approx([1, 1, 2 / 3, 3 / 4, 3 / 5])
    assert recall.tolist() == pytest.approx([0.2, 0.4, 0.4, 0.6, 0.6])
    # The plot gets a fourth panel when the answers' confidence is known.
    pred = np.array([[0, 1, 2], [2, 1, 0], [4, 3, 2], [0, 1, 2]])
    plain, gated = tmp_path / 'plain.png', tmp_path / 'gated.png'
    save_evaluation_plot(evaluate_retrieval(pred, QUERIES, MAP, 10.0), plain)
    ev = evaluate_retrieval(pred, QUERIES, MAP, 10.0, confidence=np.array([0.3, 0.2, 0.1, 0.5]))
    assert np.array_equal(ev.confidence, [0.3, 0.2, 0.1, 0.5])
    save_evaluation_plot(ev, gated)

    def width(png):  # the PNG header's IHDR width
        return int.from_bytes(png.read_bytes()[16:20], 'big')

    assert width(gated) > width(plain)


def test_per_query_csv_by_hand():
    """One row a query: a right answer (its own scan first), a wrong one whose positive is 2nd (its own scan not in the
    map), and a refused frame (empty ranking)."""
    import csv
    import io

    from i2p_rec_core.jobs.evaluate import PER_QUERY_COLUMNS, per_query_csv

    map_xyz = np.array([[0.0, 0, 0], [20.0, 0, 0], [40.0, 0, 0]])
    query_xyz = np.array([[1.0, 0, 0], [41.0, 0, 0], [20.0, 0, 0]])
    pred = np.array([[0, 1, 2], [1, 2, 0], [-1, -1, -1]])
    ev = evaluate_retrieval(pred, query_xyz, map_xyz, 10.0, confidence=np.array([0.5, 0.1, np.nan]))
    text = per_query_csv(ev, np.array([7, 12, 9]), np.array([7, 8, 9]), refused=['', '', 'empty BEV'],
                         query_yaw=np.zeros(3), answer_yaw=np.array([0.1, np.pi, np.nan]), same_time=True)
    rows = list(csv.DictReader(io.StringIO(text)))
    assert tuple(rows[0]) == PER_QUERY_COLUMNS and [r['frame'] for r in rows] == ['7', '12', '9']
    a, b, c = rows
    assert (a['correct'], a['top1_frame'], a['top1_error_m'], a['first_positive_rank'], a['own_scan_rank']) == \
        ('1', '7', '1.000', '1', '1')
    assert a['confidence'] == '0.5000' and float(a['heading_error_deg']) == pytest.approx(math.degrees(0.1), abs=0.01)
    assert (b['correct'], b['top1_frame'], b['top1_error_m'], b['first_positive_rank'], b['own_scan_rank']) == \
        ('0', '8', '21.000', '2', '')
    assert b['heading_error_deg'] == '180.00'
    assert (c['refused'], c['correct'], c['top1_row'], c['first_positive_rank'], c['confidence']) == \
        ('empty BEV', '0', '', '', '')
