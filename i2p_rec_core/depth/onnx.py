"""Bring-your-own depth network as an ONNX file, run by onnxruntime (the optional extra ``[onnx]``).

Inputs are fed in the model's declared order (mono: one image; stereo: left, right, or one 6-channel
tensor with ``input.stereo_inputs: concat``), float32 unless the model declares float16. The output is
the one named by ``output.key`` or numbered ``output.index``. Fixed input sizes in the graph are checked
against the sidecar when the model is loaded. See :mod:`i2p_rec_core.depth.external` for the data path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DepthError, ModelError
from .external import ExternalDepth
from .sidecar import ModelSpec, load_spec

__all__ = ['OnnxDepth']

_TYPES = {'tensor(float)': np.float32, 'tensor(float16)': np.float16, 'tensor(double)': np.float64}


class OnnxDepth(ExternalDepth):
    """Depth from an ONNX model file and its sidecar.

    Args:
        path: the ``.onnx`` file.
        sidecar: sidecar path or mapping; default: found next to ``path``.
        threads: onnxruntime intra-op threads (0: its default, all cores).
        camera_height: overrides ``alignment.camera_height`` of relative models.
    """

    def __init__(
        self, path: str | Path, sidecar: str | Path | dict | ModelSpec | None = None, threads: int = 0,
        camera_height: float | None = None,
    ) -> None:
        self.path = Path(path)
        spec = sidecar if isinstance(sidecar, ModelSpec) else load_spec(self.path, sidecar)
        try:
            import onnxruntime as ort
        except ImportError:
            msg = (f'{self.path}: ONNX depth models need onnxruntime; install the extra: '
                   "pip install 'i2p_rec_ros[onnx]' (or pip install onnxruntime)")
            raise ModelError(msg) from None
        if not self.path.is_file():
            msg = f'{self.path}: ONNX depth model not found'
            raise ModelError(msg)
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.log_severity_level = 3  # errors only: no per-node chatter on the node's console
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=['CPUExecutionProvider'])
        except Exception as err:  # onnxruntime raises its own Fail/InvalidGraph/InvalidProtobuf classes
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            msg = f'{self.path}: not a loadable ONNX model ({first})'
            raise ModelError(msg) from None
        super().__init__(spec, camera_height)
        self._inputs = self.session.get_inputs()
        want = 2 if spec.needs_right and spec.input.stereo_inputs == 'pair' else 1
        if len(self._inputs) != want:
            msg = (f'{self.path}: the graph has {len(self._inputs)} input(s) '
                   f'({", ".join(i.name for i in self._inputs)}) but the sidecar ({spec.source}) needs {want}')
            raise ModelError(msg)
        self._dtypes = []
        for i in self._inputs:
            if i.type not in _TYPES:
                msg = f'{self.path}: input {i.name} has type {i.type}; only float, float16 and double inputs are fed'
                raise ModelError(msg)
            self._dtypes.append(_TYPES[i.type])
            self._check_shape(i.name, i.shape, spec)
        outputs = [o.name for o in self.session.get_outputs()]
        o = spec.output
        if o.key is not None and o.key not in outputs:
            msg = f'{self.path}: no output named {o.key!r}; the graph has {", ".join(outputs)}'
            raise ModelError(msg)
        if o.key is None and o.index >= len(outputs):
            msg = f'{self.path}: output.index {o.index} but the graph has {len(outputs)} output(s)'
            raise ModelError(msg)
        self._output = o.key or outputs[o.index]

    def _check_shape(self, name: str, shape: list, spec: ModelSpec) -> None:
        """Fixed graph dimensions must match the sidecar's layout, channels and size."""
        i = spec.input
        channels = i.channels * (2 if spec.needs_right and i.stereo_inputs == 'concat' else 1)
        if len(shape) != 4:
            msg = (f'{self.path}: input {name} has rank {len(shape)}; '
                   'a batch of images [N, C, H, W] / [N, H, W, C] is fed')
            raise ModelError(msg)
        if i.layout == 'nchw':
            want = {1: channels, 2: i.height, 3: i.width}
        else:
            want = {1: i.height, 2: i.width, 3: channels}
        for axis, value in want.items():
            dim = shape[axis]
            if isinstance(dim, int) and value is not None and dim != value:
                msg = (f'{self.path}: input {name} has shape {shape} but the sidecar ({spec.source}) feeds '
                       f'{i.layout} with {channels} channel(s) at {i.width}x{i.height}')
                raise ModelError(msg)

    def _run(self, inputs: list[np.ndarray]) -> object:
        feed = {i.name: x.astype(t, copy=False) for i, x, t in zip(self._inputs, inputs, self._dtypes)}
        try:
            (out,) = self.session.run([self._output], feed)
        except Exception as err:  # shape/type errors inside the graph: one line naming the model
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            shapes = ', '.join(f'{k} {list(v.shape)}' for k, v in feed.items())
            msg = f'{self.name}: onnxruntime failed on input(s) {shapes}: {first}'
            raise DepthError(msg) from None
        return out
