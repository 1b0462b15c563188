"""i2p-rec replay: a bag's camera topics through the Localizer -> a results bag (thin wrapper of msg_tools.replay)."""

from __future__ import annotations

import argparse
from pathlib import Path

from msg_tools.handoff import DEFAULT_CONSISTENCY_RADIUS_M, DEFAULT_MIN_CONFIDENCE, HANDOFF_POLICIES

from .common import (
    add_check_arguments,
    add_gate_arguments,
    add_index_argument,
    add_lateral_argument,
    add_runtime_argument,
    add_sequence_lines_argument,
)

HELP = 'localize every frame of a rosbag2 offline and write the node\'s output topics to a results bag'
DESCRIPTION = """\
Reads the image + CameraInfo topics of a rosbag2 (default: the topics `i2p-rec kitti2bag` writes),
pairs left/right images by stamp (as place_node does, --sync-slop), runs the Localizer on each
frame and writes a results bag with the topics and types place_node publishes:
  /candidates         geometry_msgs/PoseArray: top-K map poses, best first, frame map, stamp = image stamp
  /scored_candidates  sensor_msgs/PointCloud2: the same candidates as a stamped table (pose, descriptor
                      distance, BEV check, confidence, map row, frame)
  /best_pose          geometry_msgs/PoseWithCovarianceStamped: top-1 of every answer, covariance from the
                      top-5 spread
  /initialpose        the same, only for the answers handed off (--initialpose-policy, --min-confidence,
                      --consistency-frames, --consistency-radius: place_node's parameters and defaults)
  /bev                sensor_msgs/Image mono8 query BEV (only with --bev)
Frames that carry no place (blank, too small, an empty BEV) are refused and counted, and a jump of the
image stamps (a looped recording) starts the pairing and the hand-off over, as in the node.
If the input bag has ground-truth poses (/kitti/ground_truth/pose), recall@1, recall@1 %, the
recall@N curve, top-1 errors, recall@1 by direction (same / crossing / opposite) and the answers'
heading errors against the map's poses are printed and written to --json (evaluate's keys).
--protocol says which frame that ground truth is in:
  same-frame   the map's (default): the map is of this bag's drive, or of a drive posed in one frame
               with it; exact@1 tells whether the top-1 is the frame's own scan.
  cross-drive  the bag is another drive of the map's place, its ground truth posed from its own first
               frame: it is brought into the map's frame through the frame both drives declare (the
               bag's custom_data i2p_rec.common_frame, which kitti2bag writes from the sequence's
               common_frame.json or synth.json, or --common-frame FILE; the map's schema
               source.common_frame, which build-map and --build-map-from-bag record).

--build-map-from-bag [BAG] first builds the map directory --map (which must not exist, unless
--overwrite-map) from BAG's (default: --bag's) PointCloud2 + ground-truth pose topics, with the
Velodyne -> camera transform from /tf_static, using --model (default: the shipped model, else
the training-free descriptor), with build-map's views of each scan (--views).

Problems never hang the replay: a missing topic is an error before anything is written; a
truncated bag is read up to the cut; unpairable stereo, frames before any CameraInfo and bad
images are skipped and counted. The results bag must not exist; it is written under a
temporary name and renamed when complete.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--bag', required=True, type=Path, help='input rosbag2 directory (or .mcap / .db3 file)')
    p.add_argument('--map', required=True, type=Path, help='map directory (built here with --build-map-from-bag)')
    p.add_argument('--model', type=Path, default=None,
                   help="descriptor checkpoint (default: the describer the map's schema names)")
    p.add_argument('--mode', default='stereo', choices=['stereo', 'mono'], help='input images (default: %(default)s)')
    p.add_argument('--depth-backend', default='',
                   help="depth back-end: '' = the node's default, sgbm-fast (stereo) / mono (mono: motion stereo on "
                        "the bag's --odom-topic, the shipped network for frames without); or sgbm | sgbm-3q | "
                        'sgbm-fast | mono[:PATH] | mono-net[:PATH] | motion | torchscript:PATH | onnx:PATH')
    p.add_argument('--top-k', type=int, default=10, help='candidates per frame (default: %(default)s)')
    p.add_argument('--out', required=True, type=Path, help='results bag directory to write (must not exist)')
    p.add_argument('--json', default=None, help='also write the summary + per-frame candidates as JSON (- = stdout)')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'], help='results bag storage (default: mcap)')
    p.add_argument('--build-map-from-bag', nargs='?', const='', default=None, metavar='BAG',
                   help='build --map from this bag\'s LiDAR + pose topics first (no value: --bag)')
    p.add_argument('--overwrite-map', action='store_true', help='with --build-map-from-bag: replace an existing --map')
    p.add_argument('--views', default=None,
                   help='with --build-map-from-bag: the views kept of each scan, as build-map --views (default: '
                        "0,180:3.5, the camera's view and the rear seen from one lane to the left)")
    p.add_argument('--crop', default='frustum', choices=['frustum', 'window'],
                   help='LiDAR crop when building the map (default: %(default)s)')
    p.add_argument('--sync-slop', type=float, default=0.01,
                   help='largest left/right stamp difference of a stereo pair, seconds (default: %(default)s)')
    p.add_argument('--protocol', default='same-frame', choices=['same-frame', 'cross-drive'],
                   help="the frame of the bag's ground truth: the map's, or another drive's (see above; default: "
                        '%(default)s)')
    p.add_argument('--common-frame', type=Path, default=None, metavar='FILE',
                   help='with --protocol cross-drive: the bag\'s drive\'s common_frame.json ({"name", '
                        '"T_common_base0": 12 numbers}), for a bag that does not record one (a recording of a real '
                        'robot); it replaces the bag\'s')
    p.add_argument('--threshold', type=float, default=10.0,
                   help='positive radius of the recall metrics, metres (default: %(default)s)')
    p.add_argument('--bev', action='store_true', help='also write the query BEV images on /bev')
    p.add_argument('--no-best-pose', action='store_true', help='do not write /best_pose')
    p.add_argument('--sequence-length', type=int, default=1,
                   help="sequence matching over the last N frames (place_node's sequence_length; 1 = off; "
                        'default: %(default)s)')
    add_sequence_lines_argument(p)
    p.add_argument('--initialpose-policy', default='once', choices=HANDOFF_POLICIES,
                   help="when an answer is written to /initialpose (place_node's initialpose_policy; "
                        'default: %(default)s)')
    p.add_argument('--min-confidence', type=float, default=DEFAULT_MIN_CONFIDENCE,
                   help="least confidence of an answer that counts towards a hand-off, 0..1 (place_node's "
                        'min_confidence; docs/place_node.md "Confidence"); default: %(default)s')
    p.add_argument('--consistency-frames', type=int, default=3,
                   help='consecutive confident answers that must agree before a hand-off (default: %(default)s)')
    p.add_argument('--consistency-radius', type=float, default=DEFAULT_CONSISTENCY_RADIUS_M,
                   help='largest distance between the answers of a hand-off run, metres (default: %(default)s)')
    p.add_argument('--left-topic', default='/kitti/camera_left/image_rect', help='left (mono: the) image topic')
    p.add_argument('--left-info-topic', default='/kitti/camera_left/camera_info', help='left CameraInfo topic')
    p.add_argument('--right-topic', default='/kitti/camera_right/image_rect', help='right image topic')
    p.add_argument('--right-info-topic', default='/kitti/camera_right/camera_info', help='right CameraInfo topic')
    p.add_argument('--gt-topic', default='/kitti/ground_truth/pose', help='ground-truth PoseStamped topic')
    p.add_argument('--cloud-topic', default='/kitti/velodyne/points', help='LiDAR PointCloud2 topic (map building)')
    p.add_argument('--odom-topic', default='/odom',
                   help='mono: the robot\'s nav_msgs/Odometry, the baseline of motion stereo (kitti2bag writes it)')
    p.add_argument('--no-progress', action='store_true', help='no progress bars')
    p.add_argument('--camera-mount', default='',
                   help="where the camera sits on the robot, as place_node's camera_mount: '' = level at base_link "
                        "(the poses are the map scans'), 'x y z roll pitch yaw' (metres, radians) or 'tf' (the "
                        "bag's /tf_static: --base-frame -> the left CameraInfo's frame); it applies to the map built "
                        'with --build-map-from-bag and to the queries')
    p.add_argument('--base-frame', default='base_link', help="robot frame of --camera-mount tf (default: %(default)s)")
    add_check_arguments(p)
    add_lateral_argument(p)
    add_index_argument(p)
    add_runtime_argument(p)
    add_gate_arguments(p)


def bag_truth_frame(bag: Path, common_frame_file: Path | None, map_source: Path | None):
    """(the CommonFrame of the bag's drive, where it came from) for ``--protocol cross-drive``: ``common_frame_file``
    when given, else the bag's custom_data. DataError, before any work, when it declares none, or the map is to be
    built (``map_source``) from this very bag or from one that declares none."""
    from msg_tools.replay import read_bag_common_frame

    from ...datasets.kitti import read_common_frame
    from ...errors import DataError

    if map_source is not None and _same_path(map_source, bag):
        msg = (f'--protocol cross-drive: the map would be built from this very bag ({bag}); use a map of another '
               'drive (or --protocol same-frame)')
        raise DataError(msg)
    if map_source is not None and read_bag_common_frame(map_source) is None:
        msg = (f'cross-drive: the mapping bag {map_source} declares no common frame, so a map built from it could '
               'not score another drive (convert it with kitti2bag from a drive that declares one)')
        raise DataError(msg)
    if common_frame_file is not None:
        return read_common_frame(common_frame_file), f'the bag {bag} (--common-frame {common_frame_file})'
    frame = read_bag_common_frame(bag)
    if frame is None:
        msg = (f'cross-drive: the bag {bag} declares no common frame (kitti2bag records a sequence\'s '
               'common_frame.json or synth.json, a raw drive\'s with --common-latitude; or name the drive\'s with '
               '--common-frame FILE)')
        raise DataError(msg)
    return frame, f'the bag {bag}'


def cross_drive_truth(map_dir: Path, bag: Path, query_frame, bag_where: str):
    """float64 [4, 4] the bag's ground-truth frame -> the map's, through the frame both drives declare (the bag's
    ``query_frame``; the map's schema). DataError when the map declares none, they are not one place, or the map
    was built from this very bag."""
    from ...errors import DataError
    from ...map import map_common_frame, read_map_schema
    from ..evaluate import cross_drive_transform

    schema = read_map_schema(map_dir)
    source = schema.get('source') or {}
    if source.get('dataset') == 'rosbag2' and _same_path(source.get('bag'), bag):
        msg = (f'--protocol cross-drive: {map_dir} was built from this very bag ({bag}); use a map of another '
               'drive (or --protocol same-frame)')
        raise DataError(msg)
    return cross_drive_transform(map_common_frame(schema, map_dir), query_frame, f'the map {map_dir}', bag_where)


def _same_path(a, b) -> bool:
    try:
        return a is not None and Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def run(args: argparse.Namespace) -> int:
    from msg_tools.handoff import HandOffConfig
    from msg_tools.replay import ReplayTopics, build_map_from_bag, read_camera_mount, replay_bag

    from ...calib import CameraMount
    from ...depth.factory import build_depth, default_backend
    from ...errors import ConfigError
    from ...localizer import Localizer
    from ...model.checkpoint import load_describer
    from ...retrieval.sequence import SequenceConfig
    from ..evaluate import replay_metrics
    from .common import check_config, gate_config, write_json

    if args.top_k < 1:
        msg = f'--top-k must be >= 1, got {args.top_k}'
        raise ConfigError(msg)
    if args.common_frame is not None and args.protocol != 'cross-drive':
        msg = '--common-frame is the bag\'s drive\'s frame for --protocol cross-drive; name that protocol too'
        raise ConfigError(msg)
    map_source = None
    if args.build_map_from_bag is not None:
        map_source = Path(args.build_map_from_bag) if args.build_map_from_bag else args.bag
    truth = (bag_truth_frame(args.bag, args.common_frame, map_source) if args.protocol == 'cross-drive' else None)
    # bad values fail before any work
    handoff = HandOffConfig(args.initialpose_policy, args.min_confidence, args.consistency_frames,
                            args.consistency_radius)
    sequence = SequenceConfig(length=args.sequence_length, lines=args.sequence_lines)
    gate = gate_config(args)
    topics = ReplayTopics(left_image=args.left_topic, left_info=args.left_info_topic, right_image=args.right_topic,
                          right_info=args.right_info_topic, ground_truth=args.gt_topic, cloud=args.cloud_topic,
                          odometry=args.odom_topic)
    progress = not args.no_progress
    mount_spec = args.camera_mount.strip()
    fixed_mount = None if mount_spec in ('', 'tf') else CameraMount.parse(mount_spec)
    if map_source is not None:
        source = map_source
        describer = load_describer(args.model if args.model is not None else 'default')
        _, report = build_map_from_bag(source, args.map, describer, topics=topics, crop=args.crop,
                                       overwrite=args.overwrite_map, progress=progress,
                                       camera_mount='tf' if mount_spec == 'tf' else fixed_mount,
                                       base_frame=args.base_frame, views=args.views)
        skipped = sum(report['skipped'].values())
        white = report.get('whitened_to')
        print(f'built map {args.map} from {source}: {report["scans_in_bag"] - skipped} scans '
              f'({describer.kind} descriptor' + (f', rows whitened to {white}' if white else '')
              + f'), {report["seconds"]:.1f} s' + (f'; skipped {report["skipped"]}' if skipped else ''))
    T_map_truth = None if truth is None else cross_drive_truth(args.map, args.bag, *truth)
    spec = args.depth_backend or default_backend(args.mode)
    depth = build_depth(spec, require=args.mode)
    check = check_config(args)
    stereo = args.mode == 'stereo'
    localizer = Localizer.from_paths(args.map, args.model, index=args.index, depth=depth if stereo else None,
                                     mono_depth=None if stereo else depth, top_k=args.top_k, verify=check,
                                     sequence=sequence, gate=gate,
                                     mount=read_camera_mount(args.bag, topics, args.base_frame) if mount_spec == 'tf'
                                     else fixed_mount, runtime=args.describer_runtime,
                                     lateral_cells=args.lateral_cells)
    res = replay_bag(args.bag, localizer, args.out, mode=args.mode, top_k=args.top_k, topics=topics,
                     sync_slop_s=args.sync_slop, storage=args.storage,
                     publish_best_pose=not args.no_best_pose, publish_bev=args.bev, progress=progress,
                     handoff=handoff)
    print(f'replayed {args.bag}: {len(res.frames)} frames localized on a {len(localizer.database)}-row map, '
          f'{res.messages_written} messages -> {res.out} ({res.seconds:.1f} s)')
    for reason, n in res.skipped.items():
        print(f'  skipped {n}: {reason}')
    if res.truncated:
        print(f'  input truncated: {res.truncated}')
    if handoff.policy != 'never':
        print(f'  /initialpose written {res.extra["initialposes"]} time(s) (policy {handoff.policy}, '
              f'min_confidence {handoff.min_confidence:g}, {handoff.consistency_frames} answers within '
              f'{handoff.consistency_radius_m:g} m)')
    metrics = replay_metrics(res, localizer.database, args.threshold, T_map_truth)
    if metrics is not None:
        m = metrics
        print(f'  recall@1 {m["recall@1"]:.3f}, recall@1% (N={m["recall@1%_n"]}) {m["recall@1%"]:.3f} '
              f'at {m["threshold_m"]:g} m over {m["queries"]} queries ({args.protocol})')
        by = m.get('recall@1_by_direction') or {}
        print('  by direction: ' + ', '.join(
            f'{name} {"-" if d["recall@1"] is None else format(d["recall@1"], ".3f")} ({d["queries"]})'
            for name, d in by.items()))
    if res.timing_ms:
        print('  mean ms per frame: ' + ', '.join(f'{k} {v:.1f}' for k, v in res.timing_ms.items()))
    if args.json is not None:
        write_json({**res.to_dict(), 'metrics': metrics}, args.json)
    return 0
