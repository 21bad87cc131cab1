"""The synthetic language's tokenizer: a byte-level BPE (``tokenizers``) saved as a Hugging Face tokenizer.

It is trained on :func:`~mindvla_jax.data.synthetic.labels.language_corpus`, every question and answer the
templates can produce -- the complete support of the generated text -- so it depends on nothing but the
templates: train, val and test written in any order share one tokenizer, and the same code always gives the
same files. The special tokens of :data:`mindvla_jax.data.prompt.SPECIAL_TOKENS` get ids 0..8 in that order
(the ``synth-tiny`` preset hard-codes them); the vocabulary is at most 512 (``synth-tiny``'s ``vocab_size``).
The directory loads with ``transformers.AutoTokenizer.from_pretrained`` like a real checkpoint's tokenizer.
"""

from __future__ import annotations

import os
from pathlib import Path

from mindvla_jax.data.prompt import SPECIAL_TOKENS
from mindvla_jax.data.synthetic.labels import language_corpus

VOCAB_SIZE = 512


def train_tokenizer(texts: list[str] | None = None, vocab_size: int = VOCAB_SIZE):
    """A ``PreTrainedTokenizerFast`` trained on ``texts`` (default: the synthetic language corpus)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    if vocab_size < 256 + len(SPECIAL_TOKENS):
        raise ValueError(f"vocab_size {vocab_size} cannot hold the 256 byte symbols and {len(SPECIAL_TOKENS)} "
                         "special tokens")
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), min_frequency=1,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(language_corpus() if texts is None else texts, trainer)
    ids = [tok.token_to_id(t) for t in SPECIAL_TOKENS]
    if ids != list(range(len(SPECIAL_TOKENS))):
        raise RuntimeError(f"special tokens got ids {ids}, expected 0..{len(SPECIAL_TOKENS) - 1}")
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=SPECIAL_TOKENS[0], eos_token=SPECIAL_TOKENS[5],
                                   additional_special_tokens=[t for t in SPECIAL_TOKENS if t not in
                                                              (SPECIAL_TOKENS[0], SPECIAL_TOKENS[5])])


def save_tokenizer(directory: str | os.PathLike, vocab_size: int = VOCAB_SIZE) -> Path:
    """Train and save the tokenizer into ``directory`` (``save_pretrained``); returns the directory."""
    directory = Path(directory)
    train_tokenizer(vocab_size=vocab_size).save_pretrained(str(directory))
    return directory
