"""The one attention-mask builder.

Every token carries a *block id* (openpi's cumulative ``ar_mask``): a query sees a key iff the key is valid and
its block id is not larger than the query's. Causal text is one block per token; the N action tokens share a
single block, so they see each other (bidirectional) and everything before them, while no earlier token sees
them. The four orderings of the paper are four block layouts (see :mod:`mindvla_jax.model.tokens`):

* ``vqa_first``    M V S Q R | A      the action sees the answer; the answer never sees the action
* ``vqa_only``     M V S Q R
* ``action_first`` M V S Q | A | R    the answer sees the trajectory; the action does not see the answer
* ``action_only``  M V S Q | A        the fast path: answer slots are physically absent

Role letters (:data:`ROLE_NAMES`): M memory, V vision, S ego-state, Q question, R response (the answer), A action.
Each letter means one thing everywhere: the MoT modality letters (:data:`mindvla_jax.config.MODALITIES`,
M V S L A) reuse M, V, S and A with the same meaning, and add L, language, the modality of both Q and R
(:data:`mindvla_jax.model.tokens.ROLE_MODALITY`). :func:`render_mask` labels rows and columns with these letters.

The same rule serves cached inference: a KV cache stores the block ids and validity of its slots, and new
tokens are masked against them with the very same function.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

ROLE_NAMES = ("M", "V", "S", "Q", "R", "A")  # memory, vision, ego-state, question, response (answer), action
ROLE = {name: i for i, name in enumerate(ROLE_NAMES)}


def attention_mask(q_block, k_block, k_valid, q_valid=None, q_branch=None, k_branch=None):
    """[B, Tq, Tk] bool: key j is visible to query i iff ``k_valid[j]`` and ``k_block[j] <= q_block[i]``.

    Blocks may be shared ``[T]`` arrays or per-example ``[B, T]``. Padding queries (``q_valid`` False) see
    nothing, which keeps their (unused) outputs finite and independent of everything else.

    Parallel branches (``q_branch`` [Tq], ``k_branch`` [Tk] int, static): several copies of the same tokens in
    one sequence, e.g. the conditional and unconditional action tokens of Intent-CFG side by side after one
    shared prefix. A key of branch ``r >= 0`` is visible only to queries of branch ``r``; keys of branch -1
    (the shared prefix) to every branch. Each branch then computes exactly what it would alone.
    """
    q_block = jnp.asarray(q_block)
    k_block = jnp.asarray(k_block)
    if q_block.ndim == 1:
        q_block = q_block[None]
    if k_block.ndim == 1:
        k_block = k_block[None]
    mask = (k_block[:, None, :] <= q_block[:, :, None]) & jnp.asarray(k_valid)[:, None, :]
    if q_valid is not None:
        mask = mask & jnp.asarray(q_valid)[:, :, None]
    if (q_branch is None) != (k_branch is None):
        raise ValueError("give both q_branch and k_branch, or neither")
    if q_branch is not None:
        qb, kb = np.asarray(q_branch), np.asarray(k_branch)
        mask = mask & jnp.asarray((kb[None, :] < 0) | (kb[None, :] == qb[:, None]))[None]
    return mask


def render_mask(mask, roles=None, max_tokens: int = 80) -> str:
    """A readable picture of one [Tq, Tk] mask: ``#`` visible, ``.`` hidden, rows/cols labelled by role.

    Consecutive tokens of the same role are shown once per token; a long mask is cut at ``max_tokens``.
    """
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[0]
    tq, tk = m.shape
    tq, tk = min(tq, max_tokens), min(tk, max_tokens)
    labels = [ROLE_NAMES[r] for r in np.asarray(roles)] if roles is not None else ["?"] * max(m.shape)
    header = "    " + "".join(labels[:tk])
    rows = [header]
    for i in range(tq):
        rows.append(f"{labels[i]:>2}  " + "".join("#" if m[i, j] else "." for j in range(tk)))
    if m.shape[0] > tq or m.shape[1] > tk:
        rows.append(f"... ({m.shape[0]} x {m.shape[1]} in all)")
    return "\n".join(rows)


def check_no_prefix_sees_action(mask, roles) -> None:
    """Causality check used in tests and debugging: no prefix token (one placed before the action segment) may
    see an action token. Tokens after the action segment (the answer in ``action_first``) may."""
    m = np.asarray(mask)
    roles = np.asarray(roles)
    act = roles == ROLE["A"]
    if not act.any():
        return
    prefix = np.arange(len(roles)) < np.argmax(act)
    if m.ndim == 2:
        m = m[None]
    leak = m[:, prefix][:, :, act]
    if leak.any():
        raise AssertionError("a prefix token attends to an action token")
