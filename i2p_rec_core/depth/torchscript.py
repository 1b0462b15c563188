"""Bring-your-own depth network as a TorchScript file (``torch.jit.save`` of a traced or scripted model),
or as a ``torch.export`` program (``torch.export.save``, a ``.pt2`` file: PyTorch's successor of TorchScript,
which PyTorch 2.13 marks deprecated but still runs).

The model is called as ``model(image)`` (mono) or ``model(left, right)`` / ``model(left_right)`` (stereo,
``input.stereo_inputs``) with float32 tensors laid out as the sidecar says, on the CPU unless a device is
given. It may return a tensor, a tuple/list (``output.index``) or a dict (``output.key``). See
:mod:`i2p_rec_core.depth.external` for the data path and docs/depth_backends.md for exporting models.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import DepthError, ModelError
from .external import ExternalDepth
from .sidecar import ModelSpec, load_spec

__all__ = ['TorchScriptDepth']


class TorchScriptDepth(ExternalDepth):
    """Depth from a TorchScript model file and its sidecar.

    Args:
        path: the ``.pt`` / ``.ts`` TorchScript file, or a ``.pt2`` torch.export program.
        sidecar: sidecar path or mapping; default: found next to ``path``.
        device: torch device string (default ``cpu``).
        camera_height: overrides ``alignment.camera_height`` of relative models.
    """

    def __init__(
        self, path: str | Path, sidecar: str | Path | dict | ModelSpec | None = None, device: str = 'cpu',
        camera_height: float | None = None,
    ) -> None:
        import torch

        self.path = Path(path)
        spec = sidecar if isinstance(sidecar, ModelSpec) else load_spec(self.path, sidecar)
        if not self.path.is_file():
            msg = f'{self.path}: TorchScript depth model not found'
            raise ModelError(msg)
        exported = self.path.suffix == '.pt2'
        try:
            with warnings.catch_warnings():
                # torch.jit is deprecated upstream; the warning would repeat on every node start.
                warnings.simplefilter('ignore', DeprecationWarning)
                if exported:
                    self.model = torch.export.load(str(self.path)).module().to(device)
                else:
                    self.model = torch.jit.load(str(self.path), map_location=device)
                    self.model.eval()
        except Exception as err:  # torch raises RuntimeError/ValueError/pickle errors for bad files
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            what = 'torch.export (.pt2) program' if exported else 'TorchScript file'
            msg = f'{self.path}: not a loadable {what} ({first})'
            raise ModelError(msg) from None
        self.device = device
        super().__init__(spec, camera_height)

    def _run(self, inputs: list[np.ndarray]) -> object:
        import torch

        tensors = [torch.from_numpy(x).to(self.device) for x in inputs]
        try:
            with torch.inference_mode():
                out = self.model(*tensors)
        except Exception as err:  # a model that fails on its input: one line, naming the file and the input
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            shapes = ', '.join(str(list(t.shape)) for t in tensors)
            msg = f'{self.name}: the model failed on input(s) {shapes}: {first}'
            raise DepthError(msg) from None
        return _to_numpy(out)


def _to_numpy(out: object) -> object:
    import torch

    if isinstance(out, torch.Tensor):
        return out.detach().float().cpu().numpy()
    if isinstance(out, dict):
        return {k: _to_numpy(v) for k, v in out.items()}
    if isinstance(out, list | tuple):
        return [_to_numpy(v) for v in out]
    return out
