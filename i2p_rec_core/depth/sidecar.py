"""The sidecar that declares how to run a bring-your-own depth model (TorchScript or ONNX).

A model file ``net.onnx`` (or ``net.pt``) comes with ``net.onnx.yaml`` / ``net.yaml`` (or ``.json``) next to
it, or a sidecar path given explicitly. It says what the network eats and what it gives::

    task: mono                  # mono: image -> map; stereo: (left, right) -> disparity
    input:
      width: 640                # network input size; omit both to feed the image size
      height: 192               #   (rounded to a multiple of `multiple_of`)
      multiple_of: 1
      colour: rgb               # rgb | bgr | grey
      scale: 255.0              # pixels are divided by this ...
      mean: [0.485, 0.456, 0.406]   # ... then (x - mean) / std per channel
      std: [0.229, 0.224, 0.225]
      layout: nchw              # nchw | nhwc
      stereo_inputs: pair       # stereo only: pair (two inputs) | concat (one 6-channel input)
    output:
      kind: depth               # depth | inverse_depth | disparity
      units: metric             # metric | relative (relative needs `alignment`)
      scale: 1.0                # value = raw * scale + shift, before the kind is interpreted
      shift: 0.0
      index: 0                  # which output (tuple/list index, or ONNX output number)
      key: null                 # dict key (TorchScript) or output name (ONNX); wins over index
      focal: null               # metric models trained at one focal length: depth *= f_net / focal
      baseline: null            # mono disparity models: the training rig's baseline in metres
      min_depth: 0.5            # depths outside [min_depth, max_depth] are marked invalid (0)
      max_depth: 80.0
    alignment:                  # only for units: relative (see depth/align.py)
      method: ground            # none | ground
      camera_height: 1.65       # metres above the road of the camera centre
      fit: auto                 # auto | scale | scale_shift  (auto: scale for depth, scale_shift otherwise)

Every key is optional except ``output.kind``; unknown keys are an error (a typo must not pass silently).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ModelError

__all__ = ['AlignSpec', 'InputSpec', 'ModelSpec', 'OutputSpec', 'find_sidecar', 'load_spec', 'spec_from_dict']

_TASKS = ('mono', 'stereo')
_COLOURS = ('rgb', 'bgr', 'grey')
_LAYOUTS = ('nchw', 'nhwc')
_STEREO_INPUTS = ('pair', 'concat')
_KINDS = ('depth', 'inverse_depth', 'disparity')
_UNITS = ('metric', 'relative')
_METHODS = ('none', 'ground')
_FITS = ('auto', 'scale', 'scale_shift')


@dataclass(frozen=True)
class InputSpec:
    """How an image becomes the network's input tensor (see the module docstring)."""

    width: int | None = None
    height: int | None = None
    multiple_of: int = 1
    colour: str = 'rgb'
    scale: float = 255.0
    mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    std: tuple[float, ...] = (1.0, 1.0, 1.0)
    layout: str = 'nchw'
    stereo_inputs: str = 'pair'

    @property
    def channels(self) -> int:
        return 1 if self.colour == 'grey' else 3

    def size_for(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the network input for an image of ``width x height``."""
        if self.width is not None and self.height is not None:
            return self.width, self.height
        m = self.multiple_of
        return max(m, round(width / m) * m), max(m, round(height / m) * m)


@dataclass(frozen=True)
class OutputSpec:
    """How the network's output becomes metric depth (see the module docstring)."""

    kind: str = 'depth'
    units: str = 'metric'
    scale: float = 1.0
    shift: float = 0.0
    index: int = 0
    key: str | None = None
    focal: float | None = None
    baseline: float | None = None
    min_depth: float = 0.5
    max_depth: float = 80.0


@dataclass(frozen=True)
class AlignSpec:
    """Scale alignment of relative outputs by the ground plane (see :mod:`i2p_rec_core.depth.align`)."""

    method: str = 'none'
    camera_height: float = 1.65
    fit: str = 'auto'


@dataclass(frozen=True)
class ModelSpec:
    """A parsed sidecar. ``source`` names the file it came from (for error messages)."""

    task: str = 'mono'
    input: InputSpec = field(default_factory=InputSpec)
    output: OutputSpec = field(default_factory=OutputSpec)
    alignment: AlignSpec = field(default_factory=AlignSpec)
    source: str = '<dict>'

    @property
    def needs_right(self) -> bool:
        return self.task == 'stereo'

    @property
    def fit(self) -> str:
        """The alignment fit actually used: 'scale' or 'scale_shift'."""
        if self.alignment.fit != 'auto':
            return self.alignment.fit
        return 'scale' if self.output.kind == 'depth' else 'scale_shift'


def find_sidecar(model_path: str | Path) -> Path | None:
    """The sidecar next to a model file: ``M.yaml``, ``M.yml``, ``M.json`` or the same with M's suffix replaced."""
    model_path = Path(model_path)
    names = [model_path.name + ext for ext in ('.yaml', '.yml', '.json')]
    names += [model_path.stem + ext for ext in ('.yaml', '.yml', '.json')]
    for name in names:
        candidate = model_path.with_name(name)
        if candidate.is_file():
            return candidate
    return None


def _read(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as err:
        msg = f'{path}: cannot read depth model sidecar ({err.strerror or err})'
        raise ModelError(msg) from None
    try:
        if path.suffix == '.json':
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except (ValueError, ImportError) as err:
        msg = f'{path}: depth model sidecar is not valid {path.suffix[1:].upper()}: {err}'
        raise ModelError(msg) from None
    except Exception as err:  # yaml.YAMLError has no common base we can import lazily
        msg = f'{path}: depth model sidecar is not valid YAML: {err}'
        raise ModelError(msg) from None
    if not isinstance(data, dict):
        msg = f'{path}: depth model sidecar must be a mapping, got {type(data).__name__}'
        raise ModelError(msg)
    return data


def _section(data: dict, key: str, allowed: set[str], source: str) -> dict:
    sec = data.get(key) or {}
    if not isinstance(sec, dict):
        msg = f'{source}: "{key}" must be a mapping, got {type(sec).__name__}'
        raise ModelError(msg)
    unknown = sorted(set(sec) - allowed)
    if unknown:
        msg = f'{source}: unknown key(s) in "{key}": {", ".join(unknown)} (known: {", ".join(sorted(allowed))})'
        raise ModelError(msg)
    return sec


def _choice(value: object, options: tuple[str, ...], where: str, source: str) -> str:
    if value not in options:
        msg = f'{source}: {where} must be one of {", ".join(options)}, got {value!r}'
        raise ModelError(msg)
    return str(value)


def _number(value: object, where: str, source: str, positive: bool = False, optional: bool = False) -> float | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = f'{source}: {where} must be a number, got {value!r}'
        raise ModelError(msg)
    if positive and not value > 0:
        msg = f'{source}: {where} must be positive, got {value!r}'
        raise ModelError(msg)
    return float(value)


def _int(value: object, where: str, source: str, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        msg = f'{source}: {where} must be a positive integer, got {value!r}'
        raise ModelError(msg)
    return int(value)


def _triple(value: object, n: int, where: str, source: str) -> tuple[float, ...]:
    vals = [value] * n if isinstance(value, int | float) and not isinstance(value, bool) else value
    if not isinstance(vals, list | tuple) or len(vals) not in (1, n):
        msg = f'{source}: {where} must be a number or a list of {n} numbers, got {value!r}'
        raise ModelError(msg)
    vals = list(vals) * (n if len(vals) == 1 else 1)
    return tuple(_number(v, where, source) for v in vals)


def spec_from_dict(data: dict, source: str = '<dict>') -> ModelSpec:
    """Validate a sidecar mapping into a :class:`ModelSpec` (ModelError naming ``source`` on any problem)."""
    unknown = sorted(set(data) - {'task', 'input', 'output', 'alignment', 'format', 'version', 'description'})
    if unknown:
        msg = f'{source}: unknown key(s): {", ".join(unknown)} (known: task, input, output, alignment)'
        raise ModelError(msg)
    task = _choice(data.get('task', 'mono'), _TASKS, 'task', source)

    i = _section(data, 'input', set(InputSpec.__dataclass_fields__), source)
    colour = _choice(i.get('colour', 'rgb'), _COLOURS, 'input.colour', source)
    channels = 1 if colour == 'grey' else 3
    width = _int(i.get('width'), 'input.width', source, optional=True)
    height = _int(i.get('height'), 'input.height', source, optional=True)
    if (width is None) != (height is None):
        msg = f'{source}: give both input.width and input.height, or neither (to feed the image size)'
        raise ModelError(msg)
    std = _triple(i.get('std', 1.0), channels, 'input.std', source)
    if any(s == 0 for s in std):
        msg = f'{source}: input.std must not hold zeros'
        raise ModelError(msg)
    inp = InputSpec(
        width=width, height=height,
        multiple_of=_int(i.get('multiple_of', 1), 'input.multiple_of', source),
        colour=colour,
        scale=_number(i.get('scale', 255.0), 'input.scale', source, positive=True),
        mean=_triple(i.get('mean', 0.0), channels, 'input.mean', source),
        std=std,
        layout=_choice(i.get('layout', 'nchw'), _LAYOUTS, 'input.layout', source),
        stereo_inputs=_choice(i.get('stereo_inputs', 'pair'), _STEREO_INPUTS, 'input.stereo_inputs', source),
    )

    o = _section(data, 'output', set(OutputSpec.__dataclass_fields__), source)
    if 'kind' not in o:
        msg = f'{source}: output.kind is required (one of {", ".join(_KINDS)})'
        raise ModelError(msg)
    kind = _choice(o['kind'], _KINDS, 'output.kind', source)
    units = _choice(o.get('units', 'metric'), _UNITS, 'output.units', source)
    key = o.get('key')
    if key is not None and not isinstance(key, str):
        msg = f'{source}: output.key must be a string, got {key!r}'
        raise ModelError(msg)
    index = o.get('index', 0)
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        msg = f'{source}: output.index must be an integer >= 0, got {index!r}'
        raise ModelError(msg)
    out = OutputSpec(
        kind=kind, units=units,
        scale=_number(o.get('scale', 1.0), 'output.scale', source),
        shift=_number(o.get('shift', 0.0), 'output.shift', source),
        index=index, key=key,
        focal=_number(o.get('focal'), 'output.focal', source, positive=True, optional=True),
        baseline=_number(o.get('baseline'), 'output.baseline', source, positive=True, optional=True),
        min_depth=_number(o.get('min_depth', 0.5), 'output.min_depth', source, positive=True),
        max_depth=_number(o.get('max_depth', 80.0), 'output.max_depth', source, positive=True),
    )
    if out.scale == 0:
        msg = f'{source}: output.scale must not be 0'
        raise ModelError(msg)
    if out.max_depth <= out.min_depth:
        msg = f'{source}: output.max_depth ({out.max_depth}) must exceed output.min_depth ({out.min_depth})'
        raise ModelError(msg)

    a = _section(data, 'alignment', set(AlignSpec.__dataclass_fields__), source)
    align = AlignSpec(
        method=_choice(a.get('method', 'none'), _METHODS, 'alignment.method', source),
        camera_height=_number(a.get('camera_height', 1.65), 'alignment.camera_height', source, positive=True),
        fit=_choice(a.get('fit', 'auto'), _FITS, 'alignment.fit', source),
    )

    # Combinations that cannot give metric depth are refused here, not at the first frame.
    if task == 'stereo' and kind != 'disparity':
        msg = f'{source}: a stereo model must output disparity (output.kind: disparity), got {kind}'
        raise ModelError(msg)
    if units == 'relative' and align.method == 'none':
        msg = (f'{source}: output.units is relative but no alignment is set; add "alignment: {{method: ground, '
               'camera_height: <metres>}}" or export a metric model')
        raise ModelError(msg)
    if units == 'metric' and align.method != 'none':
        msg = f'{source}: alignment is only for relative outputs (output.units: relative)'
        raise ModelError(msg)
    if task == 'mono' and kind == 'disparity' and units == 'metric' and out.baseline is None:
        msg = (f'{source}: a mono model that outputs disparity in pixels needs output.baseline '
               '(the baseline of the stereo rig it was trained on, metres)')
        raise ModelError(msg)
    if task == 'stereo' and units == 'relative':
        msg = f'{source}: stereo disparity is metric through the camera baseline; units: relative is not supported'
        raise ModelError(msg)
    if align.method == 'ground' and align.fit == 'scale_shift' and kind == 'depth':
        msg = (f'{source}: alignment.fit scale_shift is for inverse depth / disparity (affine-invariant outputs); '
               'a relative depth output takes fit scale')
        raise ModelError(msg)
    return ModelSpec(task=task, input=inp, output=out, alignment=align, source=source)


def load_spec(model_path: str | Path, sidecar: str | Path | dict | None = None) -> ModelSpec:
    """The spec of a model: from ``sidecar`` (path or mapping) or the file found next to ``model_path``."""
    if isinstance(sidecar, dict):
        return spec_from_dict(sidecar, f'sidecar of {model_path}')
    path = Path(sidecar) if sidecar is not None else find_sidecar(model_path)
    if path is None:
        msg = (f'{model_path}: no sidecar found (looked for {Path(model_path).name}.yaml/.json and '
               f'{Path(model_path).stem}.yaml/.json next to it); see docs/depth_backends.md')
        raise ModelError(msg)
    return spec_from_dict(_read(path), str(path))
