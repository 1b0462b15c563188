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
