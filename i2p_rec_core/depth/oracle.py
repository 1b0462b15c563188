"""Oracle depth: the frame's own LiDAR scan projected into the camera (sparse, metric).

The upper bound of the depth step for evaluation; it needs the scan, so it is built per frame.
"""

from __future__ import annotations

import numpy as np

from ..calib import CameraModel

__all__ = ['OracleDepth', 'project_points', 'sparse_depth_image']


def project_points(
    points_cam: np.ndarray, camera: CameraModel, min_depth: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project float [N, 3] optical-frame points; gives (u int, v int, depth float32) of those in view.

    Pixel centres sit at integer coordinates (K's convention, and :func:`depth_to_points`'), so a
    point belongs to the pixel its projection rounds to.
    """
    z = points_cam[:, 2]
    front = z > min_depth
    p = points_cam[front]
    u = camera.fx * p[:, 0] / p[:, 2] + camera.cx
    v = camera.fy * p[:, 1] / p[:, 2] + camera.cy
    ui = np.rint(u).astype(np.int64)
    vi = np.rint(v).astype(np.int64)
    inside = (ui >= 0) & (ui < camera.width) & (vi >= 0) & (vi < camera.height)
    return ui[inside], vi[inside], p[inside, 2].astype(np.float32)


def sparse_depth_image(points_cam: np.ndarray, camera: CameraModel) -> np.ndarray:
    """float32 [H, W] depth of the nearest point per pixel, 0 elsewhere."""
    u, v, d = project_points(points_cam, camera)
    depth = np.full((camera.height, camera.width), np.inf, dtype=np.float32)
    np.minimum.at(depth, (v, u), d)
    depth[np.isinf(depth)] = 0.0
    return depth


class OracleDepth:
    """Depth from a LiDAR scan given in the camera's optical frame (float [N, 3])."""

    needs_right = False

    def __init__(self, points_cam: np.ndarray) -> None:
        self.points_cam = np.asarray(points_cam, dtype=np.float64)[:, :3]

    def estimate(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel) -> np.ndarray:
        return sparse_depth_image(self.points_cam, camera)
