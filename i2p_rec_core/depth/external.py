"""What every bring-your-own depth model shares: image -> input tensor, raw output -> metric depth.

The TorchScript and ONNX back-ends differ only in how they run the network; both follow the model's
sidecar (:mod:`i2p_rec_core.depth.sidecar`):

1. resize the image(s) to the network input (stretching; the intrinsics are scaled with it),
   colour order, ``/ scale``, ``(x - mean) / std``, layout;
2. run the network, pick the declared output, squeeze it to [h, w] (it must be the input size);
   NaN or inf anywhere is an error, never a silent hole in the map;
3. ``value = raw * scale + shift``, then by kind: depth as is; inverse depth ``1 / value``; disparity
   ``f_net * B / value`` (B the camera's baseline for stereo, the sidecar's for mono); metric models trained
   at one focal length are rescaled by ``f_net / focal``; relative outputs go through the ground-plane fit;
4. resize to the image, mark depths outside [min_depth, max_depth] invalid (0).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..calib import CameraModel
from ..errors import DepthError
from .align import GroundAligner
from .base import check_depth, check_pair
from .sidecar import ModelSpec

__all__ = ['ExternalDepth']


def _net_focal(camera: CameraModel, net_w: int, net_h: int) -> float:
    """Focal length in network pixels; the geometric mean of fx, fy after an anisotropic resize."""
    return float(np.sqrt(camera.fx * net_w / camera.width * camera.fy * net_h / camera.height))


class ExternalDepth:
    """A depth estimator around a network run by a subclass's :meth:`_run`.

    Subclasses set ``self.path`` and call ``super().__init__(spec)``, and implement
    ``_run(inputs: list[np.ndarray]) -> object`` (the network's raw outputs).
    """

    path: Path

    def __init__(self, spec: ModelSpec, camera_height: float | None = None) -> None:
        self.spec = spec
        self.needs_right = spec.needs_right
        self.aligner: GroundAligner | None = None
        if spec.alignment.method == 'ground':
            height = camera_height if camera_height is not None else spec.alignment.camera_height
            self.aligner = GroundAligner(height, spec.fit, inverse=spec.output.kind != 'depth', source=self.name)

    @property
    def name(self) -> str:
        return f'depth model {self.path}'

    # -- subclass hook ---------------------------------------------------------------------------------
    def _run(self, inputs: list[np.ndarray]) -> object:
        raise NotImplementedError

    # -- the data path ---------------------------------------------------------------------------------
    def _prepare(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """float32 [H, W, C] normalised network input of a uint8 image."""
        i = self.spec.input
        w, h = size
        if image.shape[1] != w or image.shape[0] != h:
            shrink = w < image.shape[1] and h < image.shape[0]
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        if image.ndim == 2:
            image = image[:, :, None]
        if i.colour == 'grey':
            if image.shape[2] == 3:
                image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[:, :, None]
        else:
            if image.shape[2] == 1:
                image = np.repeat(image, 3, axis=2)
            if i.colour == 'bgr':
                image = image[:, :, ::-1]
        x = image.astype(np.float32) / np.float32(i.scale)
        return (x - np.asarray(i.mean, np.float32)) / np.asarray(i.std, np.float32)

    def _layout(self, x: np.ndarray) -> np.ndarray:
        """[H, W, C] -> the network's batch-of-one layout."""
        if self.spec.input.layout == 'nchw':
            x = x.transpose(2, 0, 1)
        return np.ascontiguousarray(x[None])

    def _select(self, out: object) -> np.ndarray:
        o = self.spec.output
        if isinstance(out, dict):
            if o.key is None or o.key not in out:
                msg = (f'{self.name}: the model returns a dict with keys {sorted(map(str, out))}; '
                       f'set output.key in the sidecar to one of them (got {o.key!r})')
                raise DepthError(msg)
            out = out[o.key]
        elif isinstance(out, list | tuple):
            if not 0 <= o.index < len(out):
                msg = f'{self.name}: output.index {o.index} but the model returns {len(out)} outputs'
                raise DepthError(msg)
            out = out[o.index]
        try:
            return np.asarray(out, dtype=np.float32)
        except (TypeError, ValueError):
            msg = f'{self.name}: model output is a {type(out).__name__}, not an array'
            raise DepthError(msg) from None

    def raw_output(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel) -> np.ndarray:
        """float32 [h, w] raw network output at the network input size (validated: shape, finite)."""
        check_pair(left, right, camera, stereo=self.needs_right)
        size = self.spec.input.size_for(camera.width, camera.height)
        x = self._prepare(left, size)
        if self.needs_right:
            r = self._prepare(right, size)
            inputs = [self._layout(np.concatenate([x, r], axis=2))] if self.spec.input.stereo_inputs == 'concat' \
                else [self._layout(x), self._layout(r)]
        else:
            inputs = [self._layout(x)]
        out = self._select(self._run(inputs))
        w, h = size
        # Accept [h, w], [1, h, w], [1, 1, h, w]: only singleton leading axes may go.
        squeezed = out
        while squeezed.ndim > 2 and squeezed.shape[0] == 1:
            squeezed = squeezed[0]
        if squeezed.shape != (h, w):
            msg = (f'{self.name}: output has shape {tuple(out.shape)}, expected [1, 1, {h}, {w}], [1, {h}, {w}] '
                   f'or [{h}, {w}] (one map at the input size {w}x{h} declared by {self.spec.source})')
            raise DepthError(msg)
        bad = ~np.isfinite(squeezed)
        if bad.any():
            msg = f'{self.name}: output holds NaN or inf in {int(bad.sum())} of {bad.size} pixels'
            raise DepthError(msg)
        return squeezed

    def _to_depth(self, value: np.ndarray, camera: CameraModel) -> np.ndarray:
        """float32 [h, w] metric depth (0 invalid) from the scaled output at network size."""
        o = self.spec.output
        h, w = value.shape
        if o.units == 'relative':
            return self.aligner(value, camera)
        f_net = _net_focal(camera, w, h)
        depth = np.zeros_like(value)
        if o.kind == 'depth':
            depth = value.copy()
        elif o.kind == 'inverse_depth':
            np.divide(1.0, value, out=depth, where=value > 0)
        else:
            baseline = camera.baseline if self.needs_right else o.baseline
            if not baseline:
                msg = f'{self.name}: disparity needs a baseline (camera has none, sidecar gives none)'
                raise DepthError(msg)
            np.divide(np.float32(f_net * baseline), value, out=depth, where=value > 0)
        if o.focal is not None:
            depth *= np.float32(f_net / o.focal)
        return depth

    def estimate(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel) -> np.ndarray:
        """float32 [H, W] metric depth, 0 where invalid (see the module docstring)."""
        raw = self.raw_output(left, right, camera)
        o = self.spec.output
        value = raw * np.float32(o.scale) + np.float32(o.shift)
        depth = self._to_depth(value, camera)
        depth[~(depth > 0)] = 0.0
        if depth.shape != (camera.height, camera.width):
            # Nearest keeps invalid pixels invalid and does not invent depths between foreground and background.
            depth = cv2.resize(depth, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
        depth[(depth < o.min_depth) | (depth > o.max_depth)] = 0.0
        return check_depth(depth, (camera.height, camera.width), self.name)
