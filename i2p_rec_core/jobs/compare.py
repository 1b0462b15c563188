"""Paired comparison of two evaluations of the same queries: is a candidate's gain more than noise?

Two runs of ``evaluate --per-query`` over one query set (the same frames, the same map positions) differ only
where one answers a query right and the other wrong. Per set: the recall of each, the queries the candidate
fixes and breaks, and McNemar's exact test on those two counts (two-sided binomial, p = 0.5), the test for paired
binary outcomes. Over several sets: the mean of the per-set recall differences (what the design rules compare,
docs/design.md) with a bootstrap interval that resamples each set's queries with replacement, and McNemar's test
on the pooled counts. Pure functions; the command is ``i2p-rec compare``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from math import comb
from pathlib import Path

import numpy as np

from ..errors import DataError
from .evaluate import PER_QUERY_COLUMNS

__all__ = ['PairedSet', 'bootstrap_mean_difference', 'compare_sets', 'mcnemar_exact_p', 'paired_set', 'read_per_query']


@dataclass(frozen=True)
class PairedSet:
    """One query set answered by a base and a candidate: ``correct`` bool [Q] for each, over the answerable
    queries only (those with a positive), in the files' order."""

    name: str
    base: np.ndarray
    candidate: np.ndarray

    @property
    def fixes(self) -> int:
        return int(np.sum(~self.base & self.candidate))

    @property
    def breaks(self) -> int:
        return int(np.sum(self.base & ~self.candidate))

    def report(self) -> dict:
        return {'set': self.name, 'queries': len(self.base), 'recall_base': float(self.base.mean()),
                'recall_candidate': float(self.candidate.mean()),
                'difference': float(self.candidate.mean() - self.base.mean()), 'fixes': self.fixes,
                'breaks': self.breaks, 'mcnemar_p': mcnemar_exact_p(self.fixes, self.breaks)}


def read_per_query(path: str | Path) -> dict[str, np.ndarray]:
    """The columns ``frame``, ``answerable`` and ``correct`` of an ``evaluate --per-query`` CSV (int64 / bool
    arrays); DataError naming the file when it is not one."""
    path = Path(path)
    try:
        with path.open(newline='') as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as err:
        msg = f'{path}: cannot read a per-query CSV ({err})'
        raise DataError(msg) from None
    if not rows or tuple(rows[0]) != PER_QUERY_COLUMNS:
        head = rows[0][:4] if rows else []
        msg = (f'{path}: not an evaluate --per-query CSV (its header starts {head}, expected '
               f'{list(PER_QUERY_COLUMNS[:4])}...)')
        raise DataError(msg)
    cols = {name: i for i, name in enumerate(PER_QUERY_COLUMNS)}
    out: dict[str, list] = {'frame': [], 'answerable': [], 'correct': []}
    for line, row in enumerate(rows[1:], start=2):
        try:
            if len(row) != len(PER_QUERY_COLUMNS):
                raise ValueError(f'{len(row)} fields, expected {len(PER_QUERY_COLUMNS)}')
            flags = [row[cols[k]] for k in ('answerable', 'correct')]
            if any(v not in ('0', '1') for v in flags):
                raise ValueError(f'answerable / correct must be 0 or 1, got {flags}')
            out['frame'].append(int(row[cols['frame']]))
        except ValueError as err:
            msg = f'{path}: line {line}: {err}'
            raise DataError(msg) from None
        out['answerable'].append(flags[0] == '1')
        out['correct'].append(flags[1] == '1')
    return {'frame': np.asarray(out['frame'], dtype=np.int64), 'answerable': np.asarray(out['answerable'], bool),
            'correct': np.asarray(out['correct'], bool)}


def paired_set(base_path: str | Path, candidate_path: str | Path, name: str | None = None) -> PairedSet:
    """The answerable queries of two per-query CSVs of one query set; DataError when the two are not of the same
    queries (other frames, or other queries with a positive: another map or threshold)."""
    a, b = read_per_query(base_path), read_per_query(candidate_path)
    if not np.array_equal(a['frame'], b['frame']):
        msg = (f'{base_path} and {candidate_path} are not of the same queries ({len(a["frame"])} and '
               f'{len(b["frame"])} frames, not the same list)')
        raise DataError(msg)
    if not np.array_equal(a['answerable'], b['answerable']):
        n = int(np.sum(a['answerable'] != b['answerable']))
        msg = (f'{base_path} and {candidate_path}: {n} queries have a positive in one and not in the other (maps of '
               'other places, or another threshold)')
        raise DataError(msg)
    keep = a['answerable']
    return PairedSet(name or Path(candidate_path).stem, a['correct'][keep], b['correct'][keep])


def mcnemar_exact_p(fixes: int, breaks: int) -> float:
    """Two-sided exact McNemar p-value: the chance, were base and candidate alike, of a split of the ``fixes +
    breaks`` discordant queries at least this uneven (binomial, p = 0.5). 1.0 with none."""
    n = int(fixes) + int(breaks)
    if n == 0:
        return 1.0
    k = min(int(fixes), int(breaks))
    tail = sum(comb(n, i) for i in range(k + 1)) / 2.0**n
    return float(min(1.0, 2.0 * tail))


def bootstrap_mean_difference(sets: list[PairedSet], samples: int = 10000, seed: int = 0,
                              level: float = 0.95) -> tuple[float, float]:
    """The ``level`` percentile interval of the mean over ``sets`` of (candidate - base) recall, each set's
    queries resampled with replacement (the pairs kept together), ``samples`` times."""
    rng = np.random.default_rng(seed)
    diffs = np.zeros(samples)
    for s in sets:
        d = s.candidate.astype(np.float64) - s.base.astype(np.float64)
        if len(d) == 0:
            continue
        picks = rng.integers(0, len(d), size=(samples, len(d)))
        diffs += d[picks].mean(axis=1)
    diffs /= max(len(sets), 1)
    lo, hi = np.quantile(diffs, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def compare_sets(sets: list[PairedSet], samples: int = 10000, seed: int = 0) -> dict:
    """The per-set reports and the pooled figures: ``mean_difference`` (of the per-set recall differences) with
    its bootstrap 95 % interval, the pooled fixes / breaks and their McNemar p."""
    fixes, breaks = sum(s.fixes for s in sets), sum(s.breaks for s in sets)
    per_set = [s.report() for s in sets]
    lo, hi = bootstrap_mean_difference(sets, samples, seed)
    return {'sets': per_set,
            'mean_base': float(np.mean([r['recall_base'] for r in per_set])),
            'mean_candidate': float(np.mean([r['recall_candidate'] for r in per_set])),
            'mean_difference': float(np.mean([r['difference'] for r in per_set])),
            'mean_difference_95': [lo, hi], 'fixes': fixes, 'breaks': breaks,
            'mcnemar_p': mcnemar_exact_p(fixes, breaks), 'bootstrap_samples': samples, 'seed': seed}
