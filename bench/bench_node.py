"""place_node end to end over real DDS: stamp -> `candidates` latency at 10 Hz input, per-stage split, node overhead.

A map of the KITTI sample's 51 scans (`i2p-rec build-map`) and a bag of its stereo frames
(`i2p-rec kitti2bag`) are made in a temporary directory. The node runs as a subprocess
(``python -m i2p_rec_ros.place_node`` with config/place_node.yaml); this script publishes the
bag's frames at --rate Hz, each re-stamped with the wall clock just before it is sent, and
measures stamp -> receive time of the matching `candidates` message (same machine, same clock).
The per-stage split (depth, cloud, BEV, descriptor, search), the node's own overhead
(message -> numpy conversion + building and publishing the outputs) and the drop count come
from the node's /diagnostics. DDS stays on loopback (domain --domain).

Goal (issue 7): p95 <= 150 ms at 10 Hz on 2 cores; node overhead <= 5 ms per frame.
Each --depth-backend gets its own node in turn on the same frames, so their figures compare within one run.
Run: .venv/bin/python bench/bench_node.py [--frames 50] [--rate 10] [--depth-backend sgbm sgbm-fast]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'test'))

from node_harness import (  # noqa: E402 - the shared DDS harness lives beside the tests
    NodeProcess,
    RosClient,
    bag_frames,
    clean_shm,
    dds_env,
    decoded_frames,
    diagnostic_values,
    node_command,
    publish_restamped,
    run_cli,
    shm_files,
    stamp_ns,
    stereo_publishers,
)

STAGES = ('depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--frames', type=int, default=50, help='frames published (default: %(default)s)')
    parser.add_argument('--rate', type=float, default=10.0, help='input rate in Hz (default: %(default)s)')
    parser.add_argument('--descriptor', default='default', choices=('default', 'training-free'),
                        help='describer of the map (default: %(default)s = shipped model, else training-free)')
    parser.add_argument('--depth-backend', nargs='+', default=['', 'sgbm'],
                        help="depth back-ends to run, one node each ('' = the node's default; "
                             "default: %(default)s)")
    parser.add_argument('--pipeline', default='off', choices=('on', 'off', 'both'),
                        help="the node's pipeline_depth: the next frame's depth on a thread of its own ('on'), one "
                             "thread ('off', the node's default), or a node of each per back-end, alternating "
                             "('both'; default: %(default)s)")
    parser.add_argument('--domain', type=int, default=89, help='ROS_DOMAIN_ID (default: %(default)s)')
    args = parser.parse_args()
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', REPO.parent / 'shared' / 'data' / 'kitti_odometry'))
    if not (root / 'sequences' / '04').is_dir():
        print(f'bench_node: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0


    with tempfile.TemporaryDirectory(prefix='bench_node_') as tmp:
        tmp = Path(tmp)
        run_cli(['build-map', '--kitti-root', root, '--sequence', '04', '--descriptor', args.descriptor,
                 '--out', tmp / 'map'])
        run_cli(['kitti2bag', '--kitti-root', root, '--sequence', '04', '--frames', '0:51:5', '--out', tmp / 'bag'])
        frames = decoded_frames(bag_frames(tmp / 'bag'))
        failed = 0
        stages = {'on': [True], 'off': [False], 'both': [True, False]}[args.pipeline]
        for backend in args.depth_backend:
            for pipeline in stages:
                failed += run_node(args, backend, tmp, frames, pipeline)
    return 1 if failed else 0


def run_node(args: argparse.Namespace, backend: str, tmp: Path, frames: list[dict], pipeline: bool) -> int:
    """One node with depth back-end ``backend`` ('' = the node's default) and ``pipeline_depth`` ``pipeline``,
    fed --frames at --rate; prints figures."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray

    before = shm_files()
    params = {'map_dir': tmp / 'map', 'diagnostics_period': 0.5, 'pipeline_depth': pipeline}
    if backend:
        params['depth_backend'] = backend
    node = NodeProcess(node_command(params), dds_env(args.domain), tmp / 'logs')
    client = RosClient(args.domain, 'bench_node')
    try:
        cands = client.subscribe(PoseArray, '/candidates')
        diags = client.subscribe(DiagnosticArray, '/diagnostics')
        pubs = stereo_publishers(client)
        if not node.wait_log(r'\bready\b', 120):
            print(f'bench_node: the node did not come up:\n{node.log()}')
            return 1
        client.wait_matched(list(pubs.values()))
        for key in ('left_info', 'right_info'):
            pubs[key].publish(frames[0][key])
        time.sleep(0.3)

        def publish(i: int) -> None:
            publish_restamped(pubs, frames[i % len(frames)])

        publish(0)  # warm-up (first-call costs), not measured
        client.wait_for(lambda: len(cands) == 1, 60)
        n0 = len(cands)
        t0 = time.monotonic()
        for i in range(args.frames):
            time.sleep(max(0.0, t0 + i / args.rate - time.monotonic()))
            publish(i + 1)
        seconds = time.monotonic() - t0

        def settled() -> bool:
            v = diagnostic_values(diags)
            done = sum(int(v.get(k, 0)) for k in ('frames answered', 'frames dropped', 'frames skipped'))
            return bool(v) and int(v['frames received']) == args.frames + 1 and done == args.frames + 1

        client.wait_for(settled, 60)
        time.sleep(0.6)
        values = diagnostic_values(diags)
    finally:
        code = node.stop()
        client.close()
        clean_shm(before)

    lat = np.array([c.t - stamp_ns(c.msg) / 1e9 for c in cands[n0:]]) * 1e3
    if lat.size == 0:
        print(f'bench_node: no candidates received (node exit {code})')
        return 1
    load = os.getloadavg()
    from i2p_rec_core.depth.factory import default_backend

    name = backend or f'{default_backend("stereo")} (the default)'
    stages = 'two stages (pipeline_depth)' if pipeline else 'one thread'
    print(f'place_node, depth_backend {name}, {stages}: {args.frames} stereo frames (KITTI 04, 1226x370 rgb8) '
          f'at {args.frames / seconds:.1f} Hz, {os.cpu_count()} cores, load average {load[0]:.1f}')
    print(f'  answered {lat.size}, dropped {values.get("frames dropped")} (a newer frame took over), '
          f'skipped {values.get("frames skipped")}, unmatched {values.get("frames unmatched")}')
    print(f'  stamp -> candidates latency  p50 {np.percentile(lat, 50):7.1f} ms   p95 {np.percentile(lat, 95):7.1f} ms'
          f'   max {lat.max():7.1f} ms   (goal p95 <= 150 ms)')
    print(f'  in-node receive -> publish   p50 {float(values["latency p50 (ms)"]):7.1f} ms   '
          f'p95 {float(values["latency p95 (ms)"]):7.1f} ms')
    print(f'  node overhead (conversion + publish)  p50 {values["node overhead p50 (ms)"]} ms   '
          f'p95 {values["node overhead p95 (ms)"]} ms   (goal <= 5 ms; conversion p50 '
          f'{values["conversion p50 (ms)"]} ms, outputs built + published p50 {values["publish p50 (ms)"]} ms)')
    print(f'  node overhead, worker-thread CPU time  p50 {values["node overhead cpu p50 (ms)"]} ms '
          '(what it costs, whatever the load)')
    print('  Localizer stages, mean ms over the last answered frames:')
    for s in STAGES:
        print(f'    {s:<11} {values[f"{s} mean (ms)"]:>7}')
    return 0 if code == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
