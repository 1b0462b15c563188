"""place_node's parameters, declared once: the node's declarations, ``--help``, the YAML and the docs table.

:data:`PARAMETERS` is the single declaration (name -> :class:`Param`). From it come the typed, described,
range-checked rclpy declarations (:func:`i2p_rec_ros.place_node.declare_parameters`), the ``--help`` text
(:func:`usage`), ``config/place_node.yaml`` (:func:`parameters_yaml`) and the table of docs/place_node.md
(:func:`parameters_table`); tests keep the two files equal to what this module generates. To change a
parameter, edit it here and regenerate both files::

    python -m i2p_rec_ros.params --yaml > config/place_node.yaml
    python -m i2p_rec_ros.params --markdown     # paste over the table in docs/place_node.md

Pure Python: no rclpy, so ``--help`` starts no ROS.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, fields
from typing import NamedTuple

from i2p_rec_core.errors import ConfigError
from i2p_rec_core.localizer import DEFAULT_MIN_BEV_CELLS
from i2p_rec_core.model.runtime import RUNTIMES
from i2p_rec_core.retrieval.sequence import LINES
from msg_tools.handoff import DEFAULT_CONSISTENCY_RADIUS_M, DEFAULT_MIN_CONFIDENCE

__all__ = ['PARAMETERS', 'NodeParams', 'Param', 'declaration_errors', 'parameters_table', 'parameters_yaml', 'usage']

_TYPES = {'string': str, 'integer': int, 'double': float, 'bool': bool}


class Param(NamedTuple):
    """One parameter: its default, ROS type name, description and limits.

    ``limits``: (low, high) for an integer or double range, a tuple of the allowed strings for a choice,
    or None. The description's first sentence (up to the first '. ') is the YAML comment.
    """

    default: str | int | float | bool
    type: str
    description: str
    limits: tuple | None = None

    @property
    def choices(self) -> tuple[str, ...] | None:
        return self.limits if self.type == 'string' and self.limits else None

    @property
    def range(self) -> tuple[float, float] | None:
        return self.limits if self.type in ('integer', 'double') and self.limits else None


#: name -> Param, in display order
PARAMETERS: dict[str, Param] = {
    'map_dir': Param('', 'string', 'Map directory written by `i2p-rec build-map` (required).'),
    'model_path': Param('', 'string', "Descriptor model file; '' = the model the map was built with."),
    'mode': Param('stereo', 'string', "'stereo' (left/right image_rect + camera_info) or 'mono' (image + "
                  "camera_info).", ('stereo', 'mono')),
    'depth_backend': Param('', 'string', "Depth back-end; '' = sgbm-fast in mode stereo, mono in mode mono. One of "
                           "sgbm, sgbm-fast (SGBM at half resolution, fast enough for a 10 Hz camera on 2 cores; "
                           "it costs recall: docs/place_node.md, \"Benchmark\"), sgbm-3q (at 3/4 resolution: more "
                           "recall, too slow for 10 Hz on 2 cores), "
                           "mono (motion stereo from the camera's past frames and odom_topic, the shipped network "
                           "for a frame without odometry or motion; real KITTI sample recall@1 0.90), mono:PATH, "
                           "mono-net (the network alone; 0.41 there), "
                           "mono-net:PATH, motion, torchscript:PATH or onnx:PATH (docs/depth_backends.md); "
                           "`i2p-rec replay` has the same default."),
    'top_k': Param(10, 'integer', 'Number of ranked candidates published per frame.', (1, 1000)),
    'index': Param('map', 'string', "How the map is searched: 'map' = through the map's persisted index when it "
                   "has one (`i2p-rec map-index`: FAISS in the map, or a Milvus collection a fleet shares), else "
                   "exact; 'exact' = every row; 'faiss' / 'milvus' = the persisted index of that backend (the "
                   "node refuses to start without one).", ('map', 'exact', 'faiss', 'milvus')),
    'describer_runtime': Param('auto', 'string', "What runs the describer's networks: 'auto' = onnxruntime (the "
                               "two networks of the default side by side; a query's descriptor in about a third of "
                               "torch's time on 2 cores, the same answers) when it imports, else torch; "
                               "'onnxruntime' (refuse to start without it); 'torch'. The networks' ONNX "
                               "exports are kept in $I2P_REC_CACHE_DIR/onnx (default ~/.cache/i2p_rec/onnx): "
                               "a restart loads them instead of exporting again (~2.6 s).",
                               RUNTIMES),
    'check_k': Param(10, 'integer', 'BEV check of the first check_k retrieved scans; 0 = off. Those within '
                     'check_radius of the top-1 are re-ranked by full-resolution BEV similarity (maps built with '
                     'BEVs, the default of `build-map`).', (0, 1000)),
    'check_radius': Param(5.0, 'double', 'BEV check radius [m]: how far the check may move the answer.',
                          (0.0, 1000.0)),
    'rerank_k': Param(10, 'integer', 'Re-ranking by local-feature matches before the BEV check: the top-1 becomes '
                      'the one of the first rerank_k retrieved scans whose local features have the most mutual '
                      'nearest neighbours with the query\'s that agree on one shift, when it leads by rerank_lead; '
                      '0 = off. It runs on maps that store local features (`build-map` writes them unless '
                      '--no-local-features).', (0, 100)),
    'rerank_lead': Param(25, 'integer', 'The re-ranking moves the top-1 only to a scan with at least this many more '
                         'matches than it (of 256 cells; 0 = on any lead).', (0, 256)),
    'sequence_length': Param(1, 'integer', 'Sequence matching over the last sequence_length frames; 1 = off. Map '
                             'scans are scored along a line through those frames and the map drive order '
                             '(SeqSLAM-style; frames must arrive in order; see "Sequence matching").', (1, 100)),
    'sequence_lines': Param('seconds', 'string', "What a sequence line's velocity counts. 'seconds': the robot's "
                            "speed over the mapping robot's (0.5-2x), from the frames' stamps and the map's, whatever "
                            "share of the camera's frames the node processes; 'frames': 0.5-2 map rows per processed "
                            'frame (the lines before 2026-12-24).', LINES),
    'frame_id': Param('map', 'string', 'frame_id of the published poses (the map frame).'),
    'camera_mount': Param('', 'string', "Where the camera sits on the robot; '' = as the mapping camera did (level "
                          "at base_link: the poses published are the map scans'). 'x y z roll pitch yaw' (metres, "
                          "radians; the camera's body frame, x forward, y left, z up, in base_frame) or 'tf' (read "
                          "once from /tf_static: base_frame -> the CameraInfo's frame): the BEV is then "
                          "gravity-aligned and the poses published are the robot's base_frame in the map."),
    'base_frame': Param('base_link', 'string', "The robot frame of camera_mount 'tf' (and of the published poses)."),
    'odom_topic': Param('odom', 'string', "Mode mono: the robot's nav_msgs/Odometry (its base_frame in an odometry "
                        "frame, at 10 Hz or more), the baseline of motion stereo; the camera's place on the robot "
                        "is camera_mount's ('' there: the camera at base_frame). '' = no odometry (the network "
                        "answers every frame)."),
    'qos': Param('auto', 'string', "Input QoS: 'auto', 'sensor_data' (best effort) or 'reliable'. 'auto' matches "
                 "the publishers' reliability as rosbag2 does (a topic is subscribed once it has publishers: reliable "
                 "when every publisher is reliable, else best effort; re-checked twice a second); all keep the "
                 "last 5 messages.",
                 ('auto', 'sensor_data', 'reliable')),
    'image_transport': Param('raw', 'string', "Image topics: 'raw' (sensor_msgs/Image on the image topics) or "
                             "'compressed' (sensor_msgs/CompressedImage, JPEG or PNG, on <image topic>/compressed, "
                             "as image_transport publishes it).", ('raw', 'compressed')),
    'sync_slop': Param(0.01, 'double', 'Largest left/right stamp difference [s] accepted as one stereo pair.',
                       (0.0, 1.0)),
    'sync_queue_size': Param(5, 'integer', 'Unpaired stereo images kept per side while waiting for a partner.',
                             (1, 100)),
    'frame_backlog': Param(4, 'integer', 'Most complete frames waiting while one is processed; a frame arriving '
                           'when that many wait pushes out the oldest (counted as dropped). A few let a burst '
                           '(reliable DDS after a stall, a bag played fast) be answered in full; latency stays '
                           'under backlog + 1 processing times. 1 = only the newest frame waits.', (1, 100)),
    'max_rate': Param(0.0, 'double', 'Most frames processed per second [Hz]; 0 = no limit. Without one the node '
                      'processes as many as the Localizer manages. With one, the newest waiting frame is taken '
                      'and the older ones dropped.', (0.0, 1000.0)),
    'pipeline_depth': Param(False, 'bool', "Estimate the next frame's depth on a thread of its own while the current "
                            "frame is described, searched and checked: a two-stage pipeline, for a machine with cores "
                            "to spare. Frames are still answered in order, at most two in flight, and the answers are "
                            "the same. Off by default: on 2 cores it raised the latency of the default back-end "
                            "(docs/design.md). false = one thread does all of a frame."),
    'publish_best_pose': Param(True, 'bool', 'Publish best_pose (PoseWithCovarianceStamped) for every answered '
                               'frame. The answer stream, for monitoring; the localizer gets initialpose.'),
    'initialpose_policy': Param('once', 'string', "When an answer goes out on initialpose: 'once' (hand off once, "
                                "then stay silent until the relocalize service re-arms), 'always' (every frame that "
                                "passes the gate) or 'never'. The gate: consistency_frames consecutive answers, "
                                "each at least min_confidence, all within consistency_radius of each other "
                                "(see \"Hand-off to a localizer\").", ('once', 'always', 'never')),
    'min_confidence': Param(DEFAULT_MIN_CONFIDENCE, 'double', "Least confidence of an answer that counts towards a "
                            "hand-off (0..1). The confidence is 1 - the answer's descriptor distance / the best other "
                            "place's, 20 m or more away (see \"Confidence\"); the default kept 99 % precision on "
                            "validation. Calibrate it for your map with `i2p-rec evaluate` or `i2p-rec replay`.",
                            (0.0, 1.0)),
    'consistency_frames': Param(3, 'integer', 'Consecutive confident answers that must agree before a hand-off.',
                                (1, 100)),
    'consistency_radius': Param(DEFAULT_CONSISTENCY_RADIUS_M, 'double', 'Largest distance [m] between the answers '
                                'of one hand-off run. It allows for the robot moving over the frames; chosen on '
                                'validation.', (0.0, 1000.0)),
    'min_bev_cells': Param(DEFAULT_MIN_BEV_CELLS, 'integer', 'Least number of occupied cells of a query BEV (of '
                           '125 x 125). A frame under it carries no place (a blank, dark or noise image) and is '
                           'refused: counted in /diagnostics, nothing published; chosen on validation.', (0, 15625)),
    'publish_bev': Param(False, 'bool', 'Publish the query BEV as a mono8 debug image on bev.'),
    'diagnostics_period': Param(1.0, 'double', 'Seconds between /diagnostics messages.', (0.05, 3600.0)),
    'warn_period': Param(5.0, 'double', 'Seconds between two warnings about the same input problem.',
                         (0.0, 3600.0)),
}


@dataclass(frozen=True)
class NodeParams:
    """The node's parameters as read at start (the fields are :data:`PARAMETERS`, in order; a test checks)."""

    map_dir: str
    model_path: str
    mode: str
    depth_backend: str
    top_k: int
    index: str
    describer_runtime: str
    check_k: int
    check_radius: float
    rerank_k: int
    rerank_lead: int
    sequence_length: int
    sequence_lines: str
    frame_id: str
    camera_mount: str
    base_frame: str
    odom_topic: str
    qos: str
    image_transport: str
    sync_slop: float
    sync_queue_size: int
    frame_backlog: int
    max_rate: float
    pipeline_depth: bool
    publish_best_pose: bool
    initialpose_policy: str
    min_confidence: float
    consistency_frames: int
    consistency_radius: float
    min_bev_cells: int
    publish_bev: bool
    diagnostics_period: float
    warn_period: float

    def __post_init__(self) -> None:
        if not self.map_dir:
            msg = 'parameter map_dir is not set (give -p map_dir:=MAP_DIR, a map from `i2p-rec build-map`)'
            raise ConfigError(msg)
        if self.mode not in ('stereo', 'mono'):
            msg = f"parameter mode must be 'stereo' or 'mono', got {self.mode!r}"
            raise ConfigError(msg)
        for name in ('qos', 'image_transport', 'initialpose_policy', 'describer_runtime'):
            choices = PARAMETERS[name].choices
            if getattr(self, name) not in choices:
                msg = f'parameter {name} must be one of {", ".join(map(repr, choices))}, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        if not self.frame_id:
            msg = 'parameter frame_id must not be empty'
            raise ConfigError(msg)
        if self.camera_mount.strip() not in ('', 'tf'):
            from i2p_rec_core.calib import CameraMount
            from i2p_rec_core.errors import CalibrationError

            try:
                CameraMount.parse(self.camera_mount)
            except CalibrationError as err:
                msg = f'parameter camera_mount: {err}'
                raise ConfigError(msg) from None
        if self.camera_mount.strip() == 'tf' and not self.base_frame:
            msg = "parameter base_frame must not be empty with camera_mount 'tf'"
            raise ConfigError(msg)


def declaration_errors() -> list[str]:
    """What is inconsistent in the declarations (NodeParams fields vs PARAMETERS, defaults vs types); a
    test keeps this empty."""
    errors = []
    names = [f.name for f in fields(NodeParams)]
    if names != list(PARAMETERS):
        errors.append(f'NodeParams fields {names} are not the declared parameters {list(PARAMETERS)}')
    for name, p in PARAMETERS.items():
        if p.type not in _TYPES or type(p.default) is not _TYPES[p.type]:
            errors.append(f'parameter {name}: default {p.default!r} is not of type {p.type}')
        if p.limits is not None and p.range is None and p.choices is None:
            errors.append(f'parameter {name}: limits {p.limits} do not fit type {p.type}')
    return errors


def _yaml_value(value: str | int | float | bool) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value) if value == '' or not value.replace('_', '').isalnum() else value
    return repr(value)


def _first_sentence(text: str) -> str:
    head, sep, _ = text.partition('. ')
    return head + ('.' if sep else '')


def parameters_yaml() -> str:
    """The text of config/place_node.yaml: every parameter's default, its description's first sentence."""
    lines = ['# place_node parameters (defaults). Generated from i2p_rec_ros/params.py (python -m i2p_rec_ros.params'
             ' --yaml);',
             '# edit the declarations there, not this file. Use:',
             '#   ros2 run i2p_rec_ros place_node --ros-args --params-file place_node.yaml -p map_dir:=/path/to/map',
             '# Every parameter is read once at start (read-only); see docs/place_node.md.',
             '/**:', '  ros__parameters:']
    for name, p in PARAMETERS.items():
        entry = f'    {name}: {_yaml_value(p.default)}'
        lines.append(f'{entry:<40}# {_first_sentence(p.description)}')
    return '\n'.join(lines) + '\n'


def _limits_text(p: Param) -> str:
    if p.choices:
        return 'one of ' + ', '.join(f'`{c}`' for c in p.choices)
    if p.range:
        return f'{p.range[0]:g}..{p.range[1]:g}'
    return ''


def parameters_table() -> str:
    """The Markdown table of docs/place_node.md "Parameters": name, type, default, range, meaning."""
    rows = ['| name | type | default | range | meaning |', '|---|---|---|---|---|']
    for name, p in PARAMETERS.items():
        default = f"`{p.default!r}`" if isinstance(p.default, str) else f'`{_yaml_value(p.default)}`'
        rows.append(f'| `{name}` | {p.type} | {default} | {_limits_text(p)} | {p.description} |')
    return '\n'.join(rows) + '\n'


_USAGE = """\
place_node: where am I on the LiDAR map? Camera images + CameraInfo in, the top-K map poses out.

usage: place_node [--help] --ros-args -p map_dir:=MAP [--params-file place_node.yaml]
                  [-p NAME:=VALUE ...] [-r FROM:=TO ...]
       (or: ros2 run i2p_rec_ros place_node --ros-args ...)

subscribes (relative names, remap with -r): stereo mode  left/image_rect, left/camera_info,
    right/image_rect, right/camera_info (pairs matched by stamp); mono mode  image, camera_info
    (image_transport compressed: sensor_msgs/CompressedImage on <image topic>/compressed)
publishes: candidates (geometry_msgs/PoseArray in frame_id, best first, image stamp),
    scored_candidates (sensor_msgs/PointCloud2: the same candidates as a stamped table of pose, descriptor
    distance, BEV check, confidence, map row and frame), best_pose (geometry_msgs/PoseWithCovarianceStamped,
    every answer), initialpose (the same type, only when an answer is handed off to the localizer; see
    initialpose_policy), bev (sensor_msgs/Image mono8, when publish_bev), /diagnostics
services: relocalize (std_srvs/Trigger): re-arm the hand-off (a kidnapped robot, an operator's request)
Frames are processed in arrival order from a short backlog (frame_backlog); when it is full the oldest is
dropped (counted), so latency and memory stay bounded; with pipeline_depth the next frame's depth is
estimated while the current frame is described.
Frames that carry no place (blank, too small, an empty BEV) are refused and counted, and a jump of the image
stamps (a bag loop, a simulation reset) clears the pairing, the waiting frame and the hand-off run.

parameters (name (default): meaning):
"""


def usage() -> str:
    """The ``--help`` text: what the node does, how to run it, its topics and parameters (with defaults)."""
    lines = [f'  {name} ({p.default!r}): {p.description}' for name, p in PARAMETERS.items()]
    return (_USAGE + '\n'.join(lines) + '\n\nA bad map, model or parameter stops the node at start with one line '
            '(exit code 2); a bad frame is\nskipped with a throttled warning and counted in /diagnostics. '
            'See docs/place_node.md.')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m i2p_rec_ros.params',
                                     description='Print what the parameter declarations generate.')
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument('--yaml', action='store_true', help='config/place_node.yaml')
    what.add_argument('--markdown', action='store_true', help='the parameter table of docs/place_node.md')
    args = parser.parse_args(argv)
    sys.stdout.write(parameters_yaml() if args.yaml else parameters_table())
    return 0


if __name__ == '__main__':
    sys.exit(main())
