"""``mindvla eval``: evaluate a trained work directory, or a reference planner on a split (composed from above
the checkpoint reader and the evaluator, which do not import each other).

    mindvla eval --workdir runs/synth-tiny [--split val] [--step 2000] [--ordering action_only]
                 [--intent-source gt] [--cfg-scale 1.5] [--euler-steps 2] [--data ROOT]
                 [--questions driving|all] [--replicates 2000] [--bootstrap-seed 0]
    mindvla eval --baseline constant_velocity --data ROOT [--split val] [--out DIR]

Without ``--step`` the latest checkpoint is evaluated. Without ``--ordering`` the model's default one
(``vqa_first``; ``action_only`` for a VA model trained with ``action_only`` alone and for the ego-only
planner); an ordering the trained model cannot run is an error naming the ones it can. Guidance scale and
Euler steps default to the checkpoint's own action config (the model config saved with it), so an
evaluation reproduces the trained setting unless a flag says otherwise; the intent source defaults per ordering
(:func:`mindvla_jax.evaluation.resolve_settings`). ``--data`` reads ``ROOT/<split>/`` instead of the data
recorded in the work directory. Results go to ``WORKDIR/eval/<split>/step_<step>/``: ``metrics_<ordering>_
<intent>.json`` (the rows with 95 % bootstrap intervals over sequences, every setting, the frame set of every
column), the table, ``frames_<ordering>_<intent>.npz`` (the per-frame predictions ``mindvla compare``
reuses), BEV images.

``--baseline NAME`` scores a reference planner (``constant_velocity``, ``logged_future``) on ``ROOT/<split>/``
with no model and no checkpoint; results go to ``--out`` (default ``runs/baselines/<name>/<split>/``). A
learned baseline (a planner preset trained into its own work directory) needs nothing special: it is a work
directory, ``mindvla eval --workdir W``.

``--questions all`` adds a ``vqa_only`` pass that asks every frame one of its label-sidecar questions and
reports BLEU-4 / ROUGE-L per question type (short names from the synthetic world's question list where the
text is one of them).
"""

from __future__ import annotations

import argparse
import os
import sys

from mindvla_jax import evaluation
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.data.wod import split_shards
from mindvla_jax.metrics.bootstrap import DEFAULT_REPLICATES
from mindvla_jax.train import checkpoint as ckpt


def question_names() -> dict[str, str]:
    """Question text -> short name for the questions the synthetic world asks (other texts keep their text)."""
    from mindvla_jax.data.synthetic.labels import QUESTIONS

    return {text: name for name, text in QUESTIONS.items()}


def add_bootstrap_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--replicates", type=int, default=DEFAULT_REPLICATES,
                    help=f"bootstrap replicates over sequences for the 95 %% intervals (default {DEFAULT_REPLICATES})")
    ap.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the bootstrap draw (default 0)")


def _baseline(a) -> int:
    if not a.data:
        print("mindvla eval: --baseline needs --data ROOT (the split is read from ROOT/<split>/)", file=sys.stderr)
        return 2
    try:
        data_dir = split_shards(a.data, a.split)
        out = a.out or os.path.join("runs", "baselines", a.baseline, a.split)
        meta = {"split": a.split, "max_sequences": a.max_sequences}
        rows, table = evaluation.evaluate_baseline(a.baseline, data_dir, out_dir=out, meta=meta,
                                                   replicates=a.replicates, bootstrap_seed=a.bootstrap_seed,
                                                   max_sequences=a.max_sequences)
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla eval: {e}", file=sys.stderr)
        return 2
    print(f"baseline {a.baseline}, split {a.split}; results in {out}")
    print(table)
    return 0


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla eval", description="Evaluate a trained work directory (or a "
                                 "reference planner): RFS, ADE, language (answer words), intent accuracy, with 95 "
                                 "% bootstrap intervals over sequences, next to two reference planners.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir")
    src.add_argument("--baseline", choices=sorted(evaluation.BASELINES),
                     help="score a reference planner on --data ROOT/<split>/ (no model, no checkpoint)")
    ap.add_argument("--split", default="val", help="split to evaluate (default val)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step to evaluate (default: the latest)")
    ap.add_argument("--data", default=None, help="data root holding ROOT/<split>/ (default: the work directory's data)")
    ap.add_argument("--out", default=None, help="--baseline only: results folder (default runs/baselines/<name>/<split>)")
    ap.add_argument("--ordering", default=None, choices=ORDERINGS,
                    help="default: vqa_first where the model can run it, else action_only (VA, ego-only)")
    ap.add_argument("--intent-source", default=None, choices=INTENT_SOURCES,
                    help="intent that conditions the action (default: predicted for vqa_first, none otherwise)")
    ap.add_argument("--cfg-scale", type=float, default=None, help="Intent-CFG guidance (default: the checkpoint's)")
    ap.add_argument("--euler-steps", type=int, default=None, help="Euler steps (default: the checkpoint's)")
    ap.add_argument("--max-sequences", type=int, default=None, help="evaluate only the first N sequences")
    ap.add_argument("--frames", default="all", choices=("all", "rated"),
                    help="rated: only the streams that hold a rated frame (the RFS frames; every other column "
                         "then averages over those streams' frames)")
    ap.add_argument("--questions", default="driving", choices=("driving", "all"),
                    help="all: also ask every frame one of its sidecar questions (vqa_only) and report language "
                         "per question type")
    add_bootstrap_args(ap)
    a = ap.parse_args(argv)
    if a.replicates < 0:
        print("mindvla eval: --replicates must be >= 0", file=sys.stderr)
        return 2
    if a.baseline:
        return _baseline(a)
    if a.out:
        print("mindvla eval: --out is for --baseline; a work directory's results go to WORKDIR/eval/", file=sys.stderr)
        return 2
    return run(a)


def run(a) -> int:
    try:
        loaded = ckpt.load_for_eval(a.workdir, split=a.split, step=a.step)
    except (FileNotFoundError, ckpt.CheckpointCorruptError, ckpt.CheckpointMismatchError) as e:
        print(f"mindvla eval: {e}", file=sys.stderr)
        return 2
    try:
        trained = tuple(loaded.train_cfg.orderings)
        ordering = evaluation.resolve_settings(loaded.model_cfg, a.ordering, a.intent_source, a.cfg_scale,
                                               a.euler_steps, trained)["ordering"]
        data_dir = split_shards(a.data, a.split) if a.data else loaded.data_dir
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla eval: {e}", file=sys.stderr)
        return 2
    if data_dir is None:
        print(f"mindvla eval: {a.workdir} was trained on random in-memory data; pass --data ROOT", file=sys.stderr)
        return 2
    out_dir = os.path.join(a.workdir, "eval", a.split, f"step_{loaded.step}")
    meta = {"workdir": os.path.abspath(a.workdir), "split": a.split, "step": int(loaded.step),
            "max_sequences": a.max_sequences}
    rows, table = evaluation.evaluate(loaded.params, loaded.model_cfg, data_dir, loaded.data_cfg,
                                      loaded.prompt_encoder, out_dir=out_dir, meta=meta, ordering=ordering,
                                      trained_orderings=trained,
                                      intent_source=a.intent_source, cfg_scale=a.cfg_scale, steps=a.euler_steps,
                                      max_sequences=a.max_sequences, frames=a.frames, replicates=a.replicates,
                                      bootstrap_seed=a.bootstrap_seed, questions=a.questions,
                                      question_names=question_names() if a.questions == "all" else None)
    print(f"split {a.split}, step {loaded.step}, ordering {ordering}; results in {out_dir}")
    print(table)
    return 0
