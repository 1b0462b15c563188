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
  --cross-drive MAP=QUERY    map from one drive of a place, queries from another drive (another
                             day, or the other way: `synth --route-seed/--reverse`, or real drives
                             that declare a common frame, sequences/XX/common_frame.json), the
                             queries' ground truth brought into the map's frame through it;
                             a second table splits these by direction (same / crossing / opposite,
                             recall@1 at 10 m and 3 m) with the answers' heading error
Map views (--views, repeatable: one row block each): the views kept of each scan, as build-map's;
default 1 (the paper's map) for --same-time / --revisit and build-map's default (0,180:3.5) for
--cross-drive. A third table gives each view set's map rows and search + check time per query.
Query BEVs and point sets are cached (--cache-dir) exactly as `i2p-rec train` caches them.
With --check-k > 1 (default 10) every method also gets a "+ BEV check" row: its ranking after the
BEV check of the node and `evaluate` (the first K candidates within --check-radius m of the top-1
re-ranked by full-resolution BEV similarity against the map's uint8 BEVs, after the protocol's
exclusions). The rows without it are the descriptors alone, the paper's comparison. A network
describer (I2P) also gets a "+ re-ranking + BEV check" row: the default query of the node and
`evaluate`, the re-ranking by local-feature matches (--rerank-k, --rerank-lead, --rerank-weight) before the check
(i2p_rec_core.retrieval.rerank); --rerank-k 0 leaves it out.
Also writes --json with every metric of every cell.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--same-time', action='append', default=[], metavar='SPEC', help='same-time evaluation set')
    p.add_argument('--revisit', action='append', default=[], metavar='MAP[=QUERY]', help='revisit evaluation set')
    p.add_argument('--cross-drive', action='append', default=[], metavar='MAP=QUERY',
                   help='cross-drive evaluation set: map and query drives of one place (a synthetic town, or '
                        'real drives with common_frame.json)')
    p.add_argument('--views', action='append', default=None, metavar='VIEWS',
                   help='map views (build-map --views); repeat for a row block each (default: 1 for same-time '
                        'and revisit sets, 0,180:3.5 for cross-drive sets)')
    p.add_argument('--model', default=None, help='I2P checkpoint (default: the shipped model)')
    p.add_argument('--points-model', type=Path, default=None,
                   help='PointNetVLAD checkpoint (from train --representation points)')
    p.add_argument('--depth', nargs='+', default=['sgbm', 'oracle'],
                   help='query depth sources: sgbm, oracle, and mono back-ends (mono = motion stereo, the '
                        'sequence\'s poses as odometry with evaluate\'s default noise and the frames before each '
                        'as its past; mono-net = the shipped network alone; mono:PATH, mono-net:PATH, '
                        'torchscript:PATH, onnx:PATH) for the mono-I2P / mono-Points rows (default: sgbm oracle)')
    p.add_argument('--threshold', type=float, default=10.0, help='positive radius in metres (default: %(default)s)')
    p.add_argument('--exclude-seconds', type=float, default=30.0, help='single-sequence revisit exclusion (s)')
    p.add_argument('--cache-dir', type=Path, default=Path('.i2p_rec_cache'), help='frame cache (default: %(default)s)')
    p.add_argument('--out', type=Path, required=True, help='Markdown table to write')
    p.add_argument('--json', type=Path, default=None, help='all metrics as JSON')
    add_check_arguments(p)


class _Described:
    """The descriptors (and local features) of the rows one evaluation set has described so far, by each row's
    bytes: the view sets of a set share their queries and their maps' unturned views, so each such row is
    described once, not once per view set. Kept for one evaluation set and depth at a time (its memory)."""

    def __init__(self) -> None:
        self._rows: dict[tuple, tuple] = {}

    def __call__(self, model, rep: str, data, local: bool):
        """(descriptors [N, dim], local features [N, ...] or None) of ``data``'s rows, as ``model`` gives them."""
        import hashlib

        import numpy as np

        keys = [(id(model), rep, local, hashlib.blake2b(np.ascontiguousarray(row).tobytes(), digest_size=16)
                 .digest()) for row in data]
        todo = list({k: i for i, k in enumerate(keys) if k not in self._rows}.values())
        if todo:
            part = data[np.asarray(todo)]
            if local:
                desc, feats = model.describe_local(part)
            elif rep == 'bev':
                desc, feats = model.describe(part), None
            else:
                desc, feats = model.describe_points(part), None
            for j, i in enumerate(todo):
                self._rows[keys[i]] = (desc[j], None if feats is None else feats[j])
        got = [self._rows[k] for k in keys]
        desc = np.stack([g[0] for g in got])
        return desc, (np.stack([g[1] for g in got]) if local else None)


def _ranked_distances(query_desc, map_desc, ranked):
    """float [Q, K] each ranked row's descriptor distance to its query (inf at -1 pads), as the search gives it."""
    import numpy as np

    rows = np.clip(ranked, 0, None)
    d = np.linalg.norm(np.asarray(map_desc)[rows] - np.asarray(query_desc)[:, None], axis=2)
    return np.where(ranked >= 0, d, np.inf)


def _label(spec, query=None) -> str:
    name = f'{spec.root.name}/{spec.sequence}' + (f'[{spec.frames}]' if spec.frames else '')
    if query is not None:
        name += f' -> {query.sequence}' + (f'[{query.frames}]' if query.frames else '')
    return name


def run(args: argparse.Namespace) -> int:
    import json
    import time

    import numpy as np

    from ...bev import BevConfig
    from ...datasets.kitti import KittiOdometry
    from ...errors import ConfigError
    from ...geometry import yaw
    from ...io import atomic_write_bytes
    from ...map import quantize_bevs
    from ...mapping import AUTO_PCA_DIM, AUTO_WHITEN_POWER, AUTO_WHITEN_ROWS, DEFAULT_VIEWS, auto_whitened, parse_views
    from ...model.base import has_local_features
    from ...model.checkpoint import default_describer_name, load_describer
    from ...model.ensemble import describer_windows
    from ...model.training_free import TrainingFreeDescriptor
    from ...retrieval.check import verify_ranking
    from ...retrieval.rerank import rerank_by_matches
    from ..evaluate import cross_drive_transform, evaluate_retrieval, exclude_by_time, retrieve
    from ..train import DataSpec, load_frame_set, map_views
    from .common import check_config

    sets = []  # (label, protocol, map spec, query spec or None)
    for s in args.same_time:
        spec = DataSpec.parse(s)
        sets.append((_label(spec) + ' same-time', 'same-time', spec, None))
    for s in args.revisit:
        m, _, q = s.partition('=')
        ms, qs = DataSpec.parse(m), DataSpec.parse(q) if q else None
        sets.append((_label(ms, qs) + ' revisit', 'revisit', ms, qs))
    for s in args.cross_drive:
        m, _, q = s.partition('=')
        if not q:
            msg = f'--cross-drive {s!r}: expected MAP_SPEC=QUERY_SPEC (two drives of one town)'
            raise ConfigError(msg)
        ms, qs = DataSpec.parse(m), DataSpec.parse(q)
        sets.append((_label(ms, qs) + ' cross-drive', 'cross-drive', ms, qs))
    check = check_config(args)
    if not sets:
        msg = 'give at least one --same-time, --revisit or --cross-drive evaluation set'
        raise ConfigError(msg)
    view_specs = {spec: parse_views(spec) for spec in (args.views or [])}  # bad specs fail before any work
    blocks = len(view_specs) > 1  # row blocks, one per view set, named by it

    def set_views(protocol: str) -> list[str]:
        return list(view_specs) if view_specs else ([DEFAULT_VIEWS] if protocol == 'cross-drive' else ['1'])
    i2p = load_describer(args.model or default_describer_name())
    windows = describer_windows(i2p)
    methods: list[tuple[str, str, object]] = [(f'I2P ({i2p.kind})', 'bev', i2p)]
    if args.points_model is not None:
        from ...model.pointnetvlad import load_pointnetvlad

        methods.append(('Points (PointNetVLAD)', 'points', load_pointnetvlad(args.points_model)[0]))
    methods.append(('training-free', 'bev', TrainingFreeDescriptor()))

    results: dict = {}
    costs: dict = {}  # view set -> label -> {map_rows, rows_per_scan, search_ms, check_ms} (the I2P method)
    for label, protocol, map_spec, query_spec in sets:
        for depth in args.depth:
            described = _Described()
            map_fs = load_frame_set(map_spec, depth, cache_dir=args.cache_dir)
            q_fs = map_fs if query_spec is None else load_frame_set(query_spec, depth, cache_dir=args.cache_dir)
            q_poses = q_fs.poses
            if protocol == 'cross-drive':
                def where(spec):
                    return f'{spec.root}/sequences/{spec.sequence}'

                mseq, qseq = KittiOdometry(map_spec.root, map_spec.sequence), KittiOdometry(query_spec.root,
                                                                                          query_spec.sequence)
                q_poses = cross_drive_transform(mseq.common_frame, qseq.common_frame, where(map_spec),
                                                where(query_spec)) @ q_poses
            # The I2P describer's own windows (an ensemble's several): their frame sets, the default one reused.
            i2p_sets = []
            for w in windows:
                if w == BevConfig():
                    i2p_sets.append((map_fs, q_fs))
                    continue
                m_w = load_frame_set(map_spec, depth, w, cache_dir=args.cache_dir)
                i2p_sets.append((m_w, m_w if query_spec is None else load_frame_set(query_spec, depth, w,
                                                                                    cache_dir=args.cache_dir)))
            for vspec in set_views(protocol):
                views = view_specs.get(vspec) or parse_views(vspec)
                mv = map_views(map_fs, map_spec, views)
                i2p_mv = [mv if m is map_fs else map_views(m, map_spec, views, w)
                          for (m, _), w in zip(i2p_sets, windows)]
                cand = None
                if protocol == 'revisit' and query_spec is None:
                    cand = exclude_by_time(q_fs.times, mv.times, args.exclude_seconds)
                # The BEV check's map BEVs: the paper's window, and the I2P describer's first window for its rows.
                paper_bevs = quantize_bevs(mv.lidar_bev) if check.enabled else None
                i2p_bevs = paper_bevs if i2p_mv[0] is mv or not check.enabled else quantize_bevs(i2p_mv[0].lidar_bev)
                for name, rep, model in methods:
                    own = model is i2p  # in its windows; the other methods in the paper's
                    m_bev = i2p_mv[0].lidar_bev if own else mv.lidar_bev
                    # the BEVs the check scores: the Localizer's (a depth back-end's band left out)
                    q_bev = i2p_sets[0][1].checked_bev if own else q_fs.checked_bev
                    map_bevs = i2p_bevs if own else paper_bevs
                    if own and len(windows) > 1:
                        m_data = np.stack([v.lidar_bev for v in i2p_mv], axis=1)
                        q_data = np.stack([q.anchor_bev for _, q in i2p_sets], axis=1)
                    elif own:
                        m_data, q_data = m_bev, i2p_sets[0][1].anchor_bev
                    else:
                        m_data, q_data = mv.lidar(rep), q_fs.anchors(rep)
                    # A network's local features come from the descriptors' own pass, as in build-map.
                    local = rep == 'bev' and check.rerank_k > 1 and has_local_features(model)
                    m_desc, m_local = described(model, rep, m_data, local)
                    q_desc, q_local = described(model, rep, q_data, local)
                    if own:  # the product's map: its rows whitened as build-map --pca-dim auto whitens them
                        m_desc, q_desc = auto_whitened(m_desc, q_desc)
                    t0 = time.perf_counter()
                    ranked = retrieve(q_desc, m_desc, 25, cand)
                    t1 = time.perf_counter()
                    rankings = [(name, ranked)]
                    if check.enabled:
                        checked, _ = verify_ranking(ranked, q_bev, map_bevs, mv.positions, check)
                        rankings.append((f'{name} + BEV check', checked))
                    t2 = time.perf_counter()
                    if local:
                        dist = _ranked_distances(q_desc, m_desc, ranked) if check.rerank_weight > 0 else None
                        rr = np.stack([rerank_by_matches(r, q_local[i], m_local, check.rerank_k,
                                                         min_lead=check.rerank_lead,
                                                         distances=None if dist is None else dist[i],
                                                         weight=check.rerank_weight)[0]
                                       for i, r in enumerate(ranked)])
                        t3 = time.perf_counter()
                        if check.enabled:
                            rr, _ = verify_ranking(rr, q_bev, map_bevs, mv.positions, check)
                        rankings.append((f'{name} + re-ranking' + (' + BEV check' if check.enabled else ''), rr))
                    else:
                        t3 = t2
                    if model is i2p:
                        costs.setdefault(vspec, {})[label] = {
                            'map_rows': len(mv.frames), 'rows_per_scan': len(views),
                            'search_ms_per_query': 1e3 * (t1 - t0) / max(len(q_fs), 1),
                            'check_ms_per_query': 1e3 * (t2 - t1) / max(len(q_fs), 1),
                            'rerank_ms_per_query': 1e3 * (t3 - t2) / max(len(q_fs), 1)}
                    same = protocol == 'same-time'
                    for row, r in rankings:
                        top1 = np.clip(r[:, 0], 0, None)
                        ev = evaluate_retrieval(r, q_poses[:, :3, 3], mv.positions, args.threshold,
                                                candidates=cand, query_frames=q_fs.frames if same else None,
                                                map_frames=mv.frames if same else None, extra_thresholds=(3.0,),
                                                query_yaw=yaw(q_poses), map_yaw=mv.scan_yaw,
                                                answer_yaw=np.where(r[:, 0] >= 0, yaw(mv.poses[top1]), np.nan))
                        row_name = f'{row} [views {vspec}]' if blocks else row
                        results.setdefault(f'{row_name} | {depth}', {})[label] = ev.report
                        exact = f' exact@1 {ev.report["exact@1"]:.3f}' if 'exact@1' in ev.report else ''
                        print(f'{label:40s} {row_name:36s} {depth:6s} recall@1 {ev.report["recall@1"]:.3f} '
                              f'recall@1% {ev.report["recall@1%"]:.3f}{exact}', flush=True)
    labels = [s[0] for s in sets]
    def cell(report: dict | None, fmt) -> str:
        return '-' if report is None else fmt(report)

    lines = ['| Method | Depth | ' + ' | '.join(f'{lb} R@1 / R@1%' for lb in labels) + ' |',
             '|---|---|' + '---|' * len(labels)]
    for row, cells in results.items():
        name, depth = row.split(' | ')
        vals = [cell(cells.get(lb), lambda r: f'{100 * r["recall@1"]:.1f} / {100 * r["recall@1%"]:.1f}')
                for lb in labels]
        lines.append(f'| {name} | {depth} | ' + ' | '.join(vals) + ' |')
    rand = [cell(next((c[lb] for c in results.values() if lb in c), None),
                 lambda r: f'{100 * r["random_recall@1"]:.1f} / -') for lb in labels]
    lines.append('| random guess | - | ' + ' | '.join(rand) + ' |')
    text = '\n'.join(lines) + f'\n\nrecall in %, positives within {args.threshold:g} m.'
    if check.enabled:
        text += (f' "+ BEV check": the first {check.k} candidates within {check.radius_m:g} m of the top-1 '
                 're-ranked by full-resolution BEV similarity.')
    if check.rerank_k > 1:
        text += (f' "+ re-ranking": the best-matched of the first {check.rerank_k} by local-feature matches made '
                 f'the top-1 when it leads by {check.rerank_lead} matches (the default query).')
    text += (f' The I2P rows of a map of {AUTO_WHITEN_ROWS:,} rows or more are whitened to {AUTO_PCA_DIM} dimensions '
             f'(variance^-{AUTO_WHITEN_POWER:g}), as build-map\'s default makes them.\n')
    cross = [s[0] for s in sets if s[1] == 'cross-drive']
    if cross:
        names = [(lb, d) for lb in cross for d in ('same', 'crossing', 'opposite')]
        lines = ['', '| Method | Depth | ' + ' | '.join(f'{lb} {d} R@1 / @3 m (n)' for lb, d in names)
                 + ' | heading within 15 deg |', '|---|---|' + '---|' * (len(names) + 1)]

        def by_dir(r, d):
            b = r['recall@1_by_direction'][d]
            if not b['queries']:
                return '- (0)'
            pct = ['-' if v is None else f'{100 * v:.1f}' for v in (b['recall@1'], b['recall@1_at_3m'])]
            return f"{pct[0]} / {pct[1]} ({b['queries']})"

        for row, cells in results.items():
            name, depth = row.split(' | ')
            vals = [cell(cells.get(lb), lambda r, d=d: by_dir(r, d)) for lb, d in names]
            head = [cells[lb].get('top1_heading_error_deg', {}).get('within_15deg') for lb in cross if lb in cells]
            lines.append(f'| {name} | {depth} | ' + ' | '.join(vals) + ' | '
                         + ' / '.join('-' if h is None else f'{100 * h:.0f}' for h in head) + ' |')
        text += '\n'.join(lines) + ('\n\nCross-drive by direction: the query\'s heading against its best-aligned '
                                    'map scan within the threshold (same < 45 deg, crossing 45-135, opposite > 135); '
                                    'recall@1 in % at the threshold and at 3 m; heading: right answers whose pose '
                                    'heads within 15 deg of the query.\n')
    lines = ['', '| Views | Set | Map rows | Rows per scan | Search ms/query | Check ms/query | Re-rank ms/query |',
             '|---|---|---|---|---|---|---|']
    for vspec, per in costs.items():
        for lb, c in per.items():
            lines.append(f"| {vspec} | {lb} | {c['map_rows']} | {c['rows_per_scan']} | "
                         f"{c['search_ms_per_query']:.2f} | {c['check_ms_per_query']:.2f} | "
                         f"{c['rerank_ms_per_query']:.2f} |")
    text += '\n'.join(lines) + ('\n\nSearch: exact top-25 of the I2P descriptor; check: its BEV check; re-rank: its '
                                're-ranking by local-feature matches (0 when off).\n')
    atomic_write_bytes(args.out, text.encode())
    if args.json is not None:
        atomic_write_bytes(args.json, (json.dumps({**results, 'map_costs': costs}, indent=2) + '\n').encode())
    print(text)
    return 0
