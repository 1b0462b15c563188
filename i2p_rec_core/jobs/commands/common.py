"""Argument helpers and output writers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ...io import atomic_write_bytes

__all__ = ['add_check_arguments', 'add_gate_arguments', 'add_index_argument', 'add_kitti_arguments',
           'add_lateral_argument', 'add_odometry_noise_argument', 'add_sequence_lines_argument', 'check_config',
           'gate_config', 'write_json']


def add_kitti_arguments(parser: argparse.ArgumentParser, frames_default: str | None = None,
                        required: bool = True) -> None:
    parser.add_argument('--kitti-root', required=required, type=Path,
                        help='KITTI odometry root (holds sequences/ and poses/)')
    parser.add_argument('--sequence', default='04', help='sequence number (default: %(default)s)')
    parser.add_argument('--frames', default=frames_default,
                        help='frame range a:b[:s] (Python slice; default: %(default)s = all)')


def _odometry_noise(text: str):
    from ...depth import OdometryNoise
    from ...errors import ConfigError

    try:
        return OdometryNoise.parse(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_odometry_noise_argument(parser: argparse.ArgumentParser) -> None:
    """--odometry-noise: the error added to the sequence's poses where they stand in for a robot's odometry."""
    parser.add_argument('--odometry-noise', default='default', type=_odometry_noise,
                        help='mono depth (motion stereo): the sequence\'s poses are the camera\'s odometry, each frame '
                             'step off by this noise: default (2 %% of the step\'s length, 2 cm and 0.1 deg per axis, '
                             '1 sigma, i2p_rec_core/depth/motion.py OdometryNoise), none, or '
                             'scale=S,translation_m=M,rotation_deg=D[,seed=N] (default: %(default)s)')


def add_check_arguments(parser: argparse.ArgumentParser, rerank: bool = True) -> None:
    """--check-k / --check-radius / --check-shift: the BEV check of the first candidates
    (i2p_rec_core.retrieval.check); with ``rerank``, --rerank-k: the re-ranking by local-feature matches."""
    parser.add_argument('--check-k', type=int, default=10,
                        help='BEV check: re-rank the first K retrieved scans lying within --check-radius of the '
                             'top-1 by full-resolution BEV similarity (needs a map that stores BEVs; '
                             '0 = off; default: %(default)s)')
    parser.add_argument('--check-radius', type=float, default=5.0,
                        help='BEV check radius in metres: how far the check may move the answer; inf lets any '
                             'checked candidate take the top-1\'s place (default: %(default)s)')
    parser.add_argument('--check-shift', type=float, default=0.0,
                        help='BEV check: also try the query BEV shifted by up to this many metres, scoring each '
                             'candidate by its best shift (0 = aligned only; default: %(default)s)')
    if not rerank:
        return
    from ...retrieval.check import VerifyConfig

    parser.add_argument('--rerank-k', type=int, default=VerifyConfig().rerank_k,
                        help='before the BEV check, make the top-1 the one of the first K retrieved scans whose '
                             'local features have the most mutual nearest neighbours with the query\'s that agree on '
                             'one shift (i2p_rec_core.retrieval.rerank; needs a map that stores local features and a '
                             'network describer; 0 = off; default: %(default)s)')
    parser.add_argument('--rerank-lead', type=int, default=VerifyConfig().rerank_lead,
                        help='the re-ranking moves the top-1 only to a scan with at least this many more such '
                             'matches than it (0 = on any lead; default: %(default)s)')
    parser.add_argument('--rerank-weight', type=float, default=VerifyConfig().rerank_weight,
                        help='the re-ranking scores each scan by its matches less this many times its descriptor '
                             'distance, so a scan the descriptor ranks far behind needs more matches (0 = the '
                             'matches alone; default: %(default)s)')


def add_lateral_argument(parser: argparse.ArgumentParser) -> None:
    """--lateral-cells: the query also described shifted sideways (the Localizer's ``lateral_cells``)."""
    parser.add_argument('--lateral-cells', type=int, default=0, choices=range(6), metavar='CELLS',
                        help='also describe the query BEV shifted this many cells (0.4 m each) left and right and '
                             'average the three descriptors (a second drive keeps to its lane, not to the mapping '
                             "vehicle's line in it; docs/design.md, \"J\"; 0 = off, up to 5; default: %(default)s)")


def add_sequence_lines_argument(parser: argparse.ArgumentParser) -> None:
    """--sequence-lines seconds|frames: what a sequence line's velocity counts (SequenceConfig ``lines``)."""
    parser.add_argument('--sequence-lines', choices=('seconds', 'frames'), default='seconds',
                        help="with --sequence-length > 1, what a line's velocity counts: seconds = the query's "
                             "speed over the map drive's, from the stamps, whatever share of frames was processed; "
                             "frames = map rows per query frame (the lines before 2026-12-24; docs/design.md, "
                             '"SL"; default: %(default)s)')


def add_index_argument(parser: argparse.ArgumentParser) -> None:
    """--index map|exact|faiss|milvus: how the map is searched (i2p_rec_core.localizer.Localizer's ``index``)."""
    parser.add_argument('--index', default='map', choices=('map', 'exact', 'faiss', 'milvus'),
                        help="how the map is searched: map = the map's persisted index when it has one "
                             "(i2p-rec map-index), else exact; exact = exact search over every row; faiss / "
                             "milvus = the map's persisted index of that backend (an error when it has none; "
                             'default: %(default)s)')


def add_runtime_argument(parser: argparse.ArgumentParser) -> None:
    """--describer-runtime auto|onnxruntime|torch: what runs the describer's networks (the Localizer's ``runtime``)."""
    from ...model.runtime import RUNTIMES

    parser.add_argument('--describer-runtime', default='auto', choices=RUNTIMES,
                        help="what runs the describer's networks for the queries: auto = onnxruntime when it "
                             "imports (the same answers, faster), else torch (default: %(default)s)")


def add_gate_arguments(parser: argparse.ArgumentParser) -> None:
    """--min-bev-cells: the refusal of frames that carry no place (i2p_rec_core.localizer.FrameGate)."""
    from ...localizer import DEFAULT_MIN_BEV_CELLS

    parser.add_argument('--min-bev-cells', type=int, default=DEFAULT_MIN_BEV_CELLS,
                        help="frames whose BEV has fewer occupied cells (of 125 x 125) are refused as carrying no "
                             "place, like place_node's min_bev_cells (0 = none refused for it; "
                             'default: %(default)s)')


def gate_config(args: argparse.Namespace):
    """The FrameGate of --min-bev-cells."""
    from ...localizer import FrameGate

    return FrameGate(min_bev_cells=int(args.min_bev_cells))


def check_config(args: argparse.Namespace):
    """The VerifyConfig of --check-k / --check-radius / --check-shift / --rerank-k / --rerank-lead /
    --rerank-weight."""
    from ...retrieval.check import VerifyConfig

    return VerifyConfig(int(args.check_k), float(args.check_radius), float(getattr(args, 'check_shift', 0.0)),
                        int(getattr(args, 'rerank_k', VerifyConfig().rerank_k)),
                        int(getattr(args, 'rerank_lead', VerifyConfig().rerank_lead)),
                        float(getattr(args, 'rerank_weight', VerifyConfig().rerank_weight)))


def write_json(obj: object, path: str | Path) -> None:
    """JSON to ``path`` (atomically) or to stdout when ``path`` is ``-``."""
    text = json.dumps(obj, indent=2) + '\n'
    if str(path) == '-':
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        atomic_write_bytes(path, text.encode())
