"""Files the runtime writes and reads: atomic writes (and the partial directories of outputs being written),
and the one checkpoint envelope of every model file.

Every model file of the project (descriptor networks, the mono depth network, the PointNetVLAD baseline) is
one ``torch.save`` dict of plain values and tensors, read back with ``torch.load(weights_only=True)``
(nothing in it is executed)::

    {'format': 'i2p_rec.checkpoint', 'version': 2,
     'kind': 'descriptor' | 'mono_depth' | 'pointnetvlad' | 'ensemble',
     'config': {...architecture...}, 'bev': BevConfig dict or None, 'state_dict': {name: tensor},
     'extra': {...training record...}}

:func:`read_checkpoint` also reads the version-1 files, which had one layout per kind (the files shipped in
``i2p_rec_core/data`` are of that version; their weights, and so their weights hashes, are what they were):

* descriptor: ``{'format': 'i2p_rec_descriptor', 'version': 1, 'arch', 'bev', 'state_dict', 'extra'}``
* mono depth: ``{'format': 'i2p_rec.mono_depth', 'version': 1, 'config', 'state_dict', 'extra'}``
* PointNetVLAD: ``{'format': 1, 'kind': 'pointnetvlad', 'config', 'bev', 'state_dict', 'extra'}``

torch is imported on first use, so a process that never touches a network never loads it.
"""

from __future__ import annotations

import glob
import io
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ModelError

__all__ = [
    'CHECKPOINT_FORMAT',
    'CHECKPOINT_KINDS',
    'CHECKPOINT_VERSION',
    'Checkpoint',
    'atomic_write_bytes',
    'checkpoint_kind',
    'partial_dir',
    'read_checkpoint',
    'read_torch',
    'write_checkpoint',
    'write_torch',
]

CHECKPOINT_FORMAT = 'i2p_rec.checkpoint'
CHECKPOINT_VERSION = 2
#: kind -> how errors name it
CHECKPOINT_KINDS: dict[str, str] = {'descriptor': 'descriptor', 'mono_depth': 'mono depth',
                                    'pointnetvlad': 'PointNetVLAD', 'ensemble': 'ensemble'}
# The version-1 layouts: kind -> (format value, version value or None, config key)
_LEGACY = {'descriptor': ('i2p_rec_descriptor', 1, 'arch'), 'mono_depth': ('i2p_rec.mono_depth', 1, 'config'),
           'pointnetvlad': (1, None, 'config')}


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write a file so that readers see the old one or the whole new one, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def partial_dir(out: str | Path, kind: str) -> Path:
    """A new hidden directory beside ``out`` for an output being written (``.NAME.KIND-PID-XXXX``), renamed into
    place when complete.

    A run that was killed leaves its partial directory behind; such directories of ``out`` (this kind, this
    naming, the pid of a process that no longer runs) are removed first, so the next run on an ``out`` cleans
    up after the last. Nothing else is touched: another name, or a live process's run, stays.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    prefix = f'.{out.name}.{kind}-'
    for old in out.parent.glob(f'{glob.escape(prefix)}*'):
        pid = old.name[len(prefix):].split('-', 1)[0]
        if old.is_dir() and not old.is_symlink() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f'{prefix}{os.getpid()}-', dir=out.parent))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def write_torch(path: str | Path, obj: Any) -> None:
    """``torch.save`` of a dict of plain values and tensors (a model file, a training job's resume state),
    written atomically."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_torch(path: str | Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` of a file of :func:`write_torch`; ``what`` names it in errors."""
    import torch

    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many types for a bad file
        msg = f'{path}: not a readable {what} ({type(err).__name__}: {_first_line(err)})'
        raise ModelError(msg) from None


@dataclass(frozen=True)
class Checkpoint:
    """One model file's content.

    Attributes:
        kind: one of :data:`CHECKPOINT_KINDS`.
        config: the architecture (the model config class's ``to_dict()``), JSON-like.
        state_dict: name -> torch.Tensor.
        bev: the BEV config the model expects (``BevConfig.to_dict()``), None for models that take no BEV.
        extra: what the training job recorded (JSON-like: str/int/float/bool/list/dict).
    """

    kind: str
    config: dict
    state_dict: dict
    bev: dict | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in CHECKPOINT_KINDS:
            msg = f'checkpoint kind must be one of {sorted(CHECKPOINT_KINDS)}, got {self.kind!r}'
            raise ModelError(msg)


def write_checkpoint(path: str | Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` in the envelope, atomically; a value the safe loader would refuse fails here."""
    import torch

    payload = {
        'format': CHECKPOINT_FORMAT,
        'version': CHECKPOINT_VERSION,
        'kind': checkpoint.kind,
        'config': dict(checkpoint.config),
        'bev': None if checkpoint.bev is None else dict(checkpoint.bev),
        'state_dict': {k: v.detach().cpu().clone() for k, v in checkpoint.state_dict.items()},
        'extra': dict(checkpoint.extra or {}),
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


def read_checkpoint(path: str | Path, kind: str) -> Checkpoint:
    """The :class:`Checkpoint` of a model file of ``kind`` (this version's envelope or the version-1 layout).

    Checked: the file exists and loads safely, it is a checkpoint of ``kind`` and a version this code
    reads, its fields have their types, every weight is a tensor and every floating weight is finite.
    Whether the weights fit the architecture is the model loader's check. Anything wrong is a
    ModelError naming the file.
    """
    import torch

    label = CHECKPOINT_KINDS[kind]
    path = Path(path)
    if not path.is_file():
        msg = f'{path}: no such {label} model file'
        raise ModelError(msg)
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # truncated/garbled files raise pickle, zip and runtime errors alike
        msg = f'{path}: not a readable {label} checkpoint ({type(err).__name__}: {_first_line(err)})'
        raise ModelError(msg) from None
    fields = _fields(payload, kind, path)
    config, bev, state, extra = fields
    for key, value, types in (('config', config, dict), ('bev', bev, (dict, type(None))),
                              ('state_dict', state, dict), ('extra', extra, dict)):
        if not isinstance(value, types):
            msg = f'{path}: checkpoint field {key!r} missing or of the wrong type ({type(value).__name__})'
            raise ModelError(msg)
    if kind != 'mono_depth' and bev is None:
        msg = f'{path}: checkpoint field \'bev\' missing (a {label} model needs its BEV config)'
        raise ModelError(msg)
    for name, t in state.items():
        if not isinstance(t, torch.Tensor):
            msg = f'{path}: state_dict holds non-tensor values ({name})'
            raise ModelError(msg)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            msg = f'{path}: weight {name} holds NaN or inf'
            raise ModelError(msg)
    return Checkpoint(kind, config, state, bev, extra)


def _fields(payload: Any, kind: str, path: Path) -> tuple[Any, Any, Any, Any]:
    """(config, bev, state_dict, extra) of an envelope or a version-1 payload of ``kind``."""
    label = CHECKPOINT_KINDS[kind]
    if not isinstance(payload, dict):
        msg = f'{path}: not an i2p_rec {label} checkpoint (a {type(payload).__name__}, not a dict)'
        raise ModelError(msg)
    fmt = payload.get('format')
    if fmt == CHECKPOINT_FORMAT:
        if payload.get('kind') != kind:
            msg = f'{path}: not an i2p_rec {label} checkpoint (it holds a {payload.get("kind")!r} model)'
            raise ModelError(msg)
        if payload.get('version') != CHECKPOINT_VERSION:
            msg = (f'{path}: {label} checkpoint format version {payload.get("version")!r}, '
                   f'this code reads {CHECKPOINT_VERSION}')
            raise ModelError(msg)
        return payload.get('config'), payload.get('bev'), payload.get('state_dict'), payload.get('extra')
    if kind not in _LEGACY:  # a kind with no version-1 layout: the envelope only
        msg = f'{path}: not an i2p_rec {label} checkpoint (format {fmt!r})'
        raise ModelError(msg)
    legacy_format, legacy_version, config_key = _LEGACY[kind]
    if fmt == legacy_format and (kind != 'pointnetvlad' or payload.get('kind') == 'pointnetvlad'):
        if legacy_version is not None and payload.get('version') != legacy_version:
            msg = (f'{path}: {label} checkpoint format version {payload.get("version")!r}, '
                   f'this code reads {CHECKPOINT_VERSION} (and {legacy_version})')
            raise ModelError(msg)
        return (payload.get(config_key), payload.get('bev'), payload.get('state_dict'),
                payload.get('extra') or {})
    msg = f'{path}: not an i2p_rec {label} checkpoint (format {fmt!r})'
    raise ModelError(msg)


def checkpoint_kind(path: str | Path) -> str | None:
    """The ``kind`` of an envelope file (loaded safely), or None for anything else (a version-1 file, no file,
    an unreadable one: :func:`read_checkpoint` says what is wrong with those)."""
    import torch

    try:  # memory-mapped: the tensors are not read, only the plain values around them
        payload = torch.load(Path(path), map_location='cpu', weights_only=True, mmap=True)
    except Exception:  # any unreadable file (or one torch cannot map): read_checkpoint reports it
        return None
    if isinstance(payload, dict) and payload.get('format') == CHECKPOINT_FORMAT:
        kind = payload.get('kind')
        return kind if isinstance(kind, str) else None
    return None


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return (text.splitlines()[0] if text else type(err).__name__)[:200]
