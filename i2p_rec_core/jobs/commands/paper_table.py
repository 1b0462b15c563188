"""i2p-rec paper-table: every method x depth source on given data, as a table shaped like the paper's Table 3."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_check_arguments

HELP = "run I2P, the -Points baseline and the training-free descriptor with SGBM/oracle depth: Markdown table"
DESCRIPTION = """\
Evaluates, on the same queries and maps:
  I2P            the BEV descriptor network (--model, default: the shipped model)
  Points         PointNetVLAD on sampled points of the same clouds (--points-model; row
                 left out when not given)
  training-free  the describer that needs no training
each with query depth from stereo SGBM and from the LiDAR oracle (the upper bound of the
depth step), and with --depth ... mono also from the monocular network (the mono-I2P /
mono-Points rows; any mono back-end name works), and writes a Markdown table: rows method x
depth, columns recall@1 / recall@1 % per evaluation set.

Evaluation sets (repeatable; specs ROOT:SEQUENCE[:a:b[:s]]):
  --same-time SPEC           map = LiDAR scans of SPEC, queries = its images (the paper's protocol)
  --revisit MAP_SPEC=QUERY   map from one drive, queries from another drive of the same town
  --revisit SPEC             one sequence, map rows within --exclude-seconds of a query ignored
Query BEVs and point sets are cached (--cache-dir) exactly as `i2p-rec train` caches them.
With --check-k > 1 (default 10) every method also gets a "+ BEV check" row: its ranking after the
BEV check of the node and `evaluate` (the first K candidates within --check-radius m of the top-1
re-ranked by full-resolution BEV similarity against the map's uint8 BEVs, after the protocol's
exclusions). The rows without it are the descriptors alone, the paper's comparison.
Also writes --json with every metric of every cell.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--same-time', action='append', default=[], metavar='SPEC', help='same-time evaluation set')
    p.add_argument('--revisit', action='append', default=[], metavar='MAP[=QUERY]', help='revisit evaluation set')
    p.add_argument('--model', default=None, help='I2P checkpoint (default: the shipped model)')
    p.add_argument('--points-model', type=Path, default=None,
                   help='PointNetVLAD checkpoint (from train --representation points)')
    p.add_argument('--depth', nargs='+', default=['sgbm', 'oracle'],
                   help='query depth sources: sgbm, oracle, and mono back-ends (mono = the shipped network, '
                        'mono:PATH, torchscript:PATH, onnx:PATH) for the mono-I2P / mono-Points rows '
                        '(default: sgbm oracle)')
    p.add_argument('--threshold', type=float, default=10.0, help='positive radius in metres (default: %(default)s)')
    p.add_argument('--exclude-seconds', type=float, default=30.0, help='single-sequence revisit exclusion (s)')
    p.add_argument('--cache-dir', type=Path, default=Path('.i2p_rec_cache'), help='frame cache (default: %(default)s)')
    p.add_argument('--out', type=Path, required=True, help='Markdown table to write')
    p.add_argument('--json', type=Path, default=None, help='all metrics as JSON')
    add_check_arguments(p)


def _label(spec, query=None) -> str:
    name = f'{spec.root.name}/{spec.sequence}' + (f'[{spec.frames}]' if spec.frames else '')
    if query is not None:
        name += f' -> {query.sequence}' + (f'[{query.frames}]' if query.frames else '')
    return name


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from ...errors import ConfigError
    from ...geometry import yaw
    from ...io import atomic_write_bytes
    from ...map import quantize_bevs
    from ...model.checkpoint import default_describer_name, load_describer
    from ...model.training_free import TrainingFreeDescriptor
    from ...retrieval.check import verify_ranking
    from ..evaluate import evaluate_retrieval, exclude_by_time, retrieve
    from ..train import DataSpec, load_frame_set
    from .common import check_config

    sets = []  # (label, protocol, map spec, query spec or None)
    for s in args.same_time:
        spec = DataSpec.parse(s)
        sets.append((_label(spec) + ' same-time', 'same-time', spec, None))
    for s in args.revisit:
        m, _, q = s.partition('=')
        ms, qs = DataSpec.parse(m), DataSpec.parse(q) if q else None
        sets.append((_label(ms, qs) + ' revisit', 'revisit', ms, qs))
    check = check_config(args)
    if not sets:
        msg = 'give at least one --same-time or --revisit evaluation set'
        raise ConfigError(msg)
    i2p = load_describer(args.model or default_describer_name())
    methods: list[tuple[str, str, object]] = [(f'I2P ({i2p.kind})', 'bev', i2p)]
    if args.points_model is not None:
        from ...model.pointnetvlad import load_pointnetvlad

        methods.append(('Points (PointNetVLAD)', 'points', load_pointnetvlad(args.points_model)[0]))
    methods.append(('training-free', 'bev', TrainingFreeDescriptor()))

    def describe(model, rep: str, data: np.ndarray) -> np.ndarray:
        return model.describe(data) if rep == 'bev' else model.describe_points(data)

    results: dict = {}
    for label, protocol, map_spec, query_spec in sets:
        for depth in args.depth:
            map_fs = load_frame_set(map_spec, depth, cache_dir=args.cache_dir)
            q_fs = map_fs if query_spec is None else load_frame_set(query_spec, depth, cache_dir=args.cache_dir)
            cand = None
            if protocol == 'revisit' and query_spec is None:
                cand = exclude_by_time(q_fs.times, map_fs.times, args.exclude_seconds)
            map_bevs = quantize_bevs(map_fs.lidar_bev) if check.enabled else None
            for name, rep, model in methods:
                m_desc = describe(model, rep, map_fs.lidar(rep))
                q_desc = describe(model, rep, q_fs.anchors(rep))
                ranked = retrieve(q_desc, m_desc, 25, cand)
                rankings = [(name, ranked)]
                if check.enabled:
                    checked, _ = verify_ranking(ranked, q_fs.anchor_bev, map_bevs, map_fs.positions, check)
                    rankings.append((f'{name} + BEV check', checked))
                same = protocol == 'same-time'
                for row, r in rankings:
                    ev = evaluate_retrieval(r, q_fs.positions, map_fs.positions, args.threshold, candidates=cand,
                                            query_frames=q_fs.frames if same else None,
                                            map_frames=map_fs.frames if same else None, extra_thresholds=(3.0,),
                                            query_yaw=yaw(q_fs.poses), map_yaw=yaw(map_fs.poses))
                    results.setdefault(f'{row} | {depth}', {})[label] = ev.report
                    exact = f' exact@1 {ev.report["exact@1"]:.3f}' if 'exact@1' in ev.report else ''
                    print(f'{label:40s} {row:36s} {depth:6s} recall@1 {ev.report["recall@1"]:.3f} '
                          f'recall@1% {ev.report["recall@1%"]:.3f}{exact}', flush=True)
    labels = [s[0] for s in sets]
    lines = ['| Method | Depth | ' + ' | '.join(f'{lb} R@1 / R@1%' for lb in labels) + ' |',
             '|---|---|' + '---|' * len(labels)]
    for row, cells in results.items():
        name, depth = row.split(' | ')
        vals = [f'{100 * cells[lb]["recall@1"]:.1f} / {100 * cells[lb]["recall@1%"]:.1f}' for lb in labels]
        lines.append(f'| {name} | {depth} | ' + ' | '.join(vals) + ' |')
    rand = ['{:.1f}'.format(100 * next(iter(results.values()))[lb]['random_recall@1']) for lb in labels]
    lines.append('| random guess | - | ' + ' | '.join(f'{r} / -' for r in rand) + ' |')
    text = '\n'.join(lines) + f'\n\nrecall in %, positives within {args.threshold:g} m.'
    if check.enabled:
        text += (f' "+ BEV check": the first {check.k} candidates within {check.radius_m:g} m of the top-1 '
                 're-ranked by full-resolution BEV similarity.')
    text += '\n'
    atomic_write_bytes(args.out, text.encode())
    if args.json is not None:
        atomic_write_bytes(args.json, (json.dumps(results, indent=2) + '\n').encode())
    print(text)
    return 0
