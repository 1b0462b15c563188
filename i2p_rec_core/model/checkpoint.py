"""Descriptor checkpoints: a DescriptorNet in the project's checkpoint envelope (:mod:`i2p_rec_core.io`), and
the describer a map or a name asks for.

A descriptor checkpoint is the envelope of kind ``descriptor``: ``config`` is the ModelConfig, ``bev`` the
BevConfig, ``state_dict`` the weights, ``extra`` what training recorded. torch is imported on first use,
so naming the training-free describer never loads it.
"""

from __future__ import annotations

from pathlib import Path

from ..bev import BevConfig
from ..errors import ConfigError, I2PRecError, ModelError
from ..io import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, Checkpoint, checkpoint_kind, read_checkpoint, write_checkpoint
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

#: the default describer (MODEL_CARD.md): since 2026-12-22 the ensemble of the fused v7 network
#: (i2p_fused_bev.pt, the paper's window) and the ground-cut network (i2p_ground_bev.pt), half the distance each;
#: were the file missing (a stripped install), the default would fall back to the training-free describer
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent.parent / 'data' / 'i2p_ensemble_bev.pt'
TRAINING_FREE = 'training-free'


def default_describer_name() -> str:
    """The shipped model's path when it is installed, else ``training-free``."""
    return str(DEFAULT_MODEL_PATH) if DEFAULT_MODEL_PATH.is_file() else TRAINING_FREE


def save_checkpoint(path: str | Path, model, extra: dict | None = None) -> Path:
    """Write ``model`` (a DescriptorNet) and ``extra`` (JSON-like: str/int/float/bool/list/dict) atomically."""
    return write_checkpoint(path, Checkpoint('descriptor', model.config.to_dict(), model.state_dict(),
                                             model.bev_config.to_dict(), dict(extra or {})))


def load_checkpoint(path: str | Path, expect_arch=None, expect_bev: BevConfig | None = None):
    """(DescriptorNet in eval mode, extra dict) from a checkpoint file, validated.

    Args:
        expect_arch, expect_bev: when given, the checkpoint must have been saved with these
            (a mismatch is a ModelError naming both).
    """
    from .descriptor import DescriptorNet, ModelConfig

    path = Path(path)
    ck = read_checkpoint(path, 'descriptor')
    try:
        arch = ModelConfig.from_dict(ck.config)
        bev = BevConfig.from_dict(ck.bev)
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
    try:
        model.load_state_dict(ck.state_dict, strict=True)
    except RuntimeError as err:
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        msg = f'{path}: weights do not fit architecture {arch}: {" ".join(lines[1:3])[:300]}'
        raise ModelError(msg) from None
    model.eval()
    return model, ck.extra


def load_describer(path_or_name: str | Path | None = None, bev_config: BevConfig | None = None):
    """A describer by name or file: ``training-free``, ``default`` / None (shipped model, else training-free)
    or a checkpoint path (a descriptor network or an ensemble file, :mod:`.ensemble`)."""
    name = default_describer_name() if path_or_name in (None, 'default') else str(path_or_name)
    if name == TRAINING_FREE:
        return TrainingFreeDescriptor(bev_config=bev_config)
    if checkpoint_kind(name) == 'ensemble':
        from .ensemble import load_ensemble

        model = load_ensemble(name)
        if bev_config is not None and model.bev_config != bev_config:
            msg = f'{name}: BEV config {model.bev_config} does not match the expected {bev_config}'
            raise ModelError(msg)
        return model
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
    if kind == 'ensemble':
        return _shipped_ensemble_with_hash(identity.get('model_hash'))
    msg = f'the map names an unknown describer kind {kind!r}'
    raise ModelError(msg)


def _shipped_files() -> list[Path]:
    """The shipped model files, the default first."""
    return sorted(DEFAULT_MODEL_PATH.parent.glob('*.pt'), key=lambda p: (p != DEFAULT_MODEL_PATH, p.name))


def _shipped_ensemble_with_hash(model_hash: str | None):
    """The shipped ensemble file (default first) whose identity hash is ``model_hash``."""
    from .ensemble import load_ensemble

    for path in _shipped_files():
        if checkpoint_kind(path) != 'ensemble':
            continue
        model = load_ensemble(path)
        if model.identity()['model_hash'] == model_hash:
            return model
    msg = (f'the map was built with an ensemble describer ({str(model_hash)[:12]}) that is not one of the '
           f'shipped ones in {DEFAULT_MODEL_PATH.parent}: pass its file with --model')
    raise ModelError(msg)


def _shipped_model_with_hash(model_hash: str | None):
    """The shipped checkpoint (default first) whose weights hash is ``model_hash``."""
    from .descriptor import weights_hash

    for path in _shipped_files():
        try:
            model, _ = load_checkpoint(path)
        except ModelError:
            continue  # another kind of shipped file (the Points baseline, the depth network)
        if weights_hash(model) == model_hash:
            return model
    msg = (f'the map was built with a NetVLAD model (weights {str(model_hash)[:12]}) that is not one of the '
           f'shipped models in {DEFAULT_MODEL_PATH.parent}: pass its checkpoint with --model')
    raise ModelError(msg)
