"""Synthetic towns: rendering speed, a full sequence on disk, and how well SGBM matches the rendered pairs.

Prints:
  * render: wall and CPU seconds per frame (1242x375 stereo pair + depth + one 64-beam scan) in
    this process, and the share of each part (left/right camera, LiDAR);
  * sequence: ``generate_sequence`` of --frames frames into a temporary directory with --workers
    processes, frames/s including PNG/bin writing (target: a 200-frame town in <= 3 min);
  * SGBM: median / mean AbsRel of the project's SgbmDepth against the rendered depth per range band
    (target: median <= 0.05 at 10-25 m), and the share of rendered pixels SGBM gives a depth;
  * LiDAR vs rendered depth: median |delta| / depth of scan points projected into the left camera.
Targets on 2 cores: >= 1 frame/s for the stereo pair + scan.
Run: .venv/bin/python bench/bench_synth.py [--frames 200] [--workers 2] [--town-seed 0]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth import SgbmDepth
from i2p_rec_core.jobs.synth import generate_sequence, make_world, render_frame
from i2p_rec_core.jobs.synth.drive import T_CAM0_VELO
from i2p_rec_core.jobs.synth.generate import camera_pose
from i2p_rec_core.jobs.synth.lidar import scan
from i2p_rec_core.jobs.synth.render import PinholeGrid, render_camera
from i2p_rec_core.jobs.synth.writer import CAMERA_X


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--frames', type=int, default=200, help='frames of the sequence on disk (0: skip)')
    parser.add_argument('--workers', type=int, default=1)
    parser.add_argument('--town-seed', type=int, default=0)
    parser.add_argument('--samples', type=int, default=8, help='frames rendered in memory for speed and SGBM')
    args = parser.parse_args()
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
    (world, t_world, _) = _timed(lambda: make_world(args.town_seed, 0, 400))
    print(f'town {args.town_seed} ({len(world.scene)} primitives) and a 400-frame drive: {t_world:.2f} s')
    render_frame(world, 0)  # warm the ray caches
    idx = np.linspace(10, 390, args.samples).astype(int)
    parts = {'left': 0.0, 'right': 0.0, 'lidar': 0.0}
    wall = cpu = 0.0
    town = world.town
    width, height = world.image_size
    for i in idx:
        for name, fn in (
            ('left', lambda i=i: render_camera(world.scene, town.textures, town.ground_material,
                                           PinholeGrid(world.K, width, height, camera_pose(world, i, 2)))),
            ('right', lambda i=i: render_camera(world.scene, town.textures, town.ground_material,
                                            PinholeGrid(world.K, width, height, camera_pose(world, i, 3)))),
            ('lidar', lambda i=i: scan(world.scene, town.ground_material, world.drive.T_world_cam0[i] @ T_CAM0_VELO,
                                   np.random.default_rng(0))),
        ):
            _, w, c = _timed(fn)
            parts[name] += w
            wall += w
            cpu += c
    n = len(idx)
    print(f'render {width}x{height} stereo + depth + 64-beam scan: {wall / n:.3f} s/frame wall '
          f'({n / wall:.2f} frames/s), {cpu / n:.3f} s/frame CPU; '
          + ', '.join(f'{k} {v / wall:.0%}' for k, v in parts.items()))

    if args.frames > 0:
        with tempfile.TemporaryDirectory() as tmp:
            kids = resource.getrusage(resource.RUSAGE_CHILDREN)
            _, w, c = _timed(lambda: generate_sequence(Path(tmp), '00', town_seed=args.town_seed, drive_seed=1,
                                                       frames=args.frames, workers=args.workers, progress=False))
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            c += (after.ru_utime + after.ru_stime) - (kids.ru_utime + kids.ru_stime)  # worker processes
            size = sum(p.stat().st_size for p in Path(tmp).rglob('*') if p.is_file())
            # CPU time is what other jobs on the machine do not inflate: on idle cores, a sequence
            # takes about CPU / min(workers, cores).
            print(f'sequence of {args.frames} frames with {args.workers} worker(s): {w:.1f} s wall '
                  f'({args.frames / w:.2f} frames/s incl. town, drive and writing), {c / args.frames:.3f} CPU s/frame '
                  f'(idle-machine estimate {c / min(args.workers, os.cpu_count() or 1):.0f} s), {size / 2**20:.0f} MiB')

    camera = CameraModel(world.K, width, height, 0.54)
    sgbm = SgbmDepth()
    bands = {(0, 10): [], (10, 25): [], (25, 50): []}
    valid, lid = [], []
    T_cam2_velo = np.eye(4)
    T_cam2_velo[0, 3] = -CAMERA_X[2]  # cam2 centre is 6 cm left of cam0: X_cam2 = X_cam0 + (0.06, 0, 0)
    T_cam2_velo = T_cam2_velo @ T_CAM0_VELO
    for i in idx:
        f = render_frame(world, int(i))
        est = sgbm.estimate(f.left, f.right, camera)
        ok = (est > 0) & (f.depth > 0)
        valid.append(ok.sum() / max((f.depth > 0).sum(), 1))
        for (lo, hi), acc in bands.items():
            sel = ok & (f.depth >= lo) & (f.depth < hi)
            acc.append(np.abs(est[sel] - f.depth[sel]) / f.depth[sel])
        pc = f.scan[:, :3].astype(np.float64) @ T_cam2_velo[:3, :3].T + T_cam2_velo[:3, 3]
        pc = pc[pc[:, 2] > 0.5]
        u = np.round(camera.fx * pc[:, 0] / pc[:, 2] + camera.cx).astype(int)
        v = np.round(camera.fy * pc[:, 1] / pc[:, 2] + camera.cy).astype(int)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        d = f.depth[v[inside], u[inside]]
        z = pc[inside, 2]
        lid.append((np.abs(d - z) / z)[d > 0])
    print(f'SGBM vs rendered depth ({n} frames, valid on {np.mean(valid):.0%} of rendered pixels):')
    for (lo, hi), acc in bands.items():
        r = np.concatenate(acc)
        print(f'  {lo:>2}-{hi:<2} m: median AbsRel {np.median(r):.4f}, mean {r.mean():.4f} ({len(r)} px)')
    lid = np.concatenate(lid)
    print(f'LiDAR points vs rendered depth: median |delta|/depth {np.median(lid):.4f} ({len(lid)} points)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
