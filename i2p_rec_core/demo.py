"""``make demo``: the main job on a built-in default.

For now (Step 1): stereo depth accuracy and a stereo/LiDAR BEV figure on the real KITTI
sample, when it is present. Outputs go under ``--out``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .cli import main as cli_main

__all__ = ['find_kitti', 'main']

REPO = Path(__file__).resolve().parent.parent


def find_kitti() -> Path | None:
    """$I2P_REC_KITTI_DIR, else ../shared/data/kitti_odometry beside the repository."""
    env = os.environ.get('I2P_REC_KITTI_DIR')
    for c in ([Path(env)] if env else []) + [REPO.parent / 'shared' / 'data' / 'kitti_odometry']:
        if (c / 'sequences' / '04' / 'calib.txt').is_file():
            return c
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m i2p_rec_core.demo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', type=Path, default=Path('demo_out'), help='output directory')
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    kitti = find_kitti()
    if kitti is None:
        print('KITTI sample not found: set I2P_REC_KITTI_DIR to a KITTI odometry root with sequence 04')
        return 0
    print(f'KITTI sample: {kitti}')
    rc = cli_main(['depth-eval', '--kitti-root', str(kitti), '--sequence', '04', '--frames', '0:51:10',
                   '--json', str(args.out / 'depth_eval.json')])
    rc = rc or cli_main(['bev', '--kitti-root', str(kitti), '--sequence', '04', '--frame', '0',
                         '--out', str(args.out / 'bev_frame0.png')])
    print((args.out / 'depth_eval.json').read_text())
    return rc


if __name__ == '__main__':
    sys.exit(main())
