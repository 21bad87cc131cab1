"""``mindvla eval``: evaluate a trained work directory (composed from above the checkpoint reader and the
evaluator, which do not import each other).

    mindvla eval --workdir runs/synth-tiny [--split val] [--step 2000] [--ordering action_only]
                 [--intent-source gt] [--cfg-scale 1.5] [--euler-steps 2] [--data ROOT]

Without ``--step`` the latest checkpoint is evaluated. Without ``--ordering`` the model's default one
(``vqa_first``; ``action_only`` for a VA model trained with ``action_only`` alone and for the ego-only
planner); an ordering the trained model cannot run is an error naming the ones it can. Guidance scale and
Euler steps default to the checkpoint's own action config (the model config saved with it), so an
evaluation reproduces the trained setting unless a flag says otherwise; the intent source defaults per ordering
(:func:`mindvla_jax.evaluation.resolve_settings`). ``--data`` reads ``ROOT/<split>/`` instead of the data
recorded in the work directory. Results go to ``WORKDIR/eval/<split>/step_<step>/``: ``metrics_<ordering>_
<intent>.json`` (the rows, every setting, the frame set of every column), the table, BEV images.
"""

from __future__ import annotations

import argparse
import os
import sys

from mindvla_jax import evaluation
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.data.wod import split_shards
from mindvla_jax.train import checkpoint as ckpt


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla eval", description="Evaluate a trained work directory: RFS, ADE, "
                                 "language (answer words), intent accuracy, next to two reference planners.")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--split", default="val", help="split to evaluate (default val)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step to evaluate (default: the latest)")
    ap.add_argument("--data", default=None, help="data root holding ROOT/<split>/ (default: the work directory's data)")
    ap.add_argument("--ordering", default=None, choices=ORDERINGS,
                    help="default: vqa_first where the model can run it, else action_only (VA, ego-only)")
    ap.add_argument("--intent-source", default=None, choices=INTENT_SOURCES,
                    help="intent that conditions the action (default: predicted for vqa_first, none otherwise)")
    ap.add_argument("--cfg-scale", type=float, default=None, help="Intent-CFG guidance (default: the checkpoint's)")
    ap.add_argument("--euler-steps", type=int, default=None, help="Euler steps (default: the checkpoint's)")
    ap.add_argument("--max-sequences", type=int, default=None, help="evaluate only the first N sequences")
    a = ap.parse_args(argv)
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
                                      max_sequences=a.max_sequences)
    print(f"split {a.split}, step {loaded.step}, ordering {ordering}; results in {out_dir}")
    print(table)
    return 0
