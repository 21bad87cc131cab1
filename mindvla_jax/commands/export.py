"""``mindvla export``: write a trained work directory's backbone back as a Hugging Face Qwen3-VL directory.

    mindvla export --workdir runs/wod-2b --out exports/wod-2b [--step N] [--dtype bfloat16]

What is written (:func:`mindvla_jax.hf.save`): ``config.json`` + ``model.safetensors`` +
``preprocessor_config.json`` + the run's tokenizer (the extended one of ``--init-from``, with the intent
tokens), a directory that ``transformers.Qwen3VLForConditionalGeneration.from_pretrained`` loads. Only the
dense VLM has a Hugging Face counterpart: the vision tower (ViT and mergers), the embedding, the LM head and,
of every MoT layer, **group 0, the context group** (V, L): it started as the pretrained dense layer and is
the one that serves vision and language tokens. The action group (M, S, A), the memory, the state MLPs, the
action head and the intent table are not exported (``export.json`` lists what was left out); the exported
model is the language side of the trained checkpoint, not a driving policy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla export", description="Export the backbone of a trained work "
                                 "directory as a Hugging Face Qwen3-VL directory (MoT: group 0, the context group).")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--out", required=True, help="output directory (created; existing files are overwritten)")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    ap.add_argument("--dtype", default=None, choices=("float32", "bfloat16"),
                    help="stored tensor dtype (default: the parameters' dtype)")
    a = ap.parse_args(argv)

    from mindvla_jax import hf
    from mindvla_jax.train import checkpoint as ckpt

    try:
        loaded = ckpt.load_for_eval(a.workdir, step=a.step)
    except (FileNotFoundError, ckpt.CheckpointCorruptError, ckpt.CheckpointMismatchError) as e:
        print(f"mindvla export: {e}", file=sys.stderr)
        return 2
    cfg, params = loaded.model_cfg, loaded.params
    if cfg.planner != "vla":
        print(f"mindvla export: {a.workdir} holds the {cfg.planner!r} planner, which has no backbone to export",
              file=sys.stderr)
        return 2
    dense_cfg, dense = hf.dense_view(cfg, params)
    tok = loaded.prompt_encoder.tokenizer if loaded.prompt_encoder is not None else None
    hf.save(a.out, dense_cfg, dense, tokenizer=tok, dtype=a.dtype)
    left_out = sorted(k for k in params if k not in ("text", "vision"))
    left_out += [f"text/layers/{g}" for g in params["text"]["layers"] if g != "group_0"]
    left_out += [f"text/final_norm/{g}" for g in params["text"]["final_norm"] if g != "group_0"]
    report = {"workdir": os.path.abspath(a.workdir), "step": loaded.step, "out": os.path.abspath(a.out),
              "dtype": a.dtype or dense_cfg.param_dtype, "mot_groups": list(cfg.mot.groups),
              "exported_group": {"index": 0, "modalities": cfg.mot.groups[0]}, "left_out": left_out,
              "tokenizer": tok is not None, "vocab_size": dense_cfg.text.vocab_size,
              "intent_token_ids": list(cfg.tokens.intent_token_ids),
              "mindlabel_token_ids": list(cfg.tokens.mindlabel_token_ids)}
    with open(os.path.join(a.out, "export.json"), "w") as f:
        json.dump(report, f, indent=2)
    print(json.dumps(report))
    return 0
