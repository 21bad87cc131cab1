"""Token assembly for one frame-step: the static layout of each ordering and the M-RoPE positions.

A :class:`Layout` fixes, for an ordering and a config, the role of every slot, its modality group, its block id
(for the mask builder) and how it advances the position counter. Only validity (question/answer padding) is
dynamic, so shapes never depend on the data and each ordering compiles once.

Per view the vision segment is ``<|vision_start|> image tokens <|vision_end|>``, as the Qwen3-VL processor lays
images out. Positions follow Hugging Face's ``get_rope_index``: a text token advances the counter by one; an
image's tokens sit at ``start + (t, row, col)`` and the token after the image continues at
``start + max(grid_t, rows, cols)``. Padding slots never advance the counter, so positions (and therefore every
output) do not depend on how much padding a segment carries.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from mindvla_jax.config import ORDERINGS, ModelConfig
from mindvla_jax.model.masks import ROLE

# Modality letter (for MoT grouping) of each role letter (masks.ROLE_NAMES): question and response (answer)
# are language (L); memory, vision, ego-state and action keep their letter.
ROLE_MODALITY = {"M": "M", "V": "V", "S": "S", "Q": "L", "R": "L", "A": "A"}

SEGMENTS = {
    "vqa_first": ("M", "V", "S", "Q", "R", "A"),
    "vqa_only": ("M", "V", "S", "Q", "R"),
    "action_first": ("M", "V", "S", "Q", "A", "R"),
    "action_only": ("M", "V", "S", "Q", "A"),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """Static token layout; hashed by (config, ordering) so it can be a static jit argument."""

    cfg: ModelConfig
    ordering: str
    roles: np.ndarray        # [T] role id (masks.ROLE)
    blocks: np.ndarray       # [T] block id for the mask builder
    pos_inc: np.ndarray      # [T] counter increment before this token (applied when the token is valid)
    pos_off: np.ndarray      # [3, T] per-axis offset from the counter (image rows/cols)
    vision_index: np.ndarray  # [V * n_tok] slots of image tokens (DeepStack targets)
    segment: dict            # role -> (start, length)

    def __hash__(self):
        return hash((self.cfg, self.ordering))

    def __eq__(self, other):
        return isinstance(other, Layout) and (self.cfg, self.ordering) == (other.cfg, other.ordering)

    @property
    def length(self) -> int:
        return len(self.roles)

    def slots(self, role: str) -> np.ndarray:
        start, n = self.segment.get(role, (0, 0))
        return np.arange(start, start + n)

    @property
    def modalities(self) -> tuple[str, ...]:
        names = {v: k for k, v in ROLE.items()}
        return tuple(ROLE_MODALITY[names[int(r)]] for r in self.roles)


def memory_len(cfg: ModelConfig) -> int:
    return cfg.memory.num_tokens if cfg.memory.enabled and cfg.memory.mode != "single_frame" else 0


@functools.lru_cache(maxsize=None)
def build_layout(cfg: ModelConfig, ordering: str) -> Layout:
    if ordering not in ORDERINGS:
        raise ValueError(f"unknown ordering {ordering!r}; choose one of {ORDERINGS}")
    tk, v = cfg.tokens, cfg.vision
    unit = v.patch_size * v.spatial_merge_size
    rows, cols = tk.image_size[0] // unit, tk.image_size[1] // unit
    lengths = {"M": memory_len(cfg), "S": tk.num_state_tokens, "Q": tk.question_len, "R": tk.answer_len,
               "A": cfg.action.horizon, "V": tk.num_views * (rows * cols + 2)}
    roles, blocks, inc, off = [], [], [], [[], [], []]
    vision_index = []
    segment = {}
    act_block = None

    def add(role, n_inc, o=(0, 0, 0)):
        roles.append(ROLE[role])
        inc.append(n_inc)
        for a in range(3):
            off[a].append(o[a])

    for role in SEGMENTS[ordering]:
        start = len(roles)
        if role == "V":
            for _ in range(tk.num_views):
                add("V", 1)  # <|vision_start|>
                for r in range(rows):
                    for c in range(cols):
                        vision_index.append(len(roles))
                        add("V", 1 if (r, c) == (0, 0) else 0, (0, r, c))
                add("V", max(1, rows, cols))  # <|vision_end|> continues after the image extent
        else:
            for _ in range(lengths[role]):
                add(role, 1)
        segment[role] = (start, len(roles) - start)
        # Block ids: one per prefix token; the whole action segment shares one block.
        if role == "A":
            act_block = (blocks[-1] + 1) if blocks else 0
            blocks.extend([act_block] * (len(roles) - start))
        else:
            first = (blocks[-1] + 1) if blocks else 0
            blocks.extend(range(first, first + len(roles) - start))
    inc[0] = 0
    return Layout(cfg, ordering, np.asarray(roles, np.int32), np.asarray(blocks, np.int32),
                  np.asarray(inc, np.int32), np.asarray(off, np.int32), np.asarray(vision_index, np.int32),
                  segment)


def token_valid(layout: Layout, question_mask=None, answer_mask=None, batch: int | None = None):
    """[B, T] validity: question/answer slots follow their masks, every other slot is always valid."""
    b = batch if batch is not None else (question_mask if question_mask is not None else answer_mask).shape[0]
    valid = jnp.ones((b, layout.length), bool)
    for role, m in (("Q", question_mask), ("R", answer_mask)):
        if role in layout.segment and m is not None:
            start, n = layout.segment[role]
            valid = valid.at[:, start:start + n].set(m.astype(bool))
    return valid


def positions(layout: Layout, valid, start=None):
    """[3, B, T] M-RoPE position ids from the static layout and the dynamic validity ``valid`` [B, T].

    ``start`` [B] shifts the counter (used when continuing after a cached prefix)."""
    inc = jnp.asarray(layout.pos_inc)[None] * valid.astype(jnp.int32)
    counter = jnp.cumsum(inc, axis=1)
    if start is not None:
        counter = counter + start[:, None]
    return counter[None] + jnp.asarray(layout.pos_off)[:, None, :]
