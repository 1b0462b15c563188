"""i2p-rec compare: is a candidate's recall gain over a base more than noise, on the same queries?"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'compare two evaluations of the same queries (evaluate --per-query CSVs): paired recall difference and its noise'
DESCRIPTION = """\
Each --pair names two `evaluate --per-query` CSVs of one query set: the base's (e.g. today's default) and
the candidate's, the same frames against maps of the same place. Only the queries with a positive count.
Per set: each recall, the difference, the queries the candidate fixes and breaks, and McNemar's exact
two-sided p on those two counts (the test for paired right/wrong outcomes: how likely so uneven a split
would be if the two were alike). Over the sets: the mean of the per-set differences, as the design rules
compare it (docs/design.md), with a bootstrap 95 % interval (each set's queries resampled with their
pairs, --samples times), and McNemar's p on the pooled counts.

  i2p-rec compare --pair today_98.csv,J_98.csv --pair today_99.csv,J_99.csv --json cmp.json

Prints one line a set and a summary; --json writes every figure.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--pair', action='append', required=True, metavar='BASE.csv,CANDIDATE.csv',
                   help='two per-query CSVs of one query set, the base first (repeatable: one a set)')
    p.add_argument('--samples', type=int, default=10000, help='bootstrap resamples (default: %(default)s)')
    p.add_argument('--seed', type=int, default=0, help='bootstrap seed (default: %(default)s)')
    p.add_argument('--json', type=Path, default=None, help='write the figures here (atomically); - for stdout')


def run(args: argparse.Namespace) -> int:
    from ...errors import ConfigError
    from ..compare import compare_sets, paired_set
    from .common import write_json

    if not 100 <= args.samples <= 1_000_000:
        msg = f'--samples must be 100 to 1000000, got {args.samples}'
        raise ConfigError(msg)
    sets = []
    for spec in args.pair:
        base, sep, cand = spec.partition(',')
        if not sep or not base or not cand or ',' in cand:
            msg = f'--pair {spec!r}: expected BASE.csv,CANDIDATE.csv'
            raise ConfigError(msg)
        sets.append(paired_set(base, cand))
    report = compare_sets(sets, args.samples, args.seed)
    for r in report['sets']:
        print(f"{r['set']}: {r['queries']} queries, recall {r['recall_base']:.4f} -> {r['recall_candidate']:.4f} "
              f"({r['difference']:+.4f}); fixes {r['fixes']}, breaks {r['breaks']}, McNemar p {r['mcnemar_p']:.3f}")
    lo, hi = report['mean_difference_95']
    print(f"mean over {len(sets)} sets: {report['mean_base']:.4f} -> {report['mean_candidate']:.4f} "
          f"({report['mean_difference']:+.4f}, 95 % {lo:+.4f} to {hi:+.4f}); fixes {report['fixes']}, breaks "
          f"{report['breaks']}, McNemar p {report['mcnemar_p']:.3f}")
    if args.json is not None:
        write_json(report, args.json)
    return 0
