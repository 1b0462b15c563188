"""Depth estimators behind one interface (:class:`DepthEstimator`)."""

from .base import DepthEstimator, check_depth, check_pair
from .oracle import OracleDepth, project_points, sparse_depth_image
from .sgbm import SgbmConfig, SgbmDepth

__all__ = [
    'DepthEstimator',
    'OracleDepth',
    'SgbmConfig',
    'SgbmDepth',
    'check_depth',
    'check_pair',
    'project_points',
    'sparse_depth_image',
]
