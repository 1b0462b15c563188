"""i2p-rec compare: two evaluations of the same queries, their paired difference and its noise."""

from __future__ import annotations

import json

import numpy as np
import pytest

from i2p_rec_core.errors import DataError
from i2p_rec_core.jobs.cli import main
from i2p_rec_core.jobs.compare import (
    PairedSet,
    bootstrap_mean_difference,
    compare_sets,
    mcnemar_exact_p,
    paired_set,
    read_per_query,
)
from i2p_rec_core.jobs.evaluate import PER_QUERY_COLUMNS


def _csv(path, correct, answerable=None, frames=None):
    n = len(correct)
    answerable = [1] * n if answerable is None else answerable
    frames = list(range(n)) if frames is None else frames
    lines = [','.join(PER_QUERY_COLUMNS)]
    for f, a, c in zip(frames, answerable, correct):
        lines.append(f'{f},,{a},{c},0,0,1.000,1,,0.5000,0.00')
    path.write_text('\n'.join(lines) + '\n')
    return path


def test_mcnemar_exact_p_by_hand():
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 0) == pytest.approx(2 * 0.5**5)  # 0.0625
    assert mcnemar_exact_p(3, 1) == pytest.approx(2 * (1 + 4) / 16)  # 0.625
    assert mcnemar_exact_p(1, 3) == mcnemar_exact_p(3, 1)
    assert mcnemar_exact_p(2, 2) == 1.0
    assert mcnemar_exact_p(20, 2) < 0.001


def test_paired_set_keeps_the_answerable_queries_and_counts_fixes_and_breaks(tmp_path):
    base = _csv(tmp_path / 'a.csv', [1, 0, 0, 1, 0], answerable=[1, 1, 1, 1, 0])
    cand = _csv(tmp_path / 'b.csv', [1, 1, 1, 0, 1], answerable=[1, 1, 1, 1, 0])
    s = paired_set(base, cand, 'town')
    assert len(s.base) == 4 and s.fixes == 2 and s.breaks == 1  # the unanswerable fifth query left out
    r = s.report()
    assert r['recall_base'] == 0.5 and r['recall_candidate'] == 0.75 and r['difference'] == 0.25
    assert read_per_query(base)['frame'].tolist() == [0, 1, 2, 3, 4]


def test_the_bootstrap_interval_brackets_the_difference_and_is_zero_without_one():
    rng = np.random.default_rng(1)
    base = rng.random(300) < 0.9
    same = PairedSet('same', base, base.copy())
    assert bootstrap_mean_difference([same], 500) == (0.0, 0.0)
    better = base.copy()
    better[np.flatnonzero(~base)[:15]] = True  # 15 fixes of 300, no breaks: +0.05
    lo, hi = bootstrap_mean_difference([PairedSet('b', base, better)], 2000)
    assert 0.0 < lo < 0.05 < hi < 0.1
    rep = compare_sets([same, PairedSet('b', base, better)], 2000)
    assert rep['mean_difference'] == pytest.approx(0.025) and rep['fixes'] == 15 and rep['breaks'] == 0
    assert rep['mcnemar_p'] < 1e-3 and rep['mean_difference_95'][0] > 0


def test_compare_cli_and_its_errors(tmp_path, capsys):
    a = _csv(tmp_path / 'today.csv', [1, 0, 1, 1])
    b = _csv(tmp_path / 'cand.csv', [1, 1, 1, 1])
    out = tmp_path / 'cmp.json'
    assert main(['compare', '--pair', f'{a},{b}', '--samples', '200', '--json', str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep['sets'][0]['fixes'] == 1 and rep['mean_difference'] == 0.25 and rep['bootstrap_samples'] == 200
    assert 'fixes 1, breaks 0' in capsys.readouterr().out
    assert main(['compare', '--pair', str(a)]) == 2
    assert 'expected BASE.csv,CANDIDATE.csv' in capsys.readouterr().err
    other = _csv(tmp_path / 'other.csv', [1, 1, 1, 1], frames=[0, 1, 2, 5])
    assert main(['compare', '--pair', f'{a},{other}']) == 2
    assert 'not of the same queries' in capsys.readouterr().err
    moved = _csv(tmp_path / 'moved.csv', [1, 1, 1, 1], answerable=[1, 1, 0, 1])
    with pytest.raises(DataError, match='1 queries have a positive in one'):
        paired_set(a, moved)
    (tmp_path / 'bad.csv').write_text('frame,x\n1,2\n')
    with pytest.raises(DataError, match='not an evaluate --per-query CSV'):
        read_per_query(tmp_path / 'bad.csv')
    _csv(tmp_path / 'flags.csv', [2, 1])
    with pytest.raises(DataError, match='line 2: answerable / correct must be 0 or 1'):
        read_per_query(tmp_path / 'flags.csv')
    with pytest.raises(DataError, match='cannot read'):
        read_per_query(tmp_path / 'missing.csv')
