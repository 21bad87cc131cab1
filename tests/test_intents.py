"""The two intent vocabularies: sizes, unique names, and index lookups that fail loudly."""

import pytest

from mindvla_jax.data.intents import MINDLABEL_INTENTS, VOCABULARIES, WOD_INTENTS, intent_index
from mindvla_jax.data.prompt import wod_intent_to_class


def test_vocabularies_have_the_papers_sizes_and_unique_names():
    assert len(WOD_INTENTS) == 3 and len(MINDLABEL_INTENTS) == 20
    assert len(set(MINDLABEL_INTENTS)) == 20 and set(VOCABULARIES) == {"wod", "mindlabel"}
    # the WOD class order is the one the WOD EgoIntent mapping produces
    assert [WOD_INTENTS[wod_intent_to_class(i)] for i in (1, 2, 3)] == ["straight", "left", "right"]


def test_intent_index_names_the_vocabulary_on_error():
    assert intent_index("mindlabel", "u_turn") == MINDLABEL_INTENTS.index("u_turn")
    with pytest.raises(ValueError, match="not a wod intent"):
        intent_index("wod", "u_turn")
    with pytest.raises(ValueError, match="unknown intent vocabulary"):
        intent_index("mind", "left")
