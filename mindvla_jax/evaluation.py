"""Evaluation: stream a model over whole sequences and score it like the paper (``mindvla eval``).

Each evaluation stream covers a whole sequence at the frame spacing the model was trained with (the train
config's ``frame_step_s``), one stream per offset so that every frame is evaluated once, and the streaming
memory is carried from the first frame to the last exactly as at deployment, by the same read-forward-write
step that training scans (:func:`mindvla_jax.streaming.make_deployed_step`): read the channel, sample (cached
prefix, answer decoding where the ordering has one, Euler steps with Intent-CFG), write the context back. The per-frame
predictions are scored by :func:`mindvla_jax.metrics.report.compute_metrics` next to two reference rows:
constant-velocity extrapolation and the logged future scored as a prediction.

Every ordering evaluates (:data:`mindvla_jax.config.ORDERINGS`): ``vqa_first`` decodes the answer, then
denoises the action conditioned on it; ``action_first`` denoises first and decodes the commentary after;
``vqa_only`` has no action (its row has language and intent columns only, the trajectory columns are
absent); ``action_only`` has no answer (no language or intent columns). The intent that conditions the
action (:func:`resolve_settings`) defaults to the predicted one where the ordering decodes it before the
action (``vqa_first``) and to unconditional elsewhere (nothing is predicted before the action there);
asking for ``predicted`` in such an ordering is an error before anything is compiled. Guidance scale and
Euler steps default to the model's own action config (saved with the checkpoint). Every setting that
shapes the numbers is written into the metrics JSON next to them.

Baselines (docs/training.md "Baselines"). A model is evaluated only under the orderings its training can
run (:func:`mindvla_jax.config.runnable_orderings` of the checkpoint's trained orderings): a VA model
(trained with ``action_only`` alone) runs ``action_only``, which is also its default ordering; asking it for
an answer is an error before anything is compiled. The ego-only planner (``planner="ego_mlp"``) runs
``action_only`` with no intent, guidance or Euler steps, and its row has trajectory columns only. The model's
row is named by :func:`model_row_name` (also written as ``eval.model_row``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import streaming
from mindvla_jax.config import (INTENT_SOURCES, ORDERINGS, DataConfig, ModelConfig, default_ordering,
                                runnable_orderings)
from mindvla_jax.data import pipeline
from mindvla_jax.data.wod import describe_data
from mindvla_jax.memory import empty_channel
from mindvla_jax.metrics import baselines, report
from mindvla_jax.model import model as M

MODEL_KEYS = ("images", "past_states", "question_ids", "question_mask", "answer_ids", "answer_mask", "future_xy",
              "future_vel", "has_future_vel", "has_future", "intent", "pose", "time", "valid")


def resolve_settings(cfg: ModelConfig, ordering: str | None = None, intent_source: str | None = None,
                     cfg_scale: float | None = None, steps: int | None = None,
                     trained_orderings: tuple[str, ...] = ORDERINGS) -> dict:
    """The sampling settings an evaluation runs with: None falls back to the model's default ordering
    (:func:`mindvla_jax.config.default_ordering` of ``trained_orderings``, the orderings the checkpoint was
    trained with), the model's action config (guidance scale, Euler steps) and the ordering's default intent
    source (module doc). Raises ValueError for an unknown ordering/source, an ordering the trained model
    cannot run, ``predicted`` in an ordering that predicts nothing before its action, and any intent,
    guidance or Euler-step setting for the ego-only planner (it has none)."""
    if ordering is None:
        ordering = default_ordering(cfg.planner, tuple(trained_orderings))
    if ordering not in ORDERINGS:
        raise ValueError(f"unknown ordering {ordering!r}; choose one of {ORDERINGS}")
    runnable = runnable_orderings(cfg.planner, tuple(trained_orderings))
    if ordering not in runnable:
        if cfg.planner == "ego_mlp":
            why = "the ego-only planner (planner 'ego_mlp') predicts from the past ego states alone: it has no answer"
        else:
            head = "language head never learned an answer" if ordering != "action_only" and not any(
                o != "action_only" for o in trained_orderings) else "action head never learned an action"
            why = f"this model was trained with orderings {tuple(trained_orderings)} only, so its {head}"
        raise ValueError(f"ordering {ordering!r} cannot be evaluated: {why}; use --ordering {' or '.join(runnable)}")
    if intent_source not in (None, *INTENT_SOURCES):
        raise ValueError(f"unknown intent source {intent_source!r}; choose one of {INTENT_SOURCES}")
    if cfg.planner == "ego_mlp":
        bad = [f"{name} {v}" for name, v in (("--intent-source", intent_source), ("--cfg-scale", cfg_scale),
                                              ("--euler-steps", steps))
               if v is not None and not (name == "--intent-source" and v == "none")]
        if bad:
            raise ValueError(f"the ego-only planner (planner 'ego_mlp') takes no intent, guidance or Euler steps "
                             f"(an MLP regression, one pass): drop {', '.join(bad)}")
        return {"ordering": ordering, "intent_source": "none", "cfg_scale": None, "euler_steps": None,
                "decodes_answer": False, "predicts_action": True, "planner": cfg.planner}
    has_action = ordering != "vqa_only"
    if intent_source is None:
        intent_source = "predicted" if ordering == "vqa_first" else "none"
    if intent_source == "predicted" and ordering in ("action_first", "action_only"):
        raise ValueError(f"intent source 'predicted' needs the intent decoded before the action; {ordering} "
                         "decodes " + ("it after the action" if ordering == "action_first" else "no answer") +
                         "; use --intent-source none, gt or trajectory")
    return {"ordering": ordering, "intent_source": intent_source if has_action else None,
            "cfg_scale": float(cfg.action.cfg_scale if cfg_scale is None else cfg_scale) if has_action else None,
            "euler_steps": int(steps or cfg.action.euler_steps) if has_action else None,
            "decodes_answer": ordering != "action_only", "predicts_action": has_action, "planner": cfg.planner}


def model_row_name(cfg: ModelConfig, trained_orderings: tuple[str, ...] = ORDERINGS) -> str:
    """The metrics row of the evaluated model: ``MindVLA-U1 (ours)``; ``ego-only MLP`` for the ego-only
    planner; ``VA (action_only)`` for the model trained without any answer (the VA baseline), so that a
    table or a comparison never labels a baseline as the model."""
    if cfg.planner == "ego_mlp":
        return "ego-only MLP"
    if all(o == "action_only" for o in trained_orderings):
        return "VA (action_only)"
    return "MindVLA-U1 (ours)"


@functools.lru_cache(maxsize=16)
def make_stream_step(cfg: ModelConfig, ordering: str, intent_source: str, cfg_scale: float, steps: int):
    """The deployed read-sample-write step (:func:`mindvla_jax.streaming.make_deployed_step`), one jitted
    function per setting in a process (an evaluation and a submission of the same run compile it once)."""
    return streaming.make_deployed_step(cfg, ordering, intent_source, cfg_scale, steps)


def eval_streams(index, frame_step: int) -> list[tuple[int, np.ndarray]]:
    """Every (sequence number, positions) stream of ``index`` at ``frame_step``: one per offset in
    ``[0, frame_step)`` of each gap-free run (``index.runs``; a sequence without missing frames is one run),
    so every frame is evaluated once, each with a memory history at the spacing the model was trained with
    (frames ``frame_step`` apart) carried from its stream's first frame and never across missing frames."""
    out = []
    for q, a, b in index.runs:
        for off in range(min(frame_step, b - a)):
            out.append((q, np.arange(a + off, b, frame_step)))
    return out


def _load_streams(source: pipeline.WindowSource, streams, length: int, decode, prompt, seed: int) -> dict:
    """Decode a batch of streams, padded to ``length`` frames (padding frames are invalid)."""
    rows = []
    for q, pos in streams:
        pos = np.concatenate([pos, np.full(length - len(pos), -1)])
        rows.append(prompt.random_map(decode.map(source.window_at(q, pos)),
                                      np.random.default_rng([seed, q, int(pos[0])])))
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def predict(params, cfg: ModelConfig, data_dir, data_cfg: DataConfig, prompt_encoder, *, ordering=None,
            intent_source=None, cfg_scale=None, steps=None, seed=0, max_sequences=None, source=None,
            trained_orderings=ORDERINGS):
    """Stream the model over every sequence of ``data_dir`` (every offset of the frame step, see
    :func:`eval_streams`); returns per-frame numpy arrays (valid frames only), in (sequence, frame index)
    order. ``pred_xy`` is absent for ``vqa_only``, ``answer_pred`` for ``action_only``. Settings left None
    are resolved by :func:`resolve_settings` (``trained_orderings``: the checkpoint's). ``source``: an already
    built window source of ``data_dir``."""
    settings = resolve_settings(cfg, ordering, intent_source, cfg_scale, steps, trained_orderings)
    ordering = settings["ordering"]
    if source is None:
        source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    index = source.index
    streams = eval_streams(index, index.frame_step)
    if max_sequences is not None:
        streams = [st for st in streams if st[0] < max_sequences]
    if not streams:
        raise ValueError(f"no sequences to evaluate in {data_dir}")
    length = max(len(pos) for _, pos in streams)
    cameras = data_cfg.cameras or pipeline.default_cameras(cfg.tokens.num_views)
    decode = pipeline.DecodeWindow(cameras, cfg.tokens.image_size, source.probe_names)
    prompt = pipeline.EncodePrompt(prompt_encoder, data_cfg.qa_mode)
    if cfg.planner == "ego_mlp":        # no intent, guidance or Euler steps: the step ignores them
        step = make_stream_step(cfg, ordering, "none", cfg.action.cfg_scale, cfg.action.euler_steps)
    elif settings["predicts_action"]:
        step = make_stream_step(cfg, ordering, settings["intent_source"], settings["cfg_scale"],
                                settings["euler_steps"])
    else:                               # vqa_only: the sampler returns before any action setting is read
        step = make_stream_step(cfg, ordering, "none", cfg.action.cfg_scale, cfg.action.euler_steps)
    rng = jax.random.PRNGKey(seed)
    rows: dict[str, list] = {}
    # One batch shape whatever the split (8 rows, padded): an evaluation and a submission then share one
    # compiled step (make_stream_step's cache).
    bs = max(1, min(data_cfg.batch_size, 8))
    for n_batch, lo in enumerate(range(0, len(streams), bs)):
        chunk = streams[lo:lo + bs]
        chunk = chunk + [chunk[-1]] * (bs - len(chunk))  # one batch shape (one compile); extras dropped below
        real = np.arange(bs) < len(streams[lo:lo + bs])
        batch = _load_streams(source, chunk, length, decode, prompt, seed)
        b, w = batch["valid"].shape[:2]
        channel = empty_channel(cfg, b)
        for i in range(w):
            frame = {k: jnp.asarray(batch[k][:, i]) for k in MODEL_KEYS if k in batch}
            if n_batch == 0 and i == 0:
                M.check_batch(cfg, frame)  # a wrong shape or dtype names the field before tracing
            rng, key = jax.random.split(rng)
            channel, out = step(params, channel, frame, key)
            keep = np.asarray(batch["valid"][:, i]) & real
            if not keep.any():
                continue
            rec = {k: np.asarray(batch[k][:, i])[keep] for k in batch if k != "images"}
            if "trajectory" in out:          # every ordering but vqa_only
                rec["pred_xy"] = np.asarray(out["trajectory"])[keep]
            if "intent" in out:              # not the ego-only planner: it takes no intent
                rec["intent_used"] = np.asarray(out["intent"])[keep]
            if "answer_ids" in out:
                ids, am = np.asarray(out["answer_ids"])[keep], np.asarray(out["answer_mask"])[keep]
                rec["answer_pred"] = np.asarray([prompt_encoder.decode(r[m]) if prompt_encoder else ""
                                                 for r, m in zip(ids, am)], dtype=object)
                rec["intent_pred_token"] = ids[:, 1]
            for k, v in rec.items():
                rows.setdefault(k, []).append(v)
    frames = {k: np.concatenate(v) for k, v in rows.items()}
    # Frames in (sequence, frame index) order, whatever the stream order.
    order = np.lexsort((frames["frame_index"], frames["sequence_id"]))
    return {k: v[order] for k, v in frames.items()}


def score(frames: dict, cfg: ModelConfig, probe_names=(), name: str = "MindVLA-U1 (ours)") -> dict:
    """Metrics rows for the model (row ``name``, :func:`model_row_name`) and the two reference planners from
    :func:`predict`'s per-frame arrays."""
    base = {k: frames.get(k) for k in ("rater_xy", "rater_scores", "past_states", "future_xy", "has_future",
                                       "sequence_id", "pose", "time")}
    base["cluster"] = frames.get("cluster")
    if "probes" in frames and len(probe_names):
        base["probes"] = {name: frames["probes"][:, j] for j, name in enumerate(probe_names)}
    inv = {tid: cls for cls, tid in enumerate(cfg.tokens.intent_token_ids)}
    model_row = dict(base, pred_xy=frames.get("pred_xy"))    # None for vqa_only: language columns only
    if "answer_pred" in frames:
        model_row.update(answer_pred=list(frames["answer_pred"]), answer_ref=list(frames["answer"]))
        pred_cls = np.asarray([inv.get(int(t), -1) for t in frames["intent_pred_token"]])
        # WOD intent (1..3) -> class (0..2); unknown (0) is excluded by intent_ignore
        model_row.update(intent_pred=pred_cls + 1, intent_gt=frames["intent"])
    rows = {
        name: report.compute_metrics(model_row),
        "constant velocity": report.compute_metrics(dict(base, pred_xy=baselines.constant_velocity(
            frames["past_states"]))),
    }
    logged = dict(base, pred_xy=np.where(frames["has_future"][:, None, None], frames["future_xy"], 0.0))
    rows["logged future"] = report.compute_metrics(logged)
    return rows


def evaluate(params, cfg: ModelConfig, data_dir, data_cfg: DataConfig, prompt_encoder, out_dir=None, *,
             meta: dict | None = None, trained_orderings: tuple[str, ...] = ORDERINGS, **kw):
    """Predict, score, print the table; write ``out_dir/metrics_<ordering>_<intent>.json`` (the rows, the
    resolved settings and ``meta`` -- split, step, ... -- under ``"eval"``, and the frame set of every column
    under ``"frame_sets"``), the table, and BEV PNGs. Returns (rows, table)."""
    source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    settings = resolve_settings(cfg, kw.get("ordering"), kw.get("intent_source"), kw.get("cfg_scale"),
                                kw.get("steps"), trained_orderings)
    frames = predict(params, cfg, data_dir, data_cfg, prompt_encoder, source=source,
                     trained_orderings=trained_orderings, **kw)
    name = model_row_name(cfg, tuple(trained_orderings))
    rows = score(frames, cfg, source.probe_names, name=name)
    table = report.format_table(rows)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        tag = f"{settings['ordering']}_{settings['intent_source'] or 'noaction'}"
        n_seq = len(source.index.sequences)
        info = {**(meta or {}), **settings, "model_row": name, "trained_orderings": list(trained_orderings),
                "data": describe_data(data_dir), "frame_step_s": data_cfg.frame_step_s,
                "sequences": n_seq if kw.get("max_sequences") is None else min(n_seq, kw["max_sequences"]),
                "sequences_in_split": n_seq, "frames": int(len(frames["frame_name"]))}
        doc = {"eval": info, "frame_sets": dict(report.FRAME_SETS), "rows": rows}
        (out / f"metrics_{tag}.json").write_text(json.dumps(doc, indent=2))
        (out / f"table_{tag}.txt").write_text(table + "\n")
        if "pred_xy" in frames:
            from mindvla_jax.metrics.bev import draw_bev
            for j in np.linspace(0, len(frames["pred_xy"]) - 1, num=min(4, len(frames["pred_xy"])), dtype=int):
                frame = {k: frames[k][j] for k in ("past_states", "future_xy", "rater_xy", "rater_scores")
                         if k in frames}
                draw_bev(out / f"bev_{tag}_{str(frames['frame_name'][j])}.png", frame, frames["pred_xy"][j])
    return rows, table
