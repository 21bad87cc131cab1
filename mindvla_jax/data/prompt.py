"""The project's prompt format: special tokens shared by the synthetic tokenizer and the model config.

Sequence of one frame-step (see DESIGN.md section 1): the model itself places the vision tokens
(``<|vision_start|>`` + image pads + ``<|vision_end|>`` per view); the data pipeline supplies the question ids and
the answer ids ``[<|answer|>, <WOD intent token>, (<MindLabel intent token>,) answer words..., <|eos|>]``. The
answer-start slot is the query that predicts the WOD intent token (the deployed, 3-class intent of the paper),
so it is predicted after the question in ``vqa_first`` and after the trajectory in ``action_first``. Where the
label sidecar gives the frame a MindLabel intent (``intent20``, an index into
:data:`mindvla_jax.intents.MINDLABEL_INTENTS`), its token follows the WOD token, so the WOD token's slot
predicts it; where there is none (``-1``) the token is left out and nothing is learned about it (no target).
"""

from __future__ import annotations

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS

# Order matters: the synthetic tokenizer assigns ids 0.. in this order, and the synth presets hard-code them.
# The MindLabel intent tokens are appended (ids 9..28), so the ids of the first nine never move.
MINDLABEL_TOKENS = tuple(f"<|mindlabel_{name}|>" for name in MINDLABEL_INTENTS)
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
    *MINDLABEL_TOKENS,      # 9..28  MindLabel intent classes 0..19
)
INTENT_TOKENS = SPECIAL_TOKENS[6:9]


def wod_intent_to_class(intent: int) -> int:
    """WOD EgoIntent (1 straight, 2 left, 3 right; 0 unknown) -> model intent class (0..2), -1 for unknown."""
    return {1: 0, 2: 1, 3: 2}.get(int(intent), -1)


# ------------------------------------------------------------------------------------------ prompt encoding

DRIVING_QUESTION = "What should the ego vehicle do next?"
# Templated answer to the driving question when the label sidecar has none, by model intent class.
DRIVING_ANSWERS = ("go straight", "turn left", "turn right")


def driving_answer(intent: int) -> str | None:
    """The templated answer for a WOD intent (``"<|intent_left|> turn left"``); None for UNKNOWN."""
    c = wod_intent_to_class(intent)
    return None if c < 0 else f"{INTENT_TOKENS[c]} {DRIVING_ANSWERS[c]}"


class PromptEncoder:
    """Turns (question, answer) strings into the fixed-length id arrays of ``SAMPLE_FIELDS`` and back.

    ``tokenizer`` is a Hugging Face fast tokenizer (``AutoTokenizer.from_pretrained(local_dir)``) whose vocab
    holds the intent tokens; ``tokens`` is the model's :class:`~mindvla_jax.config.TokenConfig`, which fixes
    the lengths and the special ids (answer start, eos, pad). The intent ids come from
    ``tokens.intent_token_ids`` when set (and must then match the tokenizer), else from the tokenizer; the
    MindLabel ids likewise from ``tokens.mindlabel_token_ids``. A tokenizer without the MindLabel tokens (one
    saved before they existed) serves a config that sets no MindLabel ids: its answers then carry none.

    * question -> ``question_ids/question_mask`` [Lq]: the question's tokens, truncated, padded with pad_id.
    * answer -> ``answer_ids/answer_mask`` [La]: ``[answer_start, intent, (mindlabel,) answer tokens..., eos]``,
      padded; the MindLabel token only where ``intent20 >= 0``; when too long the answer tokens are cut and the
      eos kept. The answer text must begin with an intent token
      string (``"<|intent_left|> turn left ..."``); ``None`` (no answer, e.g. unknown intent) gives an
      all-False mask, so the frame carries no language supervision.
    """

    def __init__(self, tokenizer, tokens):
        self.tokenizer = tokenizer
        self.tokens = tokens
        vocab_ids = [tokenizer.convert_tokens_to_ids(t) for t in INTENT_TOKENS]
        unk = getattr(tokenizer, "unk_token_id", None)
        if any(i is None or i == unk for i in vocab_ids):
            raise ValueError(f"tokenizer lacks the intent tokens {INTENT_TOKENS} (got ids {vocab_ids})")
        if tokens.intent_token_ids:
            if tuple(tokens.intent_token_ids) != tuple(vocab_ids[:len(tokens.intent_token_ids)]):
                raise ValueError(f"TokenConfig.intent_token_ids={tokens.intent_token_ids} disagree with the "
                                 f"tokenizer's ids {vocab_ids} for {INTENT_TOKENS}")
            self.intent_ids = tuple(tokens.intent_token_ids)
        else:
            self.intent_ids = tuple(vocab_ids)
        self._intent_of_token = {t: c for c, t in enumerate(INTENT_TOKENS[:len(self.intent_ids)])}
        ml_ids = [tokenizer.convert_tokens_to_ids(t) for t in MINDLABEL_TOKENS]
        has_ml = all(i is not None and i != unk for i in ml_ids)
        want = tuple(getattr(tokens, "mindlabel_token_ids", ()) or ())
        if want and (not has_ml or tuple(ml_ids) != want):
            raise ValueError(f"TokenConfig.mindlabel_token_ids={want} disagree with the tokenizer's ids "
                             f"{ml_ids if has_ml else 'none (it lacks the MindLabel tokens; regenerate the data)'} "
                             f"for {MINDLABEL_TOKENS[0]}..{MINDLABEL_TOKENS[-1]}")
        self.mindlabel_ids = want

    def _ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def encode_question(self, question: str) -> tuple[np.ndarray, np.ndarray]:
        n = self.tokens.question_len
        ids = self._ids(question)[:n]
        out = np.full((n,), self.tokens.pad_id, np.int32)
        out[:len(ids)] = ids
        return out, np.arange(n) < len(ids)

    def split_intent(self, answer: str) -> tuple[int, str]:
        """``"<|intent_left|> turn left"`` -> (1, "turn left"); ValueError when no intent token leads."""
        head, _, rest = answer.strip().partition(" ")
        if head not in self._intent_of_token:
            for tok, c in self._intent_of_token.items():  # intent token glued to the text
                if head.startswith(tok):
                    return c, (head[len(tok):] + " " + rest).strip()
            raise ValueError(f"answer {answer!r} does not begin with an intent token {INTENT_TOKENS}")
        return self._intent_of_token[head], rest.strip()

    def encode_answer(self, answer: str | None, intent20: int = -1) -> tuple[np.ndarray, np.ndarray]:
        n = self.tokens.answer_len
        out = np.full((n,), self.tokens.pad_id, np.int32)
        if answer is None:
            return out, np.zeros((n,), bool)
        intent, rest = self.split_intent(answer)
        body = self._ids(rest) if rest else []
        ml = []
        if intent20 >= 0 and self.mindlabel_ids:
            if intent20 >= len(self.mindlabel_ids):
                raise ValueError(f"intent20={intent20} is not a MindLabel class (0..{len(self.mindlabel_ids) - 1})")
            ml = [self.mindlabel_ids[intent20]]
        ids = [self.tokens.answer_start_id, self.intent_ids[intent]] + ml + body
        ids = ids[:n - 1] + [self.tokens.eos_id]
        out[:len(ids)] = ids
        return out, np.arange(n) < len(ids)

    def encode(self, question: str, answer: str | None, intent20: int = -1) -> dict[str, np.ndarray]:
        q, qm = self.encode_question(question)
        a, am = self.encode_answer(answer, intent20)
        return {"question_ids": q, "question_mask": qm, "answer_ids": a, "answer_mask": am}

    def decode_intent(self, ids) -> int:
        """Model intent class of generated answer ids (leading answer-start optional); -1 if none."""
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        if ids and ids[0] == self.tokens.answer_start_id:
            ids = ids[1:]
        return self.intent_ids.index(ids[0]) if ids and ids[0] in self.intent_ids else -1

    def decode_mindlabel(self, ids) -> int:
        """MindLabel class of generated answer ids (the token after the WOD intent token); -1 if none."""
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        if ids and ids[0] == self.tokens.answer_start_id:
            ids = ids[1:]
        return self.mindlabel_ids.index(ids[1]) if len(ids) > 1 and ids[1] in self.mindlabel_ids else -1

    def decode(self, ids) -> str:
        """Generated answer ids -> text in the answer format (``"<|intent_left|> turn left"``).

        A leading answer-start is dropped, decoding stops at the first eos, and pad ids are skipped. The
        MindLabel token after the WOD token is left out: the text is the sidecar's answer format (what BLEU,
        ROUGE and a reader see), and :meth:`decode_mindlabel` returns that class.
        """
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        if ids and ids[0] == self.tokens.answer_start_id:
            ids = ids[1:]
        if self.tokens.eos_id in ids:
            ids = ids[:ids.index(self.tokens.eos_id)]
        ids = [i for i in ids if i != self.tokens.pad_id]
        prefix = ""
        if ids and ids[0] in self.intent_ids:
            prefix = INTENT_TOKENS[self.intent_ids.index(ids[0])]
            ids = ids[1:]
        if ids and ids[0] in self.mindlabel_ids:  # a label token, not answer text (see decode_mindlabel)
            ids = ids[1:]
        text = self.tokenizer.decode(ids, skip_special_tokens=True).strip() if ids else ""
        return f"{prefix} {text}".strip()
