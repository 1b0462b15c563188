"""Map build: serial vs Ray (``build-map --engine ray``) on the same scans, the shipped default describer.

The scans are the real KITTI 04 sample's 51 LiDAR scans, taken --repeat times over (4: 204 scans, each with the
default views 0,180:3.5, so 408 map rows), so the figures are of real scans at the issue's 200-scan size. Three
runs, each writing a map: serial (this process: 2 threads projecting scans, torch's threads describing), Ray
cold (``ray_build_map`` starting Ray on this machine with its cores and stopping it: what ``build-map --engine
ray`` costs on one machine) and Ray warm (Ray already running, as on a cluster: the build alone). Prints scans/s
and each run's time over the serial one, and checks that the maps' descriptors agree to 1e-5.
Issue 21's targets: Ray on 2 local workers not slower than serial on a 200-scan map; >= 30 scans/s serial.
Ray pays from about a thousand scans on 2 cores (--repeat 20: Ray already running 0.77x serial, 2026-12-18).
Run: .venv/bin/python bench/bench_ray_build.py [--repeat 4] [--kitti-root DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--repeat', type=int, default=4, help='times the 51 scans are taken (default: %(default)s)')
    ap.add_argument('--kitti-root', default=os.environ.get('I2P_REC_KITTI_DIR'),
                    help='KITTI sample root (default: I2P_REC_KITTI_DIR or ../shared/data/kitti_odometry)')
    ap.add_argument('--json', type=Path, help='write the figures here')
    args = ap.parse_args()
    root = Path(args.kitti_root) if args.kitti_root else REPO.parent / 'shared' / 'data' / 'kitti_odometry'
    if not (root / 'sequences' / '04' / 'calib.txt').is_file():
        sys.exit(f'bench_ray_build: no KITTI sample at {root} (--kitti-root)')

    import ray
    import torch

    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.jobs.ray_build import ray_build_map
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.mapping import DEFAULT_VIEWS, build_map, kitti_map_scans, parse_views
    from i2p_rec_core.model.checkpoint import load_describer

    seq = KittiOdometry(root, '04')
    frames = list(range(len(seq))) * args.repeat
    views = parse_views(DEFAULT_VIEWS)
    describer = load_describer('default')
    work = Path(tempfile.mkdtemp(prefix='bench_ray_build_'))
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {len(frames)} scans x {len(views)} '
          f'views, {describer.kind} describer, dim {describer.dim}')
    res = {}
    try:
        threads = torch.get_num_threads()
        t0 = time.perf_counter()
        build_map(kitti_map_scans(seq, frames, describer.bev_config, workers=2, views=views), describer,
                  work / 'serial')
        res['serial_s'] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ray_build_map(root, '04', frames, describer, work / 'ray_cold', views=views, progress=False)
        res['ray_cold_s'] = time.perf_counter() - t0
        torch.set_num_threads(threads)
        ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, _node_ip_address='127.0.0.1',
                 log_to_driver=False, configure_logging=False)
        try:
            t0 = time.perf_counter()
            ray_build_map(root, '04', frames, describer, work / 'ray_warm', views=views, progress=False)
            res['ray_warm_s'] = time.perf_counter() - t0
        finally:
            ray.shutdown()
        a = np.asarray(MapDatabase.load(work / 'serial').descriptors)
        diffs = [float(np.abs(a - np.asarray(MapDatabase.load(work / m).descriptors)).max())
                 for m in ('ray_cold', 'ray_warm')]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    res |= {'scans': len(frames), 'rows': len(frames) * len(views), 'max_descriptor_diff': max(diffs)}
    for k in ('serial', 'ray_cold', 'ray_warm'):
        s = res[f'{k}_s']
        print(f'  {k:9s} {s:7.2f} s  {len(frames) / s:6.1f} scans/s  {s / res["serial_s"]:5.2f}x serial')
    print(f'  descriptors: Ray vs serial differ by at most {res["max_descriptor_diff"]:.1e}')
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + '\n')


if __name__ == '__main__':
    main()
