"""Depth estimators behind one interface (:class:`DepthEstimator`).

Build any of them by name with :func:`build_depth` (``sgbm``, ``mono``, ``mono:PATH``, ``motion``,
``torchscript:PATH``, ``onnx:PATH``). The learned network lives in :mod:`i2p_rec_core.depth.learned`
(not imported here, so that importing this package does not load torch).
"""

from .align import GroundAligner, fit_ground, road_depth
from .base import DepthEstimator, check_depth, check_pair
from .factory import DEPTH_SPEC_HELP, build_depth, depth_fingerprint, describe_depth, parse_depth_spec
from .motion import MotionStereoConfig, MotionStereoDepth, OdometryNoise, noisy_odometry
from .onnx import OnnxDepth
from .oracle import OracleDepth, project_points, sparse_depth_image
from .sgbm import SgbmConfig, SgbmDepth
from .sidecar import ModelSpec, load_spec, spec_from_dict
from .torchscript import TorchScriptDepth

__all__ = [
    'DEPTH_SPEC_HELP',
    'DepthEstimator',
    'GroundAligner',
    'ModelSpec',
    'MotionStereoConfig',
    'MotionStereoDepth',
    'OdometryNoise',
    'OnnxDepth',
    'OracleDepth',
    'SgbmConfig',
    'SgbmDepth',
    'TorchScriptDepth',
    'build_depth',
    'check_depth',
    'check_pair',
    'depth_fingerprint',
    'describe_depth',
    'fit_ground',
    'load_spec',
    'noisy_odometry',
    'parse_depth_spec',
    'project_points',
    'road_depth',
    'sparse_depth_image',
    'spec_from_dict',
]
