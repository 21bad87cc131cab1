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
asking for ``predicted`` in such an ordering is an error before anything is compiled. ``action_first`` plans
unconditionally whatever the source (its answer reads the action tokens, so a conditioning intent would leak
into the answer's own intent prediction; :func:`mindvla_jax.model.action.conditioning_rows`), so only
``none`` is accepted there. Intent accuracy (the answer's first token against the WOD label) is reported by
every ordering that decodes an answer, in its own metrics file (one per ordering). Guidance scale and
Euler steps default to the model's own action config (saved with the checkpoint). Every setting that
shapes the numbers is written into the metrics JSON next to them.

Every number comes with a 95 % bootstrap interval over sequences (:func:`score`,
:mod:`mindvla_jax.metrics.report`), and the per-frame predictions are saved beside the metrics
(:func:`save_frames`) so that a paired comparison of runs on the same frames (``mindvla compare``) needs no
second pass of the model. The reference planners are scored without any model too
(:func:`evaluate_baseline`, :func:`read_frames`).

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
from mindvla_jax.data.roads import frame_roads
from mindvla_jax.data.wod import describe_data
from mindvla_jax.memory import empty_channel
from mindvla_jax.metrics import baselines, report
from mindvla_jax.metrics.bootstrap import DEFAULT_REPLICATES
from mindvla_jax.model import model as M

MODEL_KEYS = ("images", "past_states", "question_ids", "question_mask", "answer_ids", "answer_mask", "future_xy",
              "future_vel", "has_future_vel", "has_future", "intent", "intent20", "pose", "time", "valid")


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
                         ("; use --intent-source none" if ordering == "action_first" else
                          "; use --intent-source none, gt or trajectory"))
    if ordering == "action_first" and intent_source not in (None, "none"):
        raise ValueError(f"intent source {intent_source!r} cannot condition action_first: its answer reads the "
                         "action tokens, so action_first plans unconditionally (no label leak into the "
                         "answer's intent); use --intent-source none")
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


def channel_like(params, cfg: ModelConfig, batch: int):
    """An empty memory channel placed like ``params`` (replicated on their mesh). Why: the deployed step
    returns the channel on the parameters' mesh (a checkpoint is restored onto one), and a fresh channel on
    the default device is another input sharding to jit, so the second frame would compile the step again."""
    channel = empty_channel(cfg, batch)
    sharding = getattr(jax.tree.leaves(params)[0], "sharding", None)
    if isinstance(sharding, jax.sharding.NamedSharding):
        channel = jax.device_put(channel, jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec()))
    return channel


@functools.lru_cache(maxsize=16)
def make_stream_step(cfg: ModelConfig, ordering: str, intent_source: str, cfg_scale: float, steps: int):
    """The deployed read-sample-write step (:func:`mindvla_jax.streaming.make_deployed_step`), one jitted
    function per setting in a process (an evaluation and a submission of the same run compile it once)."""
    return streaming.make_deployed_step(cfg, ordering, intent_source, cfg_scale, steps)


EVAL_FRAMES = ("all", "rated")


def eval_streams(index, frame_step: int, frames: str = "all") -> list[tuple[int, np.ndarray]]:
    """Every (sequence number, positions) stream of ``index`` at ``frame_step``: one per offset in
    ``[0, frame_step)`` of each gap-free run (``index.runs``; a sequence without missing frames is one run),
    so every frame is evaluated once, each with a memory history at the spacing the model was trained with
    (frames ``frame_step`` apart) carried from its stream's first frame and never across missing frames.

    ``frames="rated"`` keeps only the streams that hold a rated frame (``SequenceInfo.rated``). RFS is
    scored on rated frames only, so this gives the same RFS frame set at a fraction of the cost where the
    ratings fall on few offsets (the synthetic world rates every 10th frame: at a 1 s spacing that is one
    stream in ten); the other columns then average over the frames of those streams (their N says so)."""
    if frames not in EVAL_FRAMES:
        raise ValueError(f"frames must be one of {EVAL_FRAMES}, got {frames!r}")
    out = []
    for q, a, b in index.runs:
        rated = getattr(index.sequences[q], "rated", None)
        for off in range(min(frame_step, b - a)):
            pos = np.arange(a + off, b, frame_step)
            if frames == "rated" and (rated is None or not np.asarray(rated)[pos].any()):
                continue
            out.append((q, pos))
    return out


def _stream_transforms(cfg: ModelConfig, source: pipeline.WindowSource, data_cfg: DataConfig, prompt_encoder,
                       qa_mode: str | None = None):
    """The decode and prompt transforms a model stream reads frames through: the model's cameras and image
    size, the source's probes, ``qa_mode`` (default the data config's)."""
    cameras = data_cfg.cameras or pipeline.default_cameras(cfg.tokens.num_views)
    return (pipeline.DecodeWindow(cameras, cfg.tokens.image_size, source.probe_names),
            pipeline.EncodePrompt(prompt_encoder, qa_mode or data_cfg.qa_mode))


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
            qa_mode=None, trained_orderings=ORDERINGS, frames="all", with_inputs=False):
    """Stream the model over every sequence of ``data_dir`` (every offset of the frame step, see
    :func:`eval_streams`; ``frames="rated"``: only the streams holding a rated frame); returns per-frame numpy
    arrays (valid frames only), in (sequence, frame index) order. ``pred_xy`` is absent for ``vqa_only``,
    ``answer_pred`` for ``action_only``. Settings left None are resolved by :func:`resolve_settings`
    (``trained_orderings``: the checkpoint's). ``source``: an already built window source of ``data_dir``.
    ``qa_mode``: the question choice (``pipeline.QA_MODES``; default: ``data_cfg.qa_mode``).
    ``with_inputs``: also keep each frame's ``images`` and the memory channel it read (``channel_tokens``,
    ``channel_pose``, ``channel_time``, ``channel_valid``: the channel before the frame), so a frame can be
    planned again later with the memory this stream gave it (RL post-training's rollouts,
    :mod:`mindvla_jax.rl`)."""
    settings = resolve_settings(cfg, ordering, intent_source, cfg_scale, steps, trained_orderings)
    ordering = settings["ordering"]
    if source is None:
        source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    index = source.index
    streams = eval_streams(index, index.frame_step, frames)
    if max_sequences is not None:
        streams = [st for st in streams if st[0] < max_sequences]
    if not streams:
        raise ValueError(f"no sequences to evaluate in {data_dir}")
    length = max(len(pos) for _, pos in streams)
    decode, prompt = _stream_transforms(cfg, source, data_cfg, prompt_encoder, qa_mode)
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
        channel = channel_like(params, cfg, b)
        for i in range(w):
            frame = {k: jnp.asarray(batch[k][:, i]) for k in MODEL_KEYS if k in batch}
            if n_batch == 0 and i == 0:
                M.check_batch(cfg, frame)  # a wrong shape or dtype names the field before tracing
            rng, key = jax.random.split(rng)
            before = channel
            channel, out = step(params, channel, frame, key)
            keep = np.asarray(batch["valid"][:, i]) & real
            if not keep.any():
                continue
            rec = {k: np.asarray(batch[k][:, i])[keep] for k in batch if k != "images" or with_inputs}
            if with_inputs:
                rec.update({f"channel_{f}": np.asarray(getattr(before, f))[keep] for f in before._fields})
            if "trajectory" in out:          # every ordering but vqa_only
                rec["pred_xy"] = np.asarray(out["trajectory"])[keep]
            if "intent" in out:              # not the ego-only planner: it takes no intent
                rec["intent_used"] = np.asarray(out["intent"])[keep]
            if "answer_ids" in out:
                ids, am = np.asarray(out["answer_ids"])[keep], np.asarray(out["answer_mask"])[keep]
                rec["answer_pred"] = np.asarray([prompt_encoder.decode(r[m]) if prompt_encoder else ""
                                                 for r, m in zip(ids, am)], dtype=object)
                rec["intent_pred_token"] = ids[:, 1]
                if ids.shape[1] > 2:  # the MindLabel token, where the model emits one after the WOD token
                    rec["intent20_pred_token"] = ids[:, 2]
            for k, v in rec.items():
                rows.setdefault(k, []).append(v)
    frames = {k: np.concatenate(v) for k, v in rows.items()}
    # Frames in (sequence, frame index) order, whatever the stream order.
    order = np.lexsort((frames["frame_index"], frames["sequence_id"]))
    return {k: v[order] for k, v in frames.items()}


# ------------------------------------------------------------------------------ one sequence, traced
def trace_sequence(params, cfg: ModelConfig, source, sequence: int, *, data_cfg: DataConfig | None = None,
                   prompt_encoder=None, ordering=None, seed: int = 0, max_frames: int | None = None) -> dict:
    """Stream sequence number ``sequence`` of ``source`` through the deployed step (the first evaluation stream
    of the sequence, at the trained frame spacing, as :func:`predict` streams it) and keep what the memory
    does: per frame ``pred_xy`` [F, N, 2] (the plan with the carried memory), ``pred_xy_no_memory`` (the same
    frame, key and settings from an empty channel: what the memory changes), the channel after the frame's
    write (``channel_valid`` [F, N_g], ``channel_time`` [F, N_g], ``channel_tokens`` [F, N_g, N_m, H]), and the
    frame's fields (``frame_name``, ``time``, ``pose``, ``past_states``, ``future_xy``, ``has_future``, the
    front camera ``image``). What ``streaming_demo`` shows."""
    data_cfg = data_cfg or DataConfig()
    settings = resolve_settings(cfg, ordering)
    index = source.index
    if not 0 <= sequence < len(index.sequences):
        raise ValueError(f"trace_sequence: sequence {sequence} is not in the data ({len(index.sequences)} sequences)")
    streams = [st for st in eval_streams(index, index.frame_step) if st[0] == sequence]
    q, pos = streams[0]
    pos = pos[:max_frames] if max_frames else pos
    decode, prompt = _stream_transforms(cfg, source, data_cfg, prompt_encoder)
    batch = _load_streams(source, [(q, pos)], len(pos), decode, prompt, seed)
    step = make_stream_step(cfg, settings["ordering"], settings["intent_source"], settings["cfg_scale"],
                            settings["euler_steps"])
    channel = empty = channel_like(params, cfg, 1)
    rng = jax.random.PRNGKey(seed)
    got: dict[str, list] = {}
    for i in range(len(pos)):
        frame = {k: jnp.asarray(batch[k][:, i]) for k in MODEL_KEYS if k in batch}
        if i == 0:
            M.check_batch(cfg, frame)
        rng, key = jax.random.split(rng)
        channel, out = step(params, channel, frame, key)
        _, alone = step(params, empty, frame, key)
        rec = {"pred_xy": out["trajectory"][0], "pred_xy_no_memory": alone["trajectory"][0],
               "channel_valid": channel.valid[0], "channel_time": channel.time[0], "channel_tokens": channel.tokens[0],
               "image": batch["images"][0, i, 0]}
        rec.update({k: batch[k][0, i] for k in ("frame_name", "time", "pose", "past_states", "future_xy",
                                                "has_future") if k in batch})
        for k, v in rec.items():
            got.setdefault(k, []).append(np.asarray(v))
    out = {k: np.stack(v) for k, v in got.items()}
    out["sequence_id"] = index.sequences[q].sequence_id
    return out


# ------------------------------------------------------------------------------------- Intent-CFG fan-out
FANOUT_SCALES = (0.0, 1.0, 1.5, 3.0)


def fanout_frames(frames: dict, probe_names, spec: str = "probe:intent", max_frames: int = 6,
                  alternatives=None) -> np.ndarray:
    """Indices into :func:`read_frames`' arrays of the frames a fan-out plans.

    ``spec``: ``probe:NAME`` (frames carrying that probe: one per sequence, the middle of its probe frames, so
    the picks span scenes rather than neighbouring frames of one), ``rated`` (rated frames, one per sequence),
    ``alternatives`` (frames whose label sidecar holds an alternative future, one per sequence: the frames a
    fan-out can be checked against most; ``alternatives`` [F] gives each frame's count of them) or
    comma-separated frame names (all of them, in that order). At most ``max_frames`` for the first three."""
    names = np.asarray(frames["frame_name"]).astype(str)
    if spec.startswith("probe:") or spec in ("rated", "alternatives"):
        if spec == "alternatives":
            if alternatives is None or not np.any(alternatives):
                raise ValueError("fanout: no frame of this data has an alternative future (labels.jsonl "
                                 "`alternatives`; the synthetic world writes them)")
            mask = np.asarray(alternatives) > 0
        elif spec == "rated":
            mask = np.asarray(frames["rater_scores"])[:, 0] >= 0
        else:
            probe = spec[len("probe:"):]
            if probe not in list(probe_names):
                raise ValueError(f"fanout: no probe {probe!r} in this data (probes: {list(probe_names)})")
            mask = np.asarray(frames["probes"])[:, list(probe_names).index(probe)].astype(bool)
        seq = np.asarray(frames["sequence_id"]).astype(str)
        picks = []
        for sid in dict.fromkeys(seq[mask]):
            idx = np.nonzero(mask & (seq == sid))[0]
            picks.append(int(idx[len(idx) // 2]))
            if len(picks) == max_frames:
                break
        if not picks:
            raise ValueError(f"fanout: no frame matches {spec!r}")
        return np.asarray(picks)
    wanted = [n.strip() for n in spec.split(",") if n.strip()]
    where = {n: i for i, n in enumerate(names)}
    missing = [n for n in wanted if n not in where]
    if missing:
        raise ValueError(f"fanout: frame(s) {missing[:5]} not in the split (first frames: {names[:3].tolist()})")
    return np.asarray([where[n] for n in wanted])


def fanout(params, cfg: ModelConfig, source, frame_names, rows, scales=FANOUT_SCALES, *, ordering="action_only",
           steps=None, seed=0, data_cfg: DataConfig | None = None, prompt_encoder=None) -> dict:
    """Plan each frame of ``frame_names`` under every embedding row of ``rows`` and guidance scale of
    ``scales``, each frame streamed with its memory as :func:`predict` streams it (from the first frame of its
    evaluation stream, at the trained frame spacing) so a memory-dependent intent is planned with its cue.

    Rows are padded at the front (invalid frames neither read nor write the channel), so every target frame
    is the last of its row and one batch shape serves all. The frames before the target run the deployed
    step of ``ordering`` with its default intent source; the target runs
    ``sampling.sample(..., fanout=(rows, scales))`` (one prefix, one noise for all plans).
    Returns ``trajectory`` [R, S, F, N, 2] (ego frame, metres), the targets' ``images`` [F, V, H, W, 3] and their per-frame fields (past, future,
    intents, identity)."""
    data_cfg = data_cfg or DataConfig()
    settings = resolve_settings(cfg, ordering)
    index = source.index
    targets = []
    for n in frame_names:
        if n not in index.frame_position:
            raise ValueError(f"fanout: frame {n!r} is not in the data")
        q, p = index.frame_position[n]
        a = next(int(r0) for r0, r1 in np.asarray(index.sequences[q].runs) if r0 <= p < r1)
        fs = index.frame_step
        targets.append((q, np.arange(a + (p - a) % fs, p + 1, fs)))
    length = max(len(pos) for _, pos in targets)
    decode, prompt = _stream_transforms(cfg, source, data_cfg, prompt_encoder)
    step = make_stream_step(cfg, ordering, settings["intent_source"], settings["cfg_scale"], settings["euler_steps"])
    plan = streaming.make_fanout_step(cfg, ordering, rows, scales, steps or settings["euler_steps"])
    rng = jax.random.PRNGKey(seed)
    bs = 8
    got: dict[str, list] = {}
    for lo in range(0, len(targets), bs):
        chunk = targets[lo:lo + bs]
        n_real = len(chunk)
        chunk = chunk + [chunk[-1]] * (bs - n_real)
        rows_in = [prompt.random_map(decode.map(source.window_at(q, np.concatenate(
            [np.full(length - len(pos), -1), pos]))), np.random.default_rng([seed, q, int(pos[-1])]))
            for q, pos in chunk]
        batch = {k: np.stack([r[k] for r in rows_in]) for k in rows_in[0]}
        channel = channel_like(params, cfg, bs)
        for i in range(length - 1):
            frame = {k: jnp.asarray(batch[k][:, i]) for k in MODEL_KEYS if k in batch}
            rng, key = jax.random.split(rng)
            channel, _ = step(params, channel, frame, key)
        frame = {k: jnp.asarray(batch[k][:, -1]) for k in MODEL_KEYS if k in batch}
        M.check_batch(cfg, frame)
        rng, key = jax.random.split(rng)
        got.setdefault("trajectory", []).append(np.asarray(plan(params, channel, frame, key))[:, :, :n_real])
        for k in ("images", "past_states", "future_xy", "has_future", "intent", "intent20", "frame_name",
                  "sequence_id", "cluster", "frame_index"):
            if k in batch:
                got.setdefault(k, []).append(np.asarray(batch[k][:n_real, -1]))
    out = {k: np.concatenate(v, axis=2 if k == "trajectory" else 0) for k, v in got.items()}
    out["scales"] = np.asarray(scales, np.float32)
    # the road around each frame where the data has one (the synthetic world's roads.jsonl), for the figure
    out["road"] = frame_roads(Path(index.paths[0]).parent, index, list(frame_names))
    return out


# --------------------------------------------------------------------------------- scoring and the results
BASELINES = {"constant_velocity": "constant velocity", "logged_future": "logged future"}
MODEL_ROW = "MindVLA-U1 (ours)"
# What a saved frames file holds (:func:`save_frames`): everything :func:`metric_inputs` reads, the frame
# identity (names, sequences, clusters, probes) and the predictions; never the images.
FRAME_FIELDS = ("frame_name", "sequence_id", "frame_index", "cluster", "probes", "probe_known", "past_states",
                "future_xy", "has_future", "rater_xy", "rater_scores", "pose", "time", "intent", "question",
                "answer", "pred_xy", "intent_used", "answer_pred", "intent_pred", "intent20", "intent20_pred")


def with_intent_classes(frames: dict, cfg: ModelConfig) -> dict:
    """``intent_pred`` (WOD intent 1..3, 0 where the decoded token is no intent token) from the decoded
    ``intent_pred_token``, and ``intent20_pred`` (MindLabel class, -1 none) from ``intent20_pred_token``, so
    that a saved frames file is scored without the model config (``intent20`` beside it is the label)."""
    if "intent_pred" in frames or "intent_pred_token" not in frames:
        return frames
    inv = {tid: cls for cls, tid in enumerate(cfg.tokens.intent_token_ids)}
    out = {**frames, "intent_pred": np.asarray([inv.get(int(t), -1) for t in frames["intent_pred_token"]]) + 1}
    if "intent20_pred_token" in frames:  # MindLabel class of the answer's second token, -1 where it is none
        inv20 = {tid: cls for cls, tid in enumerate(cfg.tokens.mindlabel_token_ids)}
        out["intent20_pred"] = np.asarray([inv20.get(int(t), -1) for t in frames["intent20_pred_token"]], np.int32)
    return out


def metric_inputs(frames: dict, probe_names=(), *, baseline: str | None = None) -> dict:
    """:func:`mindvla_jax.metrics.report.compute_metrics`' input from per-frame arrays (:func:`predict`'s,
    with ``intent_pred`` from :func:`with_intent_classes`, or :func:`read_frames`'). ``baseline``: the row of a
    reference planner (:data:`BASELINES`) on the same frames instead of the model's: its trajectory, no
    answers. A model row of ``vqa_only`` has no ``pred_xy`` (language columns only)."""
    base = {k: frames.get(k) for k in ("rater_xy", "rater_scores", "past_states", "future_xy", "has_future",
                                       "sequence_id", "pose", "time", "cluster")}
    probe_names = list(probe_names)
    if frames.get("probes") is not None and probe_names:
        p = np.asarray(frames["probes"], bool)
        if p.ndim != 2 or p.shape[1] != len(probe_names):
            raise ValueError(f"probes has shape {p.shape}, expected [frames, {len(probe_names)}] for {probe_names}")
        base["probes"] = {name: p[:, j] for j, name in enumerate(probe_names)}
    if baseline is not None:
        return dict(base, pred_xy=baseline_prediction(baseline, frames))
    row = dict(base, pred_xy=frames.get("pred_xy"))
    if frames.get("answer_pred") is not None:
        if frames.get("intent_pred") is None:
            raise ValueError("metric_inputs: answers without intent_pred (see with_intent_classes)")
        # WOD intent (1..3) against the decoded class + 1; unknown (0) is excluded by intent_ignore
        row.update(answer_pred=list(frames["answer_pred"]), answer_ref=list(frames["answer"]),
                   intent_pred=np.asarray(frames["intent_pred"]), intent_gt=frames["intent"])
    return row


def baseline_prediction(name: str, frames: dict) -> np.ndarray:
    """The trajectory [B, 20, 2] of the reference planner ``name`` (:mod:`mindvla_jax.metrics.baselines`);
    the logged future is zero where a frame has none (its GT ADE skips those frames)."""
    if name == "constant_velocity":
        return baselines.constant_velocity(frames["past_states"])
    if name == "logged_future":
        future, has = baselines.logged_future(frames["future_xy"], frames["has_future"])
        return np.where(has[:, None, None], future, 0.0)
    raise ValueError(f"unknown baseline {name!r}; choose one of {sorted(BASELINES)}")


def score(frames: dict, cfg: ModelConfig | None = None, probe_names=(), *, replicates: int = DEFAULT_REPLICATES,
          seed: int = 0, name: str = MODEL_ROW) -> dict:
    """Metrics rows for the model (row ``name``, :func:`model_row_name`) and the two baselines from
    :func:`predict`'s per-frame arrays, each with 95 % bootstrap intervals over sequences (``replicates``
    draws seeded by ``seed``; 0: no intervals)."""
    if cfg is not None:
        frames = with_intent_classes(frames, cfg)
    kw = {"replicates": replicates, "seed": seed}
    rows = {name: report.compute_metrics(metric_inputs(frames, probe_names), **kw)}
    for base, label in BASELINES.items():
        rows[label] = report.compute_metrics(metric_inputs(frames, probe_names, baseline=base), **kw)
    return rows


def question_rows(frames: dict, question_names: dict | None = None, *, replicates: int = DEFAULT_REPLICATES,
                  seed: int = 0) -> dict:
    """BLEU-4 / ROUGE-L per question type of a ``vqa_only`` pass that asked each frame one of its sidecar
    questions (:func:`evaluate` with ``questions="all"``): {type: row} with ``question``, ``num_frames``,
    ``num_language``, ``bleu4``, ``rouge_l`` and their ``intervals`` (over sequences, every type's frames
    resampled together so the rows share one bootstrap). The type is ``question_names[text]`` where known,
    else the question text."""
    names = question_names or {}
    qs = np.asarray(frames["question"]).astype(str)
    kinds = {}
    for text in sorted(set(qs.tolist())):
        kinds[names.get(text, text)] = qs == text
    doc = report.compute_metrics({"answer_pred": list(frames["answer_pred"]), "answer_ref": list(frames["answer"]),
                                  "sequence_id": frames["sequence_id"], "cluster": frames.get("cluster"),
                                  "probes": kinds}, replicates=replicates, seed=seed)
    text_of = {names.get(t, t): t for t in set(qs.tolist())}
    keep = ("num_frames", "num_language", "num_no_reference", "bleu4", "rouge_l", "intervals")
    return {k: {"question": text_of[k], **{f: v for f, v in doc["per_probe"][k].items() if f in keep}}
            for k in kinds}


def save_frames(path, frames: dict, probe_names=(), meta: dict | None = None) -> Path:
    """Write the per-frame arrays of :data:`FRAME_FIELDS` (strings as str arrays, no pickles), the probe
    names and ``meta`` (JSON: split, step, settings, data) to ``path`` (npz), so ``mindvla compare`` scores
    the run again without re-running the model."""
    out = {}
    for k in FRAME_FIELDS:
        if frames.get(k) is None:
            continue
        v = np.asarray(frames[k])
        out[k] = v.astype(str) if v.dtype == object or v.dtype.kind == "U" else v
    out["probe_names"] = np.asarray(list(probe_names), dtype=str)
    out["meta_json"] = np.asarray(json.dumps(meta or {}))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)
    return path


def load_frames(path) -> tuple[dict, list[str], dict]:
    """(frames, probe names, meta) of a :func:`save_frames` file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            frames = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable frames file ({e})") from e
    missing = [k for k in ("frame_name", "sequence_id", "meta_json", "probe_names") if k not in frames]
    if missing:
        raise ValueError(f"{path}: frames file lacks {missing}")
    meta = json.loads(str(frames.pop("meta_json")))
    return frames, frames.pop("probe_names").tolist(), meta


def read_frames(data_dir, data_cfg: DataConfig | None = None, *, max_sequences=None, source=None,
                seed: int = 0) -> dict:
    """Every valid frame of ``data_dir`` without a model (what a reference planner needs: past, future,
    raters, identity, probes, the reference answer), in :func:`predict`'s (sequence, frame index) order.
    Images are decoded at 8 x 8 from one camera only (the reader validates every record all the same)."""
    data_cfg = data_cfg or DataConfig()
    if source is None:
        source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    decode = pipeline.DecodeWindow(pipeline.default_cameras(1), (8, 8), source.probe_names, data_cfg.on_corrupt)
    prompt = pipeline.EncodePrompt(None, data_cfg.qa_mode)
    streams = [st for st in eval_streams(source.index, 1) if max_sequences is None or st[0] < max_sequences]
    if not streams:
        raise ValueError(f"no sequences to read in {data_dir}")
    rows: dict[str, list] = {}
    for q, pos in streams:
        batch = _load_streams(source, [(q, pos)], len(pos), decode, prompt, seed)
        keep = np.asarray(batch["valid"][0], bool)
        for k, v in batch.items():
            if k != "images":
                rows.setdefault(k, []).append(np.asarray(v[0])[keep])
    frames = {k: np.concatenate(v) for k, v in rows.items()}
    order = np.lexsort((frames["frame_index"], frames["sequence_id"]))
    return {k: v[order] for k, v in frames.items()}


def _write(out: Path, tag: str, doc: dict, table: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"metrics_{tag}.json").write_text(json.dumps(doc, indent=2))
    (out / f"table_{tag}.txt").write_text(table + "\n")


def evaluate(params, cfg: ModelConfig, data_dir, data_cfg: DataConfig, prompt_encoder, out_dir=None, *,
             meta: dict | None = None, replicates: int = DEFAULT_REPLICATES, bootstrap_seed: int = 0,
             questions: str = "driving", question_names: dict | None = None,
             trained_orderings: tuple[str, ...] = ORDERINGS, **kw):
    """Predict, score, print the table; write ``out_dir/metrics_<tag>.json`` (tag: ``<ordering>_<intent>``;
    the rows with their intervals, the resolved settings, the bootstrap and ``meta`` -- split, step, ... --
    under ``"eval"``, and the frame set of every column under ``"frame_sets"``), the table,
    ``frames_<tag>.npz`` (:func:`save_frames`, what ``mindvla compare`` reuses) and BEV PNGs.

    ``questions="all"``: a second, ``vqa_only`` pass asks every frame one of its sidecar questions (a seeded
    draw per frame, ``qa_mode="random"``) and the model row gets ``per_question`` (:func:`question_rows`).
    Returns (rows, table)."""
    if questions not in ("driving", "all"):
        raise ValueError(f"questions must be 'driving' or 'all', got {questions!r}")
    source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    settings = resolve_settings(cfg, kw.get("ordering"), kw.get("intent_source"), kw.get("cfg_scale"),
                                kw.get("steps"), trained_orderings)
    frames = with_intent_classes(predict(params, cfg, data_dir, data_cfg, prompt_encoder, source=source,
                                         trained_orderings=trained_orderings, **kw), cfg)
    name = model_row_name(cfg, tuple(trained_orderings))
    rows = score(frames, None, source.probe_names, replicates=replicates, seed=bootstrap_seed, name=name)
    if questions == "all":
        qkw = {k: v for k, v in kw.items() if k in ("seed", "max_sequences", "frames")}
        qframes = predict(params, cfg, data_dir, data_cfg, prompt_encoder, source=source, ordering="vqa_only",
                          qa_mode="random", **qkw)
        rows[name]["per_question"] = question_rows(qframes, question_names, replicates=replicates,
                                                        seed=bootstrap_seed)
    table = report.format_table(rows)
    if out_dir is not None:
        out = Path(out_dir)
        tag = f"{settings['ordering']}_{settings['intent_source'] or 'noaction'}"
        n_seq = len(source.index.sequences)
        info = {**(meta or {}), **settings, "model_row": name, "trained_orderings": list(trained_orderings),
                "data": describe_data(data_dir), "frame_step_s": data_cfg.frame_step_s,
                "sequences": n_seq if kw.get("max_sequences") is None else min(n_seq, kw["max_sequences"]),
                "sequences_in_split": n_seq, "frames": int(len(frames["frame_name"])), "questions": questions,
                # the flags as asked (None: the checkpoint's own), what a later comparison matches against
                "requested": {"cfg_scale": kw.get("cfg_scale"), "euler_steps": kw.get("steps"),
                              "max_sequences": kw.get("max_sequences"), "frames": kw.get("frames", "all")}}
        doc = {"eval": info, "bootstrap": rows[name].get("bootstrap"), "frame_sets": dict(report.FRAME_SETS),
               "rows": rows}
        _write(out, tag, doc, table)
        save_frames(out / f"frames_{tag}.npz", frames, source.probe_names, info)
        if "pred_xy" in frames:
            from mindvla_jax.metrics.bev import draw_bev
            for j in np.linspace(0, len(frames["pred_xy"]) - 1, num=min(4, len(frames["pred_xy"])), dtype=int):
                frame = {k: frames[k][j] for k in ("past_states", "future_xy", "rater_xy", "rater_scores")
                         if k in frames}
                draw_bev(out / f"bev_{tag}_{str(frames['frame_name'][j])}.png", frame, frames["pred_xy"][j])
    return rows, table


def evaluate_baseline(name: str, data_dir, data_cfg: DataConfig | None = None, out_dir=None, *,
                      meta: dict | None = None, replicates: int = DEFAULT_REPLICATES, bootstrap_seed: int = 0,
                      max_sequences=None):
    """Score the reference planner ``name`` (:data:`BASELINES`) on every frame of ``data_dir`` without a
    model or a checkpoint (:func:`read_frames`); writes ``metrics_baseline.json``, ``table_baseline.txt`` and
    ``frames_baseline.npz`` to ``out_dir`` like :func:`evaluate`. Returns (rows, table)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose one of {sorted(BASELINES)}")
    data_cfg = data_cfg or DataConfig()
    source = pipeline.make_source(data_dir, dataclasses.replace(data_cfg, window=1, stride=1))
    frames = read_frames(data_dir, data_cfg, max_sequences=max_sequences, source=source)
    frames = dict(frames, pred_xy=baseline_prediction(name, frames))
    rows = {BASELINES[name]: report.compute_metrics(metric_inputs(frames, source.probe_names),
                                                    replicates=replicates, seed=bootstrap_seed)}
    table = report.format_table(rows)
    if out_dir is not None:
        out = Path(out_dir)
        n_seq = len(source.index.sequences)
        info = {**(meta or {}), "baseline": name, "data": describe_data(data_dir),
                "sequences": n_seq if max_sequences is None else min(n_seq, max_sequences),
                "sequences_in_split": n_seq, "frames": int(len(frames["frame_name"]))}
        doc = {"eval": info, "bootstrap": rows[BASELINES[name]].get("bootstrap"),
               "frame_sets": dict(report.FRAME_SETS), "rows": rows}
        _write(out, "baseline", doc, table)
        save_frames(out / "frames_baseline.npz", frames, source.probe_names, info)
    return rows, table
