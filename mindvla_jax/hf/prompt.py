"""Tokenizer of a local Hugging Face checkpoint and the driving prompt format on top of it.

The project's format (:mod:`mindvla_jax.data.prompt`, whose ``PromptEncoder`` turns question/answer strings
into ids): the model places the vision tokens of each view (``<|vision_start|>`` + n x ``<|image_pad|>`` +
``<|vision_end|>``, n = tokens per view); the question is plain text ids; the answer is
``[answer_start, intent token, answer words..., eos]``. :func:`token_config` fills the TokenConfig ids from a
Qwen3-VL tokenizer: answer start and eos are ``<|im_start|>`` and ``<|im_end|>``, padding is ``<|endoftext|>``,
and the intent tokens (the WOD ``<|intent_straight|>``..., then the 20 MindLabel ``<|mindlabel_cruising|>``...,
so the WOD ids stay 151669..151671 and the MindLabel ones follow) are added as special tokens (Qwen's
embedding table has spare rows beyond the tokenizer's vocabulary, so no resize is needed for the released
checkpoints; :mod:`mindvla_jax.hf.init` grows the table when a tokenizer has no room).

:func:`chat_prompt` builds the stock Qwen chat prompt with images expanded exactly as ``Qwen3VLProcessor``
expands them, for zero-shot use of a pretrained checkpoint.
"""

from __future__ import annotations

import dataclasses

from mindvla_jax.config import TokenConfig, VisionConfig
from mindvla_jax.data.prompt import INTENT_TOKENS, MINDLABEL_TOKENS

VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD = "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"
ANSWER_START, EOS, PAD = "<|im_start|>", "<|im_end|>", "<|endoftext|>"


def load_tokenizer(path: str):
    """``AutoTokenizer`` of a local model directory (never contacts a hub)."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(path, local_files_only=True)


def _id(tokenizer, token: str) -> int:
    i = tokenizer.convert_tokens_to_ids(token)
    if i is None or i == tokenizer.unk_token_id and token != tokenizer.unk_token:
        raise ValueError(f"tokenizer has no {token!r} token")
    return int(i)


def add_intent_tokens(tokenizer, vocab_size: int | None, names: tuple[str, ...] = INTENT_TOKENS) -> tuple[int, ...]:
    """Make sure each intent name is one special token; returns their ids in class order. They must fall inside
    the model's embedding table (``vocab_size`` rows; None: the caller grows the table, as
    :func:`mindvla_jax.hf.init.resolve` does)."""
    missing = [n for n in names if n not in tokenizer.get_vocab()]
    if missing:
        tokenizer.add_special_tokens({"extra_special_tokens": missing}, replace_extra_special_tokens=False)
    ids = tuple(_id(tokenizer, n) for n in names)
    if vocab_size is not None and max(ids) >= vocab_size:
        raise ValueError(f"intent token ids {ids} do not fit the embedding table of {vocab_size} rows; resize "
                         f"text.vocab_size")
    return ids


def token_config(tokenizer, base: TokenConfig, vocab_size: int | None,
                 intent_names: tuple[str, ...] = INTENT_TOKENS) -> TokenConfig:
    """``base`` with every special id resolved from the tokenizer (intent tokens added if needed: the WOD ones
    first, then the MindLabel ones when ``base`` has MindLabel ids, so a 3-intent config adds only three)."""
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else _id(tokenizer, PAD)
    return dataclasses.replace(
        base,
        vision_start_id=_id(tokenizer, VISION_START), vision_end_id=_id(tokenizer, VISION_END),
        image_pad_id=_id(tokenizer, IMAGE_PAD), video_pad_id=_id(tokenizer, VIDEO_PAD),
        answer_start_id=_id(tokenizer, ANSWER_START), eos_id=_id(tokenizer, EOS), pad_id=int(pad),
        intent_token_ids=add_intent_tokens(tokenizer, vocab_size, intent_names),
        mindlabel_token_ids=(add_intent_tokens(tokenizer, vocab_size, MINDLABEL_TOKENS)
                             if base.mindlabel_token_ids else ()))


def image_token_count(vision: VisionConfig, grid_thw: tuple[int, int, int]) -> int:
    """Language tokens of one image of (t, h, w) patches: the merger fuses m x m patches."""
    t, h, w = grid_thw
    return t * h * w // vision.spatial_merge_size ** 2


def image_placeholder_ids(tokens: TokenConfig, n_tokens: int) -> list[int]:
    """The id run of one view in the sequence: vision_start, n image pads, vision_end."""
    return [tokens.vision_start_id] + [tokens.image_pad_id] * n_tokens + [tokens.vision_end_id]


def expand_image_placeholders(text: str, n_tokens: list[int]) -> str:
    """Replace the k-th ``<|image_pad|>`` of ``text`` by ``n_tokens[k]`` of them (what the processor does)."""
    parts = text.split(IMAGE_PAD)
    if len(parts) - 1 != len(n_tokens):
        raise ValueError(f"text has {len(parts) - 1} {IMAGE_PAD} placeholders but {len(n_tokens)} images were given")
    out = [parts[0]]
    for n, rest in zip(n_tokens, parts[1:]):
        out += [IMAGE_PAD * n, rest]
    return "".join(out)


def chat_prompt(question: str, n_tokens: list[int], answer: str | None = None) -> str:
    """Qwen chat prompt: one user turn with the images (each ``<|vision_start|><|image_pad|>*n<|vision_end|>``)
    then the question, and the assistant turn opened (closed with ``answer`` when given)."""
    images = "".join(VISION_START + IMAGE_PAD + VISION_END for _ in n_tokens)
    text = f"{ANSWER_START}user\n{images}{question}{EOS}\n{ANSWER_START}assistant\n"
    if answer is not None:
        text += f"{answer}{EOS}\n"
    return expand_image_placeholders(text, n_tokens)


def prompt_encoder(tokenizer, tokens: TokenConfig):
    """The data pipeline's :class:`~mindvla_jax.data.prompt.PromptEncoder` over this tokenizer (question and
    answer id arrays; ``tokens`` from :func:`token_config`)."""
    from mindvla_jax.data.prompt import PromptEncoder

    return PromptEncoder(tokenizer, tokens)
