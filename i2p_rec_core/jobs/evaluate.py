"""Place-recognition metrics as pure functions on arrays, and the report / plot of one evaluation.

Conventions (the paper's, and the usual visual-place-recognition ones):

* A query's **positives** are the map rows whose ground-truth position lies within a threshold
  (default 10 m) of the query's position, among the rows the protocol allows (``candidates``).
* **recall@N** is the share of queries whose top-N retrieved rows hold at least one positive.
  Queries without any positive in the map cannot be answered right by any method; they are left
  out of every recall and counted separately (``queries_without_positive``), as in NetVLAD and
  PointNetVLAD evaluations.
* **recall@1 %** uses N = round(1 % of the map size), at least 1.
* **random-guess recall@1** is exact, not sampled: a uniform pick among a query's candidate rows
  is right with probability ``#positives / #candidates``; its mean over the answerable queries.
* **confidence metrics**: how well a per-query confidence (:mod:`i2p_rec_core.retrieval.confidence`) tells a
  right top-1 from a wrong one, over the answerable queries: the AUC (the chance that a right answer
  scores above a wrong one), the average precision of the answers sorted by confidence, and for a
  precision p the largest recall (right answers kept / answerable queries) when only answers with
  confidence >= a threshold are kept, with that threshold.
* **recall@1 by heading**: the answerable queries split by how far the best-aligned positive is turned
  from the query (the smallest heading difference among its positives; 0-30, 30-60, 60-90, 90-180
  degrees). The camera sees a cone and the map scans are cut to the same cone, so a place revisited
  only from another direction (a crossing, a drive the other way) shares little of the view.

Arrays: ``predictions`` int64 [Q, K] map rows best first (-1 = none), positions float [Q|N, 3]
in one map frame, ``candidates`` bool [Q, N] (None = every row).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError

__all__ = [
    'DIRECTIONS',
    'HEADING_EDGES_DEG',
    'PER_QUERY_COLUMNS',
    'PRECISIONS',
    'THRESHOLDS',
    'TOP_N',
    'Evaluation',
    'MotionFeed',
    'confidence_metrics',
    'cross_drive_transform',
    'direction_recall',
    'distance_matrix',
    'error_stats',
    'evaluate_retrieval',
    'exclude_by_time',
    'heading_errors',
    'heading_recall',
    'motion_history',
    'one_percent_n',
    'per_query_csv',
    'positives_mask',
    'precision_curve',
    'random_recall_at_1',
    'rank_with_mask',
    'recall_at_n',
    'replay_metrics',
    'retrieve',
    'save_evaluation_plot',
    'threshold_sweep',
    'top1_errors',
]

#: recall@N curve
TOP_N: tuple[int, ...] = tuple(range(1, 26))
#: positive thresholds of the recall@1-vs-threshold curve (metres)
THRESHOLDS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)
#: bucket edges of recall@1 by heading (degrees; the training positives' limit is 60)
HEADING_EDGES_DEG: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 180.0)
#: precisions at which the confidence metrics report the recall kept and the threshold
PRECISIONS: tuple[float, ...] = (0.95, 0.99)


def distance_matrix(query_xyz: np.ndarray, map_xyz: np.ndarray) -> np.ndarray:
    """float64 [Q, N] Euclidean distances between query and map positions (float [Q, 3], [N, 3])."""
    q = np.asarray(query_xyz, dtype=np.float64)
    m = np.asarray(map_xyz, dtype=np.float64)
    if q.ndim != 2 or m.ndim != 2 or q.shape[1] != m.shape[1]:
        msg = f'positions must be [Q, d] and [N, d] with one d, got {q.shape} and {m.shape}'
        raise ConfigError(msg)
    d2 = (q * q).sum(1)[:, None] + (m * m).sum(1)[None, :] - 2.0 * q @ m.T
    return np.sqrt(np.maximum(d2, 0.0))


def positives_mask(distances: np.ndarray, threshold: float, candidates: np.ndarray | None = None) -> np.ndarray:
    """bool [Q, N]: map rows within ``threshold`` metres of each query (and allowed by ``candidates``)."""
    pos = np.asarray(distances) <= threshold
    if candidates is not None:
        pos &= candidates
    return pos


def exclude_by_time(query_times: np.ndarray, map_times: np.ndarray, seconds: float) -> np.ndarray:
    """bool [Q, N] candidates of the single-sequence revisit protocol: map rows more than ``seconds``
    away in time from the query (so the query's own pass cannot answer it)."""
    q = np.asarray(query_times, dtype=np.float64)[:, None]
    m = np.asarray(map_times, dtype=np.float64)[None, :]
    return np.abs(q - m) > seconds


def recall_at_n(predictions: np.ndarray, positives: np.ndarray, ns: Sequence[int] = TOP_N) -> dict[int, float]:
    """recall@N for each N in ``ns`` over the queries that have at least one positive.

    Args:
        predictions: int [Q, K] retrieved map rows, best first; -1 pads a short list.
        positives: bool [Q, N] ground truth.
        ns: the N values; an N larger than K counts the K retrieved.
    Returns:
        {N: recall in [0, 1]}; NaN for every N when no query has a positive.
    """
    pred = np.asarray(predictions, dtype=np.int64)
    pos = np.asarray(positives, dtype=bool)
    if pred.ndim != 2 or pos.ndim != 2 or pred.shape[0] != pos.shape[0]:
        msg = f'predictions [Q, K] and positives [Q, N] must share Q, got {pred.shape} and {pos.shape}'
        raise ConfigError(msg)
    answerable = pos.any(axis=1)
    rows = np.arange(len(pred))[:, None]
    hit = np.where(pred >= 0, pos[rows, np.clip(pred, 0, None)], False)  # bool [Q, K]
    first_hit = np.where(hit.any(axis=1), hit.argmax(axis=1), np.iinfo(np.int64).max)  # 0-based rank
    n_ans = int(answerable.sum())
    out: dict[int, float] = {}
    for n in ns:
        if n < 1:
            msg = f'recall@N needs N >= 1, got {n}'
            raise ConfigError(msg)
        out[int(n)] = float(((first_hit < n) & answerable).sum() / n_ans) if n_ans else float('nan')
    return out


def one_percent_n(map_size: int) -> int:
    """N of recall@1 %: round(1 % of the map), at least 1."""
    return max(1, round(0.01 * map_size))


def top1_errors(predictions: np.ndarray, query_xyz: np.ndarray, map_xyz: np.ndarray) -> np.ndarray:
    """float64 [Q] position error of each query's top-1 row (NaN where nothing was retrieved)."""
    top1 = np.asarray(predictions, dtype=np.int64)[:, 0]
    q = np.asarray(query_xyz, dtype=np.float64)
    m = np.asarray(map_xyz, dtype=np.float64)
    err = np.full(len(top1), np.nan)
    ok = top1 >= 0
    err[ok] = np.linalg.norm(m[top1[ok]] - q[ok], axis=1)
    return err


def error_stats(errors: np.ndarray) -> dict[str, float]:
    """Median and 90th percentile (metres) of finite errors; NaN when there are none."""
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {'median': float('nan'), 'p90': float('nan')}
    return {'median': float(np.median(e)), 'p90': float(np.percentile(e, 90))}


def threshold_sweep(
    predictions: np.ndarray, distances: np.ndarray, thresholds: Sequence[float] = THRESHOLDS,
    candidates: np.ndarray | None = None,
) -> dict[float, float]:
    """recall@1 as the positive threshold grows: {threshold_m: recall@1}."""
    return {float(t): recall_at_n(predictions, positives_mask(distances, t, candidates), (1,))[1]
            for t in thresholds}


def random_recall_at_1(positives: np.ndarray, candidates: np.ndarray | None = None) -> float:
    """Expected recall@1 of a uniformly random pick among each query's candidates (exact)."""
    pos = np.asarray(positives, dtype=bool)
    n_cand = pos.shape[1] * np.ones(len(pos)) if candidates is None else np.asarray(candidates).sum(1)
    n_pos = pos.sum(1)
    ans = n_pos > 0
    if not ans.any():
        return float('nan')
    return float(np.mean(n_pos[ans] / n_cand[ans]))


def confidence_metrics(
    confidence: np.ndarray, correct: np.ndarray, precisions: Sequence[float] = PRECISIONS,
) -> dict:
    """How well ``confidence`` float [Q] separates right (``correct`` bool [Q]) from wrong top-1 answers.

    Pass the answerable queries only; NaN confidences count as 0 (an answer nobody would keep).
    Returns:
        ``{"auc", "average_precision", "recall_at_precision": {"0.95": {"recall", "min_confidence"}, ...}}``;
        ``auc`` is None unless both right and wrong answers exist, ``min_confidence`` None where no
        threshold reaches the precision (``recall`` then 0).
    """
    c = np.nan_to_num(np.asarray(confidence, dtype=np.float64), nan=0.0)
    y = np.asarray(correct, dtype=bool)
    if c.shape != y.shape or c.ndim != 1:
        msg = f'confidence {c.shape} and correct {y.shape} must be one list of the same length'
        raise ConfigError(msg)
    n, n_right = len(y), int(y.sum())
    auc = None
    if 0 < n_right < n:
        right, wrong = c[y], c[~y]
        auc = float((right[:, None] > wrong[None, :]).mean() + 0.5 * (right[:, None] == wrong[None, :]).mean())
    ranked = _by_confidence(c, y)
    _, ys, kept_right = ranked
    ap = float((kept_right / np.arange(1, n + 1))[ys].sum() / n_right) if n_right else 0.0
    thresholds, precision, recall = _curve(*ranked)
    at: dict[str, dict] = {}
    for p in precisions:
        ok = np.flatnonzero(precision >= p)
        if len(ok) == 0:
            at[f'{p:g}'] = {'recall': 0.0, 'min_confidence': None}
            continue
        best = ok[np.argmax(recall[ok])]
        at[f'{p:g}'] = {'recall': float(recall[best]), 'min_confidence': float(thresholds[best])}
    return {'auc': auc, 'average_precision': ap, 'recall_at_precision': at}


def precision_curve(confidence: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, precision, recall) float64 [T]: keeping the answers with confidence >= each distinct
    threshold (highest first), the share of kept answers that are right, and right kept / all answers."""
    c = np.nan_to_num(np.asarray(confidence, dtype=np.float64), nan=0.0)
    return _curve(*_by_confidence(c, np.asarray(correct, dtype=bool)))


def _by_confidence(c: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The answers sorted by confidence, highest first: (confidences, right or not, right ones so far)."""
    order = np.argsort(-c, kind='stable')
    ys = y[order]
    return c[order], ys, np.cumsum(ys)


def _curve(cs: np.ndarray, ys: np.ndarray, kept_right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # A threshold keeps whole groups of equal confidence: only the last index of each group is a choice.
    n = len(ys)
    ends = np.flatnonzero(np.r_[cs[1:] != cs[:-1], True]) if n else np.array([], dtype=np.int64)
    return cs[ends], kept_right[ends] / (ends + 1), kept_right[ends] / max(n, 1)


def _turn_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees in [0, 180]: how far heading ``a`` is turned from ``b`` (radians)."""
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))))


def heading_recall(
    predictions: np.ndarray, positives: np.ndarray, query_yaw: np.ndarray, map_yaw: np.ndarray,
    edges_deg: Sequence[float] = HEADING_EDGES_DEG,
) -> dict[str, dict]:
    """recall@1 of the answerable queries, bucketed by the heading of their best-aligned positive.

    Args:
        predictions: int [Q, K] map rows best first (-1 pads).  positives: bool [Q, N].
        query_yaw, map_yaw: float [Q], [N] headings in radians (any common reference).
        edges_deg: increasing bucket edges in degrees, from 0 to 180; a bucket is [lo, hi), the last [lo, hi].
    Returns:
        {"lo-hi": {"queries": count, "recall@1": share, or None for an empty bucket (JSON null)}}, in order.
    """
    pos = np.asarray(positives, dtype=bool)
    qy = np.asarray(query_yaw, dtype=np.float64)
    my = np.asarray(map_yaw, dtype=np.float64)
    edges = np.asarray(edges_deg, dtype=np.float64)
    if qy.shape != (pos.shape[0],) or my.shape != (pos.shape[1],):
        msg = f'headings {qy.shape} / {my.shape} do not fit positives {pos.shape}'
        raise ConfigError(msg)
    if len(edges) < 2 or edges[0] != 0 or edges[-1] != 180 or np.any(np.diff(edges) <= 0):
        msg = f'heading bucket edges must rise from 0 to 180 degrees, got {list(edges_deg)}'
        raise ConfigError(msg)
    turn = _turn_deg(qy[:, None], my[None, :])  # [Q, N] in [0, 180]
    best = np.where(pos, turn, np.inf).min(axis=1)
    bucket = np.clip(np.searchsorted(edges, best, side='right') - 1, 0, len(edges) - 2)
    pred = np.asarray(predictions, dtype=np.int64)
    top1 = pred[:, 0]
    correct = np.where(top1 >= 0, pos[np.arange(len(pred)), np.clip(top1, 0, None)], False)
    answerable = pos.any(axis=1)
    out: dict[str, dict] = {}
    for b in range(len(edges) - 1):
        sel = answerable & (bucket == b)
        n = int(sel.sum())
        out[f'{edges[b]:g}-{edges[b + 1]:g}'] = {
            'queries': n, 'recall@1': float(correct[sel].mean()) if n else None}
    return out


#: named direction buckets of a revisit (degrees between the query's heading and its best-aligned positive's)
DIRECTIONS: tuple[tuple[str, float, float], ...] = (('same', 0.0, 45.0), ('crossing', 45.0, 135.0),
                                                      ('opposite', 135.0, 180.0))


def direction_recall(
    predictions: np.ndarray, query_xyz: np.ndarray, map_xyz: np.ndarray, query_yaw: np.ndarray,
    map_yaw: np.ndarray, thresholds: Sequence[float] = (10.0, 3.0), candidates: np.ndarray | None = None,
) -> dict[str, dict]:
    """recall@1 of the queries by the direction they revisit a place in: same, crossing or opposite.

    A query's direction is the heading difference to its best-aligned map row within the first threshold
    (positives, :func:`heading_recall`'s rule), so a drive the other way on one street is ``opposite``
    and a pass through a junction on the cross street ``crossing``. Each bucket reports its answerable
    queries and recall@1 at every threshold (``recall@1`` for the first, ``recall@1_at_{t}m`` for the
    others, over the bucket's queries answerable at that threshold).
    """
    dist = distance_matrix(query_xyz, map_xyz)
    qy = np.asarray(query_yaw, dtype=np.float64)
    my = np.asarray(map_yaw, dtype=np.float64)
    turn = _turn_deg(qy[:, None], my[None, :])
    pos0 = positives_mask(dist, thresholds[0], candidates)
    best = np.where(pos0, turn, np.inf).min(axis=1)
    pred = np.asarray(predictions, dtype=np.int64)
    top1 = pred[:, 0]
    out: dict[str, dict] = {}
    for name, lo, hi in DIRECTIONS:
        sel = pos0.any(1) & (best >= lo) & ((best < hi) if hi < 180 else (best <= hi))
        entry: dict = {'queries': int(sel.sum())}
        for j, t in enumerate(thresholds):
            pos = positives_mask(dist, t, candidates)
            ok = sel & pos.any(1)
            right = np.where(top1 >= 0, pos[np.arange(len(pred)), np.clip(top1, 0, None)], False)
            key = 'recall@1' if j == 0 else f'recall@1_at_{t:g}m'
            entry[key] = float(right[ok].mean()) if ok.any() else None
        out[name] = entry
    return out


def heading_errors(answer_yaw: np.ndarray, query_yaw: np.ndarray, correct: np.ndarray,
                   within_deg: float = 15.0) -> dict:
    """How far the answers' headings are from the truth, over the right answers (``correct`` bool [Q]).

    Returns ``{"median", "p90", "within_15deg"}`` (degrees, and the share of right answers within
    ``within_deg``); NaN / None when no answer is right.
    """
    a = np.asarray(answer_yaw, dtype=np.float64)
    q = np.asarray(query_yaw, dtype=np.float64)
    ok = np.asarray(correct, dtype=bool) & np.isfinite(a)
    err = _turn_deg(a[ok], q[ok])
    key = f'within_{within_deg:g}deg'
    if not len(err):
        return {'median': float('nan'), 'p90': float('nan'), key: None}
    return {'median': float(np.median(err)), 'p90': float(np.percentile(err, 90)),
            key: float((err <= within_deg).mean())}


def cross_drive_transform(map_frame, query_frame, map_where: str, query_where: str) -> np.ndarray:
    """float64 [4, 4] the query drive's frame -> the map drive's, through the frame both declare (a synthetic
    town's, :class:`~i2p_rec_core.datasets.kitti.CommonFrame`); ``*_where`` name their sources in errors.

    Raises DataError when either declares none or they are not the same place."""
    from ..errors import DataError

    for frame, where in ((map_frame, map_where), (query_frame, query_where)):
        if frame is None:
            msg = (f'cross-drive: {where} declares no common frame (a real drive\'s common_frame.json, a synthetic '
                   'town\'s synth.json T_town_base0; add it, or regenerate the town, and build its map again)')
            raise DataError(msg)
    if query_frame.name != map_frame.name:
        msg = (f'cross-drive: the map is of "{map_frame.name}" ({map_where}), the queries of '
               f'"{query_frame.name}" ({query_where}): not the same place')
        raise DataError(msg)
    return query_frame.into(map_frame)


def motion_history(queries: Sequence, frames: Sequence, max_age_s: float) -> list[list]:
    """For each query frame (in order), the frames of the sequence a live camera showed a motion-stereo estimator
    since the previous query and within ``max_age_s`` before it (objects with ``index`` and ``time``)."""
    out, seen = [], -1
    for q in queries:
        if q.index <= seen:  # queries out of order: the estimator's past restarts
            seen = -1
        out.append([f for f in frames[seen + 1:q.index] if q.time - max_age_s <= f.time < q.time])
        seen = q.index
    return out


class MotionFeed:
    """A KITTI-format sequence fed to a motion-stereo estimator as a live camera would feed it: the camera's poses
    as the odometry (with ``noise``; None = the poses as given), and before each query the frames since the previous
    one within the estimator's ``max_age_s`` (:func:`motion_history`). ``queries``: the frames to be estimated, in
    order; :meth:`pose` of query ``i`` shows the estimator its past and gives the pose to estimate it with."""

    def __init__(self, estimator, seq, queries: Sequence, noise=None) -> None:
        from ..depth import noisy_odometry
        from ..errors import DataError

        if seq.poses is None:
            msg = f'{seq.root}/poses/{seq.sequence}.txt: motion stereo needs the sequence\'s poses (its odometry)'
            raise DataError(msg)
        poses = seq.poses @ seq.T_base_cam
        self.estimator = estimator
        self.odometry = poses if noise is None else noisy_odometry(poses, noise)
        self._queries = list(queries)
        self._past = motion_history(self._queries, seq.frames, estimator.config.max_age_s)
        self._camera = seq.calib.camera

    def pose(self, i: int) -> np.ndarray:
        """float [4, 4] T_odom_cam of query ``i``, after its past frames went to the estimator."""
        for f in self._past[i]:
            self.estimator.observe(f.read_left(), self._camera, self.odometry[f.index], f.time)
        return self.odometry[self._queries[i].index]


def rank_with_mask(
    order: np.ndarray, candidates: np.ndarray | None, k: int,
) -> np.ndarray:
    """Keep the first ``k`` allowed rows of each query's ranking.

    Args:
        order: int [Q, M] map rows best first (M >= k + the most rows any query excludes, for exactness).
        candidates: bool [Q, N] allowed rows, or None.
    Returns:
        int64 [Q, k], padded with -1 where fewer than k allowed rows were ranked.
    """
    order = np.asarray(order, dtype=np.int64)
    out = np.full((len(order), k), -1, dtype=np.int64)
    for i, row in enumerate(order):
        row = row[row >= 0]
        if candidates is not None:
            row = row[candidates[i, row]]
        row = row[:k]
        out[i, : len(row)] = row
    return out


def retrieve(query_desc: np.ndarray, map_desc: np.ndarray, k: int = 25,
             candidates: np.ndarray | None = None) -> np.ndarray:
    """int64 [Q, k] best allowed map rows of each query descriptor (exact search; -1 pads).

    Asks the search for ``k`` + the most rows any query excludes, so the masked ranking is exact.
    """
    from ..retrieval.search import search

    n = len(map_desc)
    extra = 0 if candidates is None else int((~np.asarray(candidates, dtype=bool)).sum(1).max(initial=0))
    idx, _ = search(query_desc, map_desc, min(n, k + extra))
    return rank_with_mask(idx, candidates, k)


@dataclass(frozen=True)
class Evaluation:
    """One evaluation's arrays (kept for the plot) and its JSON report."""

    report: dict
    predictions: np.ndarray  # int64 [Q, K]
    query_xyz: np.ndarray  # float64 [Q, 3]
    map_xyz: np.ndarray  # float64 [N, 3]
    correct: np.ndarray  # bool [Q] top-1 within the threshold
    answerable: np.ndarray  # bool [Q] some positive exists
    positives: np.ndarray | None = None  # bool [Q, N] the rows within the threshold the protocol allows
    confidence: np.ndarray | None = None  # float [Q] each answer's confidence, when it was given


def evaluate_retrieval(
    predictions: np.ndarray,
    query_xyz: np.ndarray,
    map_xyz: np.ndarray,
    threshold: float = 10.0,
    candidates: np.ndarray | None = None,
    query_frames: np.ndarray | None = None,
    map_frames: np.ndarray | None = None,
    extra_thresholds: Sequence[float] = (),
    query_yaw: np.ndarray | None = None,
    map_yaw: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    answer_yaw: np.ndarray | None = None,
) -> Evaluation:
    """Every metric of the issue from one ranking.

    Args:
        predictions: int [Q, K>=25 ideally] map rows best first, already restricted to ``candidates``.
        query_xyz, map_xyz: float [Q, 3], [N, 3] ground-truth positions in one frame.
        threshold: positive radius (m) of recall@1, recall@1 % and the recall@N curve.
        candidates: bool [Q, N] rows the protocol allows (None = all).
        query_frames, map_frames: source frame ids; when both are given and the map holds the query's
            own frame (same-time protocol), ``exact@1`` = share of queries whose top-1 is that frame.
        extra_thresholds: more recall@1 thresholds to report as ``recall@1_at_{t}m``.
        query_yaw, map_yaw: float [Q], [N] headings (radians); when both are given the report gets
            ``recall@1_by_heading`` (:func:`heading_recall`).
        confidence: float [Q] each query's confidence in its top-1; when given the report gets
            ``confidence`` (:func:`confidence_metrics` over the answerable queries).
        answer_yaw: float [Q] the heading each top-1 answer gives the query (radians; NaN = none); with
            ``query_yaw`` the report gets ``top1_heading_error_deg`` (:func:`heading_errors`).
    Returns:
        Evaluation with report keys ``recall@1``, ``recall@1%``, ``recall_at_n``, ``threshold_sweep``,
        ``random_recall@1``, ``top1_error_m`` and counts.
    """
    pred = np.asarray(predictions, dtype=np.int64)
    dist = distance_matrix(query_xyz, map_xyz)
    pos = positives_mask(dist, threshold, candidates)
    n_map = dist.shape[1]
    curve = recall_at_n(pred, pos, TOP_N)
    n1 = one_percent_n(n_map)
    errors = top1_errors(pred, query_xyz, map_xyz)
    top1 = pred[:, 0]
    correct = np.where(top1 >= 0, pos[np.arange(len(pred)), np.clip(top1, 0, None)], False)
    report: dict = {
        'queries': len(pred),
        'map_size': n_map,
        'threshold_m': float(threshold),
        'queries_without_positive': int((~pos.any(1)).sum()),
        'recall@1': curve[1],
        'recall@1%': recall_at_n(pred, pos, (n1,))[n1],
        'recall@1%_n': n1,
        'recall_at_n': {str(n): r for n, r in curve.items()},
        'threshold_sweep': {f'{t:g}': r for t, r in threshold_sweep(pred, dist, THRESHOLDS, candidates).items()},
        'random_recall@1': random_recall_at_1(pos, candidates),
        'top1_error_m': error_stats(errors),
    }
    for t in extra_thresholds:
        report[f'recall@1_at_{t:g}m'] = recall_at_n(pred, positives_mask(dist, t, candidates), (1,))[1]
    if confidence is not None:
        conf = np.asarray(confidence, dtype=np.float64)
        ans = pos.any(1)
        report['confidence'] = confidence_metrics(conf[ans], correct[ans])
    if query_yaw is not None and map_yaw is not None:
        report['recall@1_by_heading'] = heading_recall(pred, pos, query_yaw, map_yaw)
        report['recall@1_by_direction'] = direction_recall(pred, query_xyz, map_xyz, query_yaw, map_yaw,
                                                           (float(threshold), 3.0), candidates)
    if answer_yaw is not None and query_yaw is not None:
        report['top1_heading_error_deg'] = heading_errors(answer_yaw, query_yaw, correct)
    if query_frames is not None and map_frames is not None:
        mf = np.asarray(map_frames, dtype=np.int64)
        qf = np.asarray(query_frames, dtype=np.int64)
        own = np.isin(qf, mf)
        if own.any():
            hit = (top1 >= 0) & (mf[np.clip(top1, 0, None)] == qf)
            report['exact@1'] = float(hit[own].mean())
    return Evaluation(report=report, predictions=pred, query_xyz=np.asarray(query_xyz, dtype=np.float64),
                      map_xyz=np.asarray(map_xyz, dtype=np.float64), correct=correct, answerable=pos.any(1),
                      positives=pos,
                      confidence=None if confidence is None else np.asarray(confidence, dtype=np.float64))


#: the columns of :func:`per_query_csv`, in order
PER_QUERY_COLUMNS: tuple[str, ...] = (
    'frame', 'refused', 'answerable', 'correct', 'top1_row', 'top1_frame', 'top1_error_m', 'first_positive_rank',
    'own_scan_rank', 'confidence', 'heading_error_deg',
)


def per_query_csv(ev: Evaluation, query_frames: np.ndarray, map_frames: np.ndarray,
                  refused: Sequence[str] | None = None, query_yaw: np.ndarray | None = None,
                  answer_yaw: np.ndarray | None = None, same_time: bool = False) -> str:
    """CSV text, one row a query of ``ev`` (:data:`PER_QUERY_COLUMNS`): which frame, whether the Localizer refused
    it (the reason; empty otherwise), whether it had a positive and its top-1 is one, the top-1's map row, frame and
    distance (m), the rank (1-based, within the ranking's length) of its first positive and, with ``same_time``, of
    its own scan (empty where none is ranked), its confidence and the answer's heading error (degrees). What a
    summary cannot say: which frames fail, and how near their right answer was."""
    import csv
    import io

    pred, pos = ev.predictions, ev.positives
    errors = top1_errors(pred, ev.query_xyz, ev.map_xyz)
    mf = np.asarray(map_frames, dtype=np.int64)
    out = io.StringIO()
    w = csv.writer(out, lineterminator='\n')
    w.writerow(PER_QUERY_COLUMNS)

    def rank(hits: np.ndarray) -> str:
        where = np.flatnonzero(hits)
        return str(int(where[0]) + 1) if len(where) else ''

    def num(v: float, digits: int) -> str:
        return '' if v is None or not np.isfinite(v) else f'{v:.{digits}f}'

    for i, row in enumerate(pred):
        ok = row >= 0
        heading = None
        if query_yaw is not None and answer_yaw is not None and np.isfinite(answer_yaw[i]):
            heading = float(_turn_deg(answer_yaw[i], query_yaw[i]))
        own = rank(ok & (mf[np.clip(row, 0, None)] == int(query_frames[i]))) if same_time else ''
        conf = None if ev.confidence is None else float(ev.confidence[i])
        w.writerow([
            int(query_frames[i]), '' if refused is None else refused[i], int(bool(ev.answerable[i])),
            int(bool(ev.correct[i])), int(row[0]) if ok[0] else '', int(mf[row[0]]) if ok[0] else '',
            num(errors[i], 3), rank(ok & pos[i, np.clip(row, 0, None)]), own, num(conf, 4), num(heading, 2),
        ])
    return out.getvalue()


def replay_metrics(replay, database, threshold_m: float = 10.0, T_map_truth: np.ndarray | None = None) -> dict | None:
    """The recall report of a bag replay (:class:`msg_tools.replay.ReplayResult`) against its ground truth.

    Every localized frame with a ground-truth pose is a query; its ranking is the deeper one the replay
    kept (``FrameResult.ranking``). Frame ids are the bag's, so ``exact@1`` tells whether the top-1 is the
    query's own scan. ``T_map_truth`` float64 [4, 4]: the ground truth's frame -> the map's, for a bag of another
    drive (:func:`cross_drive_transform`; then there is no own scan and no ``exact@1``); None = the map's frame.
    Adds ``frames_with_ground_truth`` and ``correct_top1`` (per scored frame) to :func:`evaluate_retrieval`'s
    report, which has ``evaluate``'s keys (``recall@1_at_3m``, by direction, the answers' heading errors); None
    when the bag has no ground truth for any localized frame.
    """
    from ..geometry import yaw

    frames = replay.frames
    if replay.ground_truth is None or not frames:
        return None
    gt = replay.ground_truth
    ok = np.all(np.isfinite(gt[:, :3, 3]), axis=1)
    if not ok.any():
        return None
    gt = gt[ok] if T_map_truth is None else np.asarray(T_map_truth, dtype=np.float64) @ gt[ok]
    depth = max(len(f.ranking) for f in frames)
    pred = np.full((len(frames), depth), -1, dtype=np.int64)
    answer_yaw = np.full(len(frames), np.nan)
    for i, f in enumerate(frames):
        pred[i, :len(f.ranking)] = f.ranking
        if f.candidates:
            answer_yaw[i] = yaw(f.candidates[0].pose[None])[0]
    qf = np.array([f.frame for f in frames], dtype=np.int64)
    conf = np.array([np.nan if f.confidence is None else f.confidence for f in frames])
    own = T_map_truth is None
    ev = evaluate_retrieval(pred[ok], gt[:, :3, 3], database.positions, threshold=threshold_m,
                            query_frames=qf[ok] if own else None, map_frames=database.frame_ids if own else None,
                            extra_thresholds=(3.0,), query_yaw=yaw(gt), map_yaw=database.scan_yaw,
                            confidence=conf[ok], answer_yaw=answer_yaw[ok])
    report = dict(ev.report)
    report['frames_with_ground_truth'] = int(ok.sum())
    report['correct_top1'] = [bool(c) for c in ev.correct]
    return report


def save_evaluation_plot(ev: Evaluation, path: str | Path, title: str = '') -> None:
    """PNG with the Top-N recall curve, recall@1 vs threshold, and the trajectory coloured by
    correct (green) / wrong (red) top-1; grey = map, hollow = query without a positive. With the answers'
    confidence, a fourth panel: precision against the share of answers kept, as min_confidence rises."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from .viz import save_figure

    r = ev.report
    panels = 3 if ev.confidence is None else 4
    fig, axes = plt.subplots(1, panels, figsize=(16 if panels == 3 else 21, 4.8))
    ns = [int(n) for n in r['recall_at_n']]
    axes[0].plot(ns, [r['recall_at_n'][str(n)] for n in ns], 'o-', ms=3)
    axes[0].set_xlabel('N (top-N candidates)')
    axes[0].set_ylabel(f'recall@N ({r["threshold_m"]:g} m)')
    axes[0].set_title('Top-N recall')
    axes[0].set_ylim(0, 1.02)
    axes[0].grid(alpha=0.3)
    ts = [float(t) for t in r['threshold_sweep']]
    axes[1].plot(ts, list(r['threshold_sweep'].values()), 'o-', ms=3, color='tab:orange')
    axes[1].set_xlabel('positive threshold [m]')
    axes[1].set_ylabel('recall@1')
    axes[1].set_title('recall@1 vs threshold')
    axes[1].set_ylim(0, 1.02)
    axes[1].grid(alpha=0.3)
    ax = axes[2]
    ax.plot(ev.map_xyz[:, 0], ev.map_xyz[:, 1], '.', color='0.75', ms=2, label='map')
    q = ev.query_xyz
    good, bad, none = ev.correct & ev.answerable, ~ev.correct & ev.answerable, ~ev.answerable
    ax.scatter(q[good, 0], q[good, 1], s=8, c='tab:green', label=f'correct top-1 ({good.sum()})')
    ax.scatter(q[bad, 0], q[bad, 1], s=8, c='tab:red', label=f'wrong top-1 ({bad.sum()})')
    if none.any():
        ax.scatter(q[none, 0], q[none, 1], s=10, facecolors='none', edgecolors='k', lw=0.5,
                   label=f'no positive in map ({none.sum()})')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('map x [m]')
    ax.set_ylabel('map y [m]')
    ax.set_title('trajectory, queries by top-1')
    ax.legend(fontsize=7, loc='best')
    if ev.confidence is not None:
        ax = axes[3]
        ans = ev.answerable
        _, precision, recall = precision_curve(ev.confidence[ans], ev.correct[ans])
        ax.plot(recall, precision, '-', color='tab:purple')
        for key, point in r.get('confidence', {}).get('recall_at_precision', {}).items():
            if point['min_confidence'] is not None:
                ax.plot(point['recall'], float(key), 'o', color='k', ms=4)
                ax.annotate(f'min_confidence {point["min_confidence"]:.3f}', (point['recall'], float(key)),
                            textcoords='offset points', xytext=(-10, -12), ha='right', fontsize=7)
        ax.set_xlabel('right answers kept (share of all)')
        ax.set_ylabel('precision of the kept answers')
        ax.set_title('gating by confidence')
        ax.set_xlim(0, 1.02)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    plt.close(fig)
