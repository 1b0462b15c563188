"""The shipped checkpoints load safely, and a map built with one finds it again without --model."""

from __future__ import annotations

import pytest

from i2p_rec_core.errors import ModelError
from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, describer_for_map, load_describer

SHIPPED = DEFAULT_MODEL_PATH.parent / 'i2p_synth_bev.pt'


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f'{SHIPPED} is not shipped in this checkout')
def test_map_of_a_shipped_model_resolves_by_weights_hash():
    model = load_describer(SHIPPED)
    identity = model.identity()
    again = describer_for_map(identity)
    assert again.identity() == identity
    with pytest.raises(ModelError, match='not one of the shipped models.*--model'):
        describer_for_map({**identity, 'model_hash': '0' * 64})


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f'{SHIPPED} is not shipped in this checkout')
def test_shipped_bev_model_is_the_fine_tuned_plain_network():
    from i2p_rec_core.model import ModelConfig, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    assert SHIPPED.stat().st_size <= 10 * 2**20  # the size limit for a shipped model
    model, extra = load_checkpoint(SHIPPED)
    assert model.config == ModelConfig()  # the original architecture (no CoordConv planes)
    # The weights MODEL_CARD.md describes: fine-tuned (stage 2, epoch 7) from the first version 9fbf09b086cc.
    assert weights_hash(model).startswith('de0f82de0873')
    training = extra['training']
    assert training['epoch'] == 7 and training['init_hash'].startswith('9fbf09b086cc')
    assert training['config']['margin'] == 0.5 and training['config']['negatives'] == 10


MONO = DEFAULT_MODEL_PATH.parent / 'i2p_mono_bev.pt'


@pytest.mark.skipif(not MONO.is_file(), reason=f'{MONO} is not shipped in this checkout')
def test_shipped_mono_descriptor_is_the_mono_anchor_fine_tune():
    """The mono-I2P describer (DEPTH_MODEL_CARD.md): anchors through the shipped mono network, selected on
    the validation town, and a map built with it finds it again by weights hash."""
    from i2p_rec_core.model import ModelConfig, load_checkpoint
    from i2p_rec_core.model.descriptor import weights_hash

    assert MONO.stat().st_size <= 10 * 2**20
    model, extra = load_checkpoint(MONO)
    assert model.config == ModelConfig()
    training = extra['training']
    assert training['config']['depth'] == 'mono' and training['config']['margin'] == 0.5
    # Stage 2, epoch 7, fine-tuned from stage 1 (bce8ba4d5fc8), itself from the first BEV model (9fbf09b086cc).
    assert weights_hash(model).startswith('4e8a4b048fc1')
    assert training['epoch'] == 7 and training['init_hash'].startswith('bce8ba4d5fc8')
    assert weights_hash(model) != weights_hash(load_checkpoint(SHIPPED)[0])
    identity = load_describer(MONO).identity()
    assert describer_for_map(identity).identity() == identity
