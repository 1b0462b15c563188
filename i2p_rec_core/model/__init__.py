"""Describers: BEV image -> global descriptor. ResNet + NetVLAD (torch) and a training-free one (numpy).

The torch-based names are imported on first use, so ``from i2p_rec_core.model import
TrainingFreeDescriptor`` (and the map tools built on it) work without loading torch.
"""

from __future__ import annotations

import importlib

from .base import Describer, check_bevs, identity_mismatch
from .training_free import TrainingFreeConfig, TrainingFreeDescriptor

__all__ = [
    'CHECKPOINT_VERSION',
    'DEFAULT_MODEL_PATH',
    'Describer',
    'DescriptorNet',
    'ModelConfig',
    'NetVLAD',
    'ResNet',
    'TrainingFreeConfig',
    'TrainingFreeDescriptor',
    'check_bevs',
    'default_describer_name',
    'identity_mismatch',
    'load_checkpoint',
    'load_describer',
    'resnet34',
    'save_checkpoint',
]

_LAZY = {
    'ResNet': 'resnet', 'resnet34': 'resnet',
    'NetVLAD': 'netvlad',
    'DescriptorNet': 'descriptor', 'ModelConfig': 'descriptor',
    'CHECKPOINT_VERSION': 'checkpoint', 'DEFAULT_MODEL_PATH': 'checkpoint', 'default_describer_name': 'checkpoint',
    'load_checkpoint': 'checkpoint', 'load_describer': 'checkpoint', 'save_checkpoint': 'checkpoint',
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f'.{_LAZY[name]}', __name__), name)
    msg = f'module {__name__!r} has no attribute {name!r}'
    raise AttributeError(msg)
