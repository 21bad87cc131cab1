"""``mindvla eval``: evaluate a trained work directory (composed from above the checkpoint reader and the
evaluator, which do not import each other).

    mindvla eval --workdir runs/synth-tiny [--ordering action_only] [--intent-source gt]
"""

from __future__ import annotations

import argparse
import os
import sys

from mindvla_jax import evaluation
from mindvla_jax.config import INTENT_SOURCES, ORDERINGS
from mindvla_jax.train import checkpoint as ckpt


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla eval", description="Evaluate a trained work directory.")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--ordering", default="vqa_first", choices=ORDERINGS)
    ap.add_argument("--intent-source", default="predicted", choices=INTENT_SOURCES)
    ap.add_argument("--cfg-scale", type=float, default=1.5)
    ap.add_argument("--euler-steps", type=int, default=2)
    ap.add_argument("--max-sequences", type=int, default=None)
    a = ap.parse_args(argv)
    try:
        loaded = ckpt.load_for_eval(a.workdir, split=a.split)
    except (FileNotFoundError, ckpt.CheckpointCorruptError, ckpt.CheckpointMismatchError) as e:
        print(f"mindvla eval: {e}", file=sys.stderr)
        return 2
    rows, table = evaluation.evaluate(loaded.params, loaded.model_cfg, loaded.data_dir, loaded.data_cfg,
                           loaded.prompt_encoder, out_dir=os.path.join(a.workdir, "eval"), ordering=a.ordering,
                           intent_source=a.intent_source, cfg_scale=a.cfg_scale, steps=a.euler_steps,
                           max_sequences=a.max_sequences)
    print(table)
    return 0
