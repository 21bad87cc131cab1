"""The project's prompt format: special tokens shared by the synthetic tokenizer and the model config.

Sequence of one frame-step (see DESIGN.md section 1): the model itself places the vision tokens
(``<|vision_start|>`` + image pads + ``<|vision_end|>`` per view); the data pipeline supplies the question ids and
the answer ids ``[<|answer|>, <intent token>, answer words..., <|eos|>]``. The answer-start slot is the query that
predicts the intent token, so the intent token is predicted after the question in ``vqa_first`` and after the
trajectory in ``action_first``.
"""

from __future__ import annotations

# Order matters: the synthetic tokenizer assigns ids 0.. in this order, and the synth presets hard-code them.
SPECIAL_TOKENS = (
    "<|pad|>",            # 0
    "<|vision_start|>",   # 1
    "<|vision_end|>",     # 2
    "<|image_pad|>",      # 3
    "<|answer|>",         # 4  answer start
    "<|eos|>",            # 5
    "<|intent_straight|>",  # 6  intent class 0 (WOD GO_STRAIGHT)
    "<|intent_left|>",      # 7  intent class 1 (WOD GO_LEFT)
    "<|intent_right|>",     # 8  intent class 2 (WOD GO_RIGHT)
)
INTENT_TOKENS = SPECIAL_TOKENS[6:9]


def wod_intent_to_class(intent: int) -> int:
    """WOD EgoIntent (1 straight, 2 left, 3 right; 0 unknown) -> model intent class (0..2), -1 for unknown."""
    return {1: 0, 2: 1, 3: 2}.get(int(intent), -1)
