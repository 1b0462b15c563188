"""Descriptor checkpoints: one file with the weights, the architecture, the BEV config and a format version.

A checkpoint is a plain dict saved with ``torch.save`` and read back with
``torch.load(weights_only=True)`` (tensors and JSON-like values only, nothing executed)::

    {'format': 'i2p_rec_descriptor', 'version': 1, 'arch': ModelConfig dict, 'bev': BevConfig dict,
     'state_dict': {name: tensor}, 'extra': {...}}

torch is imported on first use, so naming the training-free describer never loads it.
"""

from __future__ import annotations

import io
from pathlib import Path

from ..bev import BevConfig
from ..errors import ConfigError, I2PRecError, ModelError
from .training_free import TrainingFreeDescriptor

__all__ = [
    'CHECKPOINT_FORMAT',
    'CHECKPOINT_VERSION',
    'DEFAULT_MODEL_PATH',
    'TRAINING_FREE',
    'default_describer_name',
    'describer_for_map',
    'load_checkpoint',
    'load_describer',
    'save_checkpoint',
]

CHECKPOINT_FORMAT = 'i2p_rec_descriptor'
CHECKPOINT_VERSION = 1
#: the default describer (Step 5, session 6): the fused v4 network, see MODEL_CARD.md; were the file
#: missing (a stripped install), the default would fall back to the training-free describer
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent.parent / 'data' / 'i2p_fused_bev.pt'
TRAINING_FREE = 'training-free'


def default_describer_name() -> str:
    """The shipped model's path when it is installed, else ``training-free``."""
    return str(DEFAULT_MODEL_PATH) if DEFAULT_MODEL_PATH.is_file() else TRAINING_FREE


def save_checkpoint(path: str | Path, model, extra: dict | None = None) -> Path:
    """Write ``model`` (a DescriptorNet) and ``extra`` (JSON-like: str/int/float/bool/list/dict) atomically."""
    import torch

    from ..commands.common import atomic_write_bytes

    payload = {
        'format': CHECKPOINT_FORMAT,
        'version': CHECKPOINT_VERSION,
        'arch': model.config.to_dict(),
        'bev': model.bev_config.to_dict(),
        'state_dict': {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        'extra': dict(extra or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    # Round-trip through the safe loader now: an ``extra`` it would refuse fails here, not at load time.
    try:
        torch.load(io.BytesIO(buf.getvalue()), map_location='cpu', weights_only=True)
    except Exception as err:  # any refusal of the safe unpickler means a bad ``extra``
        msg = f'{path}: checkpoint extra must hold plain values only ({type(err).__name__}: {err})'
        raise ModelError(msg) from None
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def load_checkpoint(path: str | Path, expect_arch=None, expect_bev: BevConfig | None = None):
    """(DescriptorNet in eval mode, extra dict) from a checkpoint file, validated.

    Args:
        expect_arch, expect_bev: when given, the checkpoint must have been saved with these
            (a mismatch is a ModelError naming both).
    """
    import torch

    from .descriptor import DescriptorNet, ModelConfig

    path = Path(path)
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except FileNotFoundError:
        msg = f'{path}: no such model file'
        raise ModelError(msg) from None
    except Exception as err:  # torch raises many types for truncated/foreign files
        msg = f'{path}: not a readable checkpoint ({type(err).__name__}: {str(err).splitlines()[0][:200]})'
        raise ModelError(msg) from None
    if not isinstance(payload, dict) or payload.get('format') != CHECKPOINT_FORMAT:
        msg = f'{path}: not an {CHECKPOINT_FORMAT} checkpoint'
        raise ModelError(msg)
    if payload.get('version') != CHECKPOINT_VERSION:
        msg = f'{path}: checkpoint format version {payload.get("version")!r}, this code reads {CHECKPOINT_VERSION}'
        raise ModelError(msg)
    for key, kind in (('arch', dict), ('bev', dict), ('state_dict', dict), ('extra', dict)):
        if not isinstance(payload.get(key), kind):
            msg = f'{path}: checkpoint field {key!r} missing or not a {kind.__name__}'
            raise ModelError(msg)
    try:
        arch = ModelConfig.from_dict(payload['arch'])
        bev = BevConfig.from_dict(payload['bev'])
    except (ConfigError, ModelError) as err:
        msg = f'{path}: {err}'
        raise ModelError(msg) from None
    if expect_arch is not None and arch != expect_arch:
        msg = f'{path}: architecture {arch} does not match the expected {expect_arch}'
        raise ModelError(msg)
    if expect_bev is not None and bev != expect_bev:
        msg = f'{path}: BEV config {bev} does not match the expected {expect_bev}'
        raise ModelError(msg)
    model = DescriptorNet(arch, bev)
    sd = payload['state_dict']
    if not all(isinstance(v, torch.Tensor) for v in sd.values()):
        msg = f'{path}: state_dict holds non-tensor values'
        raise ModelError(msg)
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as err:
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        msg = f'{path}: weights do not fit architecture {arch}: {" ".join(lines[1:3])[:300]}'
        raise ModelError(msg) from None
    for name, t in sd.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            msg = f'{path}: weight {name} holds NaN or inf'
            raise ModelError(msg)
    model.eval()
    return model, payload['extra']


def load_describer(path_or_name: str | Path | None = None, bev_config: BevConfig | None = None):
    """A describer by name or file: ``training-free``, ``default`` / None (shipped model, else training-free)
    or a checkpoint path."""
    name = default_describer_name() if path_or_name in (None, 'default') else str(path_or_name)
    if name == TRAINING_FREE:
        return TrainingFreeDescriptor(bev_config=bev_config)
    model, _ = load_checkpoint(name, expect_bev=bev_config)
    return model


def describer_for_map(identity: dict, model_path: str | Path | None = None):
    """The describer for a map whose schema names ``identity``.

    With ``model_path`` that file (or ``training-free``); without, the map's own: a training-free
    map's describer is rebuilt from its recorded config, a NetVLAD map's is the shipped model
    (``i2p_rec_core/data/*.pt``) whose weights hash the schema records.
    The caller still checks the identity (``MapDatabase.check_describer``).
    """
    if model_path is not None:
        return load_describer(model_path)
    kind = identity.get('kind')
    if kind == TRAINING_FREE:
        try:
            return TrainingFreeDescriptor.from_identity(identity)
        except I2PRecError as err:
            msg = f'map describer: {err}'
            raise ModelError(msg) from None
    if kind == 'netvlad':
        return _shipped_model_with_hash(identity.get('model_hash'))
    msg = f'the map names an unknown describer kind {kind!r}'
    raise ModelError(msg)


def _shipped_model_with_hash(model_hash: str | None):
    """The shipped checkpoint (default first) whose weights hash is ``model_hash``."""
    from .descriptor import weights_hash

    shipped = sorted(DEFAULT_MODEL_PATH.parent.glob('*.pt'), key=lambda p: (p != DEFAULT_MODEL_PATH, p.name))
    for path in shipped:
        try:
            model, _ = load_checkpoint(path)
        except ModelError:
            continue  # another kind of shipped file (the Points baseline, the depth network)
        if weights_hash(model) == model_hash:
            return model
    msg = (f'the map was built with a NetVLAD model (weights {str(model_hash)[:12]}) that is not one of the '
           f'shipped models in {DEFAULT_MODEL_PATH.parent}: pass its checkpoint with --model')
    raise ModelError(msg)


def save_torch_state(path: str | Path, state: dict) -> None:
    """Write a torch-serialisable dict (a training job's resume state) atomically."""
    import torch

    from ..commands.common import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_torch_state(path: str | Path, what: str) -> object:
    """Read a file written by :func:`save_torch_state` (``weights_only=True``); ``what`` names it in errors."""
    import torch

    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many types for a bad file
        msg = f'{path}: not a readable {what} ({type(err).__name__}: {str(err)[:200]})'
        raise ModelError(msg) from None
